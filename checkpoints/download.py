"""Verified, resumable, atomic downloads with the standard library only.

A download writes ``<dest>.part`` and renames it to ``<dest>`` only after its sha256 matches, so
``<dest>`` is either absent or complete and verified. A ``.part`` left by an interrupted run is
resumed with an HTTP ``Range`` request. ``<dest>.lock`` (``fcntl.flock``) serialises concurrent
downloads of the same file, across threads and processes. Proxies come from the standard
``http_proxy`` / ``https_proxy`` / ``no_proxy`` variables (``urllib`` reads them; the opener is
built per download so a changed environment is honoured).
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import re
import socket
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, List, Optional, Sequence

BASE_URL_VAR = "OPA_CHECKPOINT_BASE_URL"
DEADLINE_VAR = "OPA_DOWNLOAD_DEADLINE_S"
DEFAULT_DEADLINE_S = 1800.0  # a whole download (every URL, attempt and backoff) ends within this
_CHUNK = 1 << 16
_USER_AGENT = "opa-checkpoints/0.1 (+python-urllib)"
_CONTENT_RANGE_RE = re.compile(r"bytes\s+(\d+)-(\d+)/(\d+|\*)")

Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class DownloadError(RuntimeError):
    """No URL produced a verified file; the message lists what each URL did."""


class ChecksumError(DownloadError):
    """The downloaded bytes do not match the manifest (the temporary file was deleted)."""


class CacheNotWritable(ValueError):
    """The cache directory cannot be created or written."""


class _Retryable(Exception):
    """A failure worth retrying (timeouts, dropped connections, 5xx); the .part is kept."""


class _UrlFailed(Exception):
    """A failure specific to one URL (404, bad size, bad hash): move on to the next URL."""


class DeadlineExceeded(DownloadError):
    """The overall download deadline passed; the .part is kept, so the next try resumes it."""


def effective_deadline_s(policy: "RetryPolicy", environ=os.environ) -> float:
    if policy.deadline_s is not None:
        return float(policy.deadline_s)
    text = environ.get(DEADLINE_VAR, "").strip()
    if not text:
        return DEFAULT_DEADLINE_S
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise ValueError(f"{DEADLINE_VAR}={text!r}: must be a number of seconds > 0")
    return value


class _Deadline:
    def __init__(self, seconds: float, dest: Path) -> None:
        self.seconds, self.dest = seconds, dest
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()

    def check(self, part: Path, size: int) -> None:
        if self.left() <= 0:
            have = part.stat().st_size if part.exists() else 0
            raise DeadlineExceeded(
                f"could not download {self.dest.name} within the overall deadline of {self.seconds:g} s "
                f"({DEADLINE_VAR}); {have} of {size} bytes kept in {part} (the next try resumes it); "
                f"{self.dest} was not written")

    def timeout(self, per_read: float) -> float:
        return max(0.05, min(per_read, self.left()))


@dataclass(frozen=True)
class RetryPolicy:
    timeout_s: float = 30.0  # per socket operation (connect, each read): a stalled server trips it
    retries: int = 3  # extra attempts per URL after the first
    backoff_s: float = 1.0  # sleep backoff_s * 2**attempt between attempts
    # overall limit of one download in seconds, however the server behaves (a server that drips a
    # byte every few seconds never trips the per-read timeout); None: $OPA_DOWNLOAD_DEADLINE_S at
    # download time, else DEFAULT_DEADLINE_S
    deadline_s: Optional[float] = None

    def __post_init__(self) -> None:
        if self.deadline_s is not None and not (isinstance(self.deadline_s, (int, float)) and self.deadline_s > 0):
            raise ValueError(f"download deadline must be > 0 seconds, got {self.deadline_s!r}")
        # timeout 0 makes sockets non-blocking and retries < 0 skips every attempt: both fail obscurely
        if not self.timeout_s > 0:
            raise ValueError(f"download timeout (--timeout) must be > 0 seconds, got {self.timeout_s!r}")
        if not (isinstance(self.retries, int) and self.retries >= 0):
            raise ValueError(f"download retries (--retries) must be an integer >= 0, got {self.retries!r}")
        if not self.backoff_s >= 0:
            raise ValueError(f"download backoff_s must be >= 0 seconds, got {self.backoff_s!r}")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def expand_url(url: str, environ=os.environ) -> Optional[str]:
    """Expand ``${OPA_CHECKPOINT_BASE_URL}``; None when the URL needs it and it is unset."""
    token = "${" + BASE_URL_VAR + "}"
    if token not in url:
        return url
    base = environ.get(BASE_URL_VAR, "").strip()
    if not base:
        return None
    return url.replace(token, base.rstrip("/"))


def ensure_writable_dir(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as exc:
        raise CacheNotWritable(
            f"checkpoint cache directory {directory} is not writable ({exc.strerror or exc}); "
            f"set OPA_CACHE to a writable directory") from None


@contextlib.contextmanager
def file_lock(lock_path: Path, log: Log = _stderr) -> Iterator[None]:
    """Exclusive advisory lock. The lock file is never deleted: unlinking it would let two
    processes hold 'the' lock on different inodes."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"waiting for another download holding {lock_path}")
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _fetch_once(opener, url: str, part: Path, size: int,
                timeout_s: float, desc: str, progress: bool, deadline: Optional[_Deadline] = None) -> None:
    """One attempt: append to ``part`` from its current length until ``size`` bytes are there."""
    import urllib.request  # network modules load on first download, keeping `opa --help` fast

    offset = part.stat().st_size if part.exists() else 0
    req = urllib.request.Request(url, headers={"User-Agent": _USER_AGENT})
    if offset:
        req.add_header("Range", f"bytes={offset}-")
    if deadline is not None:
        deadline.check(part, size)
        timeout_s = deadline.timeout(timeout_s)
    resp = _open(opener, req, timeout_s, offset, part)
    with resp:
        mode, offset = _resume_mode(resp, offset, part, size)
        got = _copy_body(resp, part, mode, offset, size, timeout_s, desc, progress, deadline)
    if got < size:
        # http.client returns EOF (not an error) when the peer closes early; keep the .part to resume
        raise _Retryable(f"connection closed after {got} of {size} bytes")


