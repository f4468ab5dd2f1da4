"""The one place that knows quaternion conventions.

Project convention: a `Pose` is a position in metres plus a unit quaternion in **wxyz** order
(the ManiSkill/SAPIEN order). Other libraries differ and are converted only here:

* SAPIEN / ManiSkill: ``sapien.Pose(p, q)`` with q in wxyz (same as ours).
* scipy: ``Rotation.from_quat`` takes **xyzw**.
* mink: ``mink.SE3(wxyz_xyz)`` takes a 7-vector wxyz + xyz.
* OpenCV: Rodrigues vectors (``rvec``) and 3x3 matrices.
* torch code in ``policies`` uses rotation matrices, never quaternions across a boundary.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import numpy as np
from scipy.spatial.transform import Rotation

from opa_tasks.arrays import to_numpy

ArrayLike = Union[Sequence[float], np.ndarray]


def wxyz_to_xyzw(q: ArrayLike) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: ArrayLike) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _normalise_wxyz(q: ArrayLike) -> np.ndarray:
    q = np.asarray(q, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    q = q / n
    return q if q[0] >= 0 else -q  # canonical hemisphere so equal rotations compare equal


@dataclass(frozen=True)
class Pose:
    """Rigid transform: position ``p`` (m, shape (3,)) and unit quaternion ``q`` (wxyz, shape (4,))."""

    p: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        p = np.array(self.p, dtype=float).reshape(3)  # own copy: inputs may be read-only views
        if not np.isfinite(p).all():
            raise ValueError(f"pose position must be finite, got {p.tolist()}")
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "q", _normalise_wxyz(self.q))

    # --- constructors -------------------------------------------------------------------------
    @staticmethod
    def identity() -> "Pose":
        return Pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))

    @staticmethod
    def from_matrix(T: np.ndarray) -> "Pose":
        T = np.asarray(T, dtype=float)
        return Pose(T[:3, 3], xyzw_to_wxyz(Rotation.from_matrix(T[:3, :3]).as_quat()))

    @staticmethod
    def from_rotation(R: Union[Rotation, np.ndarray], p: ArrayLike = (0.0, 0.0, 0.0)) -> "Pose":
        rot = R if isinstance(R, Rotation) else Rotation.from_matrix(np.asarray(R, dtype=float))
        return Pose(np.asarray(p, dtype=float), xyzw_to_wxyz(rot.as_quat()))

    @staticmethod
    def from_sapien(pose) -> "Pose":
        """From a ``sapien.Pose`` or a ManiSkill batched ``Pose`` (first element is used)."""
        return Pose(to_numpy(pose.p).reshape(-1, 3)[0], to_numpy(pose.q).reshape(-1, 4)[0])

    @staticmethod
    def from_mink(wxyz_xyz: ArrayLike) -> "Pose":
        v = np.asarray(wxyz_xyz, dtype=float).reshape(7)
        return Pose(v[4:], v[:4])

    # --- conversions --------------------------------------------------------------------------
    @property
    def rotation(self) -> Rotation:
        return Rotation.from_quat(wxyz_to_xyzw(self.q))

    @property
    def R(self) -> np.ndarray:
        return self.rotation.as_matrix()

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.p
        return T

    def to_sapien(self):
        import sapien

        return sapien.Pose(self.p.astype(np.float32), self.q.astype(np.float32))

    def to_mink(self) -> np.ndarray:
        return np.concatenate([self.q, self.p])

    def to_list(self) -> list:
        """JSON-friendly ``[x, y, z, qw, qx, qy, qz]``."""
        return [float(v) for v in np.concatenate([self.p, self.q])]

    @staticmethod
    def from_list(v: ArrayLike) -> "Pose":
        v = np.asarray(v, dtype=float).reshape(7)
        return Pose(v[:3], v[3:])

    # --- algebra ------------------------------------------------------------------------------
    def __mul__(self, other: "Pose") -> "Pose":
        return Pose(self.p + self.rotation.apply(other.p), xyzw_to_wxyz((self.rotation * other.rotation).as_quat()))

    def inv(self) -> "Pose":
        rinv = self.rotation.inv()
        return Pose(-rinv.apply(self.p), xyzw_to_wxyz(rinv.as_quat()))

    def transform_points(self, pts: np.ndarray) -> np.ndarray:
        return np.asarray(pts, dtype=float) @ self.R.T + self.p

    def distance_to(self, other: "Pose") -> float:
        return float(np.linalg.norm(self.p - other.p))

    def angle_to(self, other: "Pose") -> float:
        """Geodesic angle (rad) between the two orientations."""
        return float((self.rotation.inv() * other.rotation).magnitude())


def quat_about(axis: str, angle: float) -> np.ndarray:
    """wxyz quaternion of a rotation by `angle` (rad) about the frame's "x", "y" or "z" axis."""
    return xyzw_to_wxyz(Rotation.from_euler(axis, float(angle)).as_quat())
