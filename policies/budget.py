"""The adaptation budget every method (and `policies.opa.adapt.adapt`) is given.

Its own module so that `policies.opa` can take a `Budget` without importing `policies.baselines`
(which imports `policies.opa`); `policies.baselines.Budget` is the public name.
"""
from __future__ import annotations

import time
from typing import Dict

import numpy as np

CLOCKS = ("work", "wall")


class Budget:
    """Adaptation budget in seconds.

    clock="wall": stop when `seconds` of wall-clock time have passed (what a user experiences).
    clock="work": stop when the work done, counted in units each method declares with a fixed cost
        in seconds measured on the reference machine (`WORK_COST_S` of the method, see
        docs/baselines.md), reaches `seconds`. Deterministic, so a seed gives identical numbers on a
        loaded or a different machine; the default of the harness.
    """

    def __init__(self, seconds: float, clock: str = "work") -> None:
        if not (isinstance(seconds, (int, float)) and np.isfinite(seconds) and seconds > 0):
            raise ValueError(f"budget must be a number of seconds > 0, got {seconds!r}")
        if clock not in CLOCKS:
            raise ValueError(f"budget clock {clock!r} is not one of {list(CLOCKS)}")
        self.seconds = float(seconds)
        self.clock = clock
        self.restart()

    def restart(self) -> "Budget":
        self._t0 = time.perf_counter()
        self._cpu_last = time.thread_time()
        self.work_s = 0.0
        self.units: Dict[str, int] = {}
        self.cpu_s: Dict[str, float] = {}  # this thread's CPU time per unit kind (to check calibration)
        return self

    def spend(self, unit: str, count: int, cost_s: float) -> None:
        """Record `count` units of work that each cost `cost_s` seconds on the reference machine
        (the CPU time since the previous `spend` is booked to this unit)."""
        now = time.thread_time()
        self.cpu_s[unit] = self.cpu_s.get(unit, 0.0) + now - self._cpu_last
        self._cpu_last = now
        self.units[unit] = self.units.get(unit, 0) + int(count)
        self.work_s += count * cost_s

    def measured_cost_s(self) -> Dict[str, float]:
        """CPU seconds per unit measured in this budget (what WORK_COST_S should be on this machine)."""
        return {k: self.cpu_s[k] / max(self.units[k], 1) for k in self.units}

    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def used(self) -> float:
        return self.work_s if self.clock == "work" else self.elapsed()

    def left(self) -> float:
        return self.seconds - self.used()

    def exhausted(self, reserve_s: float = 0.0) -> bool:
        return self.left() <= reserve_s
