"""Metres-facing poses and scene graphs -> the policy's tensors (normalised units), and back.

3-D policies use the full pose. 2-D policies use the x-y plane: position (x, y) and the yaw of the
orientation about the world z axis; their output keeps the caller's z and is a pure yaw rotation.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from opa_tasks.poses import Pose
from perception.scene_graph import SceneGraph
from policies.units import to_metres, to_units


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def pose_position(pose: Pose, dim: int) -> np.ndarray:
    """Position in normalised units, (dim,)."""
    return to_units(pose.p[:dim])


def pose_rotation(pose: Pose, dim: int):
    """2-D: yaw angle (rad); 3-D: rotation matrix (3, 3)."""
    return yaw_of(pose.R) if dim == 2 else pose.R


@dataclass(frozen=True)
class SceneTensors:
    """The objects of a scene graph in policy units: positions (N, d), radii (N,), rotations
    (N,) yaw angles in 2-D or (N, 3, 3) matrices in 3-D, and the objects' names in order."""

    names: Tuple[str, ...]
    positions: torch.Tensor
    radii: torch.Tensor
    rotations: torch.Tensor

    @staticmethod
    def from_graph(graph: SceneGraph, dim: int) -> "SceneTensors":
        nodes = list(graph.nodes)
        names = tuple(n.name for n in nodes)
        if len(set(names)) != len(names):
            raise ValueError(f"scene graph has duplicate object names {sorted(names)}; the policy keys features by name")
        for n in nodes:
            if not (np.isfinite(n.radius) and n.radius > 0):
                raise ValueError(f"scene graph object {n.name!r}: radius must be a finite number > 0 (m), got {n.radius!r}")
        pos = np.array([pose_position(n.pose, dim) for n in nodes], dtype=np.float32).reshape(len(nodes), dim)
        rad = np.array([to_units(n.radius) for n in nodes], dtype=np.float32)
        if dim == 2:
            rot = np.array([pose_rotation(n.pose, 2) for n in nodes], dtype=np.float32)
        else:
            rot = np.array([n.pose.R for n in nodes], dtype=np.float32).reshape(len(nodes), 3, 3)
        return SceneTensors(names, torch.from_numpy(pos), torch.from_numpy(rad), torch.from_numpy(rot))


def encoding_to_pose(position_units: np.ndarray, w: np.ndarray, dim: int, z_m: float = 0.0) -> Pose:
    """Policy output (position in units, orientation encoding) -> metres-facing Pose."""
    if dim == 2:
        theta = float(np.arctan2(w[1], w[0]))
        p = np.array([*to_metres(np.asarray(position_units, dtype=float)), z_m])
        return Pose.from_rotation(Rotation.from_rotvec([0.0, 0.0, theta]), p)
    x = w[:3] / np.linalg.norm(w[:3])
    y = w[3:] - (x @ w[3:]) * x
    y = y / np.linalg.norm(y)
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    return Pose.from_rotation(R, to_metres(np.asarray(position_units, dtype=float)))


def encode_pose_rotation(pose: Pose, dim: int) -> np.ndarray:
    """Orientation encoding of a pose: [cos, sin] of yaw (2-D) or the first two columns (3-D)."""
    if dim == 2:
        t = yaw_of(pose.R)
        return np.array([np.cos(t), np.sin(t)])
    R = pose.R
    return np.concatenate([R[:, 0], R[:, 1]])
