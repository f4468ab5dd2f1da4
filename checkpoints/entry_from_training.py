"""Add or update a manifest entry from a checkpoint file and its ``*.train.json``.

The ``*.train.json`` (``policies.opa.train.write_train_record``) must hold ``config`` (the training
configuration), ``data_seed`` (top level, as ``seed``, or inside ``config``) and results: a
``metrics`` object and/or ``final_losses``, ``train_wall_time_s``, ... (``RESULT_KEYS``). Results
go to the entry's ``metrics``; every other key is kept under ``trained_on``.
"""
from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from checkpoints.download import BASE_URL_VAR, file_lock, sha256_file
from checkpoints.manifest import CheckpointEntry, ManifestError, read_manifest, write_manifest

DEFAULT_LICENCE = "MIT"  # the project's licence; the weights are trained by this project


# Top-level keys of a ``*.train.json`` that report results rather than how the file was made
# (``policies.opa.train.write_train_record`` writes these; a plain ``metrics`` object works too).
RESULT_KEYS = ("metrics", "final_losses", "train_wall_time_s", "learned_care_offset", "ignore_calibration")


def _summary_metrics(results: dict) -> dict:
    """What the manifest keeps: scalars and short number lists, one level of objects flattened to
    ``outer.inner``. Per-epoch histories stay in the ``*.train.json`` and the checkpoint."""
    keep = {}
    for k, v in results.items():
        if isinstance(v, (int, float, str, bool)) or v is None:
            keep[k] = v
        elif isinstance(v, list) and len(v) <= 16 and all(isinstance(x, (int, float)) for x in v):
            keep[k] = v
        elif isinstance(v, dict) and k not in ("history",):
            keep.update({f"{k}.{ik}": iv for ik, iv in _summary_metrics(v).items() if "." not in ik})
    return keep


def trained_on_from_meta(meta_path: Path) -> tuple[dict, dict]:
    """(trained_on, metrics) from a ``*.train.json``."""
    try:
        meta = json.loads(Path(meta_path).read_text())
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{meta_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise ManifestError(f"{meta_path}: must be a JSON object with keys config, data_seed and metrics")
    meta = {k: v for k, v in meta.items() if k not in ("name", "file")}  # the manifest has its own
    config = meta.get("config")
    # The data seed may sit at the top level (data_seed / seed) or inside the training config.
    if "data_seed" not in meta and "seed" in meta:
        meta["data_seed"] = meta.pop("seed")
    if "data_seed" not in meta and isinstance(config, dict) and "data_seed" in config:
        meta["data_seed"] = config["data_seed"]
    missing = [k for k in ("config", "data_seed") if k not in meta]
    if not any(k in meta for k in RESULT_KEYS):
        missing.append("metrics")
    if missing:
        raise ManifestError(f"{meta_path}: missing key(s) {', '.join(missing)} (required: config, data_seed at "
                            f"the top level or in config, and metrics or one of {', '.join(RESULT_KEYS[1:])}; "
                            f"present: {', '.join(sorted(meta)) or 'none'})")
    if "metrics" in meta and not isinstance(meta["metrics"], dict):
        raise ManifestError(f"{meta_path}: key 'metrics' must be an object, got {type(meta['metrics']).__name__}")
    results = dict(meta.pop("metrics", {}))
    for k in RESULT_KEYS[1:]:
        if k not in meta:
            continue
        v = meta.pop(k)
        if k == "final_losses" and isinstance(v, dict):  # the losses are the headline numbers: no prefix
            results.update(v)
        else:
            results[k] = v
    trained_on = {"config": meta.pop("config"), "data_seed": meta.pop("data_seed"), **meta,
                  "train_meta": Path(meta_path).name}
    return trained_on, _summary_metrics(results)


def default_name(meta_path: Path, file: Path) -> str:
    """The ``name`` the ``*.train.json`` gives, else the file's stem."""
    try:
        name = json.loads(Path(meta_path).read_text()).get("name")
    except (OSError, ValueError, AttributeError):
        name = None
    return name if isinstance(name, str) and name else Path(file).stem


def register(file: Path, name: str, meta_path: Path, manifest_path: Path,
             urls: Optional[Sequence[str]] = None, licence: str = DEFAULT_LICENCE) -> CheckpointEntry:
    """Hash ``file`` and write its entry into ``manifest_path`` (created if absent), atomically."""
    file, manifest_path = Path(file), Path(manifest_path)
    if not file.is_file():
        raise FileNotFoundError(f"checkpoint file {file} does not exist")
    trained_on, metrics = trained_on_from_meta(meta_path)
    entry = CheckpointEntry(
        name=name, file=file.name, sha256=sha256_file(file), size=file.stat().st_size,
        urls=tuple(urls) if urls else ("${" + BASE_URL_VAR + "}/" + file.name,),
        trained_on=trained_on, metrics=metrics, licence=licence)
    CheckpointEntry.from_dict(entry.to_dict(), str(manifest_path), 0)  # same checks as a reader
    # Lock outside the repo so registering leaves no stray files next to the manifest.
    key = hashlib.sha256(str(manifest_path.resolve()).encode()).hexdigest()[:16]
    with file_lock(Path(tempfile.gettempdir()) / f"opa-manifest-{key}.lock"):
        entries = list(read_manifest(manifest_path).entries) if manifest_path.exists() else []
        entries = [e for e in entries if e.name != name] + [entry]
        write_manifest(manifest_path, entries)
    return entry
