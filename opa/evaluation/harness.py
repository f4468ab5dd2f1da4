"""Runs the comparison: scenes and perturbations once, then one cell per (method, budget, trial).

A cell builds a fresh method (seeded from run seed, trial and method name), adapts it in the
training scene within the budget, plans in the training scene and every new scene, and scores each
plan with `opa.evaluation.metrics` against ground truth. Cells run in `workers` spawned worker
processes (single-threaded BLAS and torch, so results are bit-identical for a seed), with a
progress bar; each finished cell is written to the results file at once, so an interrupted run
resumes where it stopped. Where the cells run is an `opa.backends` backend: local worker processes
(`LocalBackend`, the default) or a Ray cluster (`RayBackend`, docs/scale.md); the numbers are the same.
"""
from __future__ import annotations

import os
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from opa.evaluation.config import EvalConfig, budget_key
from opa.evaluation.results import ResultsFile, dataset_sha256, results_lock


def method_seed(seed: int, trial: int, method: str) -> int:
    return int(np.random.SeedSequence([int(seed), int(trial), zlib.crc32(method.encode())]).generate_state(1)[0] % (2**31))


@dataclass(frozen=True)
class Workload:
    """Everything a worker needs (picklable): the scenes, the corrections, where the OPA policy is."""

    config: EvalConfig
    scenes: tuple  # EvalScene, training scene first
    perturbations: Dict[int, list]
    checkpoint_path: Optional[str]
    scene_report: Optional[dict] = None  # opa.evaluation.scenes.SceneSetReport.to_dict()


_WORK: Optional[Workload] = None
_OPA_POLICY = None


def _init_worker(work: Workload) -> None:
    """Make `work` this process's workload: torch single-threaded (bit-identical numbers), and the
    policy cached for the previous workload dropped (a Ray worker process serves many runs)."""
    global _WORK, _OPA_POLICY
    import torch

    torch.set_num_threads(1)
    if work is not _WORK:
        _OPA_POLICY = None
    _WORK = work


def _cell_task(work: Workload, cell: tuple) -> dict:
    """One cell in a backend's worker process (`opa.backends`: `fn(shared, item)`), the workload
    set up once per process."""
    if work is not _WORK:
        _init_worker(work)
    return run_cell(*cell, work=work)


def _make_method(name: str, seed: int, work: Workload):
    from opa.evaluation.plugins import is_builtin_method, method_class_of
    from policies.baselines import make_method

    train = work.scenes[0]
    if not is_builtin_method(name):  # an outside method: the contract's constructor (docs/benchmark.md)
        return method_class_of(name)(seed=seed, preference=train.preference)
    if name != "opa":
        return make_method(name, seed=seed, preference=train.preference)
    global _OPA_POLICY
    from opa.runner import STEP_M, Planner
    from policies.opa.agent import OPAAgent
    from policies.opa.checkpoint_io import load_policy
    from policies.planning.ik import PandaIK

    if work.checkpoint_path is None:
        raise ValueError("method 'opa' needs a policy checkpoint (--checkpoint)")
    if _OPA_POLICY is None:
        _OPA_POLICY = load_policy(work.checkpoint_path)
    agent = OPAAgent(_OPA_POLICY, step_m=STEP_M)
    sc = train.planning
    planner = Planner(agent, PandaIK(train.robot_base), sc.carried, sc.carried_offset, plan_steps=200)
    extra = {} if work.config.adapt_objects is None else {"adapt_objects": tuple(work.config.adapt_objects)}
    return make_method("opa", seed=seed, agent=agent, planner=planner, **extra)


_SCORING = None


