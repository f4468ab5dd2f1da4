"""Opt-in execution layer of the protocol (`opa eval adaptation --fixture-clearance lift`).

No method here plans around the objects a preference is not about (ScanItem's printer and bin,
CanInspection's zones and distractors): those collisions decide many new-scene misses, for every
method, and say nothing about whether the method understood the correction. With "lift", every
method's plan is lifted clear of them before it is scored, by the same rule for all:

- the obstacles are the catalogue objects whose role is in `OBSTACLE_ROLES`, at the poses the
  method saw (`PlanningScene.graph`: ground truth or perception); the preference's candidates
  (its target among them) are never obstacles, so a plan through the target still collides;
- the plan is resampled to the protocol's waypoints and densified as the metrics are; every
  dense pose whose carried object or hand (`opa_tasks.collision`) touches an obstacle asks for
  the least multiple of LIFT_STEP_M that leaves it touching nothing (at most MAX_LIFT_M), and
  the waypoints either side of it are raised by that much, so the path goes up before the
  obstacle and down after it; start and goal stay;
- the lifted plan is checked again where the metrics will check it (its own waypoints, densified:
  the layer returns the protocol's waypoint count, so the executability projection does not
  resample it). A lifted pose must touch no obstacle and go no deeper into any other object (the
  target among them) than the plan did; the waypoints of a segment that still breaks that are
  raised one LIFT_STEP_M more (up to MAX_LIFT_M), and of every lift tried, the plan as it was
  included, the one kept has the fewest poses in collision as the metrics count them (deeper than
  TOLERANCE_M), then the fewest touching, then the least lift. So, as planned, the layer never
  makes a plan collide where it did not. Before (nineteenth to twenty-second rounds) it raised dense poses and the
  projection resampled the lifted path by arc length, which put waypoints off the cleared heights,
  and it did not check the lifted plan: a ScanItem plan that grazed the printer by under 5 mm (a
  success) came back 1.2 cm inside the printer's frame (run seed 2, new-3001);
- a plan that touches no obstacle is scored exactly as without the layer (resampling alone moved a
  reach-limited CanInspection plan's closest approach by 1.4 cm, new-1002: success to failure with
  nothing lifted). A graze within the metrics' TOLERANCE_M is lifted too: the layer sees the plan
  before the executability projection, which moves the waypoints the arm cannot reach, so a graze
  is lifted while the layer can see it.

What the executability projection then moves is out of the layer's reach: ScanItem new-42006
(run seed 41, `randomize_preference` draw 305) touches nothing as planned, and the 8 waypoints the
projection moves take the hand 1 cm into the printer in two of three trials, with or without it;
and a lift may take waypoints out of the arm's reach: CupLowTable new-1007 (run seed 0, Unified at
120 s) touches a fixture as planned; lifted, it leaves 7 waypoints unreachable (1 before), and their
projection puts the hand 2 cm into the middle table, the target (a success without the layer). A
lift also moves the pass, so it can change whether the preference is met.

The lifted plan then goes through the same executability projection and metrics as any plan. The
scene sets do not change (feasibility is checked without the layer), so a run with and without it
compare scene by scene. "none" (the default) leaves every plan as it is (`config.CLEARANCE_MODES`).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from opa.evaluation.hand_model import collision_probe
from opa_tasks.catalogue import TaskCatalogue
from opa_tasks.collision import TOLERANCE_M, CollisionProbe, check_path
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


def lift_clear(tcp: Trajectory, scene, catalogue: TaskCatalogue, probe: Optional[CollisionProbe] = None,
               tolerance_m: float = 0.0, max_rounds: int = 30, patience: int = 6) -> Trajectory:
    """`tcp` (a method's TCP plan in an `opa.evaluation.scenes.EvalScene`) lifted clear of the
    scene's obstacles (see the module docstring), as the protocol's waypoints; a plan that touches
    none comes back as it is (the same object). tolerance_m: the depth a pose may have in an
    obstacle without being lifted, and a lifted pose still; 0 (touching nothing) leaves the
    metrics' TOLERANCE_M as the margin for what the projection moves. max_rounds: checks of the
    lifted plan, each raising the waypoints of the segments that still touch; patience: rounds
    without a better lift before it stops."""
    from opa.evaluation.metrics import DENSIFY, densify
    from policies.baselines.base import resample

    obstacles = obstacle_poses(scene, catalogue)
    if not obstacles:
        return tcp
    probe = probe or collision_probe(catalogue)  # the protocol's hand
    steps = scene.planning.steps
    way = tcp if len(tcp) == steps else resample(list(tcp.poses()), steps)  # as `metrics.executable_plan`
    dense = densify(way)
    P, R = dense.positions, dense.rotations
    offset = scene.planning.carried_offset
    others = _other_poses(scene, catalogue)

    def depths(points, rots):
        """(obstacle depth, depth in any other object) per pose."""
        d_o = check_path(points, rots, offset, catalogue, obstacles, probe, tolerance_m).depth_m
        d_n = check_path(points, rots, offset, catalogue, others, probe, tolerance_m).depth_m if others else np.zeros(len(points))
        return d_o, d_n

    d_o, d_n0 = depths(P, R)
    free = np.ones(len(P), dtype=bool)
    free[[0, -1]] = False  # start and goal are where the task puts them
    hit = (d_o > tolerance_m) & free
    if not hit.any():
        return tcp
    A = _interpolation(len(way), DENSIFY)
    movable = np.ones(len(way), dtype=bool)
    movable[[0, -1]] = False

    def judge(o, n, idx):
        """Of the dense poses `idx` with obstacle depths `o` and other depths `n`: (in collision as the
        metrics count it, touching: an obstacle, or deeper into another object than the plan went)."""
        deeper = n > d_n0[idx] + 1e-9
        return (o > TOLERANCE_M) | (deeper & (n > TOLERANCE_M)), (o > tolerance_m) | deeper

    def raised(lift_dense, idx):
        """`judge` of the dense poses `idx` raised by `lift_dense`."""
        return judge(*depths(P[idx] + lift_dense[:, None] * _UP, R[idx]), idx)

    # the least raise that clears each touching pose on its own, for every candidate height in one check
    idx = np.flatnonzero(hit)
    raises = np.arange(1, int(round(MAX_LIFT_M / LIFT_STEP_M)) + 1) * LIFT_STEP_M
    ok = ~raised(np.tile(raises, len(idx)), np.repeat(idx, len(raises)))[1].reshape(len(idx), len(raises))
    need = np.where(ok.any(axis=1), raises[ok.argmax(axis=1)], raises[-1])
    h = np.zeros(len(way))
    for j, r in zip(idx, need):
        ends = (A[j] > 0) & movable
        h[ends] = np.maximum(h[ends], r)
    every = np.flatnonzero(free)

    def score(h, verdict):
        """(any pose in collision as the metrics count it, how many, how many touching, total lift), and the touching poses."""
        deep, touch = verdict
        return (bool(deep.any()), int(deep.sum()), int(touch.sum()), float(h.sum())), every[touch]

    best = np.zeros(len(way))  # the plan as it is competes too, judged on the depths already measured
    best_key, _ = score(best, judge(d_o[every], d_n0[every], every))
    stale = 0
    for _ in range(max_rounds):
        key, still = score(h, raised(A[every] @ h, every))
        if key < best_key:
            best, best_key, stale = h.copy(), key, 0
        else:
            stale += 1
        if not len(still) or stale > patience:
            break
        grow = ((A[still] > 0) & movable).any(axis=0) & (h < MAX_LIFT_M - 1e-9)
        if not grow.any():
            break
        h = np.where(grow, np.minimum(h + LIFT_STEP_M, MAX_LIFT_M), h)
    if not best.any():
        return tcp
    return Trajectory(way.positions + best[:, None] * _UP, way.rotations)
