"""The node types of the policy's learned type tables, in table order (torch-free, so the data
generator's worker processes can label nodes without importing torch).

The first 3 are the paper's; config.pos_types = 5 adds a strong attract (pulls from afar to a near
shell) and a learned "none" (an object the expert ignores), which is then the neutral initialisation
of new objects; 6 adds a far attract (pulls from afar to a shell near the reach's edge).

Rotation: ignore / care / start / goal (the paper's), and with config.rot_blend a far care (turns
from farther out; pre-training blends it with care).
"""
from __future__ import annotations

from typing import Tuple

POS_TYPES: Tuple[str, ...] = ("repel", "attract", "goal", "strong_attract", "none", "far_attract")
POS_TYPE_COUNTS = (3, 5, 6)  # the table sizes a policy config may ask for (the first n types)

ROT_TYPES: Tuple[str, ...] = ("ignore", "care", "start", "goal", "far_care")  # the first 4 without rot_blend
