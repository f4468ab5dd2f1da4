"""Observation -> SceneGraph: markers -> PnP -> world frame -> depth ICP -> tracking.

``scene_graph_from_observation`` is the one call the runner makes each step;
``ground_truth_scene_graph`` builds the same structure from simulator state (source="ground_truth").
"""
from __future__ import annotations

import time
import warnings
from collections import defaultdict
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from opa_tasks.arrays import project
from opa_tasks.poses import Pose
from perception.camera import CameraView, camera_views
from perception.depth import DEFAULT_VALID_RANGE_M, backproject, check_depth, depth_at
from perception.marker_detection import MarkerDetection, detect_markers
from perception.marker_pose import object_corner_points, solve_points_pnp, solve_tag_pnp
from perception.refinement import IcpConfig, IcpResult, ModelCloud, refine_icp
from perception.scene_graph import ObjectNode, SceneGraph, graph_from_poses
from perception.tracker import Measurement, Tracker

STAGES = ("detect", "pnp", "backproject", "icp")


class PerceptionWarning(UserWarning):
    """Something in the input was wrong but the graph could still be built from what is known."""


@dataclass(frozen=True)
class PerceptionConfig:
    backend: str = "aruco"
    use_icp: bool = True
    icp: IcpConfig = IcpConfig()
    model_spacing_m: float = 0.004  # model points ~ this far apart (ICP correspondences need density)
    model_points_max: int = 30000
    roi_max_pixels: int = 2500  # back-project big ROIs with a stride (ICP keeps ~150 points anyway)
    max_reprojection_px: float = 3.0  # a tag fitting worse than this is a false or broken detection
    roi_margin_px: int = 6
    plane_rms_m: float = 0.0015  # depth under a tag flatter than this gives the tag's normal
    cameras: Optional[Tuple[str, ...]] = None  # None: every camera of the observation
    # --- plausibility: a measurement failing one of these is dropped (the object's node goes
    # stale / missing with a warning naming the camera and the reason), never reported confidently
    depth_valid_range_m: Tuple[float, float] = DEFAULT_VALID_RANGE_M  # other depths are holes
    max_invalid_depth_fraction: float = 0.5  # more of the image out of range: the camera's depth is broken
    depth_scale_tolerance: float = 0.15  # |depth under a tag / its PnP depth - 1| above this: inconsistent
    icp_disagree_m: float = 0.02  # ICP's solution this far from the marker pose: the two contradict
    icp_disagree_deg: float = 20.0
    workspace_min_m: Tuple[float, float, float] = (-2.0, -2.0, -0.5)  # world box any task object lies in
    workspace_max_m: Tuple[float, float, float] = (2.0, 2.0, 2.5)


@dataclass
class ObjectEstimate:
    """Everything known about one object's measurement this step (for evaluation and debugging)."""

    name: str
    pose: Pose
    marker_pose: Pose
    cameras: Tuple[str, ...]
    tag_ids: Tuple[int, ...]
    reprojection_px: float
    icp: Optional[IcpResult] = None


@dataclass
class PerceptionResult:
    graph: SceneGraph
    estimates: Dict[str, ObjectEstimate]
    detections: Dict[str, List[MarkerDetection]]
    timings_ms: Dict[str, float]
    warnings: Tuple[str, ...] = ()


def _quad_area(c: np.ndarray) -> float:
    """Area (px^2) of a detected tag, by the shoelace formula."""
    x, y = c[:, 0], c[:, 1]
    return 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def _average_matrices(Ts: List[np.ndarray], weights: List[float]) -> np.ndarray:
    P = _average_poses([Pose.from_matrix(T) for T in Ts], weights)
    return P.matrix()


