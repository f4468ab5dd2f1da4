"""Checkpoints from a Hugging Face Hub: `hf://OWNER/REPO/FILE@REVISION` sources (checkpoints/hub.py).

A real HTTP server on 127.0.0.1 serves the hub's file-resolve route
``/{owner}/{repo}/resolve/{revision}/{file}`` (HEAD and GET, with the headers huggingface_hub reads:
ETag, X-Repo-Commit, Content-Length); `opa checkpoints ...` runs in a subprocess with HF_ENDPOINT
pointing at it and its own HF_HOME, so huggingface_hub's own download, cache and offline mode are
what is tested, with our sha256 check on top.
"""
from __future__ import annotations

import hashlib
import http.server
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from checkpoints.manifest import ManifestError, read_manifest
from checkpoints.resolution import DEFAULT_MANIFEST

REPO = "opa-lab/opa-checkpoints"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
WEIGHTS = (DEFAULT_MANIFEST.parent / "opa_3d.pt").read_bytes()


class HubHandler(http.server.BaseHTTPRequestHandler):
    files: dict = {}  # "/owner/repo/resolve/revision/file" -> bytes
    requests: list = []

    def _route(self):
        path = self.path.split("?")[0]
        self.requests.append((self.command, path))
        return self.files.get(path)

    def _headers(self, data: bytes):
        self.send_response(200)
        self.send_header("ETag", f'"{hashlib.sha256(data).hexdigest()}"')
        self.send_header("X-Repo-Commit", COMMIT)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()

    def _missing(self):
        self.send_response(404)
        self.send_header("X-Error-Code", "EntryNotFound")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def do_HEAD(self):
        data = self._route()
        self._missing() if data is None else self._headers(data)

    def do_GET(self):
        data = self._route()
        if data is None:
            return self._missing()
        self._headers(data)
        self.wfile.write(data)

    def log_message(self, *args):
        pass


@pytest.fixture
def hub():
    """The loopback hub: `opa_3d.pt` at revision main of REPO, a corrupted copy (one flipped byte,
    same size) at revision `corrupt`."""
    bad = bytearray(WEIGHTS)
    bad[len(bad) // 2] ^= 0xFF
    HubHandler.files = {f"/{REPO}/resolve/main/opa_3d.pt": WEIGHTS, f"/{REPO}/resolve/corrupt/opa_3d.pt": bytes(bad)}
    HubHandler.requests = []
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), HubHandler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    srv.endpoint = f"http://127.0.0.1:{srv.server_port}"
    yield srv
    srv.shutdown()
    srv.server_close()


def _manifest(tmp: Path, urls) -> Path:
    """The real opa_3d entry (sha256 and all) with other sources, in a folder without the weights
    (so nothing counts as shipped and the file must come from a source)."""
    entry = read_manifest(DEFAULT_MANIFEST).get("opa_3d").to_dict()
    entry["urls"] = list(urls)
    d = tmp / "manifest"
    d.mkdir(exist_ok=True)
    (d / "manifest.json").write_text(json.dumps({"format": 1, "checkpoints": [entry]}))
    return d / "manifest.json"


def _opa(args, env):
    return subprocess.run([sys.executable, "-m", "opa.cli", *args], env=env, capture_output=True, text=True, timeout=300)


def _env(tmp: Path, endpoint: str, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "OPA_OFFLINE", "OPA_CACHE"))}
    env.update(HF_ENDPOINT=endpoint, HF_HOME=str(tmp / "hf"), HF_HUB_DISABLE_TELEMETRY="1", OMP_NUM_THREADS="1", **extra)
    return env


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _hf_copies(tmp: Path):
    return sorted((tmp / "hf" / "hub").glob("models--opa-lab--opa-checkpoints/snapshots/*/opa_3d.pt"))


def test_download_from_the_hub_then_offline(hub, tmp_path):
    sha = read_manifest(DEFAULT_MANIFEST).get("opa_3d").sha256
    m = _manifest(tmp_path, [f"hf://{REPO}/opa_3d.pt@main"])
    cache = tmp_path / "cache"
    env = _env(tmp_path, hub.endpoint)
    r = _opa(["checkpoints", "download", "opa_3d", "--manifest", str(m), "--cache", str(cache)], env)
    assert r.returncode == 0, r.stderr
    ours = cache / "checkpoints" / "opa_3d.pt"
    assert r.stdout.strip().splitlines()[-1] == str(ours)
    assert _sha(ours) == sha
    (hf,) = _hf_copies(tmp_path)
    assert hf.parent.name == COMMIT and _sha(hf) == sha  # huggingface_hub's own cache layout
    assert ("HEAD", f"/{REPO}/resolve/main/opa_3d.pt") in HubHandler.requests
    assert ("GET", f"/{REPO}/resolve/main/opa_3d.pt") in HubHandler.requests

    # the hub goes away; HF_HUB_OFFLINE=1 still loads: from our cache, and with our cache emptied, from the HF cache
    hub.shutdown()
    hub.server_close()
    off = _env(tmp_path, hub.endpoint, HF_HUB_OFFLINE="1")
    load = ("import sys, checkpoints; from checkpoints.resolution import Registry; "
            "reg = Registry(manifest_path=sys.argv[1], cache_dir=sys.argv[2]); "
            "p = checkpoints.load('opa_3d', reg); print(type(p).__name__, reg.path('opa_3d'))")
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", load, str(m), str(cache)], env=off, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert r.stdout.split() == ["OPAPolicy", str(ours)]
        ours.unlink()  # second round: only the HF cache is left
    r = _opa(["checkpoints", "path", "opa_3d", "--manifest", str(m), "--cache", str(cache), "--offline"], off)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(ours) and _sha(ours) == sha  # verified again and copied back


