"""Depth refinement: point-to-plane ICP of the observed points against the catalogue model.

The observed (partial) cloud is the ICP source and the full model, with normals, the target, so
fitness means "fraction of observed points that lie on the model" and does not suffer from the
unseen back side. The marker pose is the initial guess (no global registration).

The ICP itself is a small Gauss-Newton loop over a KD-tree built once per object: open3d's
``registration_icp`` rebuilds the target tree on every call (3.3 ms per object on the 30k-point
inspector model, measured), and it cannot leave unobservable directions alone (see _solve_step).
open3d builds the model normals and back-projects the depth (perception.depth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from opa_tasks.poses import Pose


THIN_M = 0.01  # an object thinner than this along one axis is a plate
SUPPORT_SLICE_M = 0.003


@dataclass(frozen=True)
class IcpConfig:
    crop_margin_m: float = 0.008  # keep observed points this close to the model at the marker pose
    max_corr_m: float = 0.006  # correspondence distance of the (single-scale) ICP
    iterations: int = 10
    converged_m: float = 5e-5  # stop once a step moves the object's extent by less than this
    min_points: int = 40
    min_fitness: float = 0.6
    max_rmse_m: float = 0.003  # point-to-plane
    max_shift_m: float = 0.004  # the depth-checked marker pose is ~1-2 mm good: ICP refines it, never overrules it
    max_turn_deg: float = 5.0
    max_points: int = 300  # subsample the observed cloud for speed (deterministic stride)
    min_rel_eig: float = 0.02  # directions weaker than this (relative) are left at the marker's value


@dataclass(frozen=True)
class IcpResult:
    pose: Pose  # the refined pose if accepted, else the initial one
    accepted: bool
    fitness: float
    rmse_m: float
    n_points: int
    reason: str = ""
    shift_m: float = 0.0  # how far the ICP solution was from the initial (marker) pose, accepted or not
    turn_deg: float = 0.0


class ModelCloud:
    """An object's model points (object frame) with estimated normals, as an open3d target."""

    def __init__(self, points: np.ndarray):
        import open3d as o3d

        pts = np.array(points, dtype=float).reshape(-1, 3)  # open3d needs a writeable copy
        if len(pts) < 10:
            raise ValueError(f"model points: need at least 10, got {len(pts)}")
        self.points = pts
        self.lo, self.hi = pts.min(axis=0), pts.max(axis=0)
        self.pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        spacing = float(np.cbrt(np.prod(np.maximum(self.hi - self.lo, 1e-3)) / len(pts)))
        self.pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * spacing, max_nn=20))
        self.normals = np.asarray(self.pcd.normals).copy()
        self.tree = cKDTree(pts)
        self.scale = float(max(0.5 * np.linalg.norm(self.hi - self.lo), 0.01))
        # A plate (a zone marking) gives depth no grip in its own plane: the ICP may only tilt it and
        # move it along its normal; in-plane position and turn stay the marker's.
        ext = self.hi - self.lo
        k = int(np.argmin(ext))
        self.free = np.ones(6, dtype=bool)
        if ext[k] < THIN_M:
            self.free = np.array([i != k for i in range(3)] + [i == k for i in range(3)])

    def residuals(self, pts_obj: np.ndarray, max_corr: float):
        """Fraction of points with a model point within ``max_corr`` and their point-to-plane RMSE.

        Point-to-plane, not open3d's point-to-point inlier RMSE, which mostly measures how densely
        the model was sampled.
        """
        d, idx = self.tree.query(pts_obj, distance_upper_bound=max_corr)
        ok = np.isfinite(d)
        if not ok.any():
            return 0.0, float("inf")
        r = np.einsum("ij,ij->i", pts_obj[ok] - self.points[idx[ok]], self.normals[idx[ok]])
        return float(ok.mean()), float(np.sqrt(np.mean(r**2)))

    def crop(self, points_obj: np.ndarray, margin: float, max_points: int) -> np.ndarray:
        """Points within ``margin`` of the model surface (box test first, then the KD-tree).

        A box alone is too loose for a table (board + legs): the floor under it would be kept.
        """
        keep = np.all((points_obj >= self.lo - margin) & (points_obj <= self.hi + margin), axis=1)
        # Objects rest on their bottom (z = lo[2]): points at that height are the table around them,
        # and next to a side face they drag the object sideways. The bottom itself is never seen.
        keep &= points_obj[:, 2] > self.lo[2] + SUPPORT_SLICE_M
        pts = points_obj[keep]
        if len(pts) > 2 * max_points:  # deterministic thinning before the tree query
            pts = pts[:: len(pts) // (2 * max_points)]
        d, _ = self.tree.query(pts, distance_upper_bound=margin)
        return pts[np.isfinite(d)]


def _solve_step(src: np.ndarray, model: "ModelCloud", max_corr: float, min_rel_eig: float):
    """One Gauss-Newton point-to-plane step: small motion (w, v) in the object frame, and inliers.

    Directions that the points cannot constrain (turning a cylinder about its axis, sliding a thin
    plate in its plane) have tiny eigenvalues of J^T J; they are left at zero, i.e. at the marker's
    value, instead of letting noise decide them.
    """
    d, idx = model.tree.query(src, distance_upper_bound=max_corr)
    ok = np.isfinite(d)
    if ok.sum() < 6:
        return None, ok
    s, m, n = src[ok], model.points[idx[ok]], model.normals[idx[ok]]
    r = ((s - m) * n).sum(axis=1)
    w = 1.0 / (1.0 + (r / (0.5 * max_corr)) ** 2)  # Cauchy weights: a few arm / table points do not pull
    L = model.scale
    sxn = np.stack([s[:, 1] * n[:, 2] - s[:, 2] * n[:, 1], s[:, 2] * n[:, 0] - s[:, 0] * n[:, 2],
                    s[:, 0] * n[:, 1] - s[:, 1] * n[:, 0]], axis=1)  # s x n (np.cross is slow for this)
    J = np.hstack([sxn / L, n])  # rotation columns scaled to metres at the object's size
    A = (J * w[:, None]).T @ J
    b = -(J * w[:, None]).T @ r
    f = model.free
    ev, V = np.linalg.eigh(A[np.ix_(f, f)])
    keep = ev > min_rel_eig * ev.max()
    x = np.zeros(6)
    x[f] = V[:, keep] @ ((V[:, keep].T @ b[f]) / ev[keep])
    return np.concatenate([x[:3] / L, x[3:]]), ok


def refine_icp(
    scene_world: np.ndarray, model: ModelCloud, init: Pose, cfg: IcpConfig = IcpConfig(), symmetry: str = "none"
) -> IcpResult:
    """Refine T_world_obj from ``init`` with the observed world points; reject failed refinements.

    Works in the object frame of the initial guess: find D with D * points ~ model, then
    T_world_obj = init * D^-1. ``symmetry`` is accepted for the record; the degenerate-direction
    test already keeps the marker's turn about a cylinder's axis.
    """
    import cv2

    T_obj_world = np.linalg.inv(init.matrix())
    pts_obj = scene_world @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
    pts_obj = model.crop(pts_obj, cfg.crop_margin_m, cfg.max_points) if len(pts_obj) else pts_obj
    n = len(pts_obj)
    if n < cfg.min_points:
        return IcpResult(init, False, 0.0, float("inf"), n, f"only {n} depth points near the object")
    if n > cfg.max_points:
        pts_obj = pts_obj[:: int(np.ceil(n / cfg.max_points))]
    R, t = np.eye(3), np.zeros(3)
    for it in range(cfg.iterations):
        corr = cfg.max_corr_m * (2.0 - it / max(1, cfg.iterations - 1))  # coarse to fine
        src = pts_obj @ R.T + t
        step, _ = _solve_step(src, model, corr, cfg.min_rel_eig)
        if step is None:
            break
        dR = cv2.Rodrigues(step[:3].reshape(3, 1))[0]  # scipy's Rotation costs more than the step itself
        R, t = dR @ R, dR @ t + step[3:]
        if it >= 2 and np.linalg.norm(step[:3]) * model.scale < cfg.converged_m and np.linalg.norm(step[3:]) < cfg.converged_m:
            break
    D = Pose.from_rotation(R, t)
    refined = init * D.inv()
    fitness, rmse = model.residuals(pts_obj @ R.T + t, cfg.max_corr_m)
    shift = refined.distance_to(init)
    turn = np.degrees(refined.angle_to(init))
    reason = ""
    if fitness < cfg.min_fitness:
        reason = f"fitness {fitness:.2f} < {cfg.min_fitness}"
    elif rmse > cfg.max_rmse_m:
        reason = f"rmse {rmse * 1000:.1f} mm > {cfg.max_rmse_m * 1000:.1f} mm"
    elif shift > cfg.max_shift_m or turn > cfg.max_turn_deg:
        reason = f"moved {shift * 1000:.0f} mm / {turn:.1f} deg from the marker pose"
    if reason:
        return IcpResult(init, False, fitness, rmse, len(pts_obj), reason, float(shift), float(turn))
    return IcpResult(refined, True, fitness, rmse, len(pts_obj), "", float(shift), float(turn))
