"""`opa bench perception`: where the time of one frame goes, and aruco vs pupil-apriltags.

One scene is rendered once; every stage is then repeated ``reps`` times on the same images and
the median reported (render time excluded). The machine's load average is recorded with the
numbers because the cores are shared.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Dict, List

import numpy as np

from opa_tasks.arrays import project, to_numpy
from perception.camera import camera_views
from perception.depth import check_depth
from perception.marker_detection import detect_markers
from perception.metrics import rotation_error_deg, translation_error_mm
from perception.pipeline import Perceiver, PerceptionConfig
from perception.refinement import refine_icp


def _median_ms(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(ts))


def _to_numpy(obs: dict) -> dict:
    """A plain-numpy copy of the sensor part of an observation (what a real robot would hand over)."""
    return {k: to_numpy(obs[k]) for k in ("sensor_data", "sensor_param")}


def corner_errors(views, catalogue, gt, backend: str) -> List[float]:
    """Pixel distance of each detected corner to the ground-truth projection of that corner."""
    errs: List[float] = []
    for v in views:
        for d in detect_markers(v.rgb, backend=backend):
            hit = catalogue.by_tag(d.tag_id)
            if hit is None:
                continue
            uv, _ = project(gt[hit[0].name].transform_points(hit[1].corners_in_object()), v.T_cam_world, v.K)
            errs += np.linalg.norm(d.corners - uv, axis=1).tolist()
    return errs


def _pose_errors(perceiver: Perceiver, obs, catalogue, gt) -> Dict[str, float]:
    res = perceiver.perceive(obs)
    t, r, tm, rm = [], [], [], []
    for name, e in res.estimates.items():
        o = catalogue.get(name)
        t.append(translation_error_mm(e.pose, gt[name]))
        r.append(rotation_error_deg(e.pose, gt[name], o.symmetry, o.size))
        tm.append(translation_error_mm(e.marker_pose, gt[name]))
        rm.append(rotation_error_deg(e.marker_pose, gt[name], o.symmetry, o.size))
    return {
        "objects_found": len(res.estimates),
        "translation_mm_median": float(np.median(t)) if t else None,
        "rotation_deg_median": float(np.median(r)) if r else None,
        "marker_only_translation_mm_median": float(np.median(tm)) if tm else None,
        "marker_only_rotation_deg_median": float(np.median(rm)) if rm else None,
    }


def bench(task: str, seed: int, reps: int, width=None, height=None, cams=(), config: PerceptionConfig = PerceptionConfig(),
          scene: str = "train") -> dict:
    from perception.eval_env import make_env, scene_options

    if reps < 1:
        raise ValueError(f"--reps: need at least 1, got {reps}")
    env = make_env(task, width, height, cams)
    try:
        if scene not in ("train", "new"):
            raise ValueError(f"--scene: expected 'train' or 'new', got {scene!r}")
        raw, _ = env.reset(seed=seed, options=scene_options(seed) if scene == "new" else None)
        obs = _to_numpy(raw)
        cat = env.unwrapped.catalogue
        gt = env.unwrapped.ground_truth_poses()
    finally:
        env.close()
    views = camera_views(obs)
    perceiver = Perceiver(cat, config)
    first = perceiver.perceive(obs)  # warm-up: lazy imports, model clouds
    depths = {v.name: check_depth(v.depth_mm, v.name).depth_mm for v in views}
    n_tags = sum(len(d) for d in first.detections.values())

    stages: Dict[str, float] = {}
    stages["detect_per_image"] = _median_ms(lambda: [detect_markers(v.rgb, config.backend) for v in views], reps) / len(views)
    # PnP = per-camera tag poses, depth check of IPPE's two solutions, fusion (from the pipeline's own timer)
    timings = [perceiver.perceive(obs).timings_ms for _ in range(reps)]
    for k in ("detect", "pnp", "backproject", "icp", "total", "total_cpu"):
        stages[f"{k}_per_frame"] = float(np.median([t[k] for t in timings]))
    stages["frame_per_camera"] = stages["total_per_frame"] / len(views)
    stages["backproject_per_object"] = _median_ms(
        lambda: [perceiver.object_points(views, depths, n, e.marker_pose) for n, e in first.estimates.items()], reps
    ) / max(1, len(first.estimates))
    icp_inputs = [(perceiver.object_points(views, depths, n, e.marker_pose), perceiver.model(n), e.marker_pose, cat.get(n).symmetry)
                  for n, e in first.estimates.items()]
    stages["icp_per_object"] = _median_ms(lambda: [refine_icp(p, m, i, config.icp, s) for p, m, i, s in icp_inputs], reps) / max(1, len(icp_inputs))
    # one camera alone: the "one 640x480 frame" figure (the camera that sees the most objects)
    best = max(views, key=lambda v: len({cat.by_tag(d.tag_id)[0].name for d in first.detections[v.name] if cat.by_tag(d.tag_id)}))
    single = Perceiver(cat, replace(config, cameras=(best.name,)))
    single.perceive(obs)
    one = [single.perceive(obs) for _ in range(reps)]
    stages["single_camera_frame"] = float(np.median([r.timings_ms["total"] for r in one]))
    stages["single_camera_frame_cpu"] = float(np.median([r.timings_ms["total_cpu"] for r in one]))
    single_info = {"camera": best.name, "objects_found": len(one[-1].estimates)}

    comparison = {}
    for backend in ("aruco", "apriltag"):
        try:
            t_det = _median_ms(lambda: [detect_markers(v.rgb, backend) for v in views], max(3, reps // 4)) / len(views)
        except ValueError as exc:  # pupil-apriltags not installed
            comparison[backend] = {"error": str(exc)}
            continue
        errs = corner_errors(views, cat, gt, backend)
        comparison[backend] = {
            "detect_ms_per_image": t_det,
            "tags_detected": len(errs) // 4,
            "corner_error_px_median": float(np.median(errs)) if errs else None,
            "corner_error_px_p90": float(np.percentile(errs, 90)) if errs else None,
            **_pose_errors(Perceiver(cat, PerceptionConfig(backend=backend, use_icp=config.use_icp)), obs, cat, gt),
        }
    return {
        "task": task, "scene": scene, "seed": seed, "reps": reps,
        "cameras": {v.name: [int(v.shape[1]), int(v.shape[0])] for v in views},
        "n_objects_found": len(first.estimates), "n_tags": n_tags,
        "load_average_1min": os.getloadavg()[0],
        "stages_ms_median": stages,
        "single_camera": single_info,
        "detector_comparison": comparison,
    }