def test_corrupted_file_on_the_hub_is_refused_and_nothing_is_cached(hub, tmp_path):
    m = _manifest(tmp_path, [f"hf://{REPO}/opa_3d.pt@corrupt"])
    cache = tmp_path / "cache"
    r = _opa(["checkpoints", "download", "opa_3d", "--manifest", str(m), "--cache", str(cache)], _env(tmp_path, hub.endpoint))
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "does not match the manifest (sha256" in r.stderr and "nothing cached" in r.stderr
    assert ("GET", f"/{REPO}/resolve/corrupt/opa_3d.pt") in HubHandler.requests
    assert not (cache / "checkpoints" / "opa_3d.pt").exists()
    assert _hf_copies(tmp_path) == []  # the rejected file was taken out of the HF cache too
    assert not [p for p in (tmp_path / "hf" / "hub").rglob("*") if p.is_file() and p.parent.name == "blobs"]


def test_offline_with_a_cold_hf_cache_says_so(hub, tmp_path):
    m = _manifest(tmp_path, [f"hf://{REPO}/opa_3d.pt@main"])
    r = _opa(["checkpoints", "path", "opa_3d", "--manifest", str(m), "--cache", str(tmp_path / "c")],
             _env(tmp_path, hub.endpoint, HF_HUB_OFFLINE="1"))
    assert r.returncode != 0
    assert "offline" in r.stderr and "not in the HF cache" in r.stderr
    assert HubHandler.requests == []  # offline means no request at all


def test_hub_source_falls_back_to_a_plain_url(hub, tmp_path):
    """Sources are tried in order: a missing hub file, then a plain URL (same sha256 check)."""
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "opa_3d.pt").write_bytes(WEIGHTS)
    m = _manifest(tmp_path, [f"hf://{REPO}/missing.pt@main", (plain / "opa_3d.pt").as_uri()])
    r = _opa(["checkpoints", "download", "opa_3d", "--manifest", str(m), "--cache", str(tmp_path / "c")],
             _env(tmp_path, hub.endpoint))
    assert r.returncode == 0, r.stderr
    assert "missing.pt@main" in r.stderr  # the hub failure is reported
    assert _sha(tmp_path / "c" / "checkpoints" / "opa_3d.pt") == read_manifest(DEFAULT_MANIFEST).get("opa_3d").sha256


def test_export_folder_round_trips_through_the_hub(hub, tmp_path):
    """`opa checkpoints export DIR --repo`: weights + manifest entries + card; serve the folder as the
    hub repo and download from its own manifest."""
    out = tmp_path / "export"
    env = _env(tmp_path, hub.endpoint)
    r = _opa(["checkpoints", "export", str(out), "--name", "opa_3d", "--repo", REPO], env)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "manifest.json", "opa_3d.pt", "opa_3d.train.json"]
    card = (out / "README.md").read_text()
    assert card.startswith("---\nlicense: mit\n") and "## Intended use" in card and "## Limits" in card
    (e,) = read_manifest(out / "manifest.json").entries
    assert e.urls[0] == f"hf://{REPO}/opa_3d.pt@main" and e.sha256 == read_manifest(DEFAULT_MANIFEST).get("opa_3d").sha256
    for f in out.iterdir():  # "upload": the hub now serves the exported folder
        HubHandler.files[f"/{REPO}/resolve/main/{f.name}"] = f.read_bytes()
    m = _manifest(tmp_path, e.urls)
    r = _opa(["checkpoints", "download", "opa_3d", "--manifest", str(m), "--cache", str(tmp_path / "c")], env)
    assert r.returncode == 0, r.stderr
    r = _opa(["checkpoints", "export", str(out)], env)
    assert r.returncode == 2 and "not empty" in r.stderr


def test_info_prints_the_model_card_and_the_entry(tmp_path):
    r = _opa(["checkpoints", "info", "opa_3d"], dict(os.environ))
    assert r.returncode == 0, r.stderr
    e = read_manifest(DEFAULT_MANIFEST).get("opa_3d")
    assert e.sha256 in r.stdout
    for section in ("## Training data and configuration", "## Metrics", "## Intended use", "## Limits", "## Licence"):
        assert section in r.stdout
    assert json.dumps(e.metrics, indent=2) in r.stdout
    r = _opa(["checkpoints", "info", "nope"], dict(os.environ))
    assert r.returncode == 2 and "known checkpoints: opa_2d, opa_3d" in r.stderr


@pytest.mark.parametrize("url, message", [
    ("hf://opa-lab/opa-checkpoints/opa_3d.pt", "has no @REVISION"),
    ("hf://opa-lab/opa_3d.pt@main", "must name an owner, a repo, a file and a revision"),
    ("hf://opa-lab/repo/../x.pt@main", "OWNER, REPO and each FILE path part"),
    ("ftp://example.org/x.pt", "neither an http(s)/file URL"),
])
def test_bad_sources_name_the_field_and_the_form(tmp_path, url, message):
    m = _manifest(tmp_path, [url])
    with pytest.raises(ManifestError, match=r"field 'urls'.*" + message.replace("(", r"\(").replace(")", r"\)")):
        read_manifest(m)
