"""A tiny registry so each concern owns its own CLI commands without editing one big script.

Each package exposes a `commands.py` with a module-level `COMMANDS` list. Command modules must be
cheap to import (no torch / sapien at module level): heavy imports go inside `run`.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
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
CLOCKS = ("work", "wall")  # `policies.budget.CLOCKS`, spelt here so that parsers need not import numpy
CLEARANCE_MODES = ("none", "lift")  # `opa.evaluation.config.CLEARANCE_MODES`, for the same reason
HAND_MODELS = ("spheres", "hull")  # `opa.evaluation.config.HAND_MODELS`, for the same reason
DEFAULT_HAND_MODEL = "hull"  # `opa.evaluation.config.DEFAULT_HAND_MODEL`


# --- interrupts ---------------------------------------------------------------------------------
class Interrupted(KeyboardInterrupt):
    """The first SIGINT / SIGTERM of a command. `kept` says what was kept and how to resume; the CLI
    prints it in one line and exits with 128 + signum (130 for SIGINT, 143 for SIGTERM)."""

    def __init__(self, signum: int, kept: str = "") -> None:
        super().__init__(signum, kept)
        self.signum = int(signum)
        self.kept = kept

    def with_kept(self, kept: str) -> "Interrupted":
        return Interrupted(self.signum, kept)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


_SECOND_SIGNAL_HOOKS: list = []  # called (best effort) before a second signal ends the process at once
_FIRST_SIGNAL: list = []  # [signum] once the first SIGINT / SIGTERM arrived under `interrupt_handlers`


def pending_interruption() -> Optional["Interrupted"]:
    """The first SIGINT / SIGTERM that arrived under the active `interrupt_handlers`, or None."""
    return Interrupted(_FIRST_SIGNAL[0]) if _FIRST_SIGNAL else None


@contextmanager
def interruptible():
    """Inside, any other exception raised after the first SIGINT / SIGTERM arrived is re-raised as that
    `Interrupted`: a signal handled while compiled code calls back into Python (a QP solver converting
    its arguments) can surface there as another error instead (seen: "Buffer dtype mismatch")."""
    try:
        yield
    except Exception as exc:
        intr = pending_interruption()
        if intr is None:
            raise
        raise intr from exc


def on_second_signal(hook: Callable[[], None]) -> Callable[[], None]:
    """Register `hook` (e.g. kill worker processes) to run when a second signal exits at once; returns
    a function that unregisters it."""
    _SECOND_SIGNAL_HOOKS.append(hook)
    return lambda: _SECOND_SIGNAL_HOOKS.remove(hook) if hook in _SECOND_SIGNAL_HOOKS else None


def _kill_children() -> None:
    """SIGKILL every multiprocessing child and the resource tracker, and reap them (briefly)."""
    import multiprocessing
    import time

    pids = []
    for p in multiprocessing.active_children():
        try:
            p.kill()
            pids.append(p.pid)
        except Exception:
            pass
    try:
        from multiprocessing import resource_tracker

        tracker = resource_tracker._resource_tracker._pid
        if tracker is not None:
            os.kill(tracker, 9)
            pids.append(tracker)
    except Exception:
        pass
    deadline = time.monotonic() + 2.0
    for pid in pids:
        while time.monotonic() < deadline:
            try:
                if os.waitpid(pid, os.WNOHANG)[0]:
                    break
            except ChildProcessError:
                break
            time.sleep(0.01)


class interrupt_handlers:
    """While active (main thread only): the first SIGINT/SIGTERM raises `Interrupted` where the
    program is, so `finally` blocks save what is finished and remove temp files; a second one kills
    the worker processes and exits at once with 128 + signum."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def __enter__(self):
        import signal
        import threading

        self._old = {}
        self.count = 0
        _FIRST_SIGNAL.clear()
        if threading.current_thread() is not threading.main_thread():
            return self

        def handler(signum, frame):
            self.count += 1
            if self.count > 1:
                for hook in list(_SECOND_SIGNAL_HOOKS):
                    try:
                        hook()
                    except Exception:
                        pass
                _kill_children()
                try:
                    os.write(2, f"\nopa: second {signal.Signals(signum).name}: stopped at once; files already "
                             "written are kept (eval adaptation: every finished cell)\n".encode())
                finally:
                    os._exit(128 + signum)
            _FIRST_SIGNAL[:] = [signum]
            raise Interrupted(signum)

        self._handler = handler
        for name in self.SIGNALS:
            sig = getattr(signal, name)
            self._old[sig] = signal.signal(sig, handler)
        return self

    def __exit__(self, *exc) -> bool:
        import signal

        if self.count:  # interrupted: the process is on its way out; a further signal still exits at once
            self.count = max(self.count, 1)
            return False
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def interrupt_message(exc: KeyboardInterrupt) -> str:
    import signal

    signum = getattr(exc, "signum", signal.SIGINT)
    kept = getattr(exc, "kept", "") or "nothing half-written was left behind; run the same command again to start over"
    return f"opa: interrupted by {signal.Signals(signum).name}: {kept}"


def remove_stale_temp_dirs(parent: Path, prefix: str) -> None:
    """Remove `<prefix><pid>-*` folders in `parent` whose process is gone (left by a kill -9)."""
    for d in Path(parent).glob(f"{prefix}*-*"):
        pid = d.name[len(prefix):].split("-", 1)[0]
        if not pid.isdigit() or not d.is_dir():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except PermissionError:  # alive, someone else's
            pass


def add_checkpoint_argument(parser: argparse.ArgumentParser, default: str, help: str) -> None:
    """The one `--checkpoint NAME|FILE` option of every command that needs a policy (a manifest
    name or a policy file; the command passes the value to `checkpoints.load` / `checkpoints.resolve`).
    Each command keeps its own default and help text."""
    parser.add_argument("--checkpoint", default=default, help=help)


def add_backend_arguments(parser: argparse.ArgumentParser, unit: str, same: str) -> None:
    """The one `--backend local|ray` / `--address` pair (docs/scale.md). `unit`: what one Ray task
    does ("cell", "shard of 64 trajectories"); `same`: what stays identical across backends."""
    parser.add_argument("--backend", default="local", choices=("local", "ray"),
                        help=f"where the work runs: 'local' worker processes (default) or 'ray' (one Ray task per "
                             f"{unit}, docs/scale.md); {same} are the same")
    parser.add_argument("--address", default=None,
                        help="--backend ray: the Ray cluster ('auto': the one `ray start` started on this node, or "
                             "HOST:PORT of its head); default: a private local Ray instance of --workers CPUs")
