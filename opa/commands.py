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


def _existing_ancestor(path: Path) -> Path:
    anc = path
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    return anc


def check_output_file(path: Union[str, Path, None], option: str = "--json") -> Optional[Path]:
    """Refuse, before any work, an output file that cannot be written: the path is a directory, a
    folder on the way is a file, or the nearest existing folder is not writable. A missing parent
    folder is fine (it is created when the file is written). ValueError names the option and the
    user's path (never a temp file). None passes through (option not given)."""
    if path is None:
        return None
    path = Path(path)
    if str(path) in ("", "."):
        raise ValueError(f"{option}: give a file path, got {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a directory; give a file path")
    anc = _existing_ancestor(path.parent if str(path.parent) else Path("."))
    if not anc.is_dir():
        raise ValueError(f"{option} {path}: {anc} is a file, not a folder; choose another path")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: folder {anc} is not writable")
    return path


def check_output_dir(path: Union[str, Path, None], option: str = "--out") -> Optional[Path]:
    """The same check for an output folder: it may exist (as a folder) or be created."""
    if path is None:
        return None
    path = Path(path)
    anc = _existing_ancestor(path)
    if not anc.is_dir():
        raise ValueError(f"{option} {path}: {anc} is a file, not a folder; choose another path")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: folder {anc} is not writable")
    return path


def write_json(path: Union[str, Path], data: Any, option: str = "--json") -> Path:
    """Write a command's `--json` result atomically (temp file + rename): a crash never leaves half a file."""
    path = check_output_file(path, option)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot be written ({exc.strerror})") from exc
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def check_int(value, option: str, lo: Optional[int] = None, hi: Optional[int] = None):
    """Bounds of an integer option, checked before any work: ValueError naming the option and range."""
    if value is None:
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{option} must be an integer, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        rng = f"in [{lo}, {hi}]" if lo is not None and hi is not None else (f">= {lo}" if lo is not None else f"<= {hi}")
        raise ValueError(f"{option} must be {rng}, got {value}")
    return value


MAX_SEED = 2**31 - 1  # numpy / torch / SAPIEN seeds
