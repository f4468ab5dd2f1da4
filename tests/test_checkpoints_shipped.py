"""The repo's own manifest and the checkpoints shipped with it, used offline."""
from __future__ import annotations

import importlib.util

import pytest

import checkpoints
from checkpoints import DEFAULT_MANIFEST, Registry
from checkpoints.manifest import read_manifest

ENTRIES = read_manifest(DEFAULT_MANIFEST).entries  # a malformed shipped manifest fails collection


def _offline(tmp_path) -> Registry:
    # No base URL, an empty cache and downloads switched off: only shipped files can satisfy it.
    return Registry(cache_dir=tmp_path / "empty-cache", environ={"OPA_OFFLINE": "1"}, log=lambda s: None)


@pytest.mark.skipif(not ENTRIES, reason="no checkpoints registered in checkpoints/manifest.json yet")
@pytest.mark.parametrize("name", [e.name for e in ENTRIES])
def test_shipped_checkpoint_verifies_offline(name, tmp_path):
    reg = _offline(tmp_path)
    p = reg.path(name)
    assert p == reg.shipped_path(reg.entry(name))
    assert all(c.ok for c in reg.verify(name) if c.present)


@pytest.mark.skipif(not ENTRIES or importlib.util.find_spec("policies.opa.checkpoint_io") is None,
                    reason="needs registered checkpoints and policies.opa.checkpoint_io")
@pytest.mark.parametrize("name", [e.name for e in ENTRIES])
def test_load_builds_a_policy_offline(name, tmp_path):
    reg = _offline(tmp_path)
    policy = checkpoints.load(name, registry=reg)
    assert policy.checkpoint_info["path"] == str(reg.shipped_path(reg.entry(name)))