def _scoring(work: Workload):
    """What every plan is scored with, built once per process: the arm's IK (the executability
    projection), the task's catalogue (collisions), its success tolerances and the collision probe
    of the run's hand model."""
    global _SCORING
    if _SCORING is None or _SCORING[0] is not work.config:
        from opa.evaluation.hand_model import collision_probe
        from opa.evaluation.metrics import Tolerances
        from opa_tasks import task_class
        from policies.planning.ik import PandaIK

        cls = task_class(work.config.task)
        _SCORING = (work.config, PandaIK(work.scenes[0].robot_base), cls.CATALOGUE, Tolerances.of_task(cls),
                    collision_probe(cls.CATALOGUE, work.config.hand_model))
    return _SCORING[1:]


def score_plan(traj, sc, work: Workload) -> dict:
    """One plan made executable (same waypoint count and IK projection for every method), then scored;
    with `fixture_clearance` "lift" first lifted clear of the obstacles (`opa.evaluation.clearance`)."""
    from opa.evaluation.clearance import lift_clear
    from opa.evaluation.metrics import score_executed

    ik, catalogue, tol, probe = _scoring(work)
    if work.config.fixture_clearance == "lift":
        lifted = lift_clear(traj, sc, catalogue, ik, probe, goal_radius_m=tol.goal_radius_m)
        return score_executed(lifted.plan, sc, ik, catalogue, tol, probe, (lifted.executed, lifted.moved)).to_dict()
    return score_executed(traj, sc, ik, catalogue, tol, probe).to_dict()


class CellFailed(ValueError):
    """A method broke the contract in one cell (returned NaN, the wrong type, ...)."""


def _checked_plan(traj, method: str, scene: str):
    from policies.planning.trajopt import Trajectory

    if not isinstance(traj, Trajectory):
        raise CellFailed(f"plan() returned {type(traj).__name__} in scene {scene}, expected "
                         "policies.planning.trajopt.Trajectory")
    if len(traj) < 2:
        raise CellFailed(f"plan() returned {len(traj)} waypoint(s) in scene {scene}, expected start ... goal")
    if not (np.isfinite(traj.positions).all() and np.isfinite(traj.rotations).all()):
        raise CellFailed(f"plan() returned a trajectory with non-finite values (NaN/inf) in scene {scene}")
    return traj


def run_cell(method: str, budget: float, trial: int, work: Optional[Workload] = None) -> dict:
    """Adapt + plan + score one cell; returns its JSON record.

    A method that raises, or returns what the contract does not allow (NaN plans, non-finite
    metrics), fails the cell, not the run: the record says `"failed": true` with the error and the
    end of the traceback, holds no scenes (the tables skip it and count it as failed), and is kept
    on resume (a seeded cell fails again the same way; `--retry-failed` runs such cells again)."""
    from opa.evaluation.plugins import is_builtin_method

    work = work or _WORK
    seed = method_seed(work.config.seed, trial, method)
    # a built-in that cannot be built (e.g. opa without a checkpoint) is a configuration error: it
    # stops the run; an outside method's constructor is the method's own code, like adapt and plan
    m = _make_method(method, seed, work) if is_builtin_method(method) else None
    try:
        return _run_cell(method, budget, trial, seed, work, m)
    except Exception as exc:  # not KeyboardInterrupt (opa.cli.framework.Interrupted): that stops the run
        import traceback

        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        return {"method": method, "budget": float(budget), "trial": int(trial), "seed": seed, "scenes": [],
                "failed": True, "error": f"{type(exc).__name__}: {exc}", "traceback": "".join(tb[-3:])[-2000:]}


