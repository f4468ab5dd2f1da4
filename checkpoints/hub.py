"""Checkpoints from the Hugging Face Hub: manifest sources ``hf://OWNER/REPO/FILE@REVISION``.

Resolved with `huggingface_hub.hf_hub_download`, so everything a Hub user expects holds: the
``HF_ENDPOINT`` mirror, ``HF_HUB_OFFLINE=1`` (or ``OPA_OFFLINE=1``: only the HF cache is looked at),
the HF cache (``HF_HOME`` / ``HF_HUB_CACHE``, shared with every other Hub download), revisions
(a branch, a tag or a commit; pin a commit for reproducible downloads), ``HF_TOKEN`` for private
repos. On top, our manifest check: size and sha256 of the file must match the entry, else the
copy is removed from the HF cache and nothing is cached as verified. A verified file is then
copied into our cache (``<cache>/checkpoints/FILE``), so later loads need neither the Hub nor
the HF cache.

Kept apart from `checkpoints.download` (plain URLs, its own retry and deadline logic).
"""
from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Optional

SCHEME = "hf://"
FORM = "hf://OWNER/REPO/FILE@REVISION"
_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


from checkpoints.download import DownloadError


class HubError(DownloadError):
    """An hf:// source could not give a verified file (the message says which and why)."""


@dataclass(frozen=True)
class HubSource:
    repo_id: str  # OWNER/REPO
    filename: str  # path inside the repo (may contain folders)
    revision: str

    @property
    def url(self) -> str:
        return f"{SCHEME}{self.repo_id}/{self.filename}@{self.revision}"


def is_hub_url(url: str) -> bool:
    return isinstance(url, str) and url.startswith(SCHEME)


def parse_hub_url(url: str) -> HubSource:
    """``hf://OWNER/REPO/FILE@REVISION`` -> HubSource; ValueError naming the form otherwise."""
    if not is_hub_url(url):
        raise ValueError(f"not an hf:// source: {url!r} (form: {FORM})")
    body = url[len(SCHEME):]
    if "@" not in body:
        raise ValueError(f"hf:// source {url!r} has no @REVISION (form: {FORM}; REVISION is a branch, tag or commit hash)")
    path, revision = body.rsplit("@", 1)
    parts = path.split("/")
    if len(parts) < 3 or not revision:
        raise ValueError(f"hf:// source {url!r} must name an owner, a repo, a file and a revision (form: {FORM})")
    if not all(_PART.match(p) for p in parts) or any(p in (".", "..") for p in parts):
        raise ValueError(f"hf:// source {url!r}: OWNER, REPO and each FILE path part must be letters, digits, '.', '_' "
                         f"or '-' (form: {FORM})")
    if not re.match(r"^[A-Za-z0-9][A-Za-z0-9._/-]*$", revision) or ".." in revision:
        raise ValueError(f"hf:// source {url!r}: REVISION {revision!r} is not a branch, tag or commit hash (form: {FORM})")
    return HubSource(repo_id="/".join(parts[:2]), filename="/".join(parts[2:]), revision=revision)


def hub_offline(environ: Mapping[str, str] = os.environ) -> bool:
    """HF_HUB_OFFLINE (huggingface_hub's own switch) or our OPA_OFFLINE."""
    on = lambda v: str(environ.get(v, "")).strip().lower() in ("1", "true", "yes", "on")  # noqa: E731
    return on("HF_HUB_OFFLINE") or on("OPA_OFFLINE")


def _sha256(path: Path) -> str:
    from checkpoints.download import sha256_file

    return sha256_file(path)


def _forget(hf_path: Path) -> None:
    """Remove a rejected file from the HF cache (the snapshot link and the blob it points to)."""
    blob = hf_path.resolve()
    for p in (hf_path, blob):
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def fetch_from_hub(url: str, dest: Path, sha256: str, size: int, *, offline: bool = False,
                   log: Callable[[str], None] = lambda m: None) -> Path:
    """Make ``dest`` a verified copy of the hf:// source ``url``; returns ``dest``.

    offline: only the HF cache (``local_files_only``), as with HF_HUB_OFFLINE=1."""
    src = parse_hub_url(url)
    try:
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import LocalEntryNotFoundError
    except ImportError as exc:  # a dependency in pyproject.toml; say what to install if it is missing
        raise HubError(f"{url}: huggingface_hub is needed for hf:// sources (pip install huggingface_hub): {exc}") from None
    try:
        got = Path(hf_hub_download(src.repo_id, src.filename, revision=src.revision, local_files_only=offline))
    except LocalEntryNotFoundError as exc:
        why = "offline (HF_HUB_OFFLINE / OPA_OFFLINE) and not in the HF cache" if offline else "not reachable"
        raise HubError(f"{url}: {why}: {exc}") from None
    except Exception as exc:  # the hub's own errors (404, auth, network) all derive from different bases
        raise HubError(f"{url}: {type(exc).__name__}: {exc}") from None
    actual_size = got.stat().st_size
    actual = _sha256(got) if actual_size == size else None
    if actual != sha256:
        what = f"size {actual_size}, expected {size}" if actual is None else f"sha256 {actual}, expected {sha256}"
        _forget(got)
        raise HubError(f"{url}: the file from the hub does not match the manifest ({what}); removed it from the HF cache, "
                       f"nothing cached")
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=dest.name + ".", suffix=".hub.tmp", dir=dest.parent)
    os.close(fd)
    try:
        shutil.copyfile(got, tmp)
        if _sha256(Path(tmp)) != sha256:  # the copy itself (disk full, concurrent writer)
            raise HubError(f"{url}: copying {got} to {dest} did not give the verified bytes")
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
    finally:
        Path(tmp).unlink(missing_ok=True)
    log(f"{url}: verified (sha256 {sha256[:12]}...), HF cache {got}, cached at {dest}")
    return dest
