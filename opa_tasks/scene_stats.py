"""How far the new scenes of a task really move things: `scene_stats(task, n, seed)`.

Resets `n` seeded new scenes (state obs, CPU; scene_seed = seed, seed + 1, ...) and measures, per
scene, against the training scene: the preference object's displacement and yaw change, the start
and goal displacement, whether both moved (>= 0.3 m), the sampler's draws (`layout_tries`), plus two
checks that do not trust the sampler: the start, goal and preferred TCP poses are reached by the
env's IK, and no two objects (the carried one at its start and goal included) intersect. A plain dict
of lists and medians, so a CLI can print it and add columns.
"""
from __future__ import annotations

from typing import Dict, List

import numpy as np

from opa_tasks.api import make
from opa_tasks.base import ROBOT_BASE, clearance, yaw_of
from opa_tasks.registration import check_task

MOVED_M = 0.3  # start / goal "moved" when at least this far from the training pose
BASE_COLUMN = (0.12, 0.3)  # robot base column: xy radius (m) and height above z = 0 objects must keep out of
_POINTS = 300  # surface samples per object for the overlap check


def _yaw_change_deg(a, b) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * (yaw_of(a) - yaw_of(b)))))))


def min_gap(env) -> float:
    """Smallest distance (m) from any object's surface samples to another object's primitives, at reset.

    The carried object counts at its start and at its goal pose; 0 means two bodies intersect.
    The robot's base column counts as a body too (a negative value: an object's sample inside it).
    """
    u = env.unwrapped
    cat = u.catalogue
    poses = {n: p for n, p in u.ground_truth_poses().items() if n != u.carried_name}
    poses["carried@goal"] = u.goal_carried_pose
    poses["carried@start"] = u.start_tcp_pose * u.carried_offset
    spec = {n: cat.get(u.carried_name if n.startswith("carried@") else n) for n in poses}
    pts = {n: poses[n].transform_points(cat.model_points(spec[n].name, _POINTS, 0)) for n in poses}
    gap = np.inf
    for a in poses:
        for b in poses:
            if a != b and not (a.startswith("carried@") and b.startswith("carried@")):
                gap = min(gap, float(clearance(spec[b], poses[b], pts[a]).min()))
        low = pts[a][pts[a][:, 2] < BASE_COLUMN[1]]
        if len(low):
            r = np.linalg.norm(low[:, :2] - ROBOT_BASE.p[:2], axis=1).min()
            if r < BASE_COLUMN[0]:
                gap = min(gap, float(r - BASE_COLUMN[0]))
    return gap


def scene_stats(task: str, n: int = 50, seed: int = 0) -> Dict[str, object]:
    """Per-scene lists and medians over `n` new scenes of `task` (scene_seed = seed + i)."""
    task = check_task(task)
    if int(n) < 1:
        raise ValueError(f"scene_stats: n must be >= 1, got {n}")
    env = make(task)
    try:
        u = env.unwrapped
        env.reset(seed=seed)
        target = u.DEFAULT_PREFERENCE.target
        train_obj = u.ground_truth_poses()[target]
        train_start, train_goal = u.start_tcp_pose, u.goal_tcp_pose
        out: Dict[str, List] = {k: [] for k in (
            "scene_seed", "preference_displacement_m", "preference_yaw_change_deg", "start_displacement_m",
            "goal_displacement_m", "start_goal_moved", "tries", "reachable", "min_gap_m")}
        for i in range(int(n)):
            s = int(seed) + i
            env.reset(seed=s, options={"scene": "new", "scene_seed": s})
            obj = u.ground_truth_poses()[target]
            d_start, d_goal = u.start_tcp_pose.distance_to(train_start), u.goal_tcp_pose.distance_to(train_goal)
            _, tcp_pref = u.preferred_poses(u._layout)
            out["scene_seed"].append(s)
            out["preference_displacement_m"].append(obj.distance_to(train_obj))
            out["preference_yaw_change_deg"].append(_yaw_change_deg(obj, train_obj))
            out["start_displacement_m"].append(d_start)
            out["goal_displacement_m"].append(d_goal)
            out["start_goal_moved"].append(bool(d_start >= MOVED_M and d_goal >= MOVED_M))
            out["tries"].append(int(u.layout_tries))
            out["reachable"].append(all(u._reachable(t) for t in (u.start_tcp_pose, u.goal_tcp_pose, tcp_pref)))
            out["min_gap_m"].append(min_gap(env))
    finally:
        env.close()
    stats: Dict[str, object] = {"task": task, "n": int(n), "seed": int(seed), "preference_target": target, **out}
    for k in ("preference_displacement_m", "preference_yaw_change_deg", "start_displacement_m", "goal_displacement_m",
              "tries", "min_gap_m"):
        stats[f"median_{k}"] = float(np.median(out[k]))
    moved = [i for i, m in enumerate(out["start_goal_moved"]) if m]
    for k in ("start_displacement_m", "goal_displacement_m"):  # over the scenes that move them (nan if none)
        stats[f"median_{k}_when_moved"] = float(np.median([out[k][i] for i in moved])) if moved else float("nan")
    stats["fraction_start_goal_moved"] = float(np.mean(out["start_goal_moved"]))
    stats["mean_tries"] = float(np.mean(out["tries"]))
    stats["all_reachable"] = bool(all(out["reachable"]))
    stats["all_overlap_free"] = bool(min(out["min_gap_m"]) > 0.0)
    return stats
