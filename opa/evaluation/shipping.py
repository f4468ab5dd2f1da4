"""A workload for worker processes on other machines (Ray): the files it names travel with it.

The eval workload names the OPA checkpoint by path, and that path is the driver's private,
verified snapshot (a temporary folder no other node has). `ship` packs the file's bytes and sha256
with the workload; on a worker, `run_shipped` writes them once per process to the node's temporary
folder (`opa-checkpoint-<sha256>.pt`, checked against the sha256, written atomically), points the
workload at that copy and runs the task on it, as a local worker would.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Optional, Tuple


@dataclass(frozen=True)
class ShippedWorkload:
    work: Any  # opa.evaluation.harness.Workload (a dataclass with `checkpoint_path`)
    task: Callable[[Any, Any], Any]  # what runs on the localised workload: task(work, item)
    checkpoint_bytes: Optional[bytes]
    checkpoint_sha256: Optional[str]


def ship(work: Any, task: Callable[[Any, Any], Any]) -> ShippedWorkload:
    if work.checkpoint_path is None:
        return ShippedWorkload(work, task, None, None)
    data = Path(work.checkpoint_path).read_bytes()
    return ShippedWorkload(work, task, data, hashlib.sha256(data).hexdigest())


_LOCALISED: Optional[Tuple[ShippedWorkload, Any]] = None  # this process's (shipped, localised work)


def localise(shipped: ShippedWorkload) -> Any:
    """The workload with its checkpoint on this node's file system."""
    if shipped.checkpoint_bytes is None:
        return shipped.work
    if hashlib.sha256(shipped.checkpoint_bytes).hexdigest() != shipped.checkpoint_sha256:
        raise ValueError("the checkpoint shipped to this worker does not match its sha256 (corrupted in transit)")
    path = Path(tempfile.gettempdir()) / f"opa-checkpoint-{shipped.checkpoint_sha256}.pt"
    if not path.is_file() or path.stat().st_size != len(shipped.checkpoint_bytes):
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(shipped.checkpoint_bytes)
        os.replace(tmp, path)
    return replace(shipped.work, checkpoint_path=str(path))


def run_shipped(shipped: ShippedWorkload, item: Any) -> Any:
    """A backend task (`fn(shared, item)`): the workload localised once per process, then the task."""
    global _LOCALISED
    if _LOCALISED is None or _LOCALISED[0] is not shipped:
        _LOCALISED = (shipped, localise(shipped))
    return shipped.task(_LOCALISED[1], item)
