"""Collision check of the carried object (and the gripper around it) against the catalogue's geometry.

Metrics need to know whether a plan drives the carried object *through* an object (e.g. the
inspector's torso) instead of past it. Every non-carried catalogue object is its primitives (main
body + `parts`, boxes / cylinders / spheres, `opa_tasks.catalogue`); the carried object is a fixed
set of points on its surface plus a short chain of spheres along the gripper (TCP up the hand).
A waypoint collides when any point is deeper than `tolerance_m` inside any primitive. The scenery
that is not a catalogue object (workbench top, floor, walls) is not checked.

The spheres cover the hand's middle (±5 cm), not its ends: the Panda hand is 21 cm across the
fingers' travel. The protocol (`opa.evaluation`) adds the simulator's collision hulls of the hand
and link 7 as points (`opa.evaluation.hand_model`, `opa eval adaptation --hand-model hull`, its
default); a probe of this module alone is the spheres, the protocol's hand before.

Signed distances are exact for boxes and cylinders (the usual closed forms) and spheres.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from opa_tasks.catalogue import ObjectSpec, ShapePart, TaskCatalogue
from opa_tasks.poses import Pose

TOLERANCE_M = 0.005  # grazing contact (a few mm, e.g. a cup set down on its table) is not a collision
HAND_SPHERES = ((0.0, 0.035), (-0.05, 0.045), (-0.10, 0.05))  # (z along the TCP frame (m), radius): fingers -> hand


def _sdf_box(pts: np.ndarray, size: np.ndarray) -> np.ndarray:
    q = np.abs(pts) - size / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def _sdf_cylinder(pts: np.ndarray, size: np.ndarray) -> np.ndarray:
    d = np.stack([np.linalg.norm(pts[..., :2], axis=-1) - size[0] / 2, np.abs(pts[..., 2]) - size[2] / 2], axis=-1)
    return np.minimum(d.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


def _sdf_sphere(pts: np.ndarray, size: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pts, axis=-1) - size[0] / 2


_SDF = {"box": _sdf_box, "cylinder": _sdf_cylinder, "sphere": _sdf_sphere}


def primitives(spec: ObjectSpec) -> List[Tuple[str, np.ndarray, Pose]]:
    """(shape, size, pose in the object frame) of the object's main body and of every part."""
    out = [(spec.shape, np.asarray(spec.size, dtype=float), Pose.identity())]
    out += [(p.shape, np.asarray(p.size, dtype=float), p.pose) for p in spec.parts]
    return out


def signed_distance(points: np.ndarray, spec: ObjectSpec, pose: Pose) -> np.ndarray:
    """Signed distance (m, negative inside) of world points (..., 3) to the object at `pose`."""
    pts = np.asarray(points, dtype=float)
    best = np.full(pts.shape[:-1], np.inf)
    for shape, size, local in primitives(spec):
        frame = pose * local
        p_local = (pts - frame.p) @ frame.R  # R^T (p - t), batched
        best = np.minimum(best, _SDF[shape](p_local, size))
    return best


@dataclass(frozen=True)
class CollisionProbe:
    """Points on the carried object (its frame) and spheres along the gripper (TCP frame)."""

    carried_points: np.ndarray  # (P, 3) in the carried object's frame
    hand_centres: np.ndarray  # (H, 3) in the TCP frame
    hand_radii: np.ndarray  # (H,)

    @staticmethod
    def for_task(catalogue: TaskCatalogue, n_points: int = 64) -> "CollisionProbe":
        carried = catalogue.carried
        rng = np.random.default_rng(0)  # a fixed set of surface points: the check is deterministic
        pts = ShapePart(carried.shape, carried.size).sample_surface(n_points, rng)
        centres = np.array([[0.0, 0.0, z] for z, _ in HAND_SPHERES])
        radii = np.array([r for _, r in HAND_SPHERES])
        return CollisionProbe(pts, centres, radii)

    def hand_bound(self) -> Tuple[np.ndarray, float]:
        """(centre in the TCP frame, radius) of a sphere holding every hand sphere."""
        centre = (self.hand_centres.min(axis=0) + self.hand_centres.max(axis=0)) / 2
        return centre, float((np.linalg.norm(self.hand_centres - centre, axis=1) + self.hand_radii).max())


