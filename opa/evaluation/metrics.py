"""The paper's adaptation metrics, computed on the carried object's poses along a planned trajectory.

position_loss_m: min over waypoints of |distance(carried, preference object) - preference.distance|
    (the task's own `distance_error`; with distance 0 it is the paper's "minimum achieved distance").
rotation_loss_rad: min over waypoints of the geodesic angle between the carried object's orientation
    and the desired one, R_target * R_rel (`Preference.desired_orientation`).
goal_reached: the last waypoint puts the carried object within `goal_radius_m` of its goal.
Distances are between object origins, as in the task's `evaluate()`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import numpy as np

from opa_tasks.poses import Pose
from opa_tasks.preference import Preference
from policies.trajopt import Trajectory

METRICS = ("position_loss_m", "rotation_loss_rad", "goal_reached_rate")
GOAL_RADIUS_M = 0.05  # the tasks' GOAL_RADIUS


@dataclass(frozen=True)
class TrajectoryMetrics:
    position_loss_m: float
    rotation_loss_rad: float
    goal_reached: bool

    def to_dict(self) -> dict:
        return {"position_loss_m": self.position_loss_m, "rotation_loss_rad": self.rotation_loss_rad,
                "goal_reached": bool(self.goal_reached)}


def trajectory_metrics(tcp: Trajectory, carried_offset: Pose, gt_poses: Dict[str, Pose], preference: Preference,
                       goal_carried: Pose, goal_radius_m: float = GOAL_RADIUS_M) -> TrajectoryMetrics:
    """Metrics of a TCP trajectory against the ground-truth scene (never the perceived one)."""
    if preference.target not in gt_poses:
        raise ValueError(f"preference target {preference.target!r} is not in the scene; objects: {sorted(gt_poses)}")
    carried = tcp.transformed(carried_offset)
    target = gt_poses[preference.target]
    d = np.linalg.norm(carried.positions - target.p, axis=1)
    R_des = preference.desired_orientation(target).R
    # geodesic angle from the trace of R_des^T R_t
    cos = np.clip((np.einsum("ij,tij->t", R_des, carried.rotations) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    reached = float(np.linalg.norm(carried.positions[-1] - goal_carried.p)) < goal_radius_m
    return TrajectoryMetrics(float(np.abs(d - preference.distance).min()), float(ang.min()), reached)
