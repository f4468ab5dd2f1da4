"""Opt-in execution layer of the protocol (`opa eval adaptation --fixture-clearance lift`).

No method here plans around the objects a preference is not about (ScanItem's printer and bin,
CanInspection's zones and distractors): those collisions decide many new-scene misses, for every
method, and say nothing about whether the method understood the correction. With "lift", every
method's plan is lifted clear of them before it is scored, by the same rule for all:

- the obstacles are the catalogue objects whose role is in `OBSTACLE_ROLES`, at the poses the
  method saw (`PlanningScene.graph`: ground truth or perception); the preference's candidates
  (its target among them) are never obstacles, so a plan through the target still collides;
- the plan is resampled to the protocol's waypoints and executed once as the metrics will execute
  it (`metrics.executable_plan`: the waypoints the arm cannot reach replaced by the poses it
  reaches), and that execution is densified as the metrics densify it. Every executed dense pose
  whose carried object or hand (`opa_tasks.collision`) touches an obstacle asks for the least
  multiple of LIFT_STEP_M that leaves it touching nothing (at most MAX_LIFT_M), and the planned
  waypoints either side of it are raised by that much, so the path goes up before the obstacle and
  down after it; start and goal stay;
- each lifted plan is executed again, and its execution is judged where the metrics judge it: a
  pose must touch no obstacle and go no deeper into any other object (the target among them) than
  the execution of the plan as it was; the waypoints of a segment that still breaks that are raised
  one LIFT_STEP_M more (up to MAX_LIFT_M, at most `max_rounds` executions, stopping after `patience`
  rounds without a better one). Of every lift tried, the plan as it was included, the one kept
  first still ends at the goal (within the task's goal radius of the plan's end, where the plan as
  it was may not), then has the fewest poses in collision as the metrics count them (deeper than
  TOLERANCE_M), then the fewest touching, then the least lift. So, at the poses the method saw,
  the layer never makes a plan's execution collide, or miss the goal, where it did not;
- a plan whose execution touches no obstacle is scored exactly as without the layer (the same
  execution: resampling alone moved a reach-limited CanInspection plan's closest approach by
  1.4 cm, new-1002, so the plan is never replaced by its resampling when nothing is lifted).

Rule 3 (`config.CLEARANCE_RULE`, issue 11's twenty-fourth round) judges the execution; rule 2
(twenty-third round) judged the planned waypoints, so it could not see what the projection then
moved: in CanInspection run seed 0, three of Unified's plans at 120 s are executed into the bottle,
a distractor (new-1000 in trials 0 and 1, new-1004 in trial 0); rule 2 left them there, rule 3
lifts them clear. Rule 1 (nineteenth to twenty-second rounds) raised dense poses, which the
projection resampled off the cleared heights, and checked nothing after. A lift still moves the
pass, so it can change whether the preference is met, and what the arm executes is still only as
good as the projection's reach. CupLowTable has no fixture or distractor, so the layer leaves
every plan of it as it is.

The kept plan's execution is scored by the same metrics as any plan (`score_executed` with the
layer's execution, so it is projected once). The scene sets do not change (feasibility is checked
without the layer), so a run with and without it compare scene by scene. "none" (the default)
leaves every plan as it is (`config.CLEARANCE_MODES`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from opa.evaluation.hand_model import collision_probe
from opa_tasks.catalogue import TaskCatalogue
from opa_tasks.collision import TOLERANCE_M, CollisionProbe, check_path
from opa_tasks.preference import GOAL_RADIUS_M
from policies.planning.trajopt import Trajectory

OBSTACLE_ROLES = ("fixture", "distractor")
LIFT_STEP_M = 0.01
MAX_LIFT_M = 0.30
_UP = np.array([0.0, 0.0, 1.0])


def obstacle_poses(scene, catalogue: TaskCatalogue) -> dict:
    """{name: pose} of the obstacles in the graph the method saw (roles in OBSTACLE_ROLES)."""
    roles = {o.name: o.role for o in catalogue.objects}
    return {n.name: n.pose for n in scene.planning.graph.nodes if roles.get(n.name) in OBSTACLE_ROLES}


def _other_poses(scene, catalogue: TaskCatalogue) -> dict:
    """{name: pose} of every other object in that graph (the target, the candidates): a lift may not go deeper into them."""
    roles = {o.name: o.role for o in catalogue.objects}
    return {n.name: n.pose for n in scene.planning.graph.nodes
            if n.name in roles and roles[n.name] not in OBSTACLE_ROLES + ("carried",)}


def _interpolation(n: int, per_segment: int) -> np.ndarray:
    """(dense poses, waypoints) weights of `metrics.densify`'s linear interpolation: a dense pose's
    lift is this row times the waypoints' lifts."""
    A = np.zeros(((n - 1) * per_segment + 1, n))
    A[0, 0] = 1.0
    j = np.arange(1, len(A))
    seg, s = (j - 1) // per_segment, ((j - 1) % per_segment + 1) / per_segment
    A[j, seg], A[j, seg + 1] = 1.0 - s, s
    return A


@dataclass(frozen=True)
class Lifted:
    """What the layer hands the metrics: `plan`, the method's plan (lifted, or as it was) as the
    protocol's waypoints, and `executed`, `plan` through the executability projection with `moved`
    waypoints the arm could not reach (`metrics.executable_plan`), so the plan is projected once."""

    plan: Trajectory
    executed: Trajectory
    moved: int
    lift_m: float = 0.0  # the highest waypoint's lift (0: the plan as it was)


