"""Which markers a camera *should* see, from ground truth: the one definition, used by the task
conformance tests and `opa bench tasks` (`expected_visible`) and by perception's evaluation
(`perception.scoring.visible_tags`), each with its own documented thresholds.

A marker counts as visible in a camera when all of it lies in front of the camera, its black
square projects inside the image (at least `margin_px` from the border), faces the camera (angle
between its normal and the line of sight at most `max_angle_deg`), spans at least `min_side_px`
pixels on its shortest side, and is not occluded: the rendered depth at 5 x 5 probes spread over
the tag (out to `probe_extent` x its side from the centre, the white border when > 0.5) matches the
probes' own depth within `depth_tol_m` (a hole, NaN, never matches).

Without a render (the new scenes' placement rule), the occlusion half is geometry: no segment from
the camera to a probe may pass through a blocker before its last `CLEAR_M` (the depth tolerance):
convex hulls (the arm's links, `convex_blocker`) or the catalogue objects' primitives (`sdf_blocker`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from opa_tasks.arrays import project, to_numpy
from opa_tasks.markers import tag_corners_in_marker_frame
from opa_tasks.poses import Pose

MIN_Z_M = 0.02  # a marker closer to the camera than this is not "seen"


@dataclass(frozen=True)
class ExpectedMarker:
    tag_id: int
    object_name: str
    camera: str
    corners_px: np.ndarray  # (4,2) TL, TR, BR, BL; pixel centres at integer coordinates
    min_side_px: float
    view_angle_deg: float
    probes_world: Optional[np.ndarray] = None  # (25, 3) the 5 x 5 probes over the tag (world), as the depth test uses


@dataclass(frozen=True)
class VisibilityThresholds:
    """What "a camera shows this marker" means; each caller passes its documented values."""

    min_side_px: float
    max_angle_deg: float
    depth_tol_m: float
    margin_px: float = 0.0
    probe_extent: float = 0.5


# the conformance tests' "clearly visible": a detector must find every such marker
CLEARLY_VISIBLE = VisibilityThresholds(min_side_px=20.0, max_angle_deg=60.0, depth_tol_m=0.01, margin_px=2.0,
                                       probe_extent=0.56)


# looser than "clearly visible": what a good detector can still find (perception's evaluation,
# `perception.scoring`, and the new scenes' placement rule, `in_view_markers`)
FINDABLE = VisibilityThresholds(min_side_px=10.0, max_angle_deg=75.0, depth_tol_m=0.006, margin_px=0.0, probe_extent=0.5)


def look_at_camera(eye, target, fov_rad: float, resolution: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """(K, T_cam_world) of a pinhole camera at `eye` looking at `target` with world z up (as ManiSkill's
    `sapien_utils.look_at` places a task's cameras): K (3, 3) with pixel centres at integers from the
    vertical field of view and (width, height); T_cam_world (4, 4) world -> OpenCV camera."""
    eye, target = np.asarray(eye, dtype=float), np.asarray(target, dtype=float)
    if not (eye.shape == target.shape == (3,) and np.isfinite(eye).all() and np.isfinite(target).all()):
        raise ValueError(f"camera eye and target must be finite 3-vectors, got {eye.tolist()} and {target.tolist()}")
    if not (np.isfinite(fov_rad) and 0.0 < fov_rad < np.pi):
        raise ValueError(f"camera vertical field of view must be in (0, pi) rad, got {fov_rad!r}")
    dist = np.linalg.norm(target - eye)
    fwd = (target - eye) / max(dist, 1e-12)
    left = np.cross([0.0, 0.0, 1.0], fwd)
    if dist < 1e-6 or np.linalg.norm(left) < 1e-6:
        # look_at has no "left" then: ManiSkill's gives a degenerate camera pose too
        raise ValueError(f"camera at {eye.tolist()} looking at {target.tolist()}: the view must not be straight up "
                         "or down (or zero-length); tilt it a little")
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    R = np.stack([-left, -up, fwd], axis=1)  # OpenCV x right, y down, z forward, in world axes
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ eye
    w, h = resolution
    f = 0.5 * h / np.tan(0.5 * fov_rad)
    K = np.array([[f, 0.0, 0.5 * (w - 1)], [0.0, f, 0.5 * (h - 1)], [0.0, 0.0, 1.0]])
    return K, T


def camera_centre(T_cam_world: np.ndarray) -> np.ndarray:
    """The camera's centre (world) of a world -> camera transform (4, 4) or (3, 4)."""
    return np.linalg.inv(np.vstack([np.asarray(T_cam_world, float)[:3], [0, 0, 0, 1]]))[:3, 3]


def _seen_markers(catalogue, poses: Dict[str, Pose], camera: str, K: np.ndarray, T_cam_world: np.ndarray,
                  image_size: Tuple[int, int], th: VisibilityThresholds, depth_m=None) -> List[ExpectedMarker]:
    """The markers of the objects in `poses` that lie in front of the camera, inside the image
    (width, height), face it and are large enough; with `depth_m`, also not occluded."""
    w, h = image_size
    cam_centre = camera_centre(T_cam_world)
    g = np.linspace(-th.probe_extent, th.probe_extent, 5)
    out: List[ExpectedMarker] = []
    for spec in catalogue.objects:
        if spec.name not in poses:
            continue
        for m in spec.markers:
            T = poses[spec.name] * m.pose_in_object
            probes = T.transform_points(np.array([[a, b, 0.0] for a in g for b in g]) * m.size_m)
            uv, z = project(np.vstack([T.transform_points(tag_corners_in_marker_frame(m.size_m)), probes]), T_cam_world, K)
            corners = uv[:4]
            if (z <= MIN_Z_M).any() or (corners < th.margin_px).any() or (corners[:, 0] > w - 1 - th.margin_px).any() \
                    or (corners[:, 1] > h - 1 - th.margin_px).any():
                continue
            sides = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
            ray = cam_centre - T.p
            angle = float(np.degrees(np.arccos(np.clip(T.R[:, 2] @ ray / np.linalg.norm(ray), -1, 1))))
            if sides.min() < th.min_side_px or angle > th.max_angle_deg:
                continue
            if depth_m is not None:
                px = np.clip(np.rint(uv[4:]).astype(int), [0, 0], [w - 1, h - 1])
                if not np.all(np.abs(depth_m[px[:, 1], px[:, 0]] - z[4:]) <= th.depth_tol_m):
                    continue  # something is in front of (part of) the tag
            out.append(ExpectedMarker(m.tag_id, spec.name, camera, corners, float(sides.min()), angle, probes))
    return out


def visible_markers(catalogue, poses: Dict[str, Pose], camera: str, K: np.ndarray, T_cam_world: np.ndarray,
                    depth_m: np.ndarray, th: VisibilityThresholds) -> List[ExpectedMarker]:
    """Markers of the catalogue objects in `poses` (world, ground truth) that this camera shows.

    K: (3, 3) intrinsics with pixel centres at integers; T_cam_world: world -> OpenCV camera;
    depth_m: (H, W) rendered depth in metres (NaN or 0 at holes)."""
    h, w = depth_m.shape
    return _seen_markers(catalogue, poses, camera, K, T_cam_world, (w, h), th, depth_m)


def in_view_markers(catalogue, poses: Dict[str, Pose], cameras: Dict[str, Tuple[np.ndarray, np.ndarray]],
                    image_size: Tuple[int, int], th: VisibilityThresholds = FINDABLE) -> List[ExpectedMarker]:
    """Markers of the objects in `poses` that some camera of `cameras` ({name: (K, T_cam_world)})
    would show were nothing in the way: the placement half of `visible_markers`, no render needed."""
    out: List[ExpectedMarker] = []
    for cam, (K, T) in cameras.items():
        out += _seen_markers(catalogue, poses, cam, K, T, image_size, th)
    return out


# --- what is in the way, without a render (the new scenes' placement rule) ------------------------
# A segment is blocked when it enters a body farther than this from its end (the depth test's tolerance)
CLEAR_M = FINDABLE.depth_tol_m
Blocker = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (eye (3,), ends (n, 3)) -> blocked (n,) bool


def convex_halfspaces(vertices: np.ndarray, triangles: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(normals (F, 3), offsets (F,)) of a convex mesh, outward: x is inside when normals @ x <= offsets."""
    v = np.asarray(vertices, dtype=float)
    a, b, c = (v[np.asarray(triangles)[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    keep = np.linalg.norm(n, axis=1) > 1e-12  # degenerate triangles carry no face
    n, a = n[keep] / np.linalg.norm(n[keep], axis=1, keepdims=True), a[keep]
    n *= np.where(((v.mean(0) - a) * n).sum(1) > 0, -1.0, 1.0)[:, None]  # away from the centroid
    return n, (n * a).sum(1)


def convex_blocker(bodies: Sequence[Tuple[np.ndarray, np.ndarray]], clear_m: float = CLEAR_M) -> Blocker:
    """Segments blocked by convex bodies ((normals, offsets) in world, `convex_halfspaces`): a segment
    eye -> end is blocked if it is inside some body anywhere before its last `clear_m` metres."""
    def blocked(eye: np.ndarray, ends: np.ndarray) -> np.ndarray:
        d = np.asarray(ends, dtype=float) - eye  # (n, 3); the segment is eye + t d, t in [0, 1]
        t_max = np.clip(1.0 - clear_m / np.maximum(np.linalg.norm(d, axis=1), 1e-12), 0.0, 1.0)
        out = np.zeros(len(d), dtype=bool)
        for normals, offsets in bodies:
            num = offsets - normals @ eye  # (F,): >= 0 where the eye is inside that face's half-space
            den = d @ normals.T  # (n, F)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = num[None] / den
            enter = np.where(den < 0, t, -np.inf).max(1)
            leave = np.where(den > 0, t, np.inf).min(1)
            parallel_out = ((den == 0) & (num[None] < 0)).any(1)
            out |= ~parallel_out & (np.maximum(enter, 0.0) <= np.minimum(leave, t_max))
        return out
    return blocked


def sdf_blocker(catalogue, poses: Dict[str, Pose], clear_m: float = CLEAR_M, step_m: float = 0.004) -> Blocker:
    """Segments blocked by the catalogue objects in `poses` (their primitives,
    `opa_tasks.collision.signed_distance`): sampled every `step_m`, inside an object before the last
    `clear_m` metres."""
    from opa_tasks.collision import signed_distance

    specs = [(catalogue.get(n), p) for n, p in poses.items()]

    def blocked(eye: np.ndarray, ends: np.ndarray) -> np.ndarray:
        d = np.asarray(ends, dtype=float) - eye
        length = np.linalg.norm(d, axis=1)
        k = int(np.ceil(length.max() / step_m)) + 1
        t = np.linspace(0.0, 1.0, k)[None] * np.clip(1.0 - clear_m / np.maximum(length, 1e-12), 0.0, 1.0)[:, None]
        pts = eye + t[..., None] * d[:, None]  # (n, k, 3)
        return np.any([(signed_distance(pts, spec, pose) < 0).any(1) for spec, pose in specs], axis=0)
    return blocked


def unblocked(marker: ExpectedMarker, cameras: Dict[str, Tuple[np.ndarray, np.ndarray]],
              blockers: Sequence[Blocker]) -> bool:
    """Whether the camera of `marker` (`in_view_markers`) sees each of its probes along a segment that
    no blocker blocks (tried in order): the occlusion half of `visible_markers`, from geometry
    instead of a render."""
    eye = camera_centre(cameras[marker.camera][1])
    return not any(b(eye, marker.probes_world).any() for b in blockers)


def expected_visible(env, obs, th: VisibilityThresholds = CLEARLY_VISIBLE) -> List[ExpectedMarker]:
    """Markers each camera of `obs` (an rgbd observation of `env.unwrapped`) should show clearly."""
    poses = env.unwrapped.ground_truth_poses()
    out: List[ExpectedMarker] = []
    for cam, params in obs["sensor_param"].items():
        K = to_numpy(params["intrinsic_cv"])[0].astype(float)
        K[:2, 2] -= 0.5  # SAPIEN's K puts pixel corners at integers
        depth = to_numpy(obs["sensor_data"][cam]["depth"])[0, ..., 0].astype(float) / 1000.0
        out += visible_markers(env.unwrapped.catalogue, poses, cam, K, to_numpy(params["extrinsic_cv"])[0], depth, th)
    return out
