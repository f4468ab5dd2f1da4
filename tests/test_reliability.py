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
    from opa.cli.framework import write_json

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
    from opa.dataset.format import load_dataset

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


# --- 1 and 9: signals on long commands (real subprocesses, real signals) -----------------------
def _env():
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    return env


def _start(argv, cwd=ROOT, env=None, **kw):
    """`opa ARGV` in its own session (like a terminal job: a signal to the group reaches every process)."""
    return subprocess.Popen([sys.executable, "-m", "opa.cli", *argv], cwd=cwd, env=env or _env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, **kw)


def _wait_for(cond, timeout, proc=None, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"process ended (rc {proc.returncode}) before {what}:\n{out[-2000:]}\n{err[-3000:]}")
        time.sleep(0.1)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def _session_alive(sid: int):
    """Processes of session `sid` still running (zombies are dead: they only wait to be reaped)."""
    alive = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[3]) == sid and fields[0] != "Z":
            alive.append((int(d.name), (d / "cmdline").read_bytes().replace(b"\0", b" ")[:200]))
    return alive


def _no_orphans(sid: int, timeout: float = 10.0):
    t0 = time.monotonic()
    while _session_alive(sid) and time.monotonic() - t0 < timeout:
        time.sleep(0.2)
    left = _session_alive(sid)
    for pid, _ in left:  # do not leave them to the next test
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left running: {left}"


def _finish(proc, timeout):
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"still running {timeout} s after the signal:\n{err[-3000:]}")


EVAL = ["eval", "adaptation", "--methods", "online_star", "--budgets", "0.05", "--scenes", "1", "--steps", "10",
        "--workers", "1", "--no-progress"]


def _cells(path: Path) -> int:
    try:
        return len(json.loads(path.read_text())["cells"])
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_1_eval_adaptation_stops_on_the_first_signal_keeps_cells_and_resumes(sig, code, tmp_path):
    out = tmp_path / "r.json"
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    proc = _start([*EVAL, "--trials", "4", "--json", str(out)], env=dict(_env(), TMPDIR=str(tmpdir)))
    _wait_for(lambda: _cells(out) >= 1, 120, proc, "the first finished cell")
    t0 = time.monotonic()
    os.killpg(proc.pid, sig)  # the whole group, as a terminal's Ctrl-C does
    _, err = _finish(proc, 30)
    assert proc.returncode == code, err
    assert time.monotonic() - t0 < 15  # the remaining cells were not run
    assert "Traceback" not in err and "Exception" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "interrupted by" in lines[0] and "resume" in lines[0] and str(out) in lines[0], err
    kept = _cells(out)
    assert 1 <= kept < 4
    _no_orphans(proc.pid)
    assert list(tmpdir.iterdir()) == []  # the checkpoint snapshot folder went with it (finding 9)
    if sig == signal.SIGINT:  # the line's advice works: the same command resumes and finishes the rest
        done = subprocess.run([sys.executable, "-m", "opa.cli", *EVAL, "--trials", "4", "--json", str(out)], cwd=ROOT,
                              env=dict(_env(), TMPDIR=str(tmpdir)), capture_output=True, text=True, timeout=240)
        assert done.returncode == 0, done.stderr
        assert f"{kept} of 4 cells already in" in done.stdout and _cells(out) == 4
        assert list(tmpdir.iterdir()) == []


def test_1_a_second_ctrl_c_exits_at_once(tmp_path):
    out = tmp_path / "r.json"
    proc = _start([*EVAL, "--trials", "4", "--json", str(out)])
    _wait_for(lambda: _cells(out) >= 1, 120, proc, "the first finished cell")
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    t0 = time.monotonic()
    _, err = _finish(proc, 15)
    assert proc.returncode == 130 and time.monotonic() - t0 < 5, err
    assert "Traceback" not in err
    assert _cells(out) >= 1  # what was finished is still there, the file is whole
    _no_orphans(proc.pid)


def test_1_kill_9_of_the_main_process_leaves_no_worker_or_resource_tracker(tmp_path):
    out = tmp_path / "r.json"
    proc = _start([*EVAL, "--trials", "4", "--json", str(out)])
    _wait_for(lambda: _cells(out) >= 1, 120, proc, "the first finished cell")
    assert len(_session_alive(proc.pid)) >= 3  # main, worker, resource tracker
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=10)
    _no_orphans(proc.pid, timeout=10)


