"""Reliability (issue 12): interrupts, concurrent runs, resume by content, checks before work.

One test (or parametrised group) per numbered finding of the issue; each runs the real command,
file or subprocess, bounded in time. Perception's implausible-geometry cases (finding 2) are in
tests/test_perception_plausibility.py.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from opa.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
TASK = "OPA-CanInspection-v1"
SHIPPED_H5 = ROOT / "opa_tasks" / "data" / f"{TASK}.h5"


# --- 5: strict booleans in a preference ------------------------------------------------------
@pytest.mark.parametrize("value", ["false", "true", 0, 1, None, [False]])
def test_5_care_orientation_must_be_a_real_boolean(value):
    from opa_tasks.preference import Preference

    base = Preference("inspector", 0.2)
    with pytest.raises(ValueError, match="care_orientation.*boolean"):
        Preference.from_dict({"care_orientation": value}, base)
    assert Preference.from_dict({"care_orientation": False}, base).care_orientation is False
    assert Preference.from_json('{"care_orientation": false}', base).care_orientation is False


def test_5_cli_refuses_the_string_false(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["eval", "adaptation", "--methods", "online_star", "--budgets", "0.05", "--scenes", "0", "--trials", "1",
               "--steps", "5", "--no-progress", "--json", str(out), "--preference", '{"care_orientation": "false"}'])
    assert rc == 2 and "care_orientation" in capsys.readouterr().err
    assert not out.exists()


# --- 6: output paths checked before any work, naming the user's path -------------------------
def _bad_outputs(tmp_path):
    a_dir = tmp_path / "adir"
    a_dir.mkdir()
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    return {"a directory": (a_dir, "is a directory"), "under a file": (a_file / "r.json", "is a file")}


@pytest.mark.parametrize("case", ["a directory", "under a file"])
@pytest.mark.parametrize("argv", [
    ["eval", "synthetic", "--n", "1", "--no-progress", "--json", "{}"],
    ["eval", "perception", "--n", "1", "--no-occlusion", "--no-icp", "--width", "160", "--height", "120", "--json", "{}"],
    ["demo", "--no-perception", "--no-video", "--new-scenes", "1", "--out", "{tmp}/demo", "--json", "{}"],
    ["eval", "adaptation", "--methods", "online_star", "--budgets", "0.05", "--scenes", "0", "--trials", "1",
     "--steps", "5", "--no-progress", "--json", "{tmp}/r.json", "--markdown", "{}"],
    ["eval", "adaptation", "--methods", "online_star", "--budgets", "0.05", "--scenes", "0", "--trials", "1",
     "--steps", "5", "--no-progress", "--json", "{}"],
], ids=["eval-synthetic", "eval-perception", "demo", "eval-adaptation-markdown", "eval-adaptation-json"])
def test_6_output_path_checked_before_any_work(argv, case, tmp_path, capsys):
    path, message = _bad_outputs(tmp_path)[case]
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{}", str(path)) for a in argv]
    t0 = time.perf_counter()
    rc = main(argv)
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    assert message in cap.err and str(path) in cap.err and ".tmp" not in cap.err
    assert time.perf_counter() - t0 < 10.0  # refused up front, not after the work
    assert "running" not in cap.out and "built" not in cap.out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]  # nothing written


def test_6_plots_under_a_file_refused_before_work(tmp_path, capsys):
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    rc = main(["eval", "adaptation", "--methods", "online_star", "--budgets", "0.05", "--scenes", "0", "--trials", "1",
               "--no-progress", "--json", str(tmp_path / "r.json"), "--plots", str(a_file / "plots")])
    cap = capsys.readouterr()
    assert rc == 2 and "--plots" in cap.err and str(a_file) in cap.err
    assert not (tmp_path / "r.json").exists()


def test_6_write_json_names_the_users_path(tmp_path):
    from opa.commands import write_json

    (tmp_path / "adir").mkdir()
    with pytest.raises(ValueError, match=r"--json .*adir: is a directory"):
        write_json(tmp_path / "adir", {"a": 1})
    write_json(tmp_path / "new" / "deeper" / "ok.json", {"a": 1})  # a missing parent is created
    assert json.loads((tmp_path / "new" / "deeper" / "ok.json").read_text()) == {"a": 1}


# --- 7: options before the default sub-command are not ignored -------------------------------
@pytest.mark.parametrize("argv", [
    ["viz", "--checkpoint", "X.pt", "--out", "Y", "policy"],
    ["viz", "policy", "--checkpoint", "X.pt", "--out", "Y"],
    ["viz", "--checkpoint", "X.pt", "--out", "Y"],
])
def test_7_viz_options_before_the_subcommand_are_used(argv):
    args = build_parser().parse_args(argv)
    assert args.checkpoint == "X.pt" and str(args.out) == "Y"
    assert build_parser().parse_args(["viz", "policy"]).checkpoint == "opa_2d"  # defaults still apply


def test_7_viz_runs_with_the_given_checkpoint(tmp_path, capsys):
    missing = tmp_path / "nope.pt"
    rc = main(["viz", "--checkpoint", str(missing), "--out", str(tmp_path / "viz"), "policy"])
    assert rc == 2 and "nope.pt" in capsys.readouterr().err
    assert not (tmp_path / "viz").exists()


# --- 8: bounds before work ---------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["eval", "adaptation", "--steps", "100000"], "--steps must be in [3, 500]"),
    (["eval", "adaptation", "--seed", "-1"], "--seed must be in"),
    (["eval", "adaptation", "--preference", '{"distance": 5.0}'], "'distance' must be in [0, 2.0]"),
    (["eval", "synthetic", "--n", "0"], "--n must be in"),
    (["eval", "synthetic", "--seed", "-1"], "--seed must be in"),
    (["data", "generate", "--n", "0"], "--n must be in"),
    (["eval", "perception", "--width", "100000"], "--width must be in [16, 4096]"),
    (["eval", "perception", "--n", "0"], "--n must be in"),
    (["dataset", "record", "--task", TASK, "--n", "0"], "--n must be in"),
    (["dataset", "record", "--task", TASK, "--n", "1", "--seed", "-1"], "--seed must be in"),
    (["demo", "--new-scenes", "100000"], "--new-scenes must be in"),
])
def test_8_bounds_are_checked_before_any_work(argv, message, tmp_path, capsys):
    out = tmp_path / "o"
    if argv[0] == "eval" and argv[1] == "adaptation":
        argv = argv + ["--methods", "online_star", "--budgets", "0.05", "--scenes", "1", "--trials", "1",
                       "--no-progress", "--json", str(out / "r.json")]
    elif argv[0] == "dataset":
        argv = argv + ["--out", str(out / "d.h5")]
    elif argv[0] == "data":
        argv = argv + ["--out", str(out)]
    elif argv[0] == "demo":
        argv = argv + ["--out", str(out), "--no-video", "--no-perception"]
    t0 = time.perf_counter()
    rc = main(argv)
    cap = capsys.readouterr()
    assert rc == 2 and message in cap.err, cap.err
    assert "running" not in cap.out and time.perf_counter() - t0 < 10.0
    assert not out.exists()


# --- 12: a sidecar json listing fewer episodes than the h5 ------------------------------------
def test_12_sidecar_with_fewer_episodes_than_the_h5_is_an_error(tmp_path):
    from opa.dataset import load_dataset

    h5 = tmp_path / SHIPPED_H5.name
    shutil.copyfile(SHIPPED_H5, h5)
    meta = json.loads(SHIPPED_H5.with_suffix(".json").read_text())
    n = len(meta["episodes"])
    meta["episodes"] = meta["episodes"][:3]
    h5.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError) as exc:
        load_dataset(h5, TASK)
    msg = str(exc.value)
    assert str(h5) in msg and str(h5.with_suffix(".json")) in msg and "3 episode" in msg and f"{n} trajectories" in msg
    shutil.copyfile(SHIPPED_H5.with_suffix(".json"), h5.with_suffix(".json"))
    assert len(load_dataset(h5, TASK).episodes) == n  # the matching pair still loads
