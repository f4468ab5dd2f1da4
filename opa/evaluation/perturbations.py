"""The human corrections each trial learns from, all recorded in the training scene.

Sources (`--perturbations`):

* a dataset file (``PATH.h5``, the perturbation-replay format of `opa.dataset.format`), or "auto": the
  shipped dataset of the task in ``opa_tasks/data/`` when there is one and its preference is the
  evaluated one. Trial t uses episodes t, t+1, ..., t+K-1 (cyclically), K = the most any method
  needs (10); a method that needs fewer takes the first ones (so with the 10 shipped episodes,
  OPA and Online get episode t in trial t, FERL and Unified all ten).
* "kinematic" (and "auto" without a matching dataset): the simulated human's path model
  (`opa_tasks.human.SimulatedHuman.plan_path`, with its default noise) from a point of the robot's
  straight start-goal motion (taken over at a seeded 15-45 % of the way) to the preferred pose
  (`opa_tasks.human.preferred_carried_pose`). Kinematic only: the robot is not simulated while the
  human drags it, so there is no contact or IK tracking error. These are saved next to the results.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from opa_tasks import shipped_dataset
from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference

PER_TRIAL = 10  # FERL and Unified get ten corrections, OPA and Online one (the paper's protocol)
REPO = Path(__file__).resolve().parents[2]


def _same_preference(a: Preference, b: Preference) -> bool:
    return (a.target == b.target and abs(a.distance - b.distance) < 1e-9 and a.care_orientation == b.care_orientation
            and abs(abs(float(np.dot(a.relative_orientation_wxyz, b.relative_orientation_wxyz))) - 1.0) < 1e-9)


def resolve_source(source: str, task: str, preference: Preference) -> str:
    """"kinematic" or the dataset path to use, from the --perturbations value."""
    if source == "kinematic":
        return "kinematic"
    if source == "auto":
        try:
            path = shipped_dataset(task)
        except FileNotFoundError:  # no dataset shipped for the task: kinematic perturbations
            return "kinematic"
        from opa.dataset.format import load_dataset

        ds = load_dataset(path, task)
        prefs = [p.preference for p in ds.perturbations() if p.preference is not None]
        ok = prefs and all(_same_preference(p, preference) for p in prefs)
        return str(path.relative_to(REPO)) if ok else "kinematic"  # repo-relative: the same on every clone
    path = Path(source)
    if path.suffix != ".h5":
        raise ValueError(f"--perturbations must be 'auto', 'kinematic' or a dataset file PATH.h5, got {source!r}")
    if not path.is_file():
        raise FileNotFoundError(f"--perturbations: dataset file {path} does not exist")
    return str(path)


def dataset_trials(path: str, task: str, trials: int, preference: Preference) -> Dict[int, List[Perturbation]]:
    from opa.dataset.format import load_dataset

    if not Path(path).is_file() and (REPO / path).is_file():
        path = str(REPO / path)
    perts = load_dataset(path, task).perturbations()
    if not perts:
        raise ValueError(f"--perturbations: dataset {path} has no episodes")
    for i, p in enumerate(perts):
        if p.preference is not None and not _same_preference(p.preference, preference):
            raise ValueError(f"--perturbations: episode {i} of {path} was recorded for preference {p.preference.to_dict()}, "
                             f"not the evaluated {preference.to_dict()}; use --perturbations kinematic or record a dataset")
    return {t: [perts[(t + j) % len(perts)] for j in range(PER_TRIAL)] for t in range(trials)}


def kinematic_trials(train_scene, trials: int, seed: int, task: str) -> Dict[int, List[Perturbation]]:
    """PER_TRIAL simulated-human corrections per trial in the training scene (see module doc)."""
    from opa_tasks.human import SimulatedHuman, preferred_carried_pose
    from policies.planning.trajopt import straight_line

    sc = train_scene.planning
    pref = train_scene.preference
    target = train_scene.gt_poses[pref.target]  # the human sees the real scene
    off = sc.carried_offset
    n_line = max(int(np.ceil(sc.start.distance_to(sc.goal) / 0.01)), 2)  # robot moving 1 cm per control step
    line = straight_line(sc.start, sc.goal, n_line + 1).poses()
    out = {}
    for t in range(trials):
        perts = []
        for j in range(PER_TRIAL):
            rng = np.random.default_rng([int(seed), t, j])
            k = int(rng.uniform(0.15, 0.45) * n_line)
            here = line[k]
            goal = preferred_carried_pose(pref, target, here * off) * off.inv()
            human = SimulatedHuman(seed=int(rng.integers(0, 2**31 - 1)))
            path = [here] + human.plan_path(here, goal, 20.0)
            perts.append(Perturbation(tuple(path), k, k + len(path) - 1, pref, None,
                                      {"human_seed": float(human.seed), **human.noise.to_dict()}, off, task))
        out[t] = perts
    return out


def save_perturbations(path: Path, trials: Dict[int, Sequence[Perturbation]], source: str) -> None:
    """JSON record of the corrections used (TCP poses [x y z qw qx qy qz])."""
    doc = {"source": source, "trials": {str(t): [{"poses": [p.to_list() for p in pert.poses],
                                                  "start_step": pert.start_step, "end_step": pert.end_step,
                                                  "carried_offset": pert.carried_offset.to_list(),
                                                  "noise": pert.noise} for pert in ps]
                                        for t, ps in trials.items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc))
    tmp.replace(path)
