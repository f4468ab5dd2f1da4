"""`opa checkpoints ...` end to end, through opa.cli.main, with file:// URLs (no network)."""
from __future__ import annotations

import hashlib
import json
import random
from pathlib import Path

import pytest

from opa.cli import main

PAYLOAD = random.Random(11).randbytes(50_000)
SHA = hashlib.sha256(PAYLOAD).hexdigest()


def _entry(name, file, sha=SHA, size=len(PAYLOAD), urls=("${OPA_CHECKPOINT_BASE_URL}/x.pt",)):
    return {"name": name, "file": file, "sha256": sha, "size": size, "urls": list(urls),
            "trained_on": {"config": "cfg.yaml", "data_seed": 1}, "metrics": {"success": 0.875, "steps": 300},
            "licence": "MIT"}


@pytest.fixture
def repo(tmp_path, monkeypatch):
    monkeypatch.delenv("OPA_CHECKPOINT_BASE_URL", raising=False)
    monkeypatch.delenv("OPA_OFFLINE", raising=False)
    r = tmp_path / "repo"
    r.mkdir()
    (r / "shipped.pt").write_bytes(PAYLOAD)
    (tmp_path / "mirror.pt").write_bytes(PAYLOAD)
    (tmp_path / "bad.pt").write_bytes(PAYLOAD[::-1])
    entries = [_entry("alpha", "shipped.pt"), _entry("beta", "beta.pt")]
    (r / "manifest.json").write_text(json.dumps({"format": 1, "checkpoints": entries}))
    return tmp_path


def opa(repo: Path, *argv: str) -> int:
    return main(["checkpoints", *argv, "--manifest", str(repo / "repo" / "manifest.json"),
                 "--cache", str(repo / "cache")])


def test_list_download_verify_path(repo, capsys):
    assert opa(repo, "list") == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["NAME", "SIZE", "LOCAL", "METRICS"]
    assert out[1].split() == ["alpha", "48.8", "KiB", "shipped", "success=0.875", "steps=300"]
    assert out[2].split()[:4] == ["beta", "48.8", "KiB", "not"]

    # no host configured: honest error naming the variable
    assert opa(repo, "download", "beta") == 2
    assert "OPA_CHECKPOINT_BASE_URL" in capsys.readouterr().err

    assert opa(repo, "download", "beta", "--url", (repo / "bad.pt").as_uri(), "--retries", "0") == 1
    err = capsys.readouterr().err
    assert f"expected {SHA}" in err and not (repo / "cache" / "checkpoints" / "beta.pt").exists()

    assert opa(repo, "download", "beta", "--url", (repo / "mirror.pt").as_uri()) == 0
    cached = repo / "cache" / "checkpoints" / "beta.pt"
    assert capsys.readouterr().out.strip() == str(cached)
    assert opa(repo, "list") == 0
    assert capsys.readouterr().out.splitlines()[2].split()[3] == "cached"

    assert opa(repo, "download", "alpha") == 0  # shipped: nothing to do, no URL needed
    assert "ships with the repo" in capsys.readouterr().out

    assert opa(repo, "verify") == 0
    out = capsys.readouterr().out
    assert "alpha  shipped  OK" in out and "beta  cached  OK" in out

    assert opa(repo, "path", "alpha", "--offline") == 0
    assert capsys.readouterr().out.strip() == str(repo / "repo" / "shipped.pt")

    cached.write_bytes(PAYLOAD[:-1] + b"!")  # silent corruption of the cache
    assert opa(repo, "verify", "beta") == 1
    assert "beta  cached  MISMATCH" in capsys.readouterr().out
    assert opa(repo, "path", "beta", "--offline") == 2  # a bad copy is never handed out
    assert "has no verified local copy" in capsys.readouterr().err


def test_unknown_name_exits_2_and_lists_known(repo, capsys):
    assert opa(repo, "path", "gamma") == 2
    assert "known checkpoints: alpha, beta" in capsys.readouterr().err


def test_register_then_list(repo, capsys, tmp_path):
    (repo / "repo" / "new.pt").write_bytes(b"weights")
    meta = tmp_path / "new.train.json"
    meta.write_text(json.dumps({"config": {"lr": 1e-3}, "data_seed": 5, "metrics": {"val_loss": 0.25}}))
    manifest = repo / "repo" / "manifest.json"
    assert main(["checkpoints", "register", str(repo / "repo" / "new.pt"), "--name", "new",
                 "--meta", str(meta), "--manifest", str(manifest)]) == 0
    assert hashlib.sha256(b"weights").hexdigest() in capsys.readouterr().out
    assert opa(repo, "list") == 0
    rows = {r.split()[0]: r for r in capsys.readouterr().out.splitlines()[1:]}
    assert set(rows) == {"alpha", "beta", "new"} and "shipped" in rows["new"] and "val_loss=0.25" in rows["new"]


def test_resolve_accepts_names_and_files(repo, tmp_path):
    from checkpoints import Registry, resolve

    reg = Registry(manifest_path=repo / "repo" / "manifest.json", cache_dir=repo / "cache")
    assert resolve("alpha", reg) == repo / "repo" / "shipped.pt"
    own = tmp_path / "my_run.pt"
    own.write_bytes(b"x")
    assert resolve(str(own), reg) == own
    with pytest.raises(ValueError, match="known checkpoints: alpha, beta"):
        resolve(str(tmp_path / "nope.pt"), reg)
