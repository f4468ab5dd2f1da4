"""Which markers a camera *should* see, from ground truth (for conformance tests and detection-rate figures).

A marker counts as visible in a camera when its black square projects fully inside the image,
faces the camera (angle between its normal and the line of sight below `max_angle_deg`), spans at
least `min_side_px` pixels on its shortest side, and is not occluded: the rendered depth at 25
points spread over the tag and its border matches the tag's own depth.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List

import numpy as np

from opa_tasks.markers import tag_corners_in_marker_frame


@dataclass(frozen=True)
class ExpectedMarker:
    tag_id: int
    object_name: str
    camera: str
    corners_px: np.ndarray  # (4,2) TL, TR, BR, BL; pixel centres at integer coordinates
    min_side_px: float
    view_angle_deg: float


# depth probes over the tag and into its white border (the detector needs the whole outline)
_GRID = (-0.56, -0.28, 0.0, 0.28, 0.56)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def expected_visible(env, obs, min_side_px: float = 20.0, max_angle_deg: float = 60.0, depth_tol_m: float = 0.01) -> List[ExpectedMarker]:
    """Markers each camera of `obs` (an rgbd observation of `env.unwrapped`) should show clearly."""
    u = env.unwrapped
    poses = u.ground_truth_poses()
    out: List[ExpectedMarker] = []
    for cam, params in obs["sensor_param"].items():
        K = _np(params["intrinsic_cv"])[0]
        world_to_cam = _np(params["extrinsic_cv"])[0]  # 3x4, OpenCV camera frame
        depth = _np(obs["sensor_data"][cam]["depth"])[0, ..., 0].astype(float) / 1000.0
        h, w = depth.shape
        cam_center = -world_to_cam[:3, :3].T @ world_to_cam[:3, 3]
        for spec in u.catalogue.objects:
            for m in spec.markers:
                marker_world = poses[spec.name] * m.pose_in_object
                grid = np.array([[a, b, 0.0] for a in _GRID for b in _GRID]) * m.size_m
                pts_w = marker_world.transform_points(np.vstack([tag_corners_in_marker_frame(m.size_m), grid]))
                pc = pts_w @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
                if (pc[:, 2] <= 0.02).any():
                    continue
                uv = (pc @ K.T)[:, :2] / pc[:, 2:3] - 0.5  # SAPIEN's K puts pixel corners at integers
                corners = uv[:4]
                if (corners < 2).any() or (corners[:, 0] > w - 3).any() or (corners[:, 1] > h - 3).any():
                    continue
                sides = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
                ray = cam_center - marker_world.p
                cosang = float(marker_world.R[:, 2] @ ray / np.linalg.norm(ray))
                angle = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
                if sides.min() < min_side_px or angle > max_angle_deg:
                    continue
                px = np.clip(np.round(uv[4:]).astype(int), [0, 0], [w - 1, h - 1])
                if (np.abs(depth[px[:, 1], px[:, 0]] - pc[4:, 2]) > depth_tol_m).any():
                    continue  # something is in front of (part of) the tag
                out.append(ExpectedMarker(m.tag_id, spec.name, cam, corners, float(sides.min()), angle))
    return out


def detection_report(env, obs, detect) -> Dict[str, object]:
    """Compare `detect(rgb) -> [MarkerDetection]` per camera with `expected_visible`."""
    expected = expected_visible(env, obs)
    found: Dict[str, set] = {}
    for cam, data in obs["sensor_data"].items():
        found[cam] = {d.tag_id for d in detect(_np(data["rgb"])[0])}
    exp_tags = {e.tag_id for e in expected}
    seen = {t for s in found.values() for t in s}
    return {
        "expected": sorted(exp_tags),
        "detected": sorted(seen & set(env.unwrapped.catalogue.tag_ids())),
        "missed": sorted(exp_tags - seen),
        "spurious": sorted(seen - set(env.unwrapped.catalogue.tag_ids())),
        "per_camera": {c: sorted(s) for c, s in found.items()},
    }
