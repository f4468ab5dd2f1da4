"""Typed records of physical human feedback (what crosses from the simulated human to the policies)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from opa_tasks.poses import Pose
from opa_tasks.preference import Preference


@dataclass(frozen=True)
class Perturbation:
    """One physical correction: the end-effector (TCP) poses the human dragged the robot through.

    poses: TCP poses in the world frame, one per control step, from `start_step` to `end_step`.
    carried_offset: pose of the carried object in the TCP frame (so object poses can be derived).
    """

    poses: Tuple[Pose, ...]
    start_step: int
    end_step: int
    preference: Optional[Preference] = None
    scene_seed: Optional[int] = None
    noise: Dict[str, float] = field(default_factory=dict)
    carried_offset: Pose = field(default_factory=Pose.identity)
    task: Optional[str] = None

    def __post_init__(self) -> None:
        if len(self.poses) < 2:
            raise ValueError(f"a perturbation needs at least two poses (start and end), got {len(self.poses)}")
        for i, p in enumerate(self.poses):
            if not isinstance(p, Pose):
                raise ValueError(f"perturbation pose {i} is a {type(p).__name__}, expected opa_tasks.poses.Pose")
        if self.end_step < self.start_step:
            raise ValueError(f"perturbation end_step {self.end_step} is before start_step {self.start_step}")

    @property
    def start(self) -> Pose:
        return self.poses[0]

    @property
    def end(self) -> Pose:
        return self.poses[-1]

    def in_carried_frame(self) -> "Perturbation":
        """The same correction as poses of the carried object (TCP pose * carried_offset): what the
        OPA agent acts on. Everything else, `carried_offset` included, is kept."""
        return replace(self, poses=tuple(p * self.carried_offset for p in self.poses), noise=dict(self.noise))

    def positions(self) -> np.ndarray:
        return np.stack([p.p for p in self.poses])

    def quaternions(self) -> np.ndarray:
        return np.stack([p.q for p in self.poses])

    @staticmethod
    def from_arrays(positions: np.ndarray, quats_wxyz: np.ndarray, **kw: Any) -> "Perturbation":
        positions = np.asarray(positions, dtype=float)
        quats_wxyz = np.asarray(quats_wxyz, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != 3 or quats_wxyz.shape != (len(positions), 4):
            raise ValueError(
                f"perturbation arrays must be positions (T,3) and quaternions (T,4); got {positions.shape} and {quats_wxyz.shape}"
            )
        if not (np.isfinite(positions).all() and np.isfinite(quats_wxyz).all()):
            raise ValueError("perturbation contains NaN or infinite values")
        return Perturbation(poses=tuple(Pose(p, q) for p, q in zip(positions, quats_wxyz)), **kw)
