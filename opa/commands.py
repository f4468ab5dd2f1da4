"""A tiny registry so each concern owns its own CLI commands without editing one big script.

Each package exposes a `commands.py` with a module-level `COMMANDS` list. Command modules must be
cheap to import (no torch / sapien at module level): heavy imports go inside `run`.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Callable, Optional


@dataclass(frozen=True)
class Command:
    """One `opa GROUP [NAME]` command. `name=None` means the command is the group itself."""

    group: str
    name: Optional[str]
    help: str
    add_args: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    default: bool = False  # run this one when the group is given without a sub-command
