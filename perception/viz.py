"""`opa viz perception`: detected markers, estimated object frames and ground truth on the images.

Marker outlines are green with their id (red for ids not in the catalogue); estimated frames are
thick x/y/z = red/green/blue axes; ground-truth frames are thin white-tipped axes; objects the graph
lists as missing or only tracked are written in the corner.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np

from opa_tasks.arrays import project
from opa_tasks.poses import Pose
from perception.camera import CameraView, camera_views
from perception.pipeline import Perceiver, PerceptionConfig, PerceptionResult

AXIS_COLOURS = ((255, 0, 0), (0, 200, 0), (0, 80, 255))  # RGB


def _draw_frame(img, view: CameraView, pose: Pose, length: float, thick: int, tip=None) -> None:
    import cv2

    pts = pose.transform_points(np.vstack([np.zeros(3), np.eye(3) * length]))
    uv, z = project(pts, view.T_cam_world, view.K)
    if (z <= 0.01).any():
        return
    o = tuple(int(round(c)) for c in uv[0])
    for k in range(3):
        e = tuple(int(round(c)) for c in uv[k + 1])
        cv2.line(img, o, e, AXIS_COLOURS[k], thick, cv2.LINE_AA)
        if tip is not None:
            cv2.circle(img, e, 2, tip, -1, cv2.LINE_AA)


def draw_view(view: CameraView, res: PerceptionResult, catalogue, gt: Optional[Dict[str, Pose]]) -> np.ndarray:
    import cv2

    img = np.ascontiguousarray(view.rgb.copy())
    known = set(catalogue.tag_ids())
    for d in res.detections.get(view.name, []):
        col = (0, 255, 0) if d.tag_id in known else (255, 0, 0)
        cv2.polylines(img, [np.rint(d.corners).astype(np.int32).reshape(-1, 1, 2)], True, col, 1, cv2.LINE_AA)
        cv2.putText(img, str(d.tag_id), tuple(int(c) for c in d.corners[0]), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)
    for spec in catalogue.objects:
        length = float(np.clip(0.5 * max(spec.size), 0.03, 0.12))
        if gt is not None and spec.name in gt:
            _draw_frame(img, view, gt[spec.name], length, 1, tip=(255, 255, 255))
        node = res.graph.get(spec.name)
        if node is not None:
            _draw_frame(img, view, node.pose, length * 0.8, 3 if node.fresh else 1)
    lines = [view.name]
    if res.graph.missing:
        lines.append("missing: " + ", ".join(res.graph.missing))
    tracked = [n.name for n in res.graph if not n.fresh]
    if tracked:
        lines.append("tracked: " + ", ".join(tracked))
    for i, text in enumerate(lines):
        cv2.putText(img, text, (6, 16 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1, cv2.LINE_AA)
    return img


def render_debug(task: str, seed: int, out: str, width=None, height=None, cams=(),
                 config: PerceptionConfig = PerceptionConfig(), occlude: bool = False) -> Path:
    import cv2

    from perception.eval_env import make_env, scene_options
    from perception.occlusion import occluding_postures, render_with_qpos
    from perception.tracker import Tracker

    path = Path(out)
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):  # checked before the minute of rendering
        raise ValueError(f"--out: {out!r} must end in .png, .jpg or .jpeg")
    env = make_env(task, width, height, cams)
    try:
        obs, _ = env.reset(seed=seed, options=scene_options(seed))
        u = env.unwrapped
        perceiver, tracker = Perceiver(u.catalogue, config), Tracker()
        res = perceiver.perceive(obs, tracker)
        if occlude:
            postures = occluding_postures(env)
            obs = render_with_qpos(env, postures[0]) if postures else obs
            res = perceiver.perceive(obs, tracker)
        gt = u.ground_truth_poses()
        tiles = [draw_view(v, res, u.catalogue, gt) for v in camera_views(obs)]
    finally:
        env.close()
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR)):
        raise ValueError(f"--out: could not write {path}")
    return path