def lift_clear(tcp: Trajectory, scene, catalogue: TaskCatalogue, ik, probe: Optional[CollisionProbe] = None,
               tolerance_m: float = 0.0, max_rounds: int = 30, patience: int = 6,
               goal_radius_m: float = GOAL_RADIUS_M) -> Lifted:
    """`tcp` (a method's TCP plan in an `opa.evaluation.scenes.EvalScene`) lifted clear of the
    scene's obstacles where the arm executes it (see the module docstring); a plan whose execution
    touches none comes back as it is (`Lifted.plan` the same object). ik: the protocol's
    `policies.planning.ik.PandaIK` (the executability projection). tolerance_m: the depth a pose may
    have in an obstacle without being lifted, and a lifted pose still; 0 (touching nothing) leaves the
    metrics' TOLERANCE_M as a margin. max_rounds: projections of lifted plans, each raising the
    waypoints of the segments that still touch; patience: rounds without a better lift before it stops.
    goal_radius_m: the task's goal radius (`metrics.Tolerances.goal_radius_m`): an execution that ends
    farther than this from the plan's end has lost the goal."""
    from opa.evaluation.metrics import DENSIFY, densify, executable_plan
    from policies.baselines.base import resample

    steps = scene.planning.steps
    way = tcp if len(tcp) == steps else resample(list(tcp.poses()), steps)  # as `metrics.executable_plan`

    def execute(plan):
        return executable_plan(plan, ik, steps, scene.start_qpos)

    executed0, moved0 = execute(way)
    unchanged = Lifted(tcp, executed0, moved0)
    obstacles = obstacle_poses(scene, catalogue)
    if not obstacles:
        return unchanged
    probe = probe or collision_probe(catalogue)  # the protocol's hand
    offset = scene.planning.carried_offset
    others = _other_poses(scene, catalogue)

    def depths(points, rots):
        """(obstacle depth, depth in any other object) per pose."""
        d_o = check_path(points, rots, offset, catalogue, obstacles, probe, tolerance_m).depth_m
        d_n = check_path(points, rots, offset, catalogue, others, probe, tolerance_m).depth_m if others else np.zeros(len(points))
        return d_o, d_n

    dense0 = densify(executed0)
    d_o0, d_n0 = depths(dense0.positions, dense0.rotations)
    free = np.ones(len(d_o0), dtype=bool)
    free[[0, -1]] = False  # start and goal are where the task puts them
    hit = (d_o0 > tolerance_m) & free
    if not hit.any():
        return unchanged
    A = _interpolation(len(way), DENSIFY)
    movable = np.ones(len(way), dtype=bool)
    movable[[0, -1]] = False

    def lost(executed) -> bool:
        return bool(np.linalg.norm(executed.positions[-1] - way.positions[-1]) > goal_radius_m)

    def judge(o, n, idx):
        """Of the dense poses `idx` with obstacle depths `o` and other depths `n`: (in collision as the
        metrics count it, touching: an obstacle, or deeper into another object than the execution of the plan as it was)."""
        deeper = n > d_n0[idx] + 1e-9
        return (o > TOLERANCE_M) | (deeper & (n > TOLERANCE_M)), (o > tolerance_m) | deeper

    # the least raise that clears each touching executed pose on its own, every candidate height in one check
    idx = np.flatnonzero(hit)
    raises = np.arange(1, int(round(MAX_LIFT_M / LIFT_STEP_M)) + 1) * LIFT_STEP_M
    P = np.repeat(dense0.positions[idx], len(raises), axis=0) + np.tile(raises, len(idx))[:, None] * _UP
    R = np.repeat(dense0.rotations[idx], len(raises), axis=0)
    ok = ~judge(*depths(P, R), np.repeat(idx, len(raises)))[1].reshape(len(idx), len(raises))
    need = np.where(ok.any(axis=1), raises[ok.argmax(axis=1)], raises[-1])
    h = np.zeros(len(way))
    for j, r in zip(idx, need):
        ends = (A[j] > 0) & movable
        h[ends] = np.maximum(h[ends], r)
    every = np.flatnonzero(free)

    def rank(executed, verdict, h) -> tuple:
        """(the goal lost, any pose in collision as the metrics count it, how many, how many touching,
        total lift) of an execution with `judge`'s verdict on its free poses: lower is better."""
        deep, touch = verdict
        return lost(executed), bool(deep.any()), int(deep.sum()), int(touch.sum()), float(h.sum())

    def score(h, executed):
        """`rank` of an execution of the plan lifted by `h`, and its touching poses."""
        d = densify(executed)
        deep, touch = judge(*depths(d.positions[every], d.rotations[every]), every)
        return rank(executed, (deep, touch), h), every[touch]

    # the plan as it was competes too, judged on the depths already measured
    best, best_key = unchanged, rank(executed0, judge(d_o0[every], d_n0[every], every), np.zeros(len(way)))
    stale = 0
    for _ in range(max_rounds):
        plan = Trajectory(way.positions + h[:, None] * _UP, way.rotations)
        executed, moved = execute(plan)
        key, still = score(h, executed)
        if key < best_key:
            best, best_key, stale = Lifted(plan, executed, moved, float(h.max())), key, 0
        else:
            stale += 1
        if not len(still) or stale > patience:
            break
        grow = ((A[still] > 0) & movable).any(axis=0) & (h < MAX_LIFT_M - 1e-9)
        if not grow.any():
            break
        h = np.where(grow, np.minimum(h + LIFT_STEP_M, MAX_LIFT_M), h)
    return best
