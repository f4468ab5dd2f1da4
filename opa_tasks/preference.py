"""The hidden human preference of a task: which object matters, how close, and at which orientation."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from opa_tasks.poses import Pose, _normalise_wxyz

_JSON_KEYS = ("target", "distance", "relative_orientation_wxyz")

# The success thresholds of every task (OPATaskEnv) and of the protocol's metrics, defined once.
GOAL_RADIUS_M = 0.05  # carried object within this of its goal position -> goal reached
DISTANCE_TOLERANCE_M = 0.05  # |distance - preference.distance| below this (and the angle below ...)
ANGLE_TOLERANCE_RAD = 0.35  # ... this, 20 deg, when the preference cares) -> preference met
MAX_DISTANCE_M = 2.0  # a preferred distance beyond this is refused (no task's workspace is larger)


@dataclass(frozen=True)
class Preference:
    """What the simulated human wants, and what the metrics measure against.

    target: catalogue name of the preference object (the inspector, the scanner, the table).
    distance: desired distance (m) from the carried object to the target object.
    relative_orientation_wxyz: desired orientation of the carried object expressed in the target
        object's frame, i.e. desired world orientation = R_target * R_rel.
    care_orientation: False when only the distance matters (e.g. the cup task's "stay low").
    """

    target: str
    distance: float
    relative_orientation_wxyz: Tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    care_orientation: bool = True

    def __post_init__(self) -> None:
        ok = isinstance(self.distance, (int, float, np.integer, np.floating)) and not isinstance(self.distance, bool)
        if not (ok and np.isfinite(self.distance) and self.distance >= 0):
            raise ValueError(f"preference 'distance' must be a finite number >= 0 (metres), got {self.distance!r}")
        try:
            q = _normalise_wxyz(self.relative_orientation_wxyz)
        except (ValueError, TypeError) as exc:
            raise ValueError(
                "preference 'relative_orientation_wxyz' must be 4 finite numbers (w, x, y, z), "
                f"got {self.relative_orientation_wxyz!r}"
            ) from exc
        object.__setattr__(self, "relative_orientation_wxyz", tuple(float(v) for v in q))
        object.__setattr__(self, "distance", float(self.distance))

    @property
    def relative_pose(self) -> Pose:
        return Pose(np.zeros(3), np.asarray(self.relative_orientation_wxyz))

    def desired_orientation(self, target_pose: Pose) -> Pose:
        """World orientation the carried object should have near `target_pose`."""
        return Pose(target_pose.p, (target_pose * self.relative_pose).q)

    def errors(self, positions: np.ndarray, rotations: np.ndarray, target_pose: Pose):
        """Vectorised errors of carried-object poses (T,3), (T,3,3) against this preference at
        `target_pose`: distance to the target (T,), |distance - preferred| (T,) and the geodesic
        angle to the desired orientation (T,) in rad. The one definition used by the env's
        `evaluate` and by the trajectory metrics."""
        p = np.asarray(positions, dtype=float).reshape(-1, 3)
        R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
        d = np.linalg.norm(p - target_pose.p, axis=1)
        R_des = self.desired_orientation(target_pose).R
        cos = np.clip((np.einsum("ij,tij->t", R_des, R) - 1.0) / 2.0, -1.0, 1.0)
        return d, np.abs(d - self.distance), np.arccos(cos)

    def met(self, distance_errors, angles, distance_tol: float = DISTANCE_TOLERANCE_M,
            angle_tol: float = ANGLE_TOLERANCE_RAD) -> np.ndarray:
        """Per pose, whether the preference is met: the distance error (from `errors`) below
        `distance_tol` and, when the preference cares about orientation, the angle below `angle_tol`."""
        close = np.asarray(distance_errors, dtype=float) < distance_tol
        return close & (np.asarray(angles, dtype=float) < angle_tol) if self.care_orientation else close

    def to_dict(self) -> dict:
        return {
            "target": self.target,
            "distance": self.distance,
            "relative_orientation_wxyz": list(self.relative_orientation_wxyz),
            "care_orientation": self.care_orientation,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any], base: Optional["Preference"] = None) -> "Preference":
        """Parse a preference dict; keys missing from `d` are taken from `base` (a task's default)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"preference must be a JSON object, got {type(d).__name__}")
        allowed = set(_JSON_KEYS) | {"care_orientation"}
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise ValueError(f"unknown preference key(s) {unknown}; allowed keys: {sorted(allowed)}")
        merged = base.to_dict() if base is not None else {}
        merged.update(d)
        missing = [k for k in _JSON_KEYS if k not in merged]
        if missing:
            raise ValueError(f"preference is missing key(s) {missing}; required: {list(_JSON_KEYS)}")
        care = merged.get("care_orientation", True)
        if not isinstance(care, (bool, np.bool_)):  # bool("false") is True: only real booleans
            raise ValueError(f"preference 'care_orientation' must be a JSON boolean (true or false), got {care!r}")
        return Preference(
            target=str(merged["target"]),
            distance=merged["distance"],
            relative_orientation_wxyz=tuple(merged["relative_orientation_wxyz"]),
            care_orientation=bool(care),
        )

    @staticmethod
    def from_json(text: str, base: Optional["Preference"] = None) -> "Preference":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--preference is not valid JSON ({exc.msg} at char {exc.pos}): {text!r}") from exc
        return Preference.from_dict(d, base)
