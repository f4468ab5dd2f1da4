"""`opa eval perception`: pose errors of the pipeline against simulator ground truth.

Per scene: one unoccluded frame (robot at rest), then frames with the arm reaching towards
objects (so it hides markers mid-episode) perceived with one tracker, then rest again.
Which objects *can* be seen is decided from ground truth and the rendered depth (a marker is
visible when its projected interior lies on the rendered surface, faces the camera and spans at
least ``MIN_MARKER_PX``), so detection rate counts only objects a camera really shows.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from opa_tasks.poses import Pose
from perception.camera import CameraView, camera_views
from perception.depth import check_depth, depth_at
from perception.metrics import add_metric, rotation_error_deg, translation_error_mm
from perception.pipeline import Perceiver, PerceptionConfig, PerceptionResult
from perception.tracker import Tracker

MIN_MARKER_PX = 10.0  # projected black-square side below which a tag is not expected to be found
MAX_GRAZING_DEG = 75.0
ADD_THRESHOLD = 0.1  # x diameter


@dataclass(frozen=True)
class CameraOverride:
    """--camera-pose NAME=ex,ey,ez,tx,ty,tz : put camera NAME at eye e looking at target t."""

    name: str
    eye: Tuple[float, float, float]
    target: Tuple[float, float, float]

    @staticmethod
    def parse(text: str) -> "CameraOverride":
        try:
            name, vals = text.split("=", 1)
            v = [float(x) for x in vals.split(",")]
        except ValueError:
            v, name = [], ""
        if len(v) != 6 or not name:
            raise ValueError(f"--camera-pose: expected NAME=ex,ey,ez,tx,ty,tz (metres), got {text!r}")
        return CameraOverride(name, tuple(v[:3]), tuple(v[3:]))


def sensor_overrides(width: Optional[int], height: Optional[int], cams: Sequence[CameraOverride]) -> dict:
    """ManiSkill `sensor_configs` kwarg: global width/height, per-camera pose."""
    cfg: dict = {}
    for key, val in (("width", width), ("height", height)):
        if val is None:
            continue
        if not 1 <= int(val) <= 8192:  # SAPIEN aborts with an obscure error on these
            raise ValueError(f"--{key}: camera {key} must be in [1, 8192] px, got {val}")
        cfg[key] = int(val)
    if cams:
        from mani_skill.utils import sapien_utils

        for c in cams:
            cfg[c.name] = dict(pose=sapien_utils.look_at(list(c.eye), list(c.target)))
    return cfg


def make_env(task: str, width=None, height=None, cams: Sequence[CameraOverride] = ()):
    import gymnasium as gym

    import opa_tasks  # noqa: F401  (registers the tasks)
    from opa_tasks.registration import check_task

    try:  # gymnasium's NameNotFound would surface as a traceback
        check_task(task)
    except ValueError as exc:
        raise ValueError(f"--task: {exc}") from None
    try:
        env = gym.make(task, obs_mode="rgbd", render_backend="cpu", sensor_configs=sensor_overrides(width, height, cams))
    except AttributeError as exc:  # ManiSkill reads an unknown camera name as an unknown CameraConfig field
        from opa_tasks.base import CAMERA_NAMES

        raise ValueError(f"--camera-pose: task {task} has no camera {[c.name for c in cams]} ({exc}); "
                         f"cameras: {list(CAMERA_NAMES)}") from exc
    u = env.unwrapped
    known = set(u._sensor_configs)
    for c in cams:
        if c.name not in known:
            env.close()
            raise ValueError(f"--camera-pose: task {task} has no camera {c.name!r}; cameras: {sorted(known)}")
    return env


def scene_options(seed: int) -> dict:
    """Reset options for scene ``seed``: the task's randomised layout (the training layout is one fixed scene)."""
    return {"scene": "new", "scene_seed": int(seed)}


# --- ground-truth visibility -------------------------------------------------------------------
def visible_tags(view: CameraView, catalogue, gt: Dict[str, Pose], tol_m: float = 0.006) -> Dict[str, List[int]]:
    """Tags of each object that this camera really shows (ground truth + rendered depth)."""
    out: Dict[str, List[int]] = {}
    if view.depth_mm is None:
        return out
    depth = check_depth(view.depth_mm, view.name).depth_mm
    h, w = depth.shape
    cam_pos = view.T_world_cam[:3, 3]
    g = np.linspace(-0.5, 0.5, 5)  # the whole black square, border included
    for obj in catalogue.objects:
        if obj.name not in gt:
            continue
        for m in obj.markers:
            T = gt[obj.name] * m.pose_in_object
            normal, centre = T.R[:, 2], T.p
            to_cam = cam_pos - centre
            cos = float(normal @ to_cam / np.linalg.norm(to_cam))
            if cos < np.cos(np.radians(MAX_GRAZING_DEG)):
                continue
            corners = T.transform_points(np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * m.size_m / 2)
            uv, z = _project(view, corners)
            if (z <= 0).any() or (uv < 0).any() or (uv[:, 0] >= w).any() or (uv[:, 1] >= h).any():
                continue
            if np.linalg.norm(np.diff(np.vstack([uv, uv[:1]]), axis=0), axis=1).min() < MIN_MARKER_PX:
                continue
            inner = T.transform_points(np.array([[x, y, 0.0] for x in g for y in g]) * m.size_m)
            uv, z = _project(view, inner)
            meas = depth_at(depth, uv)
            if np.all(np.abs(meas - z) < tol_m):  # nothing in front of the tag or its quiet zone
                out.setdefault(obj.name, []).append(m.tag_id)
    return out


