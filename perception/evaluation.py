"""`opa eval perception`: pose errors of the pipeline against simulator ground truth.

Per scene: one unoccluded frame (robot at rest), then frames with the arm reaching towards
objects (so it hides markers mid-episode) perceived with one tracker, then rest again. The env
and its camera overrides are `perception.eval_env`, the occluding postures `perception.occlusion`,
visibility and the per-object errors `perception.scoring`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Set, Tuple

import numpy as np

from perception.camera import camera_views
from perception.eval_env import CameraOverride, make_env, scene_options
from perception.occlusion import occluding_postures, render_with_qpos
from perception.pipeline import Perceiver, PerceptionConfig
from perception.scoring import ObjectRecord, score_frame, summary
from perception.tracker import Tracker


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


@dataclass
class _Tally:
    """What the scenes of one evaluation add up to."""

    rest: List[ObjectRecord] = field(default_factory=list)
    occluded: List[ObjectRecord] = field(default_factory=list)
    frame_ms: List[float] = field(default_factory=list)
    stage_ms: Dict[str, List[float]] = field(default_factory=dict)
    tracking: Dict[str, int] = field(default_factory=lambda: {
        "hidden_frames": 0, "hidden_seen_before": 0, "hidden_tracked": 0, "hidden_never_seen": 0})
    cameras: Dict[str, List[int]] = field(default_factory=dict)

    def count_hidden(self, records: List[ObjectRecord], seen: Set[str]) -> None:
        t = self.tracking
        for r in records:
            if not r.visible:
                t["hidden_frames"] += 1
                if r.name in seen:  # hidden now, measured earlier: must be tracked, not dropped
                    t["hidden_seen_before"] += 1
                    t["hidden_tracked"] += int(r.in_graph)
                else:
                    t["hidden_never_seen"] += int(not r.in_graph)
            if r.detected:
                seen.add(r.name)


def _rest_frame(env, obs, perceiver: Perceiver, tracker: Tracker, used, tally: _Tally, warm_up: bool) -> List[ObjectRecord]:
    """Perceive and score the frame at reset (robot at rest); timed."""
    u = env.unwrapped
    views = camera_views(obs, used)
    tally.cameras = {v.name: [int(v.shape[1]), int(v.shape[0])] for v in views}
    if warm_up:  # lazy imports (open3d) and model clouds are not per-frame costs
        perceiver.perceive(obs)
    t0 = time.perf_counter()
    res = perceiver.perceive(obs, tracker)
    tally.frame_ms.append(1000 * (time.perf_counter() - t0))
    for k, v in res.timings_ms.items():
        tally.stage_ms.setdefault(k, []).append(v)
    recs = score_frame(res, views, u.catalogue, u.ground_truth_poses(), "rest")
    tally.rest += recs
    return recs


def _occluded_frames(env, perceiver: Perceiver, tracker: Tracker, used, rest_q: np.ndarray, seen: Set[str],
                     tally: _Tally) -> None:
    """The arm reaching towards objects, then back at rest, perceived with the same tracker."""
    u = env.unwrapped
    for q in occluding_postures(env) + [rest_q]:
        o = render_with_qpos(env, q)
        gt = u.ground_truth_poses()  # dynamic objects may not move: no physics step is taken
        fr = score_frame(perceiver.perceive(o, tracker), camera_views(o, used), u.catalogue, gt, "occluding")
        tally.occluded += fr
        tally.count_hidden(fr, seen)
    render_with_qpos(env, rest_q)


def _report(cfg: EvalConfig, names, tally: _Tally) -> dict:
    out = {
        "task": cfg.task, "seed": cfg.seed, "n": cfg.n, "cameras": tally.cameras,
        "config": {"backend": cfg.perception.backend, "use_icp": cfg.perception.use_icp,
                   "cameras_used": list(cfg.perception.cameras) if cfg.perception.cameras else "all"},
        **summary(tally.rest, names),
    }
    out["overall"]["frame_ms_median"] = float(np.median(tally.frame_ms))
    out["overall"]["frame_cpu_ms_median"] = float(np.median(tally.stage_ms["total_cpu"]))
    out["overall"]["n_objects"] = len(names)
    out["timings_ms_median"] = {k: float(np.median(v)) for k, v in tally.stage_ms.items()}
    if cfg.occlusion:
        occ = summary(tally.occluded, names)
        t = tally.tracking
        occ["overall"]["hidden_tracked_rate"] = t["hidden_tracked"] / t["hidden_seen_before"] if t["hidden_seen_before"] else None
        occ["overall"].update(t)
        out["occluded"] = occ
    return out


def evaluate(cfg: EvalConfig, log=print) -> dict:
    if cfg.n < 1:
        raise ValueError(f"--n: need at least one scene, got {cfg.n}")
    env = make_env(cfg.task, cfg.width, cfg.height, cfg.cameras)
    try:
        u = env.unwrapped
        perceiver = Perceiver(u.catalogue, cfg.perception)
        used = list(cfg.perception.cameras) if cfg.perception.cameras else None
        tally = _Tally()
        for i in range(cfg.n):
            obs, _ = env.reset(seed=cfg.seed + i, options=scene_options(cfg.seed + i))
            rest_q = u.agent.robot.get_qpos()[0].cpu().numpy().copy()
            tracker = Tracker()
            recs = _rest_frame(env, obs, perceiver, tracker, used, tally, warm_up=i == 0)
            if cfg.occlusion:
                _occluded_frames(env, perceiver, tracker, used, rest_q, {r.name for r in recs if r.detected}, tally)
            log(f"scene {i}: detected {sum(r.detected for r in recs)}/{sum(r.visible for r in recs)} visible, "
                f"frame {tally.frame_ms[-1]:.1f} ms")
        return _report(cfg, u.catalogue.names(), tally)
    finally:
        env.close()
