"""Opt-in execution layer of the protocol (`opa eval adaptation --fixture-clearance lift`).

No method here plans around the objects a preference is not about (ScanItem's printer and bin,
CanInspection's zones and distractors): those collisions decide many new-scene misses, for every
method, and say nothing about whether the method understood the correction. With "lift", every
method's plan is lifted clear of them before it is scored, by the same rule for all:

- the obstacles are the catalogue objects whose role is in `OBSTACLE_ROLES`, at the poses the
  method saw (`PlanningScene.graph`: ground truth or perception); the preference's candidates
  (its target among them) are never obstacles, so a plan through the target still collides;
- the plan is resampled to the protocol's waypoints and densified as the metrics are; every pose
  whose carried object or hand (`opa_tasks.collision`) touches an obstacle is raised by the least
  multiple of LIFT_STEP_M that leaves it touching nothing (at most MAX_LIFT_M); each raise is held
  over HOLD poses either side, so the path goes up before the obstacle and down after it; start
  and goal stay;
- a plan that touches no obstacle is scored exactly as without the layer (resampling alone moved a
  reach-limited CanInspection plan's closest approach by 1.4 cm, new-1002: success to failure with
  nothing lifted). A graze within the metrics' TOLERANCE_M is lifted too: the layer sees the plan
  before the executability projection, which moves the waypoints the arm cannot reach, so a graze
  is lifted while the layer can see it.

What the projection itself puts into an obstacle is out of the layer's reach: ScanItem new-42006
(run seed 41, `randomize_preference` draw 305) touches nothing as planned, and the 8 waypoints the
projection moves take the hand 1 cm into the printer in two of three trials, with or without it.

The lifted plan then goes through the same executability projection and metrics as any plan. The
scene sets do not change (feasibility is checked without the layer), so a run with and without it
compare scene by scene. "none" (the default) leaves every plan as it is (`config.CLEARANCE_MODES`).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from opa.evaluation.hand_model import collision_probe
from opa_tasks.catalogue import TaskCatalogue
from opa_tasks.collision import CollisionProbe, check_path
from policies.planning.trajopt import Trajectory

OBSTACLE_ROLES = ("fixture", "distractor")
LIFT_STEP_M = 0.01
MAX_LIFT_M = 0.30
HOLD = 4  # dense poses either side that keep a lift (with DENSIFY 4: one protocol waypoint)
_UP = np.array([0.0, 0.0, 1.0])


def obstacle_poses(scene, catalogue: TaskCatalogue) -> dict:
    """{name: pose} of the obstacles in the graph the method saw (roles in OBSTACLE_ROLES)."""
    roles = {o.name: o.role for o in catalogue.objects}
    return {n.name: n.pose for n in scene.planning.graph.nodes if roles.get(n.name) in OBSTACLE_ROLES}


def lift_clear(tcp: Trajectory, scene, catalogue: TaskCatalogue, probe: Optional[CollisionProbe] = None,
               tolerance_m: float = 0.0) -> Trajectory:
    """`tcp` (a method's TCP plan in an `opa.evaluation.scenes.EvalScene`) lifted clear of the
    scene's obstacles (see the module docstring); a plan that touches none comes back as it is (the
    same object). tolerance_m: the depth a pose may have without being lifted, and a lifted pose
    still; 0 (touching nothing) leaves the metrics' TOLERANCE_M as the margin for the executability
    projection's resampling, which puts the scored waypoints a little off the lifted ones (lifted
    only to that tolerance, 5-9 mm grazes were left)."""
    from opa.evaluation.metrics import densify
    from policies.baselines.base import resample

    obstacles = obstacle_poses(scene, catalogue)
    if not obstacles:
        return tcp
    probe = probe or collision_probe(catalogue)  # the protocol's hand
    dense = densify(resample(list(tcp.poses()), scene.planning.steps))
    P, R = dense.positions, dense.rotations
    offset = scene.planning.carried_offset
    hit = check_path(P, R, offset, catalogue, obstacles, probe, tolerance_m).collided
    hit[0] = hit[-1] = False  # start and goal are where the task puts them
    if not hit.any():
        return tcp
    # every touching pose at every candidate height, in one collision check: (hits, raises)
    idx = np.flatnonzero(hit)
    raises = np.arange(1, int(round(MAX_LIFT_M / LIFT_STEP_M)) + 1) * LIFT_STEP_M
    up = (P[idx, None] + raises[None, :, None] * _UP).reshape(-1, 3)
    clear = ~check_path(up, np.repeat(R[idx], len(raises), axis=0), offset, catalogue, obstacles, probe,
                        tolerance_m).collided.reshape(len(idx), len(raises))
    lift = np.zeros(len(P))
    lift[idx] = np.where(clear.any(axis=1), raises[clear.argmax(axis=1)], raises[-1])
    held = np.array([lift[max(0, i - HOLD): i + HOLD + 1].max() for i in range(len(lift))])
    held[0] = held[-1] = 0.0
    return Trajectory(P + held[:, None] * _UP, R)

