"""Array helpers shared by the tasks, perception and the application: torch -> numpy, and the
pinhole projection (3-D points -> pixels), one definition each.

ManiSkill's `mani_skill.utils.common.to_numpy` does the first job for the simulator's own
tensors, but it imports torch and SAPIEN and does not detach; perception runs on plain arrays
without either, so the one helper lives here (numpy only).
"""
from __future__ import annotations

from typing import Tuple

import numpy as np


def to_numpy(x):
    """A torch tensor (any device, with or without grad), a dict of them (nested), or anything
    array-like -> numpy (a dict stays a dict of numpy arrays)."""
    if isinstance(x, dict):
        return {k: to_numpy(v) for k, v in x.items()}
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def project(points: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> (N, 2) pixels and (N,) depths (m) in an OpenCV camera (x right,
    y down, z forward); `T_cam_world` is (3, 4) or (4, 4) world -> camera, `K` the (3, 3) intrinsics
    (pixel centres at integers). A point on the camera plane gets a finite, huge pixel."""
    T = np.asarray(T_cam_world, dtype=float)
    pc = np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    uv = (pc @ np.asarray(K, dtype=float).T)[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None]
    return uv, z
