"""Name -> verified local file. Resolution order: shipped in the repo -> user cache -> download.

Downloads try the entry's sources in manifest order: ``hf://OWNER/REPO/FILE@REVISION`` through
`checkpoints.hub` (huggingface_hub, its cache and offline mode), plain URLs through
`checkpoints.download`. Offline (``OPA_OFFLINE=1`` or ``HF_HUB_OFFLINE=1``) an hf:// source can
still be served from a warm HF cache; plain URLs are not tried.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List, Mapping, Optional

from checkpoints.download import (RetryPolicy, download_verified, ensure_writable_dir, expand_url, file_lock,
                                  sha256_file, BASE_URL_VAR, DownloadError, Log, _stderr)
from checkpoints.hub import HubError, fetch_from_hub, hub_offline as _hub_offline, is_hub_url
from checkpoints.manifest import CheckpointEntry, Manifest, read_manifest

PACKAGE_DIR = Path(__file__).resolve().parent
DEFAULT_MANIFEST = PACKAGE_DIR / "manifest.json"
CACHE_VAR = "OPA_CACHE"
OFFLINE_VAR = "OPA_OFFLINE"


def default_cache_dir(environ: Mapping[str, str] = os.environ) -> Path:
    """$OPA_CACHE, else $XDG_CACHE_HOME/opa, else ~/.cache/opa (checkpoints go in <that>/checkpoints)."""
    if environ.get(CACHE_VAR):
        return Path(environ[CACHE_VAR]).expanduser()
    xdg = environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "opa"


@dataclass(frozen=True)
class CopyCheck:
    """One local copy of a checkpoint and whether it matches the manifest."""

    location: str  # "shipped" | "cached"
    path: Path
    present: bool
    ok: bool = False
    actual_sha256: Optional[str] = None
    actual_size: Optional[int] = None


class Registry:
    """The checkpoints one manifest describes. Tests point it at a temporary manifest and cache."""

    def __init__(self, manifest_path: Optional[Path] = None, cache_dir: Optional[Path] = None,
                 shipped_dir: Optional[Path] = None, environ: Optional[Mapping[str, str]] = None,
                 log: Log = _stderr):
        self.environ = os.environ if environ is None else environ
        self.manifest_path = Path(manifest_path or self.environ.get("OPA_CHECKPOINT_MANIFEST") or DEFAULT_MANIFEST)
        # Shipped files sit next to the manifest unless told otherwise.
        self.shipped_dir = Path(shipped_dir) if shipped_dir else self.manifest_path.parent
        self.cache_root = Path(cache_dir) if cache_dir else default_cache_dir(self.environ)
        self.log = log

    @property
    def cache_dir(self) -> Path:
        return self.cache_root / "checkpoints"

    def manifest(self) -> Manifest:
        return read_manifest(self.manifest_path)  # re-read: `register` may have changed it

    def entry(self, name: str) -> CheckpointEntry:
        return self.manifest().get(name)

    def shipped_path(self, entry: CheckpointEntry) -> Path:
        return self.shipped_dir / entry.file

    def cached_path(self, entry: CheckpointEntry) -> Path:
        return self.cache_dir / entry.file

    def urls(self, entry: CheckpointEntry, override: Optional[str] = None) -> List[str]:
        if override:
            return [override]
        return [u for u in (expand_url(u, self.environ) for u in entry.urls) if u]

    def check(self, entry: CheckpointEntry, location: str, hash_it: bool = True) -> CopyCheck:
        p = self.shipped_path(entry) if location == "shipped" else self.cached_path(entry)
        if not p.is_file():
            return CopyCheck(location, p, present=False)
        size = p.stat().st_size
        if size != entry.size:  # cheap: also catches Git LFS pointer files
            return CopyCheck(location, p, True, ok=False, actual_size=size)
        if not hash_it:
            return CopyCheck(location, p, True, ok=True, actual_size=size)
        sha = sha256_file(p)
        return CopyCheck(location, p, True, ok=sha == entry.sha256, actual_sha256=sha, actual_size=size)

    def verify(self, name: str) -> List[CopyCheck]:
        e = self.entry(name)
        return [self.check(e, "shipped"), self.check(e, "cached")]

    def path(self, name: str, offline: Optional[bool] = None, policy: RetryPolicy = RetryPolicy(),
             progress: Optional[bool] = None) -> Path:
        """A verified local file for ``name``, downloading into the cache only if no local copy matches."""
        e = self.entry(name)
        bad = []
        for location in ("shipped", "cached"):
            c = self.check(e, location)
            if c.ok:
                return c.path
            if c.present:
                what = (f"size {c.actual_size}, expected {e.size}" if c.actual_size != e.size
                        else f"sha256 {c.actual_sha256}, expected {e.sha256}")
                bad.append(f"{location} copy {c.path} does not match the manifest {self.manifest_path} ({what})")
                self.log(bad[-1] + "; ignoring it")
        if offline is None:
            offline = self.environ.get(OFFLINE_VAR, "") not in ("", "0")
        hint = (": " + "; ".join(bad) + " (if it was retrained, run `opa checkpoints register`)") if bad else ""
        where = (f"checkpoint {name!r} has no verified local copy (shipped: {self.shipped_path(e)}, "
                 f"cached: {self.cached_path(e)})")
        if offline and self.hub_urls(e):  # HF_HUB_OFFLINE alone is handled by `download` (then plain URLs still count)
            try:
                return self._from_hub(e, self.hub_urls(e), offline=True)
            except DownloadError as exc:
                raise FileNotFoundError(f"{where}, downloads are off ({OFFLINE_VAR} / HF_HUB_OFFLINE) and the HF "
                                        f"cache has no verified copy: {exc}{hint}") from None
        if offline:
            raise FileNotFoundError(f"{where} and downloads are off ({OFFLINE_VAR} is set){hint}")
        if not self.urls(e):
            raise ValueError(f"{where} and no usable URL: the manifest URLs {list(e.urls)} need {BASE_URL_VAR} "
                             f"(no public host is configured); set it or run `opa checkpoints download "
                             f"{name} --url URL`{hint}")
        return self.download(name, policy=policy, progress=progress)

    def download(self, name: str, url: Optional[str] = None, force: bool = False,
                 policy: RetryPolicy = RetryPolicy(), progress: Optional[bool] = None) -> Path:
        e = self.entry(name)
        urls = self.urls(e, url)
        if not urls:
            raise ValueError(f"checkpoint {name!r} has no usable URL: its manifest URLs {list(e.urls)} need "
                             f"{BASE_URL_VAR} (no public host is configured); set it or pass --url URL")
        if progress is None:
            progress = sys.stderr.isatty()
        hub = [u for u in urls if is_hub_url(u)]
        plain = [u for u in urls if not is_hub_url(u)]
        failures = []
        if hub:
            dest = self.cached_path(e)
            if not force and self.check(e, "cached").ok:
                return dest
            try:
                return self._from_hub(e, hub, offline=_hub_offline(self.environ))
            except DownloadError as exc:
                if not plain:
                    raise
                failures.append(str(exc))
                self.log(f"{exc}; trying the plain URLs")
        try:
            return download_verified(plain, self.cached_path(e), e.sha256, e.size, policy=policy, force=force,
                                     progress=progress, log=self.log)
        except DownloadError as exc:
            if failures:
                raise DownloadError("; ".join(failures + [str(exc)])) from None
            raise

    def hub_urls(self, entry: CheckpointEntry) -> List[str]:
        return [u for u in entry.urls if is_hub_url(u)]

    def _from_hub(self, e: CheckpointEntry, urls: List[str], offline: bool) -> Path:
        """The first hf:// source that gives a verified file, copied into our cache (under its lock)."""
        dest = self.cached_path(e)
        ensure_writable_dir(dest.parent)
        errors = []
        with file_lock(dest.with_name(dest.name + ".lock"), self.log):
            for url in urls:
                try:
                    return fetch_from_hub(url, dest, e.sha256, e.size, offline=offline, log=self.log)
                except DownloadError as exc:
                    errors.append(str(exc))
                    self.log(str(exc))
        raise HubError("; ".join(errors))
