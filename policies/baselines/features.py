"""Trajectory features of the carried object, in torch (differentiable for the optimiser).

All features are *costs* averaged over the waypoints (lower = closer to what they measure), as in
Bajcsy et al.'s linear reward r = -theta . Phi(xi).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from opa_tasks.poses import Pose
from policies.planning.trajopt import Trajectory


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.float64)


def orientation_error(R: torch.Tensor, R_des: torch.Tensor) -> torch.Tensor:
    """(1 - cos theta) / 2 in [0, 1] for the geodesic angle theta between R (T,3,3) and R_des (K,3,3) -> (T,K)."""
    tr = torch.einsum("tij,kij->tk", R, R_des)
    return (3.0 - tr) / 4.0


@dataclass(frozen=True)
class FeatureSet:
    """Linear-reward features of the carried object's trajectory.

    dist_targets (D,3) with desired distances (D,): feature |d - d*| (smoothed), mean over waypoints.
    rot_targets (K,3,3): desired world orientations; feature: orientation_error, mean over waypoints.
    """

    names: Tuple[str, ...]
    dist_targets: np.ndarray
    desired_distances: np.ndarray
    rot_targets: np.ndarray
    mask: Optional[np.ndarray] = None  # (F,) 0 for features of objects not seen in this scene (constant 0)

    def __len__(self) -> int:
        return len(self.names)

    def __call__(self, p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """Features (F,) of the carried-object trajectory p (T,3), R (T,3,3)."""
        feats: List[torch.Tensor] = []
        if len(self.dist_targets):
            d = torch.linalg.norm(p[:, None, :] - _t(self.dist_targets)[None], dim=-1)  # (T,D)
            dev = torch.sqrt((d - _t(self.desired_distances)[None]) ** 2 + 1e-6)
            feats.append(dev.mean(0))
        if len(self.rot_targets):
            feats.append(orientation_error(R, _t(self.rot_targets)).mean(0))
        out = torch.cat(feats)
        return out if self.mask is None else out * _t(self.mask)

    def of(self, traj: Trajectory) -> np.ndarray:
        with torch.no_grad():
            return self(_t(traj.positions), _t(traj.rotations)).numpy()


def true_features(objects: Dict[str, Pose], target: str, distance: float, relative_orientation_wxyz) -> FeatureSet:
    """Online*'s two features: distance error to the preference object and orientation error to
    its desired relative orientation (R_target * R_rel). A target not seen gives constant-0 features."""
    seen = target in objects
    tp = objects[target] if seen else Pose.identity()
    R_des = (tp * Pose(np.zeros(3), np.asarray(relative_orientation_wxyz, dtype=float))).R
    return FeatureSet((f"dist:{target}", f"rot:{target}"), tp.p[None], np.array([distance]), R_des[None],
                      None if seen else np.zeros(2))


def random_offsets(n: int, seed: int) -> np.ndarray:
    """`n` rotation matrices uniform on SO(3), fixed by `seed`."""
    return Rotation.random(n, random_state=np.random.default_rng(seed)).as_matrix()


def candidate_features(objects: Dict[str, Pose], target: str, n_distractors: int = 5, n_offsets: int = 30,
                       offsets_seed: int = 0, roles: Optional[Dict[str, str]] = None,
                       all_names: Optional[Sequence[str]] = None) -> FeatureSet:
    """Online's hand-designed features: distance to the target and `n_distractors` other objects
    (raw distance, d* = 0), and orientation error to each of those objects' orientations under
    `n_offsets` random offsets (the same offsets in every scene): (1 + n_d) * (1 + n_offsets) features.
    The other objects are the task's distractors first (by `roles`), then any others, in the order
    of `all_names` (default: the objects seen); an object not seen gives constant-0 features."""
    roles = roles or {}
    pool = list(all_names) if all_names is not None else list(objects)
    others = sorted((n for n in pool if n != target), key=lambda n: roles.get(n) != "distractor")[:n_distractors]
    names = [target] + others
    pose = {n: objects.get(n, Pose.identity()) for n in names}
    seen = {n: float(n in objects) for n in names}
    offs = random_offsets(n_offsets, offsets_seed) if n_offsets > 0 else np.zeros((0, 3, 3))
    rot_names, rots, rot_mask = [], [], []
    for n in names:
        for k, off in enumerate(offs):
            rot_names.append(f"rot:{n}:{k}")
            rots.append(pose[n].R @ off)
            rot_mask.append(seen[n])
    mask = np.array([seen[n] for n in names] + rot_mask)
    return FeatureSet(tuple(f"dist:{n}" for n in names) + tuple(rot_names),
                      np.stack([pose[n].p for n in names]), np.zeros(len(names)),
                      np.stack(rots) if rots else np.zeros((0, 3, 3)), None if mask.all() else mask)


def object_state(objects: Dict[str, Pose], names: Optional[Sequence[str]] = None) -> torch.Tensor:
    """Every object's position and 6-D rotation (first two columns) in the order of `names`
    (default: the objects given); an object not seen is 9 zeros: (9 * n_objects,)."""
    names = list(objects) if names is None else list(names)
    if not names:
        return torch.zeros(0, dtype=torch.float64)
    zero = torch.zeros(9, dtype=torch.float64)
    return torch.cat([torch.cat([_t(objects[n].p), _t(objects[n].R[:, :2]).reshape(6)]) if n in objects else zero
                      for n in names])


def raw_state(p: torch.Tensor, R: torch.Tensor, objects: Dict[str, Pose] | torch.Tensor) -> torch.Tensor:
    """Raw per-waypoint state for learned rewards/features, (..., 9 + 9 * n_objects): the carried
    object's position p (...,3) and 6-D rotation from R (...,3,3), then `object_state(objects)`."""
    obj = objects if isinstance(objects, torch.Tensor) else object_state(objects)
    lead = p.shape[:-1]
    return torch.cat([p, R[..., :, :2].reshape(lead + (6,)), obj.expand(lead + obj.shape)], dim=-1)