def _project(view: CameraView, pts: np.ndarray):
    pc = pts @ view.T_cam_world[:3, :3].T + view.T_cam_world[:3, 3]
    return (pc @ view.K.T)[:, :2] / pc[:, 2:3], pc[:, 2]


# --- arm postures that hide markers ------------------------------------------------------------
def reach_qpos(yaw: float, n_joints: int) -> np.ndarray:
    """A Panda posture leaning over the table with the hand ~10 cm above it, turned by ``yaw``."""
    q = np.zeros(n_joints)
    q[:7] = [yaw, 0.75, 0.0, -1.55, 0.0, 2.3, np.pi / 4]
    q[7:] = 0.04
    return q


def occluding_postures(env, max_objects: int = 3) -> List[np.ndarray]:
    """Yaw the reaching arm towards the first few non-carried objects (deterministic)."""
    u = env.unwrapped
    base = Pose.from_sapien(u.agent.robot.pose).p
    gt = u.ground_truth_poses()
    n = int(u.agent.robot.get_qpos().shape[-1])
    names = [o.name for o in u.catalogue.objects if o.role != "carried" and o.name in gt][:max_objects]
    return [reach_qpos(float(np.arctan2(*(gt[nm].p[:2] - base[:2])[::-1])), n) for nm in names]


def render_with_qpos(env, qpos: Optional[np.ndarray]):
    import torch

    u = env.unwrapped
    if qpos is not None:
        u.agent.robot.set_qpos(torch.as_tensor(qpos, dtype=torch.float32)[None])
    return u.get_obs()


# --- errors ------------------------------------------------------------------------------------
@dataclass
class ObjectRecord:
    name: str
    frame: str  # "rest" or "occluding"
    visible: bool
    detected: bool
    in_graph: bool
    fresh: bool
    translation_mm: float = float("nan")
    rotation_deg: float = float("nan")
    add_m: float = float("nan")
    add_ok: bool = False
    marker_translation_mm: float = float("nan")
    marker_rotation_deg: float = float("nan")
    icp_accepted: Optional[bool] = None


def score_frame(res: PerceptionResult, views, catalogue, gt, frame: str) -> List[ObjectRecord]:
    vis: Dict[str, List[int]] = {}
    for v in views:
        for name, tags in visible_tags(v, catalogue, gt).items():
            vis.setdefault(name, []).extend(tags)
    recs = []
    for obj in catalogue.objects:
        if obj.name not in gt:
            continue
        node, est = res.graph.get(obj.name), res.estimates.get(obj.name)
        r = ObjectRecord(obj.name, frame, obj.name in vis, est is not None, node is not None, bool(node and node.fresh))
        if node is not None:
            pts = catalogue.model_points(obj.name, 500, seed=1)
            r.translation_mm = translation_error_mm(node.pose, gt[obj.name])
            r.rotation_deg = rotation_error_deg(node.pose, gt[obj.name], obj.symmetry, obj.size)
            r.add_m = add_metric(node.pose, gt[obj.name], pts, obj.symmetry)
            r.add_ok = r.add_m < ADD_THRESHOLD * catalogue.diameter(obj.name)
        if est is not None:
            r.marker_translation_mm = translation_error_mm(est.marker_pose, gt[obj.name])
            r.marker_rotation_deg = rotation_error_deg(est.marker_pose, gt[obj.name], obj.symmetry, obj.size)
            r.icp_accepted = None if est.icp is None else est.icp.accepted
        recs.append(r)
    return recs


def _stats(recs: List[ObjectRecord]) -> dict:
    def q(vals, p):
        vals = [v for v in vals if np.isfinite(v)]
        return float(np.percentile(vals, p)) if vals else None

    visible = [r for r in recs if r.visible]
    posed = [r for r in recs if r.in_graph]
    hidden = [r for r in recs if not r.visible]
    icp = [r.icp_accepted for r in recs if r.icp_accepted is not None]
    return {
        "n_records": len(recs),
        "n_visible": len(visible),
        "detection_rate": float(np.mean([r.detected for r in visible])) if visible else None,
        "false_detection_rate_hidden": float(np.mean([r.detected for r in hidden])) if hidden else None,
        "translation_mm_median": q([r.translation_mm for r in posed], 50),
        "translation_mm_p90": q([r.translation_mm for r in posed], 90),
        "rotation_deg_median": q([r.rotation_deg for r in posed], 50),
        "rotation_deg_p90": q([r.rotation_deg for r in posed], 90),
        "add_success_rate": float(np.mean([r.add_ok for r in posed])) if posed else None,
        "marker_only_translation_mm_median": q([r.marker_translation_mm for r in recs], 50),
        "marker_only_rotation_deg_median": q([r.marker_rotation_deg for r in recs], 50),
        "icp_accept_rate": float(np.mean(icp)) if icp else None,
    }