def test_1_data_generate_stops_on_ctrl_c(tmp_path):
    out = tmp_path / "data"
    proc = _start(["data", "generate", "--dim", "3", "--kind", "pos", "--n", "100000", "--workers", "2", "--out", str(out)])
    _wait_for(lambda: len(_session_alive(proc.pid)) >= 3, 60, proc, "the pool workers")
    time.sleep(2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = _finish(proc, 20)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "interrupted by SIGINT" in err and "not written" in err
    assert not (out / "meta.json").exists()
    _no_orphans(proc.pid)


def test_1_train_stops_on_ctrl_c_and_says_how_to_resume(tmp_path):
    for kind in ("pos", "rot"):
        subprocess.run([sys.executable, "-m", "opa.cli", "data", "generate", "--dim", "2", "--kind", kind, "--n", "20",
                        "--workers", "1", "--no-progress", "--out", str(tmp_path / kind)], cwd=ROOT, env=_env(),
                       check=True, capture_output=True, timeout=120)
    ckpt = tmp_path / "p.pt"
    proc = _start(["train", "--dim", "2", "--pos-data", str(tmp_path / "pos"), "--rot-data", str(tmp_path / "rot"),
                   "--pos-epochs", "100000", "--rot-epochs", "1", "--no-progress", "--out", str(ckpt)])
    _wait_for(ckpt.exists, 120, proc, "the first epoch's checkpoint")
    os.killpg(proc.pid, signal.SIGINT)
    _, err = _finish(proc, 20)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert f"--resume {ckpt}" in err
    from policies.opa.checkpoint_io import load_policy

    load_policy(ckpt)  # whole
    _no_orphans(proc.pid)


def test_1_demo_stops_on_ctrl_c(tmp_path):
    out = tmp_path / "demo"
    proc = _start(["demo", "--no-perception", "--no-video", "--new-scenes", "1", "--out", str(out)])
    _wait_for(out.exists, 120, proc, "the demo to start")
    time.sleep(3)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = _finish(proc, 20)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "interrupted by SIGINT" in err
    _no_orphans(proc.pid)


def test_9_dataset_record_sigint_and_sigkill_leave_no_hidden_folder(tmp_path):
    out = tmp_path / "d.h5"
    record = ["dataset", "record", "--task", TASK, "--n", "5", "--out", str(out)]
    hidden = lambda: [p for p in tmp_path.iterdir() if p.name.startswith(".record-")]  # noqa: E731
    proc = _start(record)
    _wait_for(lambda: bool(hidden()), 120, proc, "the recording's temporary folder")
    time.sleep(2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = _finish(proc, 20)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "nothing written" in err and hidden() == [] and not out.exists()
    _no_orphans(proc.pid)
    # SIGKILL: no finally runs; the next recording removes the dead one's folder
    proc = _start(record)
    _wait_for(lambda: bool(hidden()), 120, proc, "the recording's temporary folder")
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=10)
    stale = hidden()
    assert len(stale) == 1
    proc = _start(record)
    _wait_for(lambda: set(hidden()) - set(stale), 120, proc, "the next recording's folder")
    assert not stale[0].exists()
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = _finish(proc, 20)
    assert proc.returncode == 143 and "Traceback" not in err and hidden() == []
    _no_orphans(proc.pid)


# --- 3: one run per results file ----------------------------------------------------------------
def test_3_a_second_run_on_the_same_json_is_refused(tmp_path, capsys):
    out = tmp_path / "r.json"
    out.write_text("{}")  # whatever is there is not touched by the refused run
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from opa.evaluation.results import results_lock\n"
        f"with results_lock({str(out)!r}):\n    print('locked', flush=True); time.sleep(60)")],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc = main([*EVAL, "--trials", "1", "--json", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and "another run" in err and f"pid {holder.pid}" in err and str(out) in err, err
        assert out.read_text() == "{}" and not (tmp_path / "r.perturbations.json").exists()
    finally:
        holder.kill()
        holder.wait()
    # the lock went with the (killed) holder: a stale .lock file does not block the next run
    from opa.evaluation.results import results_lock

    with results_lock(out) as lp:
        assert lp.read_text().strip() == str(os.getpid())


# --- 4: resume by content; equivalent configurations accepted ------------------------------------
def test_4_resume_compares_files_by_content_and_normalises_equivalent_options(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "r.json"
    base = [*EVAL, "--trials", "1", "--json", str(out)]
    assert main(base) == 0  # checkpoint opa_3d, perturbations auto -> the shipped dataset, default preference
    first = out.read_text()
    capsys.readouterr()
    doc = json.loads(first)
    from checkpoints.download import sha256_file

    assert doc["config"]["checkpoint"] == {"sha256": sha256_file(ROOT / "checkpoints" / "opa_3d.pt")}
    assert set(doc["config"]["perturbations"]) == {"dataset_sha256"}
    own = tmp_path / "mine.pt"
    shutil.copyfile(ROOT / "checkpoints" / "opa_3d.pt", own)
    default = '{"target": "inspector", "distance": 0.35, "relative_orientation_wxyz": [0, 0, 0, 1], "care_orientation": true}'
    equivalent = [
        ["--checkpoint", str(ROOT / "checkpoints" / "opa_3d.pt")],  # the registry name's file, by path
        ["--checkpoint", str(own)],  # the same bytes elsewhere
        ["--perturbations", f"opa_tasks/data/{TASK}.h5"],  # relative
        ["--perturbations", str(SHIPPED_H5)],  # absolute
        ["--preference", default],  # the default, given explicitly
        ["--preference", '{"distance": 0.35}'],
    ]
    for extra in equivalent:
        rc = main(base + extra)
        cap = capsys.readouterr()
        assert rc == 0 and "1 of 1 cells already in" in cap.out, (extra, cap.err)
    # the checkpoint decides only OPA's cells: a file of baseline cells takes other weights ...
    shutil.copyfile(ROOT / "checkpoints" / "opa_2d.pt", own)
    rc = main(base + ["--checkpoint", str(own)])
    assert rc == 0 and "1 of 1 cells already in" in capsys.readouterr().out
    # ... a file with OPA cells refuses different weights under the same path, untouched
    out3 = tmp_path / "r3.json"
    shutil.copyfile(ROOT / "checkpoints" / "opa_3d.pt", own)
    with_opa = [*EVAL[:3], "opa", *EVAL[4:], "--trials", "1", "--json", str(out3), "--checkpoint", str(own)]
    assert main(with_opa) == 0
    capsys.readouterr()
    shutil.copyfile(ROOT / "checkpoints" / "opa_2d.pt", own)
    before = out3.read_bytes()
    rc = main(with_opa)
    err = capsys.readouterr().err
    assert rc == 2 and "another configuration" in err and "checkpoint" in err and "sha256" in err, err
    assert out3.read_bytes() == before
    # a dataset replaced under the same path: refused too
    ds = tmp_path / "d.h5"
    shutil.copyfile(SHIPPED_H5, ds)
    shutil.copyfile(SHIPPED_H5.with_suffix(".json"), ds.with_suffix(".json"))
    out2 = tmp_path / "r2.json"
    assert main([*EVAL, "--trials", "1", "--json", str(out2), "--perturbations", str(ds)]) == 0
    with open(ds, "ab") as f:
        f.write(b"\0")
    rc = main([*EVAL, "--trials", "1", "--json", str(out2), "--perturbations", str(ds)])
    err = capsys.readouterr().err
    assert rc == 2 and "perturbations" in err and "dataset_sha256" in err, err


# --- 9: no leaked /tmp/opa-eval-* ------------------------------------------------------------------
def test_9_eval_leaves_no_temp_folder_and_removes_a_dead_runs(tmp_path, capsys, monkeypatch):
    import tempfile

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp / f"opa-eval-{dead.pid}-abc"  # what a kill -9 leaves
    stale.mkdir()
    (stale / "opa_3d.pt").write_bytes(b"x")
    mine = tmp / f"opa-eval-{os.getpid()}-live"  # a live process's folder is left alone
    mine.mkdir()
    out = tmp_path / "r.json"
    # opa is the method that snapshots the checkpoint: one tiny cell of it
    assert main(["eval", "adaptation", "--methods", "opa", "--budgets", "0.05", "--scenes", "0", "--trials", "1",
                 "--steps", "5", "--no-progress", "--json", str(out)]) == 0
    assert "checkpoint opa_3d" in capsys.readouterr().out
    assert sorted(p.name for p in tmp.iterdir()) == [mine.name]
    # an error exit (a checkpoint name that is not there, found after the folder was made) removes it too
    assert main(["eval", "adaptation", "--methods", "opa", "--budgets", "0.05", "--scenes", "0", "--trials", "1",
                 "--checkpoint", "no_such_ckpt", "--no-progress", "--json", str(tmp_path / "x.json")]) == 2
    assert sorted(p.name for p in tmp.iterdir()) == [mine.name]


# --- 10: a bad checkpoint writes nothing ---------------------------------------------------------
def _nan_checkpoint(path: Path) -> str:
    import torch

    blob = torch.load(ROOT / "checkpoints" / "opa_3d.pt", map_location="cpu", weights_only=True)
    name = next(k for k, v in blob["state_dict"].items() if v.is_floating_point() and v.numel() > 1)
    blob["state_dict"][name][0] = float("nan")
    torch.save(blob, path)
    return name


@pytest.mark.parametrize("kind", ["nan", "garbage", "missing"])
def test_10_bad_checkpoint_writes_nothing(kind, tmp_path, capsys):
    ckpt = tmp_path / "bad.pt"
    tensor = None
    if kind == "nan":
        tensor = _nan_checkpoint(ckpt)
    elif kind == "garbage":
        ckpt.write_bytes(b"not a checkpoint")
    out = tmp_path / "r.json"
    rc = main(["eval", "adaptation", "--methods", "opa,online_star", "--budgets", "0.05", "--scenes", "1", "--trials", "1",
               "--no-progress", "--checkpoint", str(ckpt), "--json", str(out)])
    cap = capsys.readouterr()
    assert rc == 2 and "bad.pt" in cap.err and "opa-eval" not in cap.err, cap.err
    if tensor:
        assert f"tensor {tensor!r}" in cap.err and "NaN" in cap.err
    assert "built" not in cap.out  # refused before the scenes were built
    assert sorted(p.name for p in tmp_path.iterdir()) == (["bad.pt"] if kind != "missing" else [])


# --- 11: an overall download deadline ----------------------------------------------------------------
DRIP = bytes(range(40))


@pytest.fixture
def drip_server():
    """A loopback HTTP server that sends the headers, then one byte every second (never stalls long
    enough for a per-read timeout)."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    stop = threading.Event()

    class Drip(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Length", str(len(DRIP)))
            self.end_headers()
            for b in DRIP:
                if stop.is_set():
                    return
                try:
                    self.wfile.write(bytes([b]))
                    self.wfile.flush()
                except OSError:
                    return
                time.sleep(1.0)

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Drip)
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/drip.pt"
    stop.set()
    srv.shutdown()
    srv.server_close()


def _download_in_thread(url, dest, policy, limit_s):
    import hashlib
    import threading

    from checkpoints.download import download_verified

    box = {}

    def go():
        try:
            box["result"] = download_verified([url], dest, hashlib.sha256(DRIP).hexdigest(), len(DRIP), policy=policy,
                                              progress=False, log=lambda *_: None)
        except BaseException as exc:  # noqa: BLE001 (reported below)
            box["error"] = exc

    t0 = time.monotonic()
    th = threading.Thread(target=go, daemon=True)
    th.start()
    th.join(limit_s)
    assert not th.is_alive(), f"download still running after {limit_s} s (no overall deadline)"
    return box, time.monotonic() - t0


@pytest.mark.parametrize("how", ["parameter", "environment"])
def test_11_dripping_server_hits_the_overall_deadline(how, drip_server, tmp_path, monkeypatch):
    from checkpoints.download import DEADLINE_VAR, DownloadError, RetryPolicy

    dest = tmp_path / "drip.pt"
    if how == "parameter":
        policy = RetryPolicy(timeout_s=5.0, retries=3, backoff_s=0.01, deadline_s=3.0)
    else:
        monkeypatch.setenv(DEADLINE_VAR, "3")
        policy = RetryPolicy(timeout_s=5.0, retries=3, backoff_s=0.01)
    box, took = _download_in_thread(drip_server, dest, policy, limit_s=20)
    err = box.get("error")
    assert isinstance(err, DownloadError), box
    assert "overall deadline of 3 s" in str(err) and DEADLINE_VAR in str(err)
    assert 2.5 < took < 8.0
    assert not dest.exists()
    part = tmp_path / "drip.pt.part"
    assert 0 < part.stat().st_size < len(DRIP)  # kept for a later resume


def test_11_bad_deadline_values_are_refused(monkeypatch):
    from checkpoints.download import DEADLINE_VAR, RetryPolicy, effective_deadline_s

    with pytest.raises(ValueError, match="deadline must be > 0"):
        RetryPolicy(deadline_s=0)
    monkeypatch.setenv(DEADLINE_VAR, "soon")
    with pytest.raises(ValueError, match=DEADLINE_VAR):
        effective_deadline_s(RetryPolicy())


def test_a_signal_that_surfaces_as_another_error_is_still_the_interruption():
    """A SIGINT handled while compiled code calls back into Python can come out as another
    exception (the closed loop's QP solver once turned it into "Buffer dtype mismatch" and
    `opa dataset record` exited 2 with that message). Inside `interruptible` it is the interruption;
    outside an interrupt nothing is converted, and the next command starts with no pending signal."""
    from opa.cli.framework import Interrupted, interrupt_handlers, interruptible, pending_interruption

    def compiled_call():  # what the solver's wrapper did with the handler's exception
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler runs here and raises
        except KeyboardInterrupt:
            raise ValueError("Buffer dtype mismatch, expected 'int' but got Python object") from None

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with interrupt_handlers():
            with pytest.raises(Interrupted) as info:
                with interruptible():
                    compiled_call()
            assert info.value.signum == signal.SIGINT and info.value.exit_code == 130
        with interrupt_handlers():
            assert pending_interruption() is None
            with pytest.raises(ValueError, match="plain"):
                with interruptible():
                    raise ValueError("plain")
    finally:  # an interrupted `interrupt_handlers` leaves its handlers (the process is exiting): not pytest's
        for sig, h in before.items():
            signal.signal(sig, h)