def _average_poses(poses: List[Pose], weights: List[float]) -> Pose:
    """Weighted mean position and (eigenvector) mean quaternion."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    p = np.sum([wi * P.p for wi, P in zip(w, poses)], axis=0)
    if len(poses) == 1:
        return Pose(p, poses[0].q)
    Q = np.stack([P.q for P in poses])
    M = (Q * w[:, None]).T @ Q
    q = np.linalg.eigh(M)[1][:, -1]
    return Pose(p, q)


class Perceiver:
    """Holds the per-catalogue caches (model clouds); ``perceive`` is one step of the pipeline."""

    def __init__(self, catalogue, config: PerceptionConfig = PerceptionConfig()):
        self.catalogue = catalogue
        self.config = config
        self._models: Dict[str, ModelCloud] = {}
        self._tag_inv: Dict[int, np.ndarray] = {}

    def model(self, name: str) -> ModelCloud:
        if name not in self._models:
            area = sum(p.area() for p in self.catalogue.get(name).all_parts())
            n = int(np.clip(area / self.config.model_spacing_m**2, 1000, self.config.model_points_max))
            self._models[name] = ModelCloud(self.catalogue.model_points(name, n, seed=0))
        return self._models[name]

    # --- per camera -------------------------------------------------------------------------
    def _depth_checked(self, view: CameraView, depth_mm, size: float, cands: List[np.ndarray]) -> Optional[np.ndarray]:
        """Pick IPPE's planar solution (4x4 T_cam_tag) that agrees with the depth image, then fix it with depth.

        A 3-10 cm tag spans 20-80 px: PnP then flips or mis-tilts it easily (the wrong solution
        often fits the corners *better*; a tag seen head-on is off by 10 deg and more), and is ~1-2 cm
        off along the ray. The depth under the tag tells both: the right solution predicts a constant
        depth offset (small spread); the median measured/predicted depth rescales the translation;
        a plane fitted to the back-projected tag interior gives its normal, to which the tag's z is
        turned. Returns (T, measured/PnP depth ratio), or (None, nan) when the depth under the tag
        is unusable (holes, occlusion).
        """
        g = np.linspace(-0.35, 0.35, 5) * size
        grid = np.array([[x, y, 0.0] for x in g for y in g])
        best, best_spread, best_pts, best_ratio = None, np.inf, None, float("nan")
        for T in cands:
            uv, zc = project(grid, T, view.K)  # T: tag -> camera
            if (zc <= 0).any():
                continue
            z = depth_at(depth_mm, uv)
            ok = np.isfinite(z)
            if ok.sum() < 8:
                continue
            diff = z[ok] - zc[ok]
            spread = float(np.median(np.abs(diff - np.median(diff))))
            if spread < best_spread:
                best, best_spread = T.copy(), spread
                best_ratio = float(np.median(z[ok] / zc[ok]))
                best[:3, 3] *= best_ratio
                rays = np.linalg.solve(view.K, np.vstack([uv[ok].T, np.ones(ok.sum())])).T
                best_pts = rays * z[ok, None]
        if best is None:
            return None, float("nan")
        centre = best_pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(best_pts - centre, full_matrices=False)
        normal = vt[2] if vt[2] @ centre < 0 else -vt[2]  # the tag faces the camera
        if sv[2] / np.sqrt(len(best_pts)) < self.config.plane_rms_m:  # a clean plane: trust its normal
            a = best[:3, 2]
            axis = np.cross(a, normal)
            sn, c = np.linalg.norm(axis), float(np.clip(a @ normal, -1.0, 1.0))
            if sn > 1e-9:
                best[:3, :3] = Rotation.from_rotvec(axis / sn * np.arctan2(sn, c)).as_matrix() @ best[:3, :3]
        return best, best_ratio

    def _depth_rescaled(self, view: CameraView, depth_mm, T_cam_obj: np.ndarray, markers) -> Tuple[np.ndarray, float]:
        """Scale T_cam_obj's translation by the median measured/predicted depth over its tags'
        interiors; returns (T, that ratio) (ratio 1 when the depth is unusable)."""
        g = np.linspace(-0.35, 0.35, 5)
        unit = np.array([[x, y, 0.0] for x in g for y in g])
        pts = np.vstack([m.pose_in_object.transform_points(unit * m.size_m) for m in markers])
        uv, zc = project(pts, T_cam_obj, view.K)
        if (zc <= 0).any():
            return T_cam_obj, 1.0
        z = depth_at(depth_mm, uv)
        ok = np.isfinite(z)
        if ok.sum() < 8:
            return T_cam_obj, 1.0
        out = T_cam_obj.copy()
        ratio = float(np.median(z[ok] / zc[ok]))
        out[:3, 3] *= ratio
        return out, ratio

    def _tag_in_object(self, marker) -> np.ndarray:
        """inv(T_obj_tag) as a matrix, cached per tag."""
        if marker.tag_id not in self._tag_inv:
            self._tag_inv[marker.tag_id] = np.linalg.inv(marker.pose_in_object.matrix())
        return self._tag_inv[marker.tag_id]

    def _object_in_camera(self, view, depth_mm, spec, dets: List[MarkerDetection], warn) -> Optional[Tuple[np.ndarray, float, float]]:
        """T_cam_obj (4x4), reprojection error (px) and a weight (tag area in px) from one camera's tags."""
        cfg = self.config
        singles = []
        for d in dets:
            marker = next(m for m in spec.markers if m.tag_id == d.tag_id)
            r = solve_tag_pnp(d.corners, marker.size_m, view.K)
            T_cam_tag = r.T
            if depth_mm is not None:
                cands = [r.T] if r.T_alt is None else [r.T, r.T_alt]
                checked, ratio = self._depth_checked(view, depth_mm, marker.size_m, cands)
                if checked is not None and abs(ratio - 1.0) > cfg.depth_scale_tolerance:
                    warn(f"camera {view.name!r}: object {spec.name!r} tag {d.tag_id}: depth under the tag is "
                         f"{ratio:.2f} x the distance the marker's size gives (tolerance {cfg.depth_scale_tolerance:g}); "
                         "depth and marker contradict, not measured by this camera")
                    return None
                T_cam_tag = r.T if checked is None else checked
            singles.append((r.reprojection_px, T_cam_tag @ self._tag_in_object(marker), marker))
        singles.sort(key=lambda s: s[0])
        err, T_cam_obj, _ = singles[0]
        used = [m for _, _, m in singles]
        if len(dets) > 1 and depth_mm is not None:  # depth-corrected tags: average them
            T_cam_obj = _average_matrices([t for _, t, _ in singles], [_quad_area(d.corners) for d in dets])
        elif len(dets) > 1:  # no depth: all corners of all tags in one PnP, from the best single-tag pose
            by_id = {d.tag_id: d for d in dets}
            obj = object_corner_points([m.pose_in_object for m in used], [m.size_m for m in used])
            img = np.vstack([by_id[m.tag_id].corners for m in used])
            joint = solve_points_pnp(obj, img, view.K, T_cam_obj)
            if joint.reprojection_px <= max(err, 0.0) * 2.0 + 0.5:
                # PnP's own distance is poor for small tags: rescale it by the depth under the tags again
                T_cam_obj, err = joint.T, joint.reprojection_px
                if depth_mm is not None:
                    T_cam_obj, ratio = self._depth_rescaled(view, depth_mm, T_cam_obj, used)
                    if abs(ratio - 1.0) > cfg.depth_scale_tolerance:
                        warn(f"camera {view.name!r}: object {spec.name!r}: depth under its tags is {ratio:.2f} x the "
                             f"distance their sizes give (tolerance {cfg.depth_scale_tolerance:g}); not measured by this camera")
                        return None
        if err > cfg.max_reprojection_px:
            warn(f"camera {view.name!r}: object {spec.name!r} tags {[d.tag_id for d in dets]} reproject with "
                 f"{err:.1f} px > {cfg.max_reprojection_px} px; ignored")
            return None
        area = float(sum(_quad_area(d.corners) for d in dets))
        return T_cam_obj, err, area

    def _roi(self, view: CameraView, pose: Pose, model: ModelCloud) -> Optional[Tuple[int, int, int, int]]:
        lo, hi = model.lo, model.hi
        box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        uv, z = project(pose.transform_points(box), view.T_cam_world, view.K)
        if (z <= 0.01).any():
            return None
        m = self.config.roi_margin_px
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - m
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + m + 1
        return int(u0), int(v0), int(u1), int(v1)

    def object_points(self, views, depths, name: str, pose: Pose) -> np.ndarray:
        """World points of every depth camera's ROI around the object's box at ``pose`` (strided if large)."""
        model = self.model(name)
        clouds = []
        for v in views:  # every camera with depth that sees the object's box helps
            if depths.get(v.name) is None:
                continue
            roi = self._roi(v, pose, model)
            if roi is not None:
                npx = max(1, (roi[2] - roi[0]) * (roi[3] - roi[1]))
                stride = max(1, int(np.ceil(np.sqrt(npx / self.config.roi_max_pixels))))
                clouds.append(backproject(depths[v.name], v.K, v.T_world_cam, roi, stride=stride))
        return np.vstack(clouds) if clouds else np.zeros((0, 3))

    # --- one step ---------------------------------------------------------------------------
    def perceive(self, observation: dict, tracker: Optional[Tracker] = None, step: Optional[int] = None) -> PerceptionResult:
        cfg, cat = self.config, self.catalogue
        t = dict.fromkeys(STAGES, 0.0)
        cpu0 = time.process_time()
        msgs: List[str] = []

        def warn(msg: str) -> None:
            msgs.append(msg)
            warnings.warn(msg, PerceptionWarning, stacklevel=3)

        views = camera_views(observation, list(cfg.cameras) if cfg.cameras else None)
        depths, broken = self._checked_depths(views, warn)
        detections, per_obj = self._measure_cameras(views, depths, broken, t, warn)
        estimates: Dict[str, ObjectEstimate] = {}
        for name in cat.names():
            if per_obj.get(name):
                est = self._estimate(name, per_obj[name], views, depths, t, warn)
                if est is not None:
                    estimates[name] = est
        own_tracker = tracker if tracker is not None else Tracker()
        own_tracker.update({n: Measurement(e.pose, 1.0, e.cameras) for n, e in estimates.items()}, step)
        graph = graph_from_tracker(cat, own_tracker, estimates, tuple(msgs))
        timings = {k: 1000.0 * v for k, v in t.items()}
        timings["total"] = sum(timings.values())
        # CPU seconds of this process: on a shared machine wall time mostly measures the neighbours
        timings["total_cpu"] = 1000.0 * (time.process_time() - cpu0)
        return PerceptionResult(graph, estimates, detections, timings, tuple(msgs))

    def _checked_depths(self, views: List[CameraView], warn) -> Tuple[Dict[str, Optional[np.ndarray]], set]:
        """Each camera's depth (checked, out-of-range values made holes) and the cameras whose depth
        sensor is broken (too much out of range: they measure nothing this step)."""
        cfg = self.config
        depths: Dict[str, Optional[np.ndarray]] = {}
        broken: set = set()
        for v in views:
            if v.depth_mm is None:
                warn(f"camera {v.name!r}: no depth image; poses from markers only")
                depths[v.name] = None
                continue
            chk = check_depth(v.depth_mm, v.name, cfg.depth_valid_range_m)
            for m in chk.warnings:
                warn(m)
            depths[v.name] = chk.depth_mm
            if chk.invalid_fraction > cfg.max_invalid_depth_fraction:
                warn(f"camera {v.name!r}: {chk.invalid_fraction:.0%} of the depth image is outside the valid range "
                     f"{list(cfg.depth_valid_range_m)} m: the depth sensor is not working; nothing measured by this camera")
                broken.add(v.name)
        return depths, broken

    def _measure_cameras(self, views, depths, broken: set, t: Dict[str, float], warn):
        """Markers detected per camera, and per object its camera measurements
        (view, world pose, reprojection px, weight, tag ids)."""
        cat = self.catalogue
        detections: Dict[str, List[MarkerDetection]] = {}
        per_obj: Dict[str, List[Tuple[CameraView, Pose, float, float, Tuple[int, ...]]]] = defaultdict(list)
        for v in views:
            if v.name in broken:
                detections[v.name] = []
                continue
            t0 = time.perf_counter()
            dets = detect_markers(v.rgb, backend=self.config.backend, camera=v.name)
            t1 = time.perf_counter()
            t["detect"] += t1 - t0
            detections[v.name] = dets
            grouped: Dict[str, list] = defaultdict(list)
            for d in dets:
                hit = cat.by_tag(d.tag_id)
                if hit is None:
                    warn(f"camera {v.name!r}: marker id {d.tag_id} is not in catalogue {cat.task_id} "
                         f"(known ids {sorted(cat.tag_ids())}); ignored")
                    continue
                grouped[hit[0].name].append(d)
            for name, ds in grouped.items():
                est = self._object_in_camera(v, depths[v.name], cat.get(name), ds, warn)
                if est is not None:
                    T_cam_obj, err, area = est
                    per_obj[name].append((v, Pose.from_matrix(v.T_world_cam @ T_cam_obj), err, area, tuple(d.tag_id for d in ds)))
            t["pnp"] += time.perf_counter() - t1
        return detections, per_obj

    def _estimate(self, name: str, obs, views, depths, t: Dict[str, float], warn) -> Optional[ObjectEstimate]:
        """One object's estimate from its camera measurements: weighted marker pose, ICP on the
        depth around it, then the sanity checks (ICP far from the markers, outside the workspace)."""
        cfg, cat = self.config, self.catalogue
        t0 = time.perf_counter()
        marker_pose = _average_poses([o[1] for o in obs], [o[3] / (0.1 + o[2]) for o in obs])
        t["pnp"] += time.perf_counter() - t0
        est = ObjectEstimate(
            name, marker_pose, marker_pose, tuple(o[0].name for o in obs),
            tuple(sorted({i for o in obs for i in o[4]})), float(np.mean([o[2] for o in obs])),
        )
        if cfg.use_icp:
            t0 = time.perf_counter()
            model = self.model(name)
            pts = self.object_points(views, depths, name, marker_pose)
            t1 = time.perf_counter()
            t["backproject"] += t1 - t0
            est.icp = refine_icp(pts, model, marker_pose, cfg.icp, cat.get(name).symmetry)
            est.pose = est.icp.pose
            t["icp"] += time.perf_counter() - t1
            if not est.icp.accepted and (est.icp.shift_m > cfg.icp_disagree_m or est.icp.turn_deg > cfg.icp_disagree_deg):
                warn(f"camera(s) {list(est.cameras)}: object {name!r}: the depth fits {est.icp.shift_m * 1000:.0f} mm / "
                     f"{est.icp.turn_deg:.0f} deg away from the marker pose; depth and marker contradict, not measured")
                return None
        lo, hi = np.asarray(cfg.workspace_min_m), np.asarray(cfg.workspace_max_m)
        if not (np.all(est.pose.p >= lo) and np.all(est.pose.p <= hi)):
            warn(f"camera(s) {list(est.cameras)}: object {name!r} measured at {np.round(est.pose.p, 2).tolist()} m, "
                 f"outside the workspace {lo.tolist()}..{hi.tolist()} m; not measured")
            return None
        return est


