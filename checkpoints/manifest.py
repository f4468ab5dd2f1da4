"""The checkpoint manifest: one JSON file listing every named checkpoint and how to verify it.

Format (``checkpoints/manifest.json``)::

    {"format": 1,
     "checkpoints": [{"name": ..., "file": ..., "sha256": ..., "size": ...,
                      "urls": [...], "trained_on": {"config": ..., "data_seed": ...},
                      "metrics": {...}, "licence": ...}]}

URLs may contain ``${OPA_CHECKPOINT_BASE_URL}``; it is expanded at download time (see
``checkpoints.download.expand_url``), so the manifest never pins a host we do not run. A URL may
also be a Hugging Face Hub source ``hf://OWNER/REPO/FILE@REVISION`` (``checkpoints.hub``),
resolved with ``huggingface_hub`` (HF_ENDPOINT, HF_HUB_OFFLINE, the HF cache) and checked
against the same sha256.
"""
from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Tuple

MANIFEST_FORMAT = 1
REQUIRED_FIELDS: Tuple[str, ...] = ("name", "file", "sha256", "size", "urls", "trained_on", "metrics", "licence")
REQUIRED_TRAINED_ON: Tuple[str, ...] = ("config", "data_seed")
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


class ManifestError(ValueError):
    """The manifest (or a registration input) is malformed; the message names the file and field."""


@dataclass(frozen=True)
class CheckpointEntry:
    """One named checkpoint as the manifest describes it."""

    name: str
    file: str  # file name, relative to the manifest's directory (shipped) and to the cache
    sha256: str
    size: int  # bytes
    urls: Tuple[str, ...]
    trained_on: Dict[str, Any] = field(default_factory=dict)
    metrics: Dict[str, Any] = field(default_factory=dict)
    licence: str = ""

    @classmethod
    def from_dict(cls, d: Any, source: str, index: int) -> "CheckpointEntry":
        where = f"{source}: checkpoints[{index}]"
        if not isinstance(d, dict):
            raise ManifestError(f"{where} must be an object with fields {', '.join(REQUIRED_FIELDS)}")
        if "name" in d:
            where = f"{source}: checkpoint {d['name']!r}"
        missing = [k for k in REQUIRED_FIELDS if k not in d]
        if missing:
            raise ManifestError(f"{where} is missing field(s) {', '.join(missing)} "
                                f"(required: {', '.join(REQUIRED_FIELDS)})")
        name, file, sha, size, urls = d["name"], d["file"], d["sha256"], d["size"], d["urls"]
        if not isinstance(name, str) or not name:
            raise ManifestError(f"{where}: field 'name' must be a non-empty string")
        # `file` must stay inside the checkpoint / cache directories.
        if not isinstance(file, str) or not file or "/" in file or "\\" in file or file.startswith("."):
            raise ManifestError(f"{where}: field 'file' must be a plain file name, got {file!r}")
        if not isinstance(sha, str) or not _SHA256_RE.match(sha):
            raise ManifestError(f"{where}: field 'sha256' must be 64 lowercase hex digits, got {sha!r}")
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise ManifestError(f"{where}: field 'size' must be a non-negative integer (bytes), got {size!r}")
        if isinstance(urls, str):
            urls = [urls]
        if not isinstance(urls, list) or not urls or not all(isinstance(u, str) and u for u in urls):
            raise ManifestError(f"{where}: field 'urls' must be a non-empty list of URL strings, got {urls!r}")
        for u in urls:
            if u.startswith("hf://"):
                from checkpoints.hub import parse_hub_url

                try:
                    parse_hub_url(u)
                except ValueError as exc:
                    raise ManifestError(f"{where}: field 'urls': {exc}") from None
            elif not re.match(r"^(https?|file)://|^\$\{OPA_CHECKPOINT_BASE_URL\}", u):
                raise ManifestError(f"{where}: field 'urls': {u!r} is neither an http(s)/file URL, "
                                    "a ${OPA_CHECKPOINT_BASE_URL}/... URL nor hf://OWNER/REPO/FILE@REVISION")
        trained_on = d["trained_on"]
        if not isinstance(trained_on, dict):
            raise ManifestError(f"{where}: field 'trained_on' must be an object")
        missing_t = [k for k in REQUIRED_TRAINED_ON if k not in trained_on]
        if missing_t:
            raise ManifestError(f"{where}: field 'trained_on' is missing {', '.join(missing_t)} "
                                f"(required: {', '.join(REQUIRED_TRAINED_ON)})")
        if not isinstance(d["metrics"], dict):
            raise ManifestError(f"{where}: field 'metrics' must be an object")
        if not isinstance(d["licence"], str) or not d["licence"]:
            raise ManifestError(f"{where}: field 'licence' must be a non-empty string")
        return cls(name=name, file=file, sha256=sha, size=size, urls=tuple(urls),
                   trained_on=dict(trained_on), metrics=dict(d["metrics"]), licence=d["licence"])

    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["urls"] = list(self.urls)
        return d


@dataclass(frozen=True)
class Manifest:
    path: Path
    entries: Tuple[CheckpointEntry, ...]

    @property
    def names(self) -> List[str]:
        return [e.name for e in self.entries]

    def get(self, name: str) -> CheckpointEntry:
        for e in self.entries:
            if e.name == name:
                return e
        known = ", ".join(self.names) or "(none: the manifest is empty)"
        raise ValueError(f"unknown checkpoint {name!r} in {self.path}; known checkpoints: {known}")


def read_manifest(path: Path) -> Manifest:
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"checkpoint manifest {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict) or "checkpoints" not in raw:
        raise ManifestError(f"{path}: missing top-level field 'checkpoints' (a list of checkpoint objects)")
    if raw.get("format", MANIFEST_FORMAT) != MANIFEST_FORMAT:
        raise ManifestError(f"{path}: field 'format' is {raw.get('format')!r}; this version reads format {MANIFEST_FORMAT}")
    items = raw["checkpoints"]
    if not isinstance(items, list):
        raise ManifestError(f"{path}: field 'checkpoints' must be a list")
    entries = tuple(CheckpointEntry.from_dict(d, str(path), i) for i, d in enumerate(items))
    names = [e.name for e in entries]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ManifestError(f"{path}: duplicate checkpoint name(s) {', '.join(dupes)}")
    return Manifest(path=path, entries=entries)


def write_manifest(path: Path, entries: List[CheckpointEntry]) -> None:
    """Write atomically (temp file + rename) so a reader never sees half a manifest."""
    path = Path(path)
    body = {"format": MANIFEST_FORMAT,
            "checkpoints": [e.to_dict() for e in sorted(entries, key=lambda e: e.name)]}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(body, f, indent=2, sort_keys=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the manifest is a shared, readable file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
