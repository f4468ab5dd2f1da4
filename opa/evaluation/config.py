"""What one `opa eval adaptation` run is, validated (bad input -> ValueError naming the flag)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Optional, Tuple

import numpy as np

from policies.budget import CLOCKS

POSES = ("gt", "perception")
# Version of the evaluation protocol: scenes, rules and metrics. 2: paper-scale feasible new scenes,
# metrics on every method's executed-feasible plan, no warm start from the training correction.
PROTOCOL = 2
NOISE_KEYS = ("noise_pos_mm", "noise_rot_deg", "drop_rate")  # of EvalConfig.pose_noise
CLEARANCE_MODES = ("none", "lift")  # EvalConfig.fixture_clearance (opa.evaluation.clearance)
# Version of the "lift" rule (opa.evaluation.clearance), in a lift run's identity. 3: the plan's
# execution (the executability projection) lifted and judged (issue 11's twenty-fourth round); 2: the
# protocol's waypoints lifted and the lifted plan checked as planned (twenty-third round); a lift file
# that names none was scored by rule 1 (dense poses lifted, then resampled). A file of another rule is
# refused on resume and in a merge.
CLEARANCE_RULE = 3
HAND_MODELS = ("spheres", "hull")  # EvalConfig.hand_model (opa.evaluation.hand_model)
# The protocol's hand since issue 11's twenty-second round: the simulator's hulls
DEFAULT_HAND_MODEL = "hull"
UNNAMED_HAND_MODEL = "spheres"  # the hand of a file that names none: the default before


def budget_key(b: float) -> str:
    """JSON key of a budget: "1", "120", "0.2"."""
    return format(float(b), "g")


def parse_number_list(text: str, flag: str, ok, rule: str, example: str) -> Tuple[float, ...]:
    """A comma-separated list of numbers, each passing `ok` (ValueError naming `flag`, the `rule`
    and an `example`); duplicates dropped, order kept."""
    out = []
    for tok in str(text).split(","):
        tok = tok.strip()
        try:
            v = float(tok)
        except ValueError:
            raise ValueError(f"{flag}: {tok!r} is not a number (e.g. {flag} {example})") from None
        if not (np.isfinite(v) and ok(v)):
            raise ValueError(f"{flag}: every value must be {rule}, got {tok}")
        out.append(v)
    if not out:
        raise ValueError(f"{flag}: give at least one value, e.g. {flag} {example}")
    return tuple(dict.fromkeys(out))


def parse_names(text: str) -> Tuple[str, ...]:
    """A comma-separated list of names, blanks dropped, duplicates dropped, order kept."""
    return tuple(dict.fromkeys(t.strip() for t in str(text).split(",") if t.strip()))


def parse_budgets(text: str) -> Tuple[float, ...]:
    return parse_number_list(text, "--budgets", lambda b: b > 0, "> 0 seconds", "1,10,30,60,120")


def parse_methods(text: str) -> Tuple[str, ...]:
    """--methods: built-in names, `module:attr` import paths and entry-point names (group
    `opa.methods`); every outside one imported and checked against the contract here, so a
    wrong one is refused before any scene is built."""
    from opa.evaluation.plugins import METHOD_GROUP, _entry_points, load_method
    from policies.baselines import METHODS

    names = parse_names(text)
    eps = _entry_points(METHOD_GROUP)
    unknown = [n for n in names if n not in METHODS and ":" not in n and n not in eps]
    if unknown or not names:
        raise ValueError(f"--methods: unknown method(s) {unknown or [text]}; allowed: {','.join(METHODS)}, a "
                         f"'module:attr' import path, or an installed entry point of group {METHOD_GROUP!r} "
                         f"(installed: {sorted(eps)})")
    for n in names:
        if n not in METHODS:
            load_method(n)
    return tuple(dict.fromkeys(names))


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation. Fields in `identity()` decide the numbers of every cell; a results file
    made with a different identity is refused on resume. methods / budgets / trials only choose
    which cells are run."""

    task: str
    methods: Tuple[str, ...]
    budgets: Tuple[float, ...]
    scenes: int = 5
    trials: int = 3
    seed: int = 0
    poses: str = "gt"
    preference: Optional[dict] = None  # the parsed Preference as a dict, None: the task's default
    clock: str = "work"
    perturbations: str = "auto"
    steps: int = 30
    checkpoint: str = "opa_3d"
    workers: int = 1
    scene_set: str = "random"  # "random" (seeded paper-scale scenes) or a task's fixed set, e.g. "paper"
    adapt_objects: Optional[Tuple[str, ...]] = None  # OPA's oracle attribution (None: OPA attributes itself)
    # `opa eval robustness`: (position mm, rotation deg, drop rate) of the noise put on the gt scene
    # graphs (opa.evaluation.robustness); None: none (zero noise is None, the plain gt run)
    pose_noise: Optional[Tuple[float, float, float]] = None
    # "lift": a plan whose execution touches an object the preference is not about is lifted clear of it
    # before it is scored, whatever the method (opa.evaluation.clearance); "none": plans are scored as they are (the default)
    fixture_clearance: str = "none"
    # what the collision check takes the gripper to be: "hull", the hand's and link 7's collision hulls
    # as well as the spheres (the default), or "spheres" on the TCP's axis only (opa.evaluation.hand_model)
    hand_model: str = DEFAULT_HAND_MODEL

    def __post_init__(self) -> None:
        # "gt", "perception" or an outside estimator (checked when loaded: opa.evaluation.plugins)
        if not isinstance(self.poses, str) or not self.poses.strip():
            raise ValueError(f"--poses must be one of {list(POSES)}, a 'module:attr' import path or an "
                             f"opa.perception entry point, got {self.poses!r}")
        if self.pose_noise is not None and (len(self.pose_noise) != 3 or self.poses != "gt"
                                            or not all(np.isfinite(v) and v >= 0 for v in self.pose_noise)):
            raise ValueError(f"pose noise must be 3 finite values >= 0 on gt poses, got {self.pose_noise!r} "
                             f"(poses {self.poses!r})")
        if self.clock not in CLOCKS:
            raise ValueError(f"--clock must be one of {list(CLOCKS)}, got {self.clock!r}")
        if self.fixture_clearance not in CLEARANCE_MODES:
            raise ValueError(f"--fixture-clearance must be one of {list(CLEARANCE_MODES)}, got {self.fixture_clearance!r}")
        if self.hand_model not in HAND_MODELS:
            raise ValueError(f"--hand-model must be one of {list(HAND_MODELS)}, got {self.hand_model!r}")
        for name, v, lo in (("--scenes", self.scenes, 0), ("--trials", self.trials, 1), ("--workers", self.workers, 1),
                            ("--steps", self.steps, 3)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if not self.methods:
            raise ValueError("--methods: give at least one method")
        if not self.budgets or any(not (b > 0) for b in self.budgets):
            raise ValueError(f"--budgets must all be > 0 seconds, got {list(self.budgets)}")

    def identity(self) -> dict:
        return {"protocol": PROTOCOL, "task": self.task, "scenes": int(self.scenes), "seed": int(self.seed),
                "poses": self.poses, "preference": self.preference, "clock": self.clock,
                "perturbations": self.perturbations, "steps": int(self.steps), "checkpoint": self.checkpoint,
                "scene_set": self.scene_set,
                "adapt_objects": list(self.adapt_objects) if self.adapt_objects is not None else None,
                **({} if self.pose_noise is None else {"pose_noise": dict(zip(NOISE_KEYS, map(float, self.pose_noise)))}),
                # only when on: files written before the option existed keep their identity
                **({} if self.fixture_clearance == "none" else {"fixture_clearance": self.fixture_clearance,
                                                                 "clearance_rule": CLEARANCE_RULE}),
                # named unless "spheres", the hand of every file written before the option existed
                **({} if self.hand_model == UNNAMED_HAND_MODEL else {"hand_model": self.hand_model})}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["methods"], d["budgets"] = list(self.methods), [float(b) for b in self.budgets]
        d["adapt_objects"] = list(self.adapt_objects) if self.adapt_objects is not None else None
        d["pose_noise"] = list(self.pose_noise) if self.pose_noise is not None else None
        return d

    def hidden_preference(self):
        """The preference the simulated human holds: the given one, else the task's default."""
        from opa_tasks.preference import Preference

        return Preference.from_dict(self.preference) if self.preference is not None else task_default_preference(self.task)

    def cells(self):
        """(method, budget, trial) of every cell, in a fixed order."""
        return [(m, b, t) for b in self.budgets for m in self.methods for t in range(self.trials)]


def normalised_identity(identity: dict, *, checkpoint_sha256: Optional[str] = None,
                        dataset_sha256: Optional[str] = None, default_preference: Optional[dict] = None) -> dict:
    """`identity` with what names a file replaced by the file's content, so equivalent runs compare
    equal and a changed file does not: the checkpoint (registry name or path) by its sha256; a
    dataset (relative or absolute path) by its sha256; no preference by the task's default one."""
    out = dict(identity)
    if "checkpoint" in out:
        out["checkpoint"] = {"sha256": checkpoint_sha256} if checkpoint_sha256 else {"unresolved": out["checkpoint"]}
    if out.get("perturbations") not in (None, "kinematic"):
        out["perturbations"] = {"dataset_sha256": dataset_sha256}
    if out.get("preference") is None and default_preference is not None:
        out["preference"] = dict(default_preference)
    return out


def cell_key(method: str, budget: float, trial: int) -> str:
    return f"{method}|{budget_key(budget)}|{trial}"


def parse_preference_json(text: Optional[str], task: str):
    """--preference JSON -> Preference merged with the task's default (THE parser: Preference.from_json)."""
    from opa_tasks import parse_preference

    return None if text is None else parse_preference(task, text)


ADAPT_TARGET = "target"  # --adapt-objects keyword: the hidden preference's target object, per task


def parse_rerun(text: Optional[str], methods: Tuple[str, ...]) -> Tuple[str, ...]:
    """--rerun METHODS: methods of the run whose cells are computed again (ValueError naming the flag)."""
    if text is None:
        return ()
    names = parse_names(text)
    bad = [n for n in names if n not in methods]
    if bad or not names:
        raise ValueError(f"--rerun: {bad or [text]} not among --methods {','.join(methods)}; --rerun names methods "
                         "of this run (their cells are computed again, e.g. --rerun opa)")
    return names


def parse_adapt_objects(text: Optional[str], task: str, preference=None) -> Optional[Tuple[str, ...]]:
    """--adapt-objects NAMES (comma-separated catalogue objects) -> tuple, None when not given.

    The keyword `target` stands for the preference's target object (`preference`, default the
    task's): the paper's oracle attribution, one spelling for every task (so `--task all` takes it);
    an object of the task that is itself called "target" wins over the keyword."""
    if text is None:
        return None
    from opa_tasks import task_class

    cls = task_class(task)
    allowed = [o.name for o in cls.CATALOGUE.objects if o.role != "carried"]
    names = parse_names(text)
    if ADAPT_TARGET in names and ADAPT_TARGET not in allowed:
        goal = (preference or cls.DEFAULT_PREFERENCE).target
        names = tuple(dict.fromkeys(goal if n == ADAPT_TARGET else n for n in names))
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ValueError(f"--adapt-objects: {list(bad) or [text]} not objects of {task}; allowed: {allowed} "
                         f"or '{ADAPT_TARGET}' (the preference's target)")
    return names


def task_default_preference(task: str):
    from opa_tasks import task_class

    return task_class(task).DEFAULT_PREFERENCE


def canonical_json(d) -> str:
    """One text per value whatever the key order: how stored configurations are compared."""
    return json.dumps(d, sort_keys=True)
