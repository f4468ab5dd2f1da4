"""The adaptation metrics, computed on the *executed-feasible* plan of every method alike.

A method's TCP plan is first made executable (`executable_plan`): resampled to the protocol's
waypoint count, then every waypoint the Panda cannot reach is replaced by the nearest pose it can
(mink IK, best effort from the previous waypoint's joints, then forward kinematics) — the same
projection for every method. The metrics are then taken on that plan, densified (linear position,
slerp) so that a large step cannot jump through a thin object, against ground truth:

preference_success: at some waypoint the carried object is within the task's DISTANCE_TOLERANCE
    (5 cm) of the preferred distance *and* within ANGLE_TOLERANCE (0.35 rad) of the preferred
    relative orientation (orientation only when the preference cares), the plan ends within
    GOAL_RADIUS of the goal, and it never collides (`opa_tasks.collision`).
position_loss_m: |closest approach - preferred distance|, closest approach = the smallest distance
    from the carried object to the preference object along the path (with a preferred distance of
    0 this is the paper's minimum-distance metric). Crossing the preferred shell does not count.
rotation_loss_rad: the smallest geodesic angle to the preferred orientation along the path (as the
    paper); rotation_at_closest_rad: the angle at the waypoint of closest approach;
    rotation_loss_half_angle_rad: min arccos|q . q*| (the authors' evaluation code: half the
    geodesic angle). None when the preference does not care about orientation.
collided / goal_reached: per plan; aggregated as collision_rate and goal_reached_rate.
collision_object / collision_part / collision_depth_m: per plan, for diagnosis (not aggregated): what
    the first colliding waypoint hit, with which part ("carried": the carried object, "gripper": the
    hand), and the deepest penetration along the plan.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from opa.evaluation.hand_model import collision_probe
from opa_tasks.catalogue import TaskCatalogue
from opa_tasks.collision import CollisionProbe, check_path
from opa_tasks.poses import Pose
from opa_tasks.preference import ANGLE_TOLERANCE_RAD, DISTANCE_TOLERANCE_M, GOAL_RADIUS_M, Preference
from policies.planning.trajopt import Trajectory

METRICS = ("preference_success", "position_loss_m", "rotation_loss_rad", "rotation_at_closest_rad",
           "rotation_loss_half_angle_rad", "collision_rate", "goal_reached_rate")
# per-scene record key -> aggregated metric key (booleans become rates)
RECORD_KEYS = {"preference_success": "preference_success", "position_loss_m": "position_loss_m",
               "rotation_loss_rad": "rotation_loss_rad", "rotation_at_closest_rad": "rotation_at_closest_rad",
               "rotation_loss_half_angle_rad": "rotation_loss_half_angle_rad", "collided": "collision_rate",
               "goal_reached": "goal_reached_rate"}
DENSIFY = 4  # metric points per plan segment


@dataclass(frozen=True)
class Tolerances:
    """The task's own success thresholds (OPATaskEnv.DISTANCE_TOLERANCE / ANGLE_TOLERANCE / GOAL_RADIUS)."""

    distance_m: float = DISTANCE_TOLERANCE_M
    angle_rad: float = ANGLE_TOLERANCE_RAD
    goal_radius_m: float = GOAL_RADIUS_M

    @staticmethod
    def of_task(task_cls) -> "Tolerances":
        return Tolerances(float(task_cls.DISTANCE_TOLERANCE), float(task_cls.ANGLE_TOLERANCE), float(task_cls.GOAL_RADIUS))


@dataclass(frozen=True)
class TrajectoryMetrics:
    preference_success: bool
    position_loss_m: float
    closest_approach_m: float
    rotation_loss_rad: Optional[float]
    rotation_at_closest_rad: Optional[float]
    rotation_loss_half_angle_rad: Optional[float]
    preference_met: bool  # the preference was met at some waypoint (ignoring goal and collisions)
    collided: bool
    collision_object: Optional[str]
    goal_reached: bool
    unreachable_waypoints: int = 0  # waypoints the IK projection had to move
    collision_part: Optional[str] = None  # "carried" (the object's surface) or "gripper" (the hand), first collision
    collision_depth_m: float = 0.0  # deepest penetration into any object along the plan (0: nothing touches)

    def to_dict(self) -> dict:
        return asdict(self)


