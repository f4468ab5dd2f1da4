"""Evaluation scenes from the task env: the training scene plus paper-scale new ones, each feasible.

Each `EvalScene` holds what a method may see (`planning`: object poses from ground truth or from
perception, start/goal, carried offset) and what the metrics are computed against (ground-truth
poses, the preference, the carried object's goal). Scenes are built once in the main process
(simulator + renderer), then shipped to the worker processes, which need no simulator.

Scene sets (`--scene-set`): "random" — the task's seeded new-scene sampler (paper-scale
displacements, see the task's Randomizations); any other name — a fixed set of the task
(`env.scene_set(name)`, e.g. "paper": the authors' five CanInspection test scenes).

Feasibility: a new scene is only used if a plan that meets the preference exists there under the
protocol's own rules. The check (`feasible`) tries plans through the preferred pose (approached
from several sides, as drawn and optimised with Online*'s true-feature reward), each made
executable and scored by `opa.evaluation.metrics`; one must reach `preference_success`. A random
scene that fails is replaced by the next seed (recorded in `SceneSetReport.rejected`); a fixed set
or a training scene that fails is an error naming the scene and the preference.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from opa_tasks import make, task_class
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference
from policies.baselines.base import PlanningScene

SCENE_SET_RANDOM = "random"
MAX_TRIES_PER_SCENE = 5  # random scenes tried per scene kept, before the preference is called infeasible


def scene_sets(task: str) -> Tuple[str, ...]:
    """Scene sets `--scene-set` accepts for `task`."""
    return (SCENE_SET_RANDOM,) + tuple(getattr(task_class(task), "SCENE_SETS", ()))


def check_scene_set(task: str, name: str) -> str:
    allowed = scene_sets(task)
    if name not in allowed:
        raise ValueError(f"--scene-set: {name!r} is not a scene set of {task}; allowed: {list(allowed)}")
    return name


def new_scene_seeds(seed: int, n: int) -> List[int]:
    """Candidate scene seeds of run seed `seed` (disjoint across run seeds < 1000)."""
    return [1000 * (int(seed) + 1) + i for i in range(n)]


@dataclass(frozen=True)
class EvalScene:
    kind: str  # "original" (training scene, where the perturbations happened) or "new"
    scene_seed: Optional[int]
    planning: PlanningScene
    gt_poses: Dict[str, Pose]
    preference: Preference
    goal_carried: Pose
    robot_base: Pose
    perception_warnings: tuple = ()
    label: str = ""  # "original", "new-<seed>" or "<set>-<index>"
    start_qpos: Optional[tuple] = None  # the arm's 7 joints at reset: where every executable plan starts


@dataclass
class SceneSetReport:
    """How the new scenes were chosen: kept labels, rejected (infeasible) labels, and the digest of
    what the kept scenes are (`layouts_sha256`; None until the scenes are built)."""

    scene_set: str
    kept: List[str] = field(default_factory=list)
    rejected: List[str] = field(default_factory=list)
    layouts_sha256: Optional[str] = None

    def to_dict(self) -> dict:
        tried = len(self.kept) + len(self.rejected)
        d = {"scene_set": self.scene_set, "kept": list(self.kept), "rejected": list(self.rejected),
             "rejection_rate": (len(self.rejected) / tried) if tried else 0.0}
        if self.layouts_sha256 is not None:
            d["layouts_sha256"] = self.layouts_sha256
        return d


LAYOUT_DECIMALS = 5  # 10 um: the last bits of a float32 pose read back from the simulator do not make another scene


def layouts_sha256(scenes: List["EvalScene"]) -> str:
    """sha256 of what the scenes are: every scene's label, ground-truth object poses, start, goal and
    preference. A scene label names a sampler draw, not its content: when a task's scene rules
    change, "new-1009" is another scene, and a results file resumed across the change would mix them."""
    import hashlib
    import json

    def pose(p: Pose) -> list:
        return [round(float(v), LAYOUT_DECIMALS) + 0.0 for v in (*p.p, *p.q)]  # + 0.0: no "-0.0"

    rows = [{"label": sc.label, "objects": {n: pose(p) for n, p in sorted(sc.gt_poses.items())},
             "start": pose(sc.planning.start), "goal": pose(sc.planning.goal), "preference": sc.preference.to_dict()}
            for sc in scenes]
    return hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


def oracle_plans(scene: EvalScene):
    """Candidate plans that meet the preference by construction (TCP Trajectories, cheapest first):
    start -> the preferred pose -> goal, with the preferred pose on the side of the target facing
    the straight start-goal line, the start, the goal, the robot's shoulder or straight above; each
    as drawn, then optimised with Online*'s reward (the true features, known weights)."""
    import numpy as np
    import torch

    from opa_tasks.human import preferred_carried_pose
    from policies.baselines.base import resample
    from policies.baselines.features import true_features
    from policies.planning.ik import PANDA_SHOULDER_HEIGHT_M
    from policies.planning.trajopt import carried_poses_torch, optimise_reward, straight_line

    sc, pref = scene.planning, scene.preference
    off = sc.carried_offset
    target = scene.gt_poses[pref.target]
    line = [p * off for p in straight_line(sc.start, sc.goal, sc.steps).poses()]
    nearest = min(line, key=lambda p: abs(np.linalg.norm(p.p - target.p) - pref.distance))
    shoulder = scene.robot_base.transform_points(np.array([[0.0, 0.0, PANDA_SHOULDER_HEIGHT_M]]))[0]
    refs = [nearest.p, line[0].p, line[-1].p, shoulder, target.p + np.array([0.0, 0.0, 1.0])]
    vias = [preferred_carried_pose(pref, target, Pose(r, nearest.q)) * off.inv() for r in refs]
    drawn = [resample([sc.start, v, sc.goal], sc.steps) for v in vias]
    yield from drawn
    fs = true_features(scene.gt_poses, pref.target, pref.distance, pref.relative_orientation_wxyz)
    weights = torch.tensor([4.0, 4.0 if pref.care_orientation else 0.0], dtype=torch.float64)

    def reward(p, R):
        cp, cR = carried_poses_torch(p, R, off)
        return -(weights * fs(cp, cR)).sum()

    for init in drawn:
        yield optimise_reward(reward, sc.start, sc.goal, sc.steps, sc.step_limits(), init=init, smoothness=0.05,
                              max_iter=80).trajectory


