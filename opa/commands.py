"""A tiny registry so each concern owns its own CLI commands without editing one big script.

Each package exposes a `commands.py` with a module-level `COMMANDS` list. Command modules must be
cheap to import (no torch / sapien at module level): heavy imports go inside `run`.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Union


@dataclass(frozen=True)
class Command:
    """One `opa GROUP [NAME]` command. `name=None` means the command is the group itself."""

    group: str
    name: Optional[str]
    help: str
    add_args: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    default: bool = False  # run this one when the group is given without a sub-command


def write_json(path: Union[str, Path], data: Any) -> Path:
    """Write a command's `--json` result atomically (temp file + rename): a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
