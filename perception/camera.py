"""One camera's images and calibration, read (and checked) from a ManiSkill observation.

ManiSkill gives ``extrinsic_cv`` (3x4, world -> OpenCV camera: x right, y down, z forward) and
``cam2world_gl`` (4x4, OpenGL camera -> world: x right, y up, z backward). We work only in the
OpenCV frame; ``cam2world_gl`` is used as a cross-check because mixing the two conventions flips
y and z and silently mirrors every pose.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from opa_tasks.arrays import to_numpy

# OpenGL camera axes expressed in the OpenCV camera frame (y and z flipped).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
PIXEL_CENTRE_SHIFT = 0.5


@dataclass(frozen=True)
class CameraView:
    """rgb (H, W, 3) uint8, depth_mm (H, W) int16 or None, K (3, 3), T_world_cam (4, 4) OpenCV camera -> world."""

    name: str
    rgb: np.ndarray
    depth_mm: Optional[np.ndarray]
    K: np.ndarray
    T_world_cam: np.ndarray

    @property
    def T_cam_world(self) -> np.ndarray:
        return np.linalg.inv(self.T_world_cam)

    @property
    def shape(self):
        return self.rgb.shape[:2]


def _matrix(params: dict, key: str, cam: str, shape) -> np.ndarray:
    if key not in params:
        raise ValueError(f"sensor_param[{cam!r}]: missing key {key!r} (have {sorted(params)})")
    m = to_numpy(params[key]).astype(float)
    if m.ndim == len(shape) + 1 and m.shape[0] >= 1:
        m = m[0]
    if m.shape != tuple(shape):
        raise ValueError(f"sensor_param[{cam!r}][{key!r}]: expected shape {tuple(shape)}, got {tuple(m.shape)}")
    if not np.isfinite(m).all():
        raise ValueError(f"sensor_param[{cam!r}][{key!r}]: contains non-finite values")
    return m


def _image(data: dict, key: str, cam: str) -> Optional[np.ndarray]:
    if key not in data:
        return None
    a = to_numpy(data[key])
    if a.ndim == 4:
        a = a[0]
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    return a


def camera_views(observation: dict, cameras: Optional[List[str]] = None) -> List[CameraView]:
    """The cameras of a ManiSkill observation (obs_mode 'rgbd' or 'rgb+depth'), checked.

    Raises ValueError naming the camera and key when something is missing or mis-shaped.
    """
    if not isinstance(observation, dict) or "sensor_data" not in observation or "sensor_param" not in observation:
        keys = sorted(observation) if isinstance(observation, dict) else type(observation).__name__
        raise ValueError(f"observation: expected keys 'sensor_data' and 'sensor_param' (obs_mode='rgbd'), got {keys}")
    data: Dict[str, dict] = observation["sensor_data"]
    params: Dict[str, dict] = observation["sensor_param"]
    names = list(data) if cameras is None else list(cameras)
    views = []
    for cam in names:
        if cam not in data or cam not in params:
            raise ValueError(f"observation: camera {cam!r} not found, available: {sorted(data)}")
        rgb = _image(data[cam], "rgb", cam)
        if rgb is None:
            raise ValueError(f"sensor_data[{cam!r}]: missing 'rgb' (use obs_mode='rgbd')")
        if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
            raise ValueError(f"sensor_data[{cam!r}]['rgb']: expected shape (H, W, 3), got {tuple(rgb.shape)}")
        rgb = np.ascontiguousarray(rgb[..., :3])
        depth = _image(data[cam], "depth", cam)
        if depth is not None and depth.shape != rgb.shape[:2]:
            raise ValueError(
                f"sensor_data[{cam!r}]['depth']: shape {tuple(depth.shape)} does not match rgb {tuple(rgb.shape[:2])}"
            )
        K = _matrix(params[cam], "intrinsic_cv", cam, (3, 3)).copy()
        # SAPIEN's principal point (W/2, H/2) counts pixel edges; OpenCV puts pixel centres on integers.
        # Measured on renders: without this shift detected corners sit 0.5 px up-left of the truth.
        K[0, 2] -= PIXEL_CENTRE_SHIFT
        K[1, 2] -= PIXEL_CENTRE_SHIFT
        ext = _matrix(params[cam], "extrinsic_cv", cam, (3, 4))
        T_cam_world = np.vstack([ext, [0.0, 0.0, 0.0, 1.0]])
        T_world_cam = np.linalg.inv(T_cam_world)
        if "cam2world_gl" in params[cam]:
            gl = _matrix(params[cam], "cam2world_gl", cam, (4, 4))
            if not np.allclose(gl @ GL_TO_CV, T_world_cam, atol=1e-3):
                raise ValueError(f"sensor_param[{cam!r}]: extrinsic_cv and cam2world_gl disagree (not the same camera?)")
        views.append(CameraView(cam, rgb, depth, K, T_world_cam))
    return views