def _summary(recs: List[ObjectRecord], names: Sequence[str]) -> dict:
    return {"overall": _stats(recs), "per_object": {n: _stats([r for r in recs if r.name == n]) for n in names}}


@dataclass
class EvalConfig:
    task: str
    seed: int = 0
    n: int = 3
    width: Optional[int] = None
    height: Optional[int] = None
    cameras: Tuple[CameraOverride, ...] = ()
    occlusion: bool = True
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)


def evaluate(cfg: EvalConfig, log=print) -> dict:
    if cfg.n < 1:
        raise ValueError(f"--n: need at least one scene, got {cfg.n}")
    env = make_env(cfg.task, cfg.width, cfg.height, cfg.cameras)
    try:
        u = env.unwrapped
        cat = u.catalogue
        perceiver = Perceiver(cat, cfg.perception)
        rest_recs: List[ObjectRecord] = []
        occ_recs: List[ObjectRecord] = []
        frame_ms: List[float] = []
        stage_ms: Dict[str, List[float]] = {}
        tracking = {"hidden_frames": 0, "hidden_seen_before": 0, "hidden_tracked": 0, "hidden_never_seen": 0}
        cam_info = {}
        for i in range(cfg.n):
            obs, _ = env.reset(seed=cfg.seed + i, options=scene_options(cfg.seed + i))
            rest_q = u.agent.robot.get_qpos()[0].cpu().numpy().copy()
            gt = u.ground_truth_poses()
            tracker = Tracker()
            used = list(cfg.perception.cameras) if cfg.perception.cameras else None
            views = camera_views(obs, used)
            cam_info = {v.name: [int(v.shape[1]), int(v.shape[0])] for v in views}
            if i == 0:  # warm-up: lazy imports (open3d) and model clouds are not per-frame costs
                perceiver.perceive(obs)
            t0 = time.perf_counter()
            res = perceiver.perceive(obs, tracker)
            frame_ms.append(1000 * (time.perf_counter() - t0))
            for k, v in res.timings_ms.items():
                stage_ms.setdefault(k, []).append(v)
            recs = score_frame(res, views, cat, gt, "rest")
            rest_recs += recs
            seen = {r.name for r in recs if r.detected}
            if cfg.occlusion:
                for q in occluding_postures(env) + [rest_q]:
                    o = render_with_qpos(env, q)
                    gt = u.ground_truth_poses()  # dynamic objects may not move: no physics step is taken
                    r2 = perceiver.perceive(o, tracker)
                    fr = score_frame(r2, camera_views(o, used), cat, gt, "occluding")
                    occ_recs += fr
                    for r in fr:
                        if not r.visible:
                            tracking["hidden_frames"] += 1
                            if r.name in seen:  # hidden now, measured earlier: must be tracked, not dropped
                                tracking["hidden_seen_before"] += 1
                                tracking["hidden_tracked"] += int(r.in_graph)
                            else:
                                tracking["hidden_never_seen"] += int(not r.in_graph)
                        if r.detected:
                            seen.add(r.name)
                render_with_qpos(env, rest_q)
            log(f"scene {i}: detected {sum(r.detected for r in recs)}/{sum(r.visible for r in recs)} visible, "
                f"frame {frame_ms[-1]:.1f} ms")
        names = cat.names()
        out = {
            "task": cfg.task, "seed": cfg.seed, "n": cfg.n, "cameras": cam_info,
            "config": {"backend": cfg.perception.backend, "use_icp": cfg.perception.use_icp,
                       "cameras_used": list(cfg.perception.cameras) if cfg.perception.cameras else "all"},
            **_summary(rest_recs, names),
        }
        out["overall"]["frame_ms_median"] = float(np.median(frame_ms))
        out["overall"]["frame_cpu_ms_median"] = float(np.median(stage_ms["total_cpu"]))
        out["overall"]["n_objects"] = len(names)
        out["timings_ms_median"] = {k: float(np.median(v)) for k, v in stage_ms.items()}
        if cfg.occlusion:
            occ = _summary(occ_recs, names)
            t = tracking
            occ["overall"]["hidden_tracked_rate"] = t["hidden_tracked"] / t["hidden_seen_before"] if t["hidden_seen_before"] else None
            occ["overall"].update(t)
            out["occluded"] = occ
        return out
    finally:
        env.close()