def graph_from_tracker(catalogue, tracker: Tracker, estimates: Dict[str, ObjectEstimate], msgs=()) -> SceneGraph:
    nodes = []
    for i, spec in enumerate(catalogue.objects):
        if spec.name not in tracker.tracks:
            continue
        tr = tracker.tracks[spec.name]
        fresh = tracker.is_fresh(spec.name)
        nodes.append(ObjectNode(
            object_id=i, name=spec.name, pose=tr.pose, radius=float(spec.radius),
            confidence=float(tracker.confidence(spec.name)), cameras=tr.cameras if fresh else (),
            fresh=fresh, age=tracker.age(spec.name),
        ))
    names = catalogue.names()
    return SceneGraph(
        nodes=tuple(nodes), source="perception", step=max(tracker.step, 0),
        missing=tracker.missing(names), stale=tuple(n for n in names if tracker.is_stale(n)), warnings=tuple(msgs),
    )


def scene_graph_from_observation(observation: dict, catalogue, tracker: Optional[Tracker] = None,
                                 config: Optional[PerceptionConfig] = None, step: Optional[int] = None) -> SceneGraph:
    """The public call: a ManiSkill observation (sensor_data + sensor_param) -> SceneGraph.

    Pass the same ``tracker`` every step to keep occluded objects (with decaying confidence); it
    also caches the model clouds. Without a tracker the graph holds this frame's measurements only.
    """
    perceiver = tracker.perceiver if tracker is not None and tracker.perceiver is not None else None
    if perceiver is None or perceiver.catalogue is not catalogue or (config is not None and perceiver.config != config):
        perceiver = Perceiver(catalogue, config or PerceptionConfig())
        if tracker is not None:
            tracker.perceiver = perceiver
    return perceiver.perceive(observation, tracker, step).graph


def ground_truth_scene_graph(env, step: int = 0) -> SceneGraph:
    """The same graph from simulator state (``env.unwrapped.ground_truth_poses()``)."""
    u = env.unwrapped
    return graph_from_poses(u.catalogue, u.ground_truth_poses(), "ground_truth", step)
