"""Evaluation scenes from the task env: the training scene plus seeded new ones.

Each `EvalScene` holds what a method may see (`planning`: object poses from ground truth or from
perception, start/goal, carried offset) and what the metrics are computed against (ground-truth
poses, the preference, the carried object's goal). Scenes are built once in the main process
(simulator + renderer), then shipped to the worker processes, which need no simulator.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

from opa_tasks.poses import Pose
from opa_tasks.preference import Preference
from policies.baselines.base import PlanningScene


def task_class(task: str):
    """The env class of a task id (ValueError listing the known ids)."""
    from opa_tasks.registration import TASKS, load_task_module

    mod = load_task_module(task)  # raises ValueError for an unknown id
    for obj in vars(mod).values():
        if isinstance(obj, type) and getattr(obj, "CATALOGUE", None) is not None and obj.CATALOGUE.task_id == task:
            return obj
    raise ValueError(f"task module of {task!r} defines no env class; known tasks: {sorted(TASKS)}")


def new_scene_seeds(seed: int, n: int) -> List[int]:
    """Scene seeds of the `n` new scenes of run seed `seed` (disjoint across run seeds < 1000)."""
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


def build_scenes(task: str, n_new: int, seed: int, poses: str, preference: Optional[Preference], steps: int,
                 progress=None) -> List[EvalScene]:
    """The training scene and `n_new` new scenes; with poses="perception" every scene graph comes
    from one RGB-D frame of the task's cameras at reset (the robot at its start pose)."""
    from opa.dataset_record import make_env
    from perception.pipeline import ground_truth_scene_graph, scene_graph_from_observation

    perceive = poses == "perception"
    env = make_env(task, obs_mode="rgbd" if perceive else "state")
    try:
        u = env.unwrapped
        out = []
        specs = [("original", None)] + [("new", s) for s in new_scene_seeds(seed, n_new)]
        for kind, s in specs:
            opts = {"scene": "train"} if s is None else {"scene": "new", "scene_seed": int(s)}
            if preference is not None:
                opts["preference"] = preference
            obs, _ = env.reset(seed=int(seed), options=opts)
            gt = u.ground_truth_poses()
            graph = scene_graph_from_observation(obs, u.catalogue) if perceive else ground_truth_scene_graph(env)
            planning = PlanningScene(graph, u.start_tcp_pose, u.goal_tcp_pose, u.carried_name, u.carried_offset,
                                     steps=steps, name=kind if s is None else f"new-{s}",
                                     roles={o.name: o.role for o in u.catalogue.objects})
            out.append(EvalScene(kind, s, planning, gt, u.preference, u.goal_carried_pose,
                                 Pose.from_sapien(u.agent.robot.pose), tuple(getattr(graph, "warnings", ()))))
            if progress is not None:
                progress(kind, s)
        return out
    finally:
        env.close()