def _run_cell(method: str, budget: float, trial: int, seed: int, work: Workload, m=None) -> dict:
    from policies.baselines import AdaptReport, Budget

    cfg = work.config
    m = m if m is not None else _make_method(method, seed, work)
    train = work.scenes[0]
    perts = work.perturbations[trial][: m.n_perturbations]
    t0 = time.perf_counter()
    report = m.adapt(train.planning, perts, Budget(budget, cfg.clock))
    t_adapt = time.perf_counter() - t0
    if not isinstance(report, AdaptReport):
        raise CellFailed(f"adapt() returned {type(report).__name__}, expected policies.baselines.AdaptReport")
    scenes = []
    for sc in work.scenes:
        t1 = time.perf_counter()
        traj = _checked_plan(m.plan(sc.planning), method, sc.label)
        scored = score_plan(traj, sc, work)
        bad = [k for k, v in scored.items() if isinstance(v, float) and not np.isfinite(v)]
        if bad:
            raise CellFailed(f"metrics {bad} are not finite in scene {sc.label}")
        scenes.append({"kind": sc.kind, "scene": sc.label, "scene_seed": sc.scene_seed, **scored,
                       "plan_wall_s": time.perf_counter() - t1, "waypoints": len(traj)})
    return {"method": method, "budget": float(budget), "trial": int(trial), "seed": seed, "scenes": scenes,
            "adapt": report.to_dict(), "adapt_wall_s": t_adapt, "n_perturbations": len(perts)}


def prepare(config: EvalConfig, perturbations_path: Optional[Path] = None, log=print,
            checkpoint_path: Optional[str] = None, check_scenes=None) -> Workload:
    """Build the scenes (simulator, renderer for perception) and the perturbations of every trial.

    checkpoint_path: the (verified, snapshotted) checkpoint file `opa` uses; default: the file
    `config.checkpoint` resolves to, used in place. check_scenes(scene report dict): called once the
    scenes are built, before anything is written (a resumed file refuses other scenes)."""
    from opa.evaluation.hand_model import collision_probe
    from opa.evaluation.perturbations import dataset_trials, kinematic_trials, resolve_source, save_perturbations
    from opa.evaluation.scenes import build_scenes
    from opa_tasks import task_class

    pref = config.hidden_preference()
    t0 = time.perf_counter()
    # feasibility is judged with the hand the plans will be scored with
    probe = collision_probe(task_class(config.task).CATALOGUE, config.hand_model)
    scenes, report = build_scenes(config.task, config.scenes, config.seed, config.poses, pref, config.steps,
                                  config.scene_set, probe=probe)
    if config.pose_noise is not None:  # `opa eval robustness`: the gt graphs, noised
        from opa.evaluation.noise import noised_scenes

        scenes = noised_scenes(scenes, config.pose_noise, config.seed)
    log(f"built {len(scenes)} feasible scenes ({config.poses} poses, scene set {config.scene_set}) in "
        f"{time.perf_counter() - t0:.1f} s; {len(report.rejected)} infeasible scene(s) replaced")
    if config.pose_noise is not None:
        log("pose noise (position mm, rotation deg, drop rate) {} on every scene graph".format(config.pose_noise))
    for sc in scenes:
        if sc.planning.graph.missing:
            log(f"  scene {sc.planning.name}: not perceived: {list(sc.planning.graph.missing)}")
    if check_scenes is not None:
        check_scenes(report.to_dict())
    source = config.perturbations if config.perturbations == "kinematic" or config.perturbations.endswith(".h5") \
        else resolve_source(config.perturbations, config.task, pref)
    if source == "kinematic":
        perts = kinematic_trials(scenes[0], config.trials, config.seed, config.task)
    else:
        perts = dataset_trials(source, config.task, config.trials, pref)
    log(f"perturbations: {source} ({config.trials} trial(s) x {len(perts[0])})")
    if perturbations_path is not None:
        save_perturbations(Path(perturbations_path), perts, source)
    ckpt = None
    if "opa" in config.methods:
        import checkpoints

        ckpt = checkpoint_path or str(checkpoints.resolve(config.checkpoint))
    return Workload(config, tuple(scenes), perts, ckpt, report.to_dict())


