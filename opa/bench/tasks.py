"""Timings and marker detection figures of a task (`opa bench tasks`)."""
from __future__ import annotations

import time
from statistics import median
from typing import Dict

import numpy as np


def _timed(fn, runs: int) -> float:
    times = []
    for i in range(runs):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(median(times))


def bench_task(task_id: str, runs: int = 5, seeds: int = 20) -> Dict[str, object]:
    from opa_tasks import make
    from opa_tasks.visibility import expected_visible
    from perception.marker_detection import detect_markers

    timings = {}
    markers = {}
    for mode in ("state", "rgbd"):
        env = make(task_id, obs_mode=mode)
        u = env.unwrapped
        env.reset(seed=0)  # first reset compiles shaders / warms caches: not timed
        reset = _timed(lambda i: env.reset(seed=i, options={"scene": "new", "scene_seed": i}), runs)
        env.reset(seed=0)
        hold = np.concatenate([u.agent.robot.get_qpos()[0, :7].numpy(), [0.0]]).astype(np.float32)
        env.step(hold)
        step = _timed(lambda i: env.step(hold), max(runs, 10))
        timings[mode] = {"reset": reset, "step": step}
        if mode == "rgbd":
            visible = detected = total = anywhere = 0
            objects_seen = {o.name: 0 for o in u.catalogue.objects}
            for s in range(seeds):
                obs, _ = env.reset(seed=s, options={"scene": "new", "scene_seed": s})
                exp = {e.tag_id for e in expected_visible(env, obs)}
                seen = set()
                for cam, d in obs["sensor_data"].items():
                    seen |= {m.tag_id for m in detect_markers(d["rgb"][0].numpy())}
                visible += len(exp)
                detected += len(exp & seen)
                total += len(u.catalogue.tag_ids())
                anywhere += len(seen & set(u.catalogue.tag_ids()))
                for o in u.catalogue.objects:
                    objects_seen[o.name] += bool(seen & set(o.tag_ids))
            markers = {
                "seeds": seeds,
                "visible_total": visible,
                "visible_detected_rate": detected / visible if visible else float("nan"),
                "markers_total": total,
                "any_camera_rate": anywhere / total if total else float("nan"),
                # per object: fraction of seeds in which at least one of its markers was detected
                "object_detected_rate": {n: c / seeds for n, c in objects_seen.items()} if seeds else {},
                "camera_size": list(obs["sensor_data"][next(iter(obs["sensor_data"]))]["rgb"].shape[2:0:-1]),
            }
        env.close()
    return {"timings_s": timings, "markers": markers, "runs": runs}