def _open(opener, req, timeout_s: float, offset: int, part: Path):
    """The response to `req`; what went wrong as `_Retryable` (try again) or `_UrlFailed` (next URL)."""
    import http.client
    import urllib.error

    try:
        return opener.open(req, timeout=timeout_s)
    except urllib.error.HTTPError as exc:
        exc.close()
        if exc.code == 416 and offset:  # our partial file is not a prefix the server knows: restart
            part.unlink(missing_ok=True)
            raise _Retryable(f"HTTP 416 for a resume from byte {offset}; restarting from zero") from None
        if exc.code in (408, 425, 429) or exc.code >= 500:
            raise _Retryable(f"HTTP {exc.code} {exc.reason}") from None
        raise _UrlFailed(f"HTTP {exc.code} {exc.reason}") from None
    except urllib.error.URLError as exc:
        reason = exc.reason
        if isinstance(reason, (TimeoutError, socket.timeout)):
            raise _Retryable(f"no response within {timeout_s:g} s (timeout)") from None
        if isinstance(reason, str) and reason.startswith("unknown url type"):
            raise _UrlFailed(f"{reason} (use http://, https:// or file://)") from None
        raise _Retryable(f"cannot connect: {reason}") from None
    except (TimeoutError, socket.timeout):
        raise _Retryable(f"no response within {timeout_s:g} s (timeout)") from None
    except (ConnectionError, http.client.HTTPException, OSError) as exc:
        raise _Retryable(f"connection failed: {exc!r}") from None


def _resume_mode(resp, offset: int, part: Path, size: int):
    """(file mode, offset) the body is written with: append for an honoured resume (206 with the
    right Content-Range), from zero when the server sends the whole file; a size that contradicts
    the manifest is refused before anything is downloaded."""
    status = getattr(resp, "status", None) or 200  # file:// responses carry no status
    if offset and status == 206:
        m = _CONTENT_RANGE_RE.match(resp.headers.get("Content-Range", ""))
        if not m or int(m.group(1)) != offset:
            part.unlink(missing_ok=True)
            raise _Retryable(f"server answered the resume from byte {offset} with "
                             f"Content-Range {resp.headers.get('Content-Range')!r}; restarting from zero")
        if m.group(3) != "*" and int(m.group(3)) != size:
            raise _UrlFailed(f"server offers a {m.group(3)}-byte file, the manifest expects {size} bytes")
        return "ab", offset
    length = resp.headers.get("Content-Length")
    if length and length.isdigit() and int(length) != size:
        raise _UrlFailed(f"server offers {length} bytes, the manifest expects {size} bytes")
    return ("wb", 0) if offset else ("ab", offset)  # 200 on a resume: the server ignored Range