def verify_checkpoint(path: Path, shown: Optional[Path] = None) -> None:
    """Load the policy in `path` once and check every weight is finite; ValueError naming `shown`
    (the user's file, not a private copy) and the tensor."""
    import torch

    from policies.opa.checkpoint_io import load_policy

    shown = Path(shown or path)
    try:
        policy = load_policy(path)
    except (ValueError, FileNotFoundError) as exc:
        raise ValueError(f"--checkpoint {shown}: " + str(exc).replace(str(path), str(shown))) from None
    for name, t in policy.state_dict().items():
        if torch.is_floating_point(t) and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise ValueError(f"--checkpoint {shown}: tensor {name!r} has {bad} non-finite value(s) (NaN/inf) of "
                             f"{t.numel()}; the file is corrupt or from a diverged training run")


def _snapshot_checkpoint(name: str, folder: Path, log) -> Tuple[str, str]:
    """A private, verified copy of the checkpoint file in `folder` (the caller's temporary folder,
    removed on every exit path), so every cell of the run uses the same weights even if the file is
    replaced meanwhile. Returns (copy, its sha256)."""
    import shutil

    import checkpoints
    from checkpoints.download import sha256_file

    src = checkpoints.resolve(name)
    dst = Path(folder) / src.name
    shutil.copyfile(src, dst)
    verify_checkpoint(dst, shown=src)
    sha = sha256_file(dst)
    log(f"checkpoint {name}: {src} sha256 {sha}")
    return str(dst), sha


def _checkpoint_sha(name: str) -> Optional[str]:
    """sha256 of the file `name` resolves to, None if it does not resolve (only `opa` needs it)."""
    import checkpoints
    from checkpoints.download import sha256_file

    try:
        return sha256_file(checkpoints.resolve(name))
    except Exception:
        return None


def resolve_config(config: EvalConfig) -> EvalConfig:
    """`config` with --perturbations resolved ('auto' -> 'kinematic' or the dataset path), so the
    results file records the source actually used."""
    from dataclasses import replace

    from opa.evaluation.perturbations import resolve_source

    return replace(config, perturbations=resolve_source(config.perturbations, config.task, config.hidden_preference()))


def run_identity(config: EvalConfig, checkpoint_sha256: Optional[str]) -> dict:
    """The identity a results file is compared on: files by content, defaults made explicit."""
    from opa.evaluation.config import normalised_identity, task_default_preference

    if config.perturbations != "kinematic" and not config.perturbations.endswith(".h5"):  # 'auto' of a prepared workload
        config = resolve_config(config)
    identity = dict(config.identity(), perturbations=config.perturbations)
    from opa.evaluation.plugins import builtin_method_settings, method_identities, poses_identity

    identity["poses"] = poses_identity(config.poses)  # an outside estimator: by its code, not its name
    plugins = method_identities(config.methods)
    if plugins:  # outside methods: by their code (merged with a resumed file's, results.ResultsFile)
        identity["plugins"] = plugins
    settings = builtin_method_settings(config.methods)
    if settings:  # built-in methods: by their settings (merged the same way)
        identity["method_settings"] = settings
    return normalised_identity(identity, checkpoint_sha256=checkpoint_sha256,
                               dataset_sha256=dataset_sha256(config.perturbations),
                               default_preference=task_default_preference(config.task).to_dict())


def run(config: EvalConfig, json_path: Path, *, progress: bool = True, log=print,
        work: Optional[Workload] = None, backend: Any = None) -> ResultsFile:
    """Run every cell of `config` not yet in `json_path` (resuming), saving after each.

    backend: where the cells run (`opa.backends.LocalBackend` / `RayBackend`); default: local
    worker processes (`config.workers`), or with a prepared `work` and no backend, this process.
    The backend is connected first, so an unreachable Ray cluster is refused before anything is
    prepared or written.

    The results file is locked for the whole run (a second run on it is refused); the checkpoint
    is copied into a temporary folder that is removed on every exit path. On the first SIGINT /
    SIGTERM (`opa.cli.framework.Interrupted`, raised by the CLI's handlers) pending cells are cancelled,
    the workers terminated, the finished cells written, and Interrupted is re-raised saying so."""
    import tempfile
    from contextlib import nullcontext

    from opa.backends import LocalBackend
    from opa.cli.framework import remove_stale_temp_dirs

    json_path = Path(json_path)
    remove_stale_temp_dirs(Path(tempfile.gettempdir()), "opa-eval-")
    if backend is None and work is None:
        backend = LocalBackend(config.workers)
    with (backend if backend is not None else nullcontext()), results_lock(json_path), \
            tempfile.TemporaryDirectory(prefix=f"opa-eval-{os.getpid()}-") as tmp:
        return _run_locked(config, json_path, progress, log, work, Path(tmp), backend)