def feasible(scene: EvalScene, ik, catalogue, tolerances, probe=None) -> Tuple[bool, dict]:
    """Whether a plan meeting the preference exists in `scene` (see the module doc): the first of
    `oracle_plans` whose executable version reaches `preference_success`, and its metrics (else the
    metrics of the last candidate). probe: the collision check's (default: the protocol's hand,
    `opa.evaluation.hand_model`)."""
    from opa.evaluation.metrics import score_executed

    met = None
    for plan in oracle_plans(scene):
        met = score_executed(plan, scene, ik, catalogue, tolerances, probe)
        if met.preference_success:
            break
    return met.preference_success, met.to_dict()


def screen_new_scenes(env, candidates, n: int, ik, steps: int = 30, options: Optional[dict] = None, *,
                      estimator=None, poses: str = "gt", run_seed: int = 0, check: bool = True,
                      progress=None, probe=None) -> Tuple[List[EvalScene], SceneSetReport]:
    """The protocol's rule for new scenes, on an open env: of the candidate scene seeds, in order, the
    first `n` whose scene is `feasible` for the env's preference (`options`: extra reset options,
    e.g. {"preference": ...}); `check=False` keeps every one. Returns the kept scenes (what `poses` /
    `estimator` sees of each) and the report (kept and rejected as "new-<seed>" labels); fewer than
    `n` kept when the candidates run out (the caller says what that means). Used by `build_scenes`
    and `opa demo`."""
    from opa.evaluation.metrics import Tolerances
    from opa.evaluation.plugins import load_estimator

    u = env.unwrapped
    if estimator is None:
        estimator, _ = load_estimator(poses)
    tol = Tolerances.of_task(type(u))
    report, kept = SceneSetReport(SCENE_SET_RANDOM), []
    for s in candidates:
        if len(kept) >= n:
            break
        obs, _ = env.reset(seed=int(run_seed), options={"scene": "new", "scene_seed": int(s), **(options or {})})
        sc = _eval_scene(env, obs, "new", s, f"new-{s}", estimator, poses, steps, run_seed)
        if progress is not None:
            progress("new", sc.label)
        ok = not check or feasible(sc, ik, u.catalogue, tol, probe)[0]
        (report.kept if ok else report.rejected).append(sc.label)
        if ok:
            kept.append(sc)
    return kept, report


