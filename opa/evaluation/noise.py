"""The perception-noise model of `opa eval robustness`, applied by `harness.prepare` when
`EvalConfig.pose_noise` is set: every object the method sees, except the carried one, in every
scene (the training scene too: a perceived scene is perceived everywhere) gets

    position += noise_pos_mm / 1000 * z,  z ~ N(0, I3)         (per-axis std, metres)
    rotation  = exp(radians(noise_rot_deg) * w) * rotation,  w ~ N(0, I3)   (world frame)
    dropped (moved to graph.missing) if u < drop_rate,  u ~ U(0, 1)

z, w, u are drawn once per (run seed, scene, object), the same at every level (common random
numbers: curves differ by the noise scale only, not by a new draw). No noise: the very same scenes.
"""
from __future__ import annotations

import zlib
from dataclasses import replace
from typing import Optional, Tuple

import numpy as np


def _draws(seed: int, scene: str, name: str) -> Tuple[np.ndarray, np.ndarray, float]:
    ss = np.random.SeedSequence([int(seed), zlib.crc32(scene.encode()), zlib.crc32(name.encode()), 0x5E])
    rng = np.random.default_rng(ss)
    return rng.standard_normal(3), rng.standard_normal(3), float(rng.uniform())


def noised_graph(graph, carried: str, noise: Tuple[float, float, float], seed: int, scene: str):
    """`graph` with every object but `carried` moved, turned or dropped (see the module doc)."""
    from scipy.spatial.transform import Rotation

    from opa_tasks.poses import Pose

    pos_mm, rot_deg, drop = noise
    nodes, dropped = [], []
    for node in graph.nodes:
        if node.name == carried:
            nodes.append(node)
            continue
        z, w, u = _draws(seed, scene, node.name)
        if u < drop:
            dropped.append(node.name)
            continue
        turn = Rotation.from_rotvec(np.radians(rot_deg) * w)
        pose = Pose.from_rotation(turn * node.pose.rotation, node.pose.p + pos_mm / 1000.0 * z)
        nodes.append(replace(node, pose=pose))
    missing = tuple(graph.missing) + tuple(dropped)
    return replace(graph, nodes=tuple(nodes), missing=missing)


def noised_scenes(scenes, noise: Optional[Tuple[float, float, float]], seed: int) -> tuple:
    """The scenes with noised graphs; no noise (None or all zero): the very same scene objects."""
    if noise is None or not any(noise):
        return tuple(scenes)
    out = []
    for sc in scenes:
        g = noised_graph(sc.planning.graph, sc.planning.carried, noise, seed, sc.label)
        out.append(replace(sc, planning=replace(sc.planning, graph=g)))
    return tuple(out)
