"""Depth image (int16 millimetres, ManiSkill) -> world-frame point clouds with open3d.

Zero depth is a hole (no return) and is skipped by open3d; negative values cannot be valid
distances and are treated as holes too (with a warning from ``check_depth``).
ManiSkill truncates depth to whole millimetres (``int16(z * 1000)``), so every value is on average
0.5 mm short; ``check_depth`` adds the half millimetre back.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

MM_PER_M = 1000.0
TRUNCATION_BIAS_MM = 0.5


DEFAULT_VALID_RANGE_M = (0.05, 10.0)  # the task cameras: nothing closer than 5 cm; the floor is seen up to ~4.4 m; 32767 = saturated


@dataclass(frozen=True)
class DepthCheck:
    """depth as uint16 mm (holes = 0), the fraction of holes, the fraction of pixels outside the
    camera's valid range (made holes too), and warnings naming what was wrong."""

    depth_mm: np.ndarray
    hole_fraction: float
    warnings: Tuple[str, ...]
    invalid_fraction: float = 0.0


def check_depth(depth_mm: np.ndarray, camera: str = "",
                valid_range_m: Optional[Tuple[float, float]] = DEFAULT_VALID_RANGE_M) -> DepthCheck:
    """Validate a depth image; ValueError for a wrong shape/dtype, warnings for holes/negatives and
    for values outside ``valid_range_m`` (saturated: 32767 mm, or closer than the camera can see),
    which become holes: a depth the camera cannot produce is no measurement."""
    d = np.asarray(depth_mm)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"depth[{camera!r}]: expected shape (H, W) or (H, W, 1), got {tuple(d.shape)}")
    if not np.issubdtype(d.dtype, np.integer):
        raise ValueError(f"depth[{camera!r}]: expected integer millimetres (int16), got dtype {d.dtype}")
    warnings: List[str] = []
    if d.min() < 0:
        neg = d < 0
        warnings.append(f"depth[{camera!r}]: {int(neg.sum())} negative values treated as holes")
        d = np.where(neg, 0, d)
    u16 = np.ascontiguousarray(d.astype(np.uint16))
    invalid = 0.0
    if valid_range_m is not None:
        lo, hi = (v * MM_PER_M for v in valid_range_m)
        bad = (u16 > 0) & ((u16 < lo) | (u16 > hi))
        invalid = float(bad.mean())
        if invalid > 0:
            warnings.append(f"depth[{camera!r}]: {int(bad.sum())} pixels ({invalid:.0%}) outside the camera's valid range "
                            f"[{valid_range_m[0]:g}, {valid_range_m[1]:g}] m (saturated or implausible); treated as holes")
            u16 = np.where(bad, np.uint16(0), u16)
    holes = 1.0 - np.count_nonzero(u16) / u16.size
    if holes > 0.5:
        warnings.append(f"depth[{camera!r}]: {holes:.0%} of pixels are holes (zero depth)")
    return DepthCheck(u16, float(holes), tuple(warnings), invalid)


def backproject(
    depth_mm: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    roi: Optional[Tuple[int, int, int, int]] = None,
    depth_trunc_m: float = 5.0,
    stride: int = 1,
) -> np.ndarray:
    """(N, 3) world points of the valid pixels inside ``roi`` = (u0, v0, u1, v1) (exclusive ends).

    Only the ROI is handed to open3d, with the principal point shifted, so a small object costs a
    few thousand points rather than the whole image.
    """
    import open3d as o3d

    h, w = depth_mm.shape
    u0, v0, u1, v1 = (0, 0, w, h) if roi is None else roi
    u0, v0, u1, v1 = max(0, u0), max(0, v0), min(w, u1), min(h, v1)
    if u1 - u0 < 2 or v1 - v0 < 2:
        return np.zeros((0, 3))
    raw = depth_mm[v0:v1, u0:u1]
    # metres, with the truncation undone (+0.5 mm) on valid pixels; holes stay 0 and are skipped
    crop = np.where(raw > 0, (raw.astype(np.float32) + TRUNCATION_BIAS_MM) / np.float32(MM_PER_M), np.float32(0.0))
    intr = o3d.camera.PinholeCameraIntrinsic(
        u1 - u0, v1 - v0, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) - u0, float(K[1, 2]) - v0
    )
    pcd = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(np.ascontiguousarray(crop, dtype=np.float32)),
        intr,
        np.linalg.inv(T_world_cam),  # open3d wants world -> camera
        depth_scale=1.0,
        depth_trunc=depth_trunc_m,
        stride=stride,
    )
    return np.asarray(pcd.points)


def depth_image_m(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) depth in metres, truncation undone, NaN at holes (the values `depth_at` samples)."""
    raw = np.asarray(depth_mm).astype(float)
    return np.where(raw > 0, (raw + TRUNCATION_BIAS_MM) / MM_PER_M, np.nan)


def depth_at(depth_mm: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth (m, truncation undone) at pixel positions (nearest pixel); NaN outside the image or at holes."""
    h, w = depth_mm.shape
    u = np.rint(uv[:, 0]).astype(int)
    v = np.rint(uv[:, 1]).astype(int)
    out = np.full(len(uv), np.nan)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    raw = depth_mm[v[ok], u[ok]].astype(float)
    vals = np.where(raw > 0, (raw + TRUNCATION_BIAS_MM) / MM_PER_M, np.nan)
    out[ok] = vals
    return out
