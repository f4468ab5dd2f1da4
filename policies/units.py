"""The one place that converts metres to the policy's normalised units.

The graph policy, its synthetic data and its adaptation all work in *normalised units*:
``1 unit = 0.1 m`` (``UNITS_PER_METRE = 10``). Synthetic scenes are drawn so that radii of
influence are 0.5-1.5 units (5-15 cm) and start-goal distances 4-8 units (0.4-0.8 m), which is the
size of the factory tasks' workspace. Every metres-facing entry point (``OPAAgent``, ``adapt``)
converts with the two functions below and nothing else.
"""
from __future__ import annotations

from typing import Union

import numpy as np

UNITS_PER_METRE = 10.0

# Radii (in normalised units) of the nodes the scene graph does not carry: the agent (the carried
# object) and the imaginary start/goal nodes. They are part of a checkpoint's config.
DEFAULT_AGENT_RADIUS = 0.3
DEFAULT_GOAL_RADIUS = 1.0


def to_units(metres: Union[float, np.ndarray]) -> Union[float, np.ndarray]:
    """Metres -> normalised policy units."""
    return metres * UNITS_PER_METRE


def to_metres(units: Union[float, np.ndarray]) -> Union[float, np.ndarray]:
    """Normalised policy units -> metres."""
    return units / UNITS_PER_METRE
