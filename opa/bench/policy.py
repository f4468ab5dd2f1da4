"""`opa bench policy`: forward time per step vs object count, agent step time, adaptation time vs restarts,
and the host's speed at tiny torch ops (`torch_op_us_median`; `forward_in_torch_ops` = the forward in those units).

Single-threaded torch (the project's machines share their cores). Forward = both relation networks
(position + rotation) on prepared tensors, batch 1, under `torch.inference_mode`; agent step adds the
SceneGraph -> tensor conversion and the pose output. Adaptation times come from the synthetic eval
scenes (`policies.opa.eval_synthetic`) with the default AdaptConfig except the number of restarts.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Dict, Sequence

import numpy as np
import torch

from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa.adapt import AdaptConfig
from policies.opa.agent import OPAAgent
from policies.opa.eval_synthetic import eval_scene
from policies.opa.node_tensors import node_features, node_tensors
from policies.opa.model import OPAPolicy
from policies.opa.encoding import SceneTensors
from policies.units import to_metres

OBJECT_COUNTS = (1, 4, 8, 16)
RESTARTS = (1, 2, 4, 8, 16)


def random_graph(rng: np.random.Generator, n: int) -> SceneGraph:
    from scipy.spatial.transform import Rotation

    nodes = tuple(ObjectNode(i, f"obj{i}", Pose.from_rotation(Rotation.random(random_state=int(rng.integers(1 << 30))),
                                                               rng.uniform(-0.4, 0.4, 3)), float(rng.uniform(0.05, 0.15)))
                  for i in range(n))
    return SceneGraph(nodes=nodes, source="bench")


def torch_op_us(repeats: int = 2000) -> float:
    """Median time (µs) of one tiny torch op (`tensor + 1.0` on 3 floats): the host's speed at small ops,
    which is what the forward's time is made of (it varies 2x between hours on a shared machine)."""
    x = torch.zeros(3)
    times = []
    for i in range(repeats + 50):
        t = time.perf_counter()
        x + 1.0
        if i >= 50:
            times.append(time.perf_counter() - t)
    return 1e6 * float(np.median(times))


def forward_ms(policy: OPAPolicy, n_objects: int, repeats: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    graph = random_graph(rng, n_objects)
    dim = policy.config.dim
    scene = SceneTensors.from_graph(graph, dim)
    rot = torch.zeros(()) if dim == 2 else torch.eye(3)
    nt = node_tensors(policy, scene, torch.zeros(dim), rot, torch.full((dim,), 3.0), rot, batch=1)
    agent = OPAAgent(policy)
    feats = agent.feature_tensors(scene.names)
    x = torch.full((1, dim), -3.0)
    times = []
    with torch.inference_mode():
        c_p, c_r, off = node_features(policy, *feats)
        for i in range(repeats + 10):
            t = time.perf_counter()
            policy.position_action(x, nt.pos_p, nt.pos_r, c_p, nt.goal)
            policy.rotation_action(x, nt.rot_p, nt.rot_r, nt.rot_R, off, c_r)
            if i >= 10:  # first calls warm up the allocator
                times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def agent_step_ms(policy: OPAPolicy, n_objects: int, repeats: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    graph = random_graph(rng, n_objects)
    agent = OPAAgent(policy, step_m=0.02)
    pose, goal = Pose(np.array([-0.3, 0.0, 0.0]), [1, 0, 0, 0]), Pose(np.array([0.3, 0.1, 0.0]), [1, 0, 0, 0])
    agent.reset(pose, goal)
    times = []
    for i in range(repeats + 5):
        t = time.perf_counter()
        agent.step(pose, graph, goal)
        if i >= 5:
            times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def run_bench(policy: OPAPolicy, repeats: int = 200, restarts: Sequence[int] = RESTARTS, scenes: int = 10,
              seed: int = 0) -> Dict:
    torch.set_num_threads(1)
    out: Dict = {"device": "cpu", "torch_threads": torch.get_num_threads(), "dim": policy.config.dim,
                 "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}
    out["torch_op_us_median"] = torch_op_us()
    out["forward_ms_median"] = {str(n): forward_ms(policy, n, repeats) for n in OBJECT_COUNTS}
    # the forward in tiny-op units: comparable across hours and hosts, unlike its milliseconds
    out["forward_in_torch_ops"] = {n: 1e3 * ms / out["torch_op_us_median"] for n, ms in out["forward_ms_median"].items()}
    out["agent_step_ms_median"] = {str(n): agent_step_ms(policy, n, max(10, repeats // 4)) for n in OBJECT_COUNTS}
    adapt_t, adapt_cpu, rot_err, pos_ok = {}, {}, {}, {}
    for r in restarts:
        rows = [eval_scene(policy, seed, i, 1.0, AdaptConfig(restarts=r)) for i in range(scenes)]
        adapt_t[str(r)] = float(np.median([row["adapt_time_s"] for row in rows]))
        adapt_cpu[str(r)] = float(np.median([row["adapt_cpu_s"] for row in rows]))
        rot_err[str(r)] = float(np.median([row["rot_err_after_deg"] for row in rows]))
        pos_ok[str(r)] = float(np.mean([row["position_correct"] for row in rows]))
    out["adapt_s_median_vs_restarts"] = adapt_t
    out["adapt_cpu_s_median_vs_restarts"] = adapt_cpu
    out["adapt_rotation_error_deg_median_vs_restarts"] = rot_err
    out["adapt_position_correct_rate_vs_restarts"] = pos_ok
    out["adapt_scenes"] = scenes
    return out