def _eval_scene(env, obs, kind: str, seed: Optional[int], label: str, estimator, poses: str, steps: int,
                run_seed: int) -> EvalScene:
    """estimator: the `--poses` one (`opa.evaluation.plugins.load_estimator`): what the method sees."""
    from opa.evaluation.plugins import estimate_graph

    u = env.unwrapped
    graph = estimate_graph(estimator, poses, env, obs, label, run_seed)
    q0 = tuple(float(v) for v in u.agent.robot.get_qpos()[0, :7])
    planning = PlanningScene(graph, u.start_tcp_pose, u.goal_tcp_pose, u.carried_name, u.carried_offset,
                             steps=steps, name=label, roles={o.name: o.role for o in u.catalogue.objects},
                             start_qpos=q0)
    return EvalScene(kind, seed, planning, u.ground_truth_poses(), u.preference, u.goal_carried_pose,
                     Pose.from_sapien(u.agent.robot.pose), tuple(getattr(graph, "warnings", ())), label, q0)


def build_scenes(task: str, n_new: int, seed: int, poses: str, preference: Optional[Preference], steps: int,
                 scene_set: str = SCENE_SET_RANDOM, progress=None, check: bool = True,
                 replace_infeasible: bool = True, probe=None) -> Tuple[List[EvalScene], SceneSetReport]:
    """The training scene and `n_new` feasible new scenes (a fixed set: all of its scenes); with
    `replace_infeasible=False` exactly the first `n_new` candidate seeds, infeasible ones reported
    (and kept out of the list) instead of replaced (`opa tasks stats`). poses: "gt", "perception"
    or an outside estimator (`opa.evaluation.plugins`); an estimator that uses cameras gets one
    RGB-D frame of the task's cameras at reset (the robot at its start pose). probe: the collision
    check's (`opa.evaluation.hand_model.collision_probe`; default: the protocol's hand)."""
    from opa.evaluation.metrics import Tolerances
    from opa.evaluation.plugins import load_estimator
    from perception.contract import uses_cameras
    from policies.planning.ik import PandaIK

    check_scene_set(task, scene_set)
    estimator, _ = load_estimator(poses)
    env = make(task, obs_mode="rgbd" if uses_cameras(estimator) else "state")
    report = SceneSetReport(scene_set)
    try:
        u = env.unwrapped
        tol = Tolerances.of_task(type(u))
        ik = PandaIK(Pose.from_sapien(u.agent.robot.pose))
        base = {} if preference is None else {"preference": preference}

        def scene(kind, opts, s, label):
            obs, _ = env.reset(seed=int(seed), options={**opts, **base})
            sc = _eval_scene(env, obs, kind, s, label, estimator, poses, steps, seed)
            if progress is not None:
                progress(kind, label)
            return sc

        train = scene("original", {"scene": "train"}, None, "original")
        pref_txt = train.preference.to_dict()
        if check and not feasible(train, ik, u.catalogue, tol, probe)[0]:
            raise ValueError(f"--preference {pref_txt} is infeasible for {task}: no plan meets it in the training scene")
        out = [train]
        if scene_set == SCENE_SET_RANDOM:
            candidates = new_scene_seeds(seed, (MAX_TRIES_PER_SCENE if replace_infeasible else 1) * max(n_new, 1))
            new, report = screen_new_scenes(env, candidates, n_new, ik, steps, base, estimator=estimator, poses=poses,
                                            run_seed=seed, check=check, progress=progress, probe=probe)
            out += new
            if replace_infeasible and len(out) - 1 < n_new:
                raise ValueError(f"--preference {pref_txt} is infeasible for {task}: only {len(out) - 1} of "
                                 f"{len(report.kept) + len(report.rejected)} new scenes tried admit a plan meeting it "
                                 f"(needed {n_new}); rejected: {report.rejected[:5]}...")
        else:
            for i, layout in enumerate(u.scene_set(scene_set)):
                sc = scene("new", {"scene": "new", "layout": layout}, i, f"{scene_set}-{i}")
                if check and not feasible(sc, ik, u.catalogue, tol, probe)[0]:
                    raise ValueError(f"--scene-set {scene_set}: scene {i} of {task} is infeasible for preference "
                                     f"{pref_txt} (no plan meets it); choose another preference or scene set")
                report.kept.append(sc.label)
                out.append(sc)
        report.layouts_sha256 = layouts_sha256(out)
        return out, report
    finally:
        env.close()
