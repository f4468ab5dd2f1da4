"""Checkpoint registry against a real HTTP server on 127.0.0.1 that misbehaves on request.

The server's first path component picks a behaviour (good, corrupt, truncate_once, drop_once,
404, stall, no_range, gate); everything stays on the loopback interface.
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from checkpoints import CacheNotWritable, ChecksumError, DownloadError, ManifestError, Registry, RetryPolicy
from checkpoints.manifest import REQUIRED_FIELDS, read_manifest
from checkpoints.entry_from_training import register
from opa.cli import main

REPO = Path(__file__).resolve().parents[1]
PAYLOAD = random.Random(7).randbytes(200_000)
SHA = hashlib.sha256(PAYLOAD).hexdigest()
FAST = RetryPolicy(timeout_s=5.0, retries=2, backoff_s=0.01)
PROXY_VARS = ("http_proxy", "https_proxy", "ftp_proxy", "all_proxy", "no_proxy")


class _Handler(BaseHTTPRequestHandler):
    server_version = "opa-test"

    def log_message(self, *args):  # keep pytest output clean
        pass

    def do_GET(self):
        srv = self.server
        path = self.path
        if path.startswith("http://"):  # we are being used as a forward proxy
            srv.proxied.append(path)
            path = "/good/" + path.rsplit("/", 1)[-1]
        rng = self.headers.get("Range")
        with srv.lock:
            srv.requests.append((path, rng))
            srv.hits[path] += 1
            nth = srv.hits[path]
        mode = path.split("/")[1]
        if mode == "404":
            return self.send_error(404, "Not Found")
        body = PAYLOAD
        if mode == "corrupt":
            body = bytearray(PAYLOAD)
            body[len(body) // 2] ^= 0xFF
            body = bytes(body)
        start = 0
        if rng and mode != "no_range":
            start = int(rng.split("=")[1].split("-")[0])
        if start:
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(body) - start))
        self.end_headers()
        chunk = body[start:]
        if mode == "truncate_once" and nth == 1:
            self.wfile.write(chunk[: len(chunk) // 2])  # then a clean close: the client sees EOF early
            return
        if mode == "drop_once" and nth == 1:
            self.wfile.write(chunk[: len(chunk) // 3])
            self.wfile.flush()
            # SO_LINGER 0 turns close() into a TCP reset: a dropped connection, not a clean EOF
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.connection.close()
            return
        if mode == "stall":
            self.wfile.write(chunk[:1024])
            self.wfile.flush()
            srv.release.wait(10)
            return
        if mode == "gate":  # half the body, then wait until the test opens the gate
            self.wfile.write(chunk[: len(chunk) // 2])
            self.wfile.flush()
            srv.gate_reached.set()
            srv.gate.wait(30)
            self.wfile.write(chunk[len(chunk) // 2:])
            return
        self.wfile.write(chunk)

    def finish(self):
        try:
            super().finish()
        except OSError:
            pass  # the drop_once socket is already closed


@pytest.fixture(scope="module")
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.lock = threading.Lock()
    srv.release, srv.gate, srv.gate_reached = threading.Event(), threading.Event(), threading.Event()
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv
    srv.release.set()
    srv.gate.set()
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def http(server, monkeypatch):
    """Fresh request log; no proxy variables, so 127.0.0.1 is reached directly."""
    for v in PROXY_VARS:
        monkeypatch.delenv(v, raising=False)
        monkeypatch.delenv(v.upper(), raising=False)
    server.requests, server.hits, server.proxied = [], Counter(), []
    server.gate.clear()
    server.gate_reached.clear()
    return server


def base_url(srv) -> str:
    return f"http://127.0.0.1:{srv.server_address[1]}"


def make_manifest(root: Path, urls, name="tiny", file="tiny.pt", sha=SHA, size=len(PAYLOAD)) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    entry = {"name": name, "file": file, "sha256": sha, "size": size, "urls": list(urls),
             "trained_on": {"config": {"epochs": 1}, "data_seed": 0}, "metrics": {"loss": 0.5},
             "licence": "MIT"}
    m = root / "manifest.json"
    m.write_text(json.dumps({"format": 1, "checkpoints": [entry]}))
    return m


def make_registry(tmp_path: Path, srv, mode: str, **kw) -> Registry:
    # The manifest uses the ${OPA_CHECKPOINT_BASE_URL} template, as the shipped one does.
    m = make_manifest(tmp_path / "repo", ["${OPA_CHECKPOINT_BASE_URL}/" + mode + "/tiny.pt"], **kw)
    return Registry(manifest_path=m, cache_dir=tmp_path / "cache", log=lambda s: None,
                    environ={"OPA_CHECKPOINT_BASE_URL": base_url(srv)})


def cache_files(reg: Registry):
    return sorted(p.name for p in reg.cache_dir.iterdir() if not p.name.endswith(".lock"))


def test_good_download(tmp_path, http):
    reg = make_registry(tmp_path, http, "good")
    p = reg.path("tiny", policy=FAST, progress=False)
    assert p == reg.cache_dir / "tiny.pt"
    assert p.read_bytes() == PAYLOAD
    assert cache_files(reg) == ["tiny.pt"]  # no .part left behind
    # A second call is served from the cache without touching the network.
    assert reg.path("tiny", policy=FAST, progress=False) == p
    assert len(http.requests) == 1


def test_corrupted_file_is_refused_and_nothing_cached(tmp_path, http):
    reg = make_registry(tmp_path, http, "corrupt")
    with pytest.raises(ChecksumError) as ei:
        reg.path("tiny", policy=FAST, progress=False)
    msg = str(ei.value)
    bad = bytearray(PAYLOAD)
    bad[len(bad) // 2] ^= 0xFF
    assert f"expected {SHA}" in msg and f"got {hashlib.sha256(bad).hexdigest()}" in msg
    assert cache_files(reg) == []


def test_truncated_transfer_resumes_with_range(tmp_path, http):
    reg = make_registry(tmp_path, http, "truncate_once")
    p = reg.path("tiny", policy=FAST, progress=False)
    assert p.read_bytes() == PAYLOAD
    half = len(PAYLOAD) // 2
    assert [r for _, r in http.requests] == [None, f"bytes={half}-"]


def test_404_is_reported_without_retries(tmp_path, http):
    reg = make_registry(tmp_path, http, "404")
    with pytest.raises(DownloadError) as ei:
        reg.path("tiny", policy=FAST, progress=False)
    assert "HTTP 404" in str(ei.value) and "/404/tiny.pt" in str(ei.value)
    assert len(http.requests) == 1
    assert cache_files(reg) == []


def test_stalling_server_times_out_with_clear_error(tmp_path, http):
    reg = make_registry(tmp_path, http, "stall")
    with pytest.raises(DownloadError) as ei:
        reg.path("tiny", policy=RetryPolicy(timeout_s=0.3, retries=1, backoff_s=0.01), progress=False)
    msg = str(ei.value)
    assert "timeout" in msg and "stalled" in msg and "2 attempt" in msg
    assert not (reg.cache_dir / "tiny.pt").exists()
    assert len(http.requests) == 2  # the retry resumed from the 1024 bytes it had
    assert http.requests[1][1] == "bytes=1024-"


def test_interrupted_download_then_retry_succeeds(tmp_path, http):
    reg = make_registry(tmp_path, http, "truncate_once")
    once = RetryPolicy(timeout_s=5.0, retries=0, backoff_s=0.01)
    with pytest.raises(DownloadError, match="connection closed after 100000 of 200000 bytes"):
        reg.path("tiny", policy=once, progress=False)
    assert not (reg.cache_dir / "tiny.pt").exists()
    assert (reg.cache_dir / "tiny.pt.part").stat().st_size == len(PAYLOAD) // 2
    p = reg.path("tiny", policy=once, progress=False)  # the user runs it again
    assert p.read_bytes() == PAYLOAD
    assert http.requests[-1][1] == f"bytes={len(PAYLOAD) // 2}-"
    assert cache_files(reg) == ["tiny.pt"]


def test_dropped_connection_is_retried(tmp_path, http):
    reg = make_registry(tmp_path, http, "drop_once")
    p = reg.path("tiny", policy=FAST, progress=False)
    assert p.read_bytes() == PAYLOAD
    assert len(http.requests) == 2


def test_server_that_ignores_range_restarts_cleanly(tmp_path, http):
    reg = make_registry(tmp_path, http, "no_range")
    reg.cache_dir.mkdir(parents=True)
    (reg.cache_dir / "tiny.pt.part").write_bytes(PAYLOAD[:5000])  # left by an earlier run
    p = reg.path("tiny", policy=FAST, progress=False)
    assert p.read_bytes() == PAYLOAD
    assert http.requests[0][1] == "bytes=5000-"


def test_stale_partial_from_another_version_is_replaced(tmp_path, http):
    reg = make_registry(tmp_path, http, "good")
    reg.cache_dir.mkdir(parents=True)
    (reg.cache_dir / "tiny.pt.part").write_bytes(b"\0" * 5000)  # a prefix of some other file
    assert reg.path("tiny", policy=FAST, progress=False).read_bytes() == PAYLOAD
    assert [r for _, r in http.requests] == ["bytes=5000-", None]
    assert cache_files(reg) == ["tiny.pt"]


def test_wrong_size_is_refused_before_downloading(tmp_path, http):
    reg = make_registry(tmp_path, http, "good", size=len(PAYLOAD) + 1)
    with pytest.raises(DownloadError, match=f"server offers {len(PAYLOAD)} bytes, the manifest expects {len(PAYLOAD) + 1}"):
        reg.path("tiny", policy=FAST, progress=False)
    assert len(http.requests) == 1 and cache_files(reg) == []


def test_offline_use_of_shipped_checkpoint(tmp_path, http):
    reg = make_registry(tmp_path, http, "good")
    (reg.shipped_dir / "tiny.pt").write_bytes(PAYLOAD)
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    offline = Registry(manifest_path=reg.manifest_path, cache_dir=blocker / "cache", log=lambda s: None,
                       environ={"OPA_OFFLINE": "1"})  # no base URL, unusable cache, downloads off
    assert offline.path("tiny") == reg.shipped_dir / "tiny.pt"
    assert reg.path("tiny") == reg.shipped_dir / "tiny.pt"
    assert http.requests == []


def test_bad_shipped_copy_falls_back_to_download(tmp_path, http):
    reg = make_registry(tmp_path, http, "good")
    (reg.shipped_dir / "tiny.pt").write_text("version https://git-lfs.github.com/spec/v1\n")  # an LFS pointer
    assert reg.path("tiny", policy=FAST, progress=False) == reg.cache_dir / "tiny.pt"
    offline = Registry(manifest_path=reg.manifest_path, cache_dir=tmp_path / "empty", log=lambda s: None,
                       environ={"OPA_OFFLINE": "1"})
    with pytest.raises(FileNotFoundError, match="OPA_OFFLINE.*shipped copy .*tiny.pt does not match.*size 43, expected"):
        offline.path("tiny")
    no_host = Registry(manifest_path=reg.manifest_path, cache_dir=tmp_path / "empty", log=lambda s: None, environ={})
    with pytest.raises(ValueError, match="need OPA_CHECKPOINT_BASE_URL.*opa checkpoints register"):
        no_host.path("tiny")


def test_proxy_from_environment_is_used(tmp_path, http, monkeypatch):
    monkeypatch.setenv("http_proxy", base_url(http))  # the test server doubles as a forward proxy
    m = make_manifest(tmp_path / "repo", ["http://checkpoints.example.invalid/ckpt/tiny.pt"])
    reg = Registry(manifest_path=m, cache_dir=tmp_path / "cache", log=lambda s: None, environ={})
    assert reg.path("tiny", policy=FAST, progress=False).read_bytes() == PAYLOAD
    assert http.proxied == ["http://checkpoints.example.invalid/ckpt/tiny.pt"]


_CHILD = """
import sys
from checkpoints import Registry, RetryPolicy
reg = Registry(manifest_path=sys.argv[1], cache_dir=sys.argv[2], environ={"OPA_CHECKPOINT_BASE_URL": sys.argv[3]})
print(reg.path("tiny", policy=RetryPolicy(timeout_s=30, retries=0), progress=False))
"""


def test_concurrent_downloads_do_not_corrupt_the_cache(tmp_path, http):
    reg = make_registry(tmp_path, http, "gate")
    env = {k: v for k, v in os.environ.items() if k.lower() not in PROXY_VARS}
    env["PYTHONPATH"] = str(REPO)
    args = [sys.executable, "-c", _CHILD, str(reg.manifest_path), str(reg.cache_root), base_url(http)]
    procs = []

    def spawn(i):
        err = open(tmp_path / f"err{i}", "w+")
        procs.append((subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=err, text=True), err))

    spawn(0)
    assert http.gate_reached.wait(30), "first download never reached the server"
    spawn(1)
    spawn(2)
    # Both late-comers must be blocked on the lock while the first is mid-transfer.
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and not all(
            "waiting for another download" in (tmp_path / f"err{i}").read_text() for i in (1, 2)):
        time.sleep(0.05)
    assert (reg.cache_dir / "tiny.pt.part").exists() and not (reg.cache_dir / "tiny.pt").exists()
    http.gate.set()
    outs = []
    for p, err in procs:
        out, _ = p.communicate(timeout=60)
        err.seek(0)
        assert p.returncode == 0, err.read()
        outs.append(out.strip())
    assert all("waiting for another download" in (tmp_path / f"err{i}").read_text() for i in (1, 2))
    assert outs == [str(reg.cache_dir / "tiny.pt")] * 3
    assert (reg.cache_dir / "tiny.pt").read_bytes() == PAYLOAD
    assert len(http.requests) == 1  # the waiters found the verified file and did not download again
    assert cache_files(reg) == ["tiny.pt"]


def test_unwritable_cache_says_so(tmp_path, http):
    blocker = tmp_path / "file"
    blocker.write_text("")
    m = make_manifest(tmp_path / "repo", [base_url(http) + "/good/tiny.pt"])
    reg = Registry(manifest_path=m, cache_dir=blocker / "cache", log=lambda s: None)
    with pytest.raises(CacheNotWritable, match=r"cache directory .*file/cache/checkpoints is not writable.*OPA_CACHE"):
        reg.path("tiny", policy=FAST, progress=False)
    assert http.requests == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_readonly_cache_dir_says_so(tmp_path, http):
    ro = tmp_path / "ro"
    (ro / "checkpoints").mkdir(parents=True)
    (ro / "checkpoints").chmod(0o500)
    reg = make_registry(tmp_path, http, "good")
    reg = Registry(manifest_path=reg.manifest_path, cache_dir=ro, log=lambda s: None, environ=reg.environ)
    try:
        with pytest.raises(CacheNotWritable, match="not writable"):
            reg.path("tiny", policy=FAST, progress=False)
    finally:
        (ro / "checkpoints").chmod(0o700)


def test_unknown_name_lists_known_ones(tmp_path):
    m = make_manifest(tmp_path, ["http://127.0.0.1:9/x"], name="opa_2d")
    with pytest.raises(ValueError, match=r"unknown checkpoint 'opa_4d'.*known checkpoints: opa_2d"):
        Registry(manifest_path=m, cache_dir=tmp_path / "c").path("opa_4d")


@pytest.mark.parametrize("missing", REQUIRED_FIELDS)
def test_manifest_missing_field_is_named(tmp_path, missing):
    m = make_manifest(tmp_path, ["http://127.0.0.1:9/x"])
    raw = json.loads(m.read_text())
    del raw["checkpoints"][0][missing]
    m.write_text(json.dumps(raw))
    with pytest.raises(ManifestError) as ei:
        read_manifest(m)
    assert f"missing field(s) {missing}" in str(ei.value) and str(m) in str(ei.value)


def test_manifest_missing_trained_on_seed_is_named(tmp_path):
    m = make_manifest(tmp_path, ["http://127.0.0.1:9/x"])
    raw = json.loads(m.read_text())
    del raw["checkpoints"][0]["trained_on"]["data_seed"]
    m.write_text(json.dumps(raw))
    with pytest.raises(ManifestError, match="'trained_on' is missing data_seed"):
        read_manifest(m)


def test_register_writes_a_verifiable_entry(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    (repo / "w.pt").write_bytes(PAYLOAD)
    meta = tmp_path / "w.train.json"
    meta.write_text(json.dumps({"config": {"hidden": 64}, "seed": 3, "metrics": {"val_loss": 0.1},
                                "wall_time_s": 12.5}))
    manifest = repo / "manifest.json"
    register(repo / "w.pt", "w", meta, manifest)
    register(repo / "w.pt", "w", meta, manifest, licence="CC-BY-4.0")  # updating does not duplicate
    (e,) = read_manifest(manifest).entries
    assert (e.sha256, e.size, e.licence) == (SHA, len(PAYLOAD), "CC-BY-4.0")
    assert e.trained_on["data_seed"] == 3 and e.trained_on["wall_time_s"] == 12.5
    assert e.urls == ("${OPA_CHECKPOINT_BASE_URL}/w.pt",)
    assert Registry(manifest_path=manifest, cache_dir=tmp_path / "c").path("w") == repo / "w.pt"
    # as policies/opa/train.py writes it: the seed inside config, a per-epoch history among the metrics
    meta.write_text(json.dumps({"config": {"dim": 2, "data_seed": {"pretrain": 1}},
                                "metrics": {"test_loss": 0.2, "history": {"pretrain": [{"loss": 1}] * 50},
                                            "care_offset": [0.1, 0.2]}}))
    register(repo / "w.pt", "w", meta, manifest)
    (e,) = read_manifest(manifest).entries
    assert e.trained_on["data_seed"] == {"pretrain": 1}
    assert e.metrics == {"test_loss": 0.2, "care_offset": [0.1, 0.2]}
    # as policies.opa.train.write_train_record writes it: results as top-level keys, no `metrics`
    meta.write_text(json.dumps({"name": "w", "file": "w.pt", "config": {"lr": 0.002}, "data_seed": {"pos": 1},
                                "final_losses": {"pos_test_loss": 0.05}, "train_wall_time_s": 79.0,
                                "ignore_calibration": {"lambda_p": 0.35, "n_scenes": 48},
                                "learned_care_offset": [0.5, 0.5], "reproduce": ["opa train --dim 3"]}))
    assert main(["checkpoints", "register", str(repo / "w.pt"), "--meta", str(meta), "--manifest", str(manifest)]) == 0
    (e,) = read_manifest(manifest).entries  # --name defaults to the record's name
    assert e.metrics == {"pos_test_loss": 0.05, "train_wall_time_s": 79.0, "ignore_calibration.lambda_p": 0.35,
                         "ignore_calibration.n_scenes": 48, "learned_care_offset": [0.5, 0.5]}
    assert e.trained_on == {"config": {"lr": 0.002}, "data_seed": {"pos": 1}, "reproduce": ["opa train --dim 3"],
                            "train_meta": "w.train.json"}
    meta.write_text(json.dumps({"config": {}, "seed": 3}))
    with pytest.raises(ManifestError, match=r"w.train.json: missing key\(s\) metrics"):
        register(repo / "w.pt", "w", meta, manifest)


@pytest.mark.parametrize("kw, field", [({"timeout_s": 0}, "--timeout"), ({"retries": -1}, "--retries"),
                                       ({"backoff_s": -1.0}, "backoff_s")])
def test_bad_retry_policy_names_the_option(kw, field):
    with pytest.raises(ValueError, match=field):
        RetryPolicy(**kw)