def _run_locked(config: EvalConfig, json_path: Path, progress: bool, log, work: Optional[Workload], tmp: Path,
                backend: Any) -> ResultsFile:
    from opa.cli.framework import Interrupted

    prepared = work is not None
    ckpt_copy = None
    if not prepared:
        config = resolve_config(config)
        if "opa" in config.methods:  # load and verify it before anything is prepared or written
            ckpt_copy, ckpt_sha = _snapshot_checkpoint(config.checkpoint, tmp, log)
        else:
            ckpt_sha = _checkpoint_sha(config.checkpoint)
    else:  # a prepared workload (tests, calibration) fixes the perturbation source
        from dataclasses import replace

        from checkpoints.download import sha256_file

        config = replace(config, perturbations=work.config.perturbations)
        ckpt_sha = sha256_file(Path(work.checkpoint_path)) if work.checkpoint_path else _checkpoint_sha(config.checkpoint)
    # refuses a file of another configuration before any work
    results = ResultsFile(json_path, config, identity=run_identity(config, ckpt_sha))
    existed = json_path.exists()
    todo = [c for c in config.cells() if not results.done(*c)]
    log(f"{len(config.cells()) - len(todo)} of {len(config.cells())} cells already in {json_path}; running {len(todo)}")
    if not todo:
        results.save()
        return results
    n_before = len(results.cells)
    bar = None
    t0 = time.perf_counter()
    same_scenes = False  # a file of other scenes is refused untouched
    try:
        if work is None:
            work = prepare(config, json_path.with_name(json_path.stem + ".perturbations.json"), log,
                           checkpoint_path=ckpt_copy, check_scenes=results.adopt_scenes)
        else:
            results.adopt_scenes(work.scene_report)
        same_scenes = True
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="cells", unit="cell", disable=not progress, file=sys.stderr)
        if backend is None:  # a prepared workload and no backend (tests): this process
            _init_worker(work)
            for c in todo:
                _add_cell(results, c, run_cell(*c, work=work), bar)
        else:
            from contextlib import closing

            from opa.evaluation.shipping import run_shipped, ship

            local = getattr(backend, "name", "") == "local"  # same file system: the workload as it is
            fn, shared = (_cell_task, work) if local else (run_shipped, ship(work, _cell_task))
            with closing(backend.map_unordered(fn, shared, todo)) as finished:
                for c, record in finished:
                    _add_cell(results, c, record, bar)
    except Interrupted as exc:
        new = len(results.cells) - n_before
        left = len(todo) - new
        raise exc.with_kept(
            f"kept {len(results.cells)} finished cell(s) in {json_path} ({new} from this run); {left} cell(s) not run. "
            "Run the same command again to resume") from None
    finally:
        if bar is not None:
            bar.close()
        results.wall_time_s += time.perf_counter() - t0
        if same_scenes and (existed or len(results.cells) > n_before):  # nothing finished: write nothing
            results.save()
    return results


def _add_cell(results: ResultsFile, cell: tuple, record: dict, bar) -> None:
    """Write one finished cell: exactly once (a second result for a cell would be a backend's bug,
    e.g. a retried task counted twice, and is refused rather than silently overwriting)."""
    if results.done(*cell):
        raise RuntimeError(f"cell {cell} finished twice in one run; the results file keeps the first")
    results.add(record)
    results.save()
    bar.set_postfix_str(f"{cell[0]} {budget_key(cell[1])}s t{cell[2]}")
    bar.update()
