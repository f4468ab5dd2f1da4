"""Pose errors that respect an object's shape symmetry, and ADD / ADD-S.

symmetry (catalogue): "none"; "cylinder_z" (any turn about the object's z is equivalent; an
end-to-end flip is not, caps and handles differ); "box" (the proper rotations that map the box
onto itself: the three half-turns, and quarter-turns too about an axis whose two sides are equal).
"""
from __future__ import annotations

from functools import lru_cache
from itertools import permutations, product
from typing import Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from opa_tasks.poses import Pose

SYMMETRIES = ("none", "cylinder_z", "box")


def _check(symmetry: str) -> None:
    if symmetry not in SYMMETRIES:
        raise ValueError(f"symmetry: unknown {symmetry!r}, allowed: {', '.join(SYMMETRIES)}")


@lru_cache(maxsize=64)
def box_symmetries(size: Tuple[float, float, float], tol: float = 1e-4) -> Tuple[np.ndarray, ...]:
    """Rotation matrices (signed permutations, det +1) that map a box of ``size`` onto itself."""
    s = np.asarray(size, dtype=float)
    mats = []
    for perm in permutations(range(3)):
        if not np.allclose(s[list(perm)], s, atol=tol):
            continue
        for signs in product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            for i, j in enumerate(perm):
                R[i, j] = signs[i]
            if np.linalg.det(R) > 0:
                mats.append(R)
    return tuple(mats)


def rotation_error_deg(est: Pose, gt: Pose, symmetry: str = "none", size: Sequence[float] = (1, 1, 1)) -> float:
    """Smallest angle (deg) between the estimate and any symmetric equivalent of the truth."""
    _check(symmetry)
    if symmetry == "cylinder_z":  # only the axis direction is observable
        c = float(np.clip(est.R[:, 2] @ gt.R[:, 2], -1.0, 1.0))
        return float(np.degrees(np.arccos(c)))
    Re, Rg = est.R, gt.R
    syms = box_symmetries(tuple(float(v) for v in size)) if symmetry == "box" else (np.eye(3),)
    best = np.pi
    for S in syms:
        c = (np.trace(Re.T @ Rg @ S) - 1.0) / 2.0
        best = min(best, float(np.arccos(np.clip(c, -1.0, 1.0))))
    return float(np.degrees(best))


def translation_error_mm(est: Pose, gt: Pose) -> float:
    return 1000.0 * est.distance_to(gt)


def add(est: Pose, gt: Pose, model_points: np.ndarray) -> float:
    """ADD (m): mean distance between corresponding model points."""
    return float(np.linalg.norm(est.transform_points(model_points) - gt.transform_points(model_points), axis=1).mean())


def add_s(est: Pose, gt: Pose, model_points: np.ndarray) -> float:
    """ADD-S (m): mean distance to the closest truth-posed model point (for symmetric shapes)."""
    d, _ = cKDTree(gt.transform_points(model_points)).query(est.transform_points(model_points))
    return float(np.mean(d))


def add_metric(est: Pose, gt: Pose, model_points: np.ndarray, symmetry: str) -> float:
    """ADD for asymmetric objects, ADD-S for symmetric ones."""
    _check(symmetry)
    return add(est, gt, model_points) if symmetry == "none" else add_s(est, gt, model_points)