def _copy_body(resp, part: Path, mode: str, offset: int, size: int, timeout_s: float, desc: str, progress: bool,
               deadline: Optional[_Deadline]) -> int:
    """Write the response body to `part`; returns the bytes `part` then holds."""
    import http.client

    got = offset
    try:
        from tqdm import tqdm
        bar = tqdm(total=size, initial=offset, unit="B", unit_scale=True, unit_divisor=1024,
                   desc=desc, disable=not progress, file=sys.stderr, leave=False)
        with bar, open(part, mode) as out:
            while True:
                chunk = resp.read1(_CHUNK)  # read1: what has arrived, so a stall loses nothing
                if not chunk:
                    break
                got += len(chunk)
                if got > size:  # more bytes than the manifest promises: not our file
                    raise _UrlFailed(f"server sent more than the expected {size} bytes")
                try:
                    out.write(chunk)
                except OSError as exc:  # disk full etc.: not the network's fault, do not retry
                    raise DownloadError(f"cannot write {part}: {exc}") from None
                bar.update(len(chunk))
                if deadline is not None:
                    out.flush()
                    deadline.check(part, size)
            out.flush()
            os.fsync(out.fileno())
    except (TimeoutError, socket.timeout):
        raise _Retryable(f"stalled: no data for {timeout_s:g} s after {got} of {size} bytes (timeout)") from None
    except (ConnectionError, http.client.HTTPException, OSError) as exc:
        raise _Retryable(f"transfer interrupted after {got} of {size} bytes: {exc!r}") from None
    return got


def download_verified(urls: Sequence[str], dest: Path, sha256: str, size: int, *,
                      policy: RetryPolicy = RetryPolicy(), force: bool = False, progress: bool = True,
                      log: Log = _stderr) -> Path:
    """Make ``dest`` a verified copy of the file (sha256, size), fetching from ``urls`` in order.

    Safe to call concurrently for the same ``dest``: the first caller downloads, the others wait
    on the lock and then find the verified file.
    """
    dest = Path(dest)
    ensure_writable_dir(dest.parent)
    part = dest.with_name(dest.name + ".part")
    deadline = _Deadline(effective_deadline_s(policy), dest)
    with file_lock(dest.with_name(dest.name + ".lock"), log):
        if dest.exists() and not force:
            if dest.stat().st_size == size and sha256_file(dest) == sha256:
                return dest
            log(f"cached {dest} does not match the manifest; downloading it again")
        if force:
            part.unlink(missing_ok=True)
        if not urls:
            raise DownloadError(f"no usable URL for {dest.name}: set {BASE_URL_VAR} or pass --url")
        import urllib.request

        opener = urllib.request.build_opener()  # reads *_proxy variables now, not at import
        failures: List[str] = []
        checksum_failed = False
        for url in urls:
            try:
                _download_one(opener, url, part, size, sha256, policy, dest.name, progress, log, deadline)
            except _UrlFailed as exc:
                failures.append(f"{url}: {exc}")
                checksum_failed = checksum_failed or isinstance(exc.__cause__, ChecksumError)
                continue
            os.replace(part, dest)  # atomic: readers see no file or the whole verified file
            _fsync_dir(dest.parent)
            return dest
        kind = ChecksumError if checksum_failed else DownloadError
        raise kind(f"could not download {dest.name}; {dest} was not written:\n  " + "\n  ".join(failures))


def _download_one(opener, url: str, part: Path, size: int, sha256: str, policy: RetryPolicy,
                  desc: str, progress: bool, log: Log, deadline: Optional[_Deadline] = None) -> None:
    """Make ``part`` hold ``size`` bytes from ``url`` with the right hash, or delete it and raise."""
    if part.exists() and part.stat().st_size > size:
        part.unlink()
    resumed = part.exists() and part.stat().st_size > 0
    _transfer(opener, url, part, size, policy, desc, progress, log, deadline)
    actual = sha256_file(part)
    if actual != sha256 and resumed:
        # The old .part may come from another version of the file: one clean try from zero.
        log(f"{url}: resumed file does not match the manifest; downloading it from the start")
        part.unlink()
        _transfer(opener, url, part, size, policy, desc, progress, log, deadline)
        actual = sha256_file(part)
    if actual != sha256:
        part.unlink(missing_ok=True)
        err = ChecksumError(f"sha256 mismatch: expected {sha256}, got {actual}; the temporary file was deleted")
        raise _UrlFailed(str(err)) from err


def _transfer(opener, url: str, part: Path, size: int, policy: RetryPolicy, desc: str, progress: bool,
              log: Log, deadline: Optional[_Deadline] = None) -> None:
    """Fetch with retries and exponential backoff, resuming the .part after each failure."""
    attempts = policy.retries + 1
    for attempt in range(attempts):
        try:
            if not (part.exists() and part.stat().st_size == size):
                _fetch_once(opener, url, part, size, policy.timeout_s, desc, progress, deadline)
            return
        except _UrlFailed:
            part.unlink(missing_ok=True)
            raise
        except _Retryable as exc:
            if attempt + 1 == attempts:
                raise _UrlFailed(f"{exc} (gave up after {attempts} attempt(s))") from None
            wait = policy.backoff_s * (2 ** attempt)
            have = part.stat().st_size if part.exists() else 0
            if deadline is not None:
                wait = max(0.0, min(wait, deadline.left()))
            log(f"{url}: {exc}; retry {attempt + 1}/{policy.retries} in {wait:g} s (resuming from byte {have})")
            time.sleep(wait)


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
