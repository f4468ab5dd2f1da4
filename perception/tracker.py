"""Keeps the last good pose of objects whose markers are out of sight.

A measured object gets confidence 1 (times the measurement's own quality). Each step without a
measurement multiplies it by ``decay``; below ``stale_below`` the object is reported stale (its
node is kept, so the policy still has the last known pose, but flagged). Objects never measured
are reported missing and get no node: nothing is invented.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Tuple

from opa_tasks.poses import Pose


@dataclass
class Track:
    pose: Pose
    confidence: float
    last_step: int
    cameras: Tuple[str, ...]


@dataclass(frozen=True)
class Measurement:
    pose: Pose
    confidence: float
    cameras: Tuple[str, ...]


@dataclass
class Tracker:
    decay: float = 0.85
    stale_below: float = 0.3
    tracks: Dict[str, Track] = field(default_factory=dict)
    step: int = -1
    # Caches (model clouds) for the perception pipeline that uses this tracker, built on first use.
    perceiver: Optional[object] = None

    def __post_init__(self) -> None:
        if not 0.0 < self.decay <= 1.0:
            raise ValueError(f"tracker decay: must be in (0, 1], got {self.decay}")

    def update(self, measured: Dict[str, Measurement], step: Optional[int] = None) -> None:
        """Record this step's measurements; objects not measured keep their decaying track."""
        self.step = self.step + 1 if step is None else int(step)
        for name, m in measured.items():
            self.tracks[name] = Track(m.pose, float(m.confidence), self.step, tuple(m.cameras))

    def age(self, name: str) -> int:
        return self.step - self.tracks[name].last_step

    def confidence(self, name: str) -> float:
        t = self.tracks[name]
        return t.confidence * self.decay ** self.age(name)

    def is_fresh(self, name: str) -> bool:
        return name in self.tracks and self.age(name) == 0

    def is_stale(self, name: str) -> bool:
        return name in self.tracks and self.confidence(name) < self.stale_below

    def missing(self, names: Sequence[str]) -> Tuple[str, ...]:
        return tuple(n for n in names if n not in self.tracks)

    def reset(self) -> None:
        self.tracks.clear()
        self.step = -1
