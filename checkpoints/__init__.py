"""Named, verified policy checkpoints: `load(name)` -> policy, `path(name)` -> verified local file.

Resolution: the file shipped next to `manifest.json` -> the user cache ($OPA_CACHE, default
$XDG_CACHE_HOME/opa or ~/.cache/opa) -> a checksummed, resumable download. See docs/checkpoints.md.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from checkpoints.download import CacheNotWritable, ChecksumError, DownloadError, RetryPolicy
from checkpoints.manifest import CheckpointEntry, Manifest, ManifestError
from checkpoints.resolution import DEFAULT_MANIFEST, Registry, default_cache_dir

__all__ = ["load", "path", "resolve", "Registry", "RetryPolicy", "CheckpointEntry", "Manifest", "ManifestError",
           "DownloadError", "ChecksumError", "CacheNotWritable", "DEFAULT_MANIFEST", "default_cache_dir"]


def path(name: str, registry: Optional[Registry] = None) -> Path:
    """A local file for checkpoint `name` whose sha256 matches the manifest."""
    return (registry or Registry()).path(name)


def resolve(name_or_file: str, registry: Optional[Registry] = None) -> Path:
    """For `--checkpoint` options: a manifest name (verified, as `path`) or an existing file
    (a user's own training run, used as-is). Names win over same-named files."""
    registry = registry or Registry()
    if name_or_file not in registry.manifest().names and Path(name_or_file).is_file():
        return Path(name_or_file)
    return registry.path(name_or_file)


def load(name: str, registry: Optional[Registry] = None) -> Any:
    """A ready policy built from checkpoint `name` (or a file path, see `resolve`)."""
    from policies.opa.checkpoint_io import load_policy  # torch is heavy: import only when a policy is wanted

    return load_policy(resolve(name, registry))