def densify(traj: Trajectory, per_segment: int = DENSIFY) -> Trajectory:
    """`per_segment` - 1 interpolated waypoints inserted between every pair (linear position, slerp)."""
    from opa.planner import interpolate_knots

    if len(traj) < 2 or per_segment <= 1:
        return traj
    return Trajectory.from_poses(interpolate_knots(list(traj.poses()), [per_segment] * (len(traj) - 1)))


def trajectory_metrics(tcp: Trajectory, carried_offset: Pose, gt_poses: Dict[str, Pose], preference: Preference,
                       goal_carried: Pose, catalogue: TaskCatalogue, tolerances: Tolerances = Tolerances(),
                       probe: Optional[CollisionProbe] = None, unreachable: int = 0) -> TrajectoryMetrics:
    """Metrics of an (executable) TCP plan against the ground-truth scene (never the perceived one)."""
    if preference.target not in gt_poses:
        raise ValueError(f"preference target {preference.target!r} is not in the scene; objects: {sorted(gt_poses)}")
    dense = densify(tcp)
    carried = dense.transformed(carried_offset)
    d, err, ang = preference.errors(carried.positions, carried.rotations, gt_poses[preference.target])
    k = int(np.argmin(d))
    care = preference.care_orientation
    met = bool(preference.met(err, ang, tolerances.distance_m, tolerances.angle_rad).any())
    if probe is None:  # the protocol's hand, not check_path's spheres
        probe = collision_probe(catalogue)
    coll = check_path(dense.positions, dense.rotations, carried_offset, catalogue, gt_poses, probe)
    reached = float(np.linalg.norm(carried.positions[-1] - goal_carried.p)) < tolerances.goal_radius_m
    return TrajectoryMetrics(
        preference_success=bool(met and reached and not coll.any),
        position_loss_m=float(err[k]),
        closest_approach_m=float(d[k]),
        rotation_loss_rad=float(ang.min()) if care else None,
        rotation_at_closest_rad=float(ang[k]) if care else None,
        rotation_loss_half_angle_rad=float(ang.min() / 2) if care else None,  # arccos|q.q*| = geodesic / 2
        preference_met=met, collided=coll.any, collision_object=coll.first_object(), goal_reached=bool(reached),
        unreachable_waypoints=int(unreachable), collision_part=coll.first_part(), collision_depth_m=coll.max_depth_m)


def executable_plan(tcp: Trajectory, ik, steps: int, q_start=None) -> tuple:
    """The plan as the arm can execute it: resampled to `steps` waypoints (arc length), each
    waypoint the arm cannot reach replaced by the pose it reaches (`policies.planning.ik.reachable_poses`).
    Returns (Trajectory, number of waypoints moved)."""
    from policies.baselines.base import resample
    from policies.planning.ik import RETRY_ITERS, reachable_poses

    poses = list(resample(tcp.poses(), steps).poses()) if len(tcp) != steps else list(tcp.poses())
    out, moved = reachable_poses(ik, poses, q_start, project_ends=True, retry_iters=RETRY_ITERS)
    return Trajectory.from_poses(out), moved


def score_executed(tcp: Trajectory, scene, ik, catalogue: TaskCatalogue, tolerances: Tolerances,
                   probe: Optional[CollisionProbe] = None, executable: Optional[tuple] = None) -> TrajectoryMetrics:
    """The protocol's score of a method's plan in an `opa.evaluation.scenes.EvalScene`: made
    executable (the scene's waypoint count, from the arm's joints at reset), then measured.
    executable: `executable_plan`'s (plan, moved) of `tcp` where the caller has it already."""
    plan, moved = executable if executable is not None else executable_plan(tcp, ik, scene.planning.steps, scene.start_qpos)
    return trajectory_metrics(plan, scene.planning.carried_offset, scene.gt_poses, scene.preference,
                              scene.goal_carried, catalogue, tolerances, probe, unreachable=moved)


def combined(record: dict) -> float:
    """position + rotation loss of one scene record (position only when orientation does not matter)."""
    rot = record.get("rotation_loss_rad")
    return float(record["position_loss_m"]) + (float(rot) if rot is not None else 0.0)


def per_scene_values(records: Sequence[dict]) -> Dict[str, List[float]]:
    """Metric lists of scene records (booleans as 0/1; None, i.e. not applicable, left out)."""
    out: Dict[str, List[float]] = {m: [] for m in METRICS}
    for r in records:
        for key, metric in RECORD_KEYS.items():
            v = r.get(key)
            if v is not None:
                out[metric].append(float(v))
    return out
