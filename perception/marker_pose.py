"""Camera-frame poses from tag corners by PnP.

Tag frame (OpenCV aruco convention): origin at the tag centre, x to the printed right, y to the
printed top, z out of the tag towards the viewer; ``size`` is the side of the black square (m).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from opa_tasks.arrays import project
from opa_tasks.markers import tag_corners_in_marker_frame
from opa_tasks.poses import Pose


def rt_to_matrix(rvec, tvec) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


@dataclass(frozen=True)
class PnPResult:
    """T_cam_X (4x4), mean reprojection error (px), and IPPE's other planar solution if any."""

    T: np.ndarray
    reprojection_px: float
    T_alt: Optional[np.ndarray] = None
    alt_px: float = float("inf")

    @property
    def pose(self) -> Pose:
        return Pose.from_matrix(self.T)


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics: expected a (3, 3) camera matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _reprojection(obj: np.ndarray, img: np.ndarray, T: np.ndarray, K: np.ndarray) -> float:
    uv, _ = project(obj, T, K)
    return float(np.linalg.norm(uv - img, axis=1).mean())


def solve_tag_pnp(corners: np.ndarray, size: float, K: np.ndarray) -> PnPResult:
    """Pose of one square tag in the camera frame (IPPE square: both planar solutions kept)."""
    import cv2

    K = _check_K(K)
    img = np.asarray(corners, dtype=float).reshape(4, 2)
    obj = tag_corners_in_marker_frame(size)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n < 1:
        raise ValueError("PnP: IPPE found no solution for the tag corners")
    Ts = [rt_to_matrix(r, t) for r, t in zip(rvecs, tvecs)]
    sols = sorted(((_reprojection(obj, img, T, K), i) for i, T in enumerate(Ts)))
    best = Ts[sols[0][1]]
    if len(sols) > 1:
        return PnPResult(best, sols[0][0], Ts[sols[1][1]], sols[1][0])
    return PnPResult(best, sols[0][0])


def solve_points_pnp(obj_pts: np.ndarray, img_pts: np.ndarray, K: np.ndarray, T_init: np.ndarray) -> PnPResult:
    """Joint PnP over the corners of several tags of one object (object frame), refined from ``T_init``."""
    import cv2

    K = _check_K(K)
    obj = np.asarray(obj_pts, dtype=float).reshape(-1, 3)
    img = np.asarray(img_pts, dtype=float).reshape(-1, 2)
    rvec = cv2.Rodrigues(T_init[:3, :3])[0]
    tvec = T_init[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return PnPResult(T_init, _reprojection(obj, img, T_init, K))
    T = rt_to_matrix(rvec, tvec)
    return PnPResult(T, _reprojection(obj, img, T, K))


def object_corner_points(tag_poses_in_object: Sequence[Pose], sizes: Sequence[float]) -> np.ndarray:
    """(4k, 3) corners of k tags in the object frame, in the order their detections are stacked."""
    return np.vstack([T.transform_points(tag_corners_in_marker_frame(s)) for T, s in zip(tag_poses_in_object, sizes)])