PARTS = ("carried", "gripper")  # what a collision is of: the carried object's surface points, the hand spheres


@dataclass(frozen=True)
class CollisionReport:
    """Per waypoint: collided (bool), the deepest penetration (m, >= 0), which object and which part
    of the probe (`PARTS`) went deepest."""

    collided: np.ndarray
    depth_m: np.ndarray
    objects: Tuple[Optional[str], ...]
    parts: Tuple[Optional[str], ...] = ()

    @property
    def any(self) -> bool:
        return bool(self.collided.any())

    def first_object(self) -> Optional[str]:
        hits = [o for o, c in zip(self.objects, self.collided) if c]
        return hits[0] if hits else None

    def first_part(self) -> Optional[str]:
        """The part that collided first ("carried" or "gripper"), None without a collision."""
        hits = [p for p, c in zip(self.parts, self.collided) if c]
        return hits[0] if hits else None

    @property
    def max_depth_m(self) -> float:
        """The deepest penetration along the path (m; 0 when nothing touches)."""
        return float(self.depth_m.max()) if len(self.depth_m) else 0.0


def check_path(tcp_positions: np.ndarray, tcp_rotations: np.ndarray, carried_offset: Pose,
               catalogue: TaskCatalogue, object_poses: Dict[str, Pose], probe: Optional[CollisionProbe] = None,
               tolerance_m: float = TOLERANCE_M, exclude: Sequence[str] = ()) -> CollisionReport:
    """Collisions of the carried object and the gripper along TCP waypoints (T,3), (T,3,3).

    object_poses: world pose of every object to check (ground truth); the carried object and
    `exclude` are skipped."""
    probe = probe or CollisionProbe.for_task(catalogue)
    P = np.asarray(tcp_positions, dtype=float)
    R = np.asarray(tcp_rotations, dtype=float)
    # carried object's frame per waypoint, then its surface points in the world: (T, P, 3)
    c_R = R @ carried_offset.R
    c_p = P + R @ carried_offset.p
    carried_pts = c_p[:, None] + np.einsum("tij,pj->tpi", c_R, probe.carried_points)
    hand_pts = P[:, None] + np.einsum("tij,hj->thi", R, probe.hand_centres)
    # broad phase: a sphere around the whole hand. The signed distances are exact, so 1-Lipschitz:
    # where the bound's centre is farther than its radius from an object, no hand sphere touches it
    bound_c, bound_r = probe.hand_bound()
    bound_pts = P + R @ bound_c
    T = len(P)
    depth = np.zeros(T)
    which: List[Optional[str]] = [None] * T
    part: List[Optional[str]] = [None] * T
    for name, pose in object_poses.items():
        if name == catalogue.carried.name or name in exclude:
            continue
        spec = catalogue.get(name)
        pen_c = np.maximum(-signed_distance(carried_pts, spec, pose).min(axis=1), 0.0)
        pen_h = np.zeros(T)
        near = signed_distance(bound_pts, spec, pose) <= bound_r + 1e-9
        if near.any():
            pen_h[near] = np.maximum(probe.hand_radii[None] - signed_distance(hand_pts[near], spec, pose), 0.0).max(axis=1)
        pen = np.maximum(pen_c, pen_h)
        deeper = pen > depth
        depth = np.where(deeper, pen, depth)
        for t in np.flatnonzero(deeper):
            which[t], part[t] = name, PARTS[int(pen_h[t] > pen_c[t])]
    collided = depth > tolerance_m
    return CollisionReport(collided, depth, tuple(w if c else None for w, c in zip(which, collided)),
                           tuple(p if c else None for p, c in zip(part, collided)))
