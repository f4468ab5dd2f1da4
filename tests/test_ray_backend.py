"""`--backend ray`: the same numbers as the local backend, a killed Ray worker's cell retried and
written once, the same data set bytes, and an unreachable --address refused quickly, nothing written.

One local Ray instance (2 CPUs, small object store) serves the whole module; no mock of Ray."""
import json
import os
import signal
import threading
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from opa.backends import LocalBackend, RayBackend  # noqa: E402
from opa.cli import main  # noqa: E402
from opa.evaluation.config import EvalConfig  # noqa: E402
from opa.evaluation.harness import prepare, run  # noqa: E402
from policies.opa import data as pdata  # noqa: E402

# opa too: its checkpoint travels with the workload (a worker on another node has no driver's snapshot)
CFG = EvalConfig(task="OPA-CanInspection-v1", methods=("opa", "online_star", "unified"), budgets=(0.2, 0.4), scenes=1,
                 trials=1, seed=0, steps=20)
QUIET = dict(progress=False, log=lambda *_: None)


@pytest.fixture(scope="module")
def ray_instance():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             object_store_memory=100 * 1024**2)  # "local": a private instance even if `ray start` runs here
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def work():
    return prepare(CFG, None, log=lambda *_: None)


def _busy_ray_workers():
    """Pids of Ray worker processes running one of our tasks now (Ray titles them `ray::opa_task`)."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and (d / "cmdline").read_bytes().startswith(b"ray::opa_task"):
                out.append(int(d.name))
        except OSError:  # gone meanwhile
            pass
    return out


def _metrics(doc):
    """Every cell's per-scene numbers without the wall times (which no backend can repeat)."""
    return {k: [{m: v for m, v in s.items() if not m.endswith("wall_s")} for s in c["scenes"]]
            for k, c in doc["cells"].items()}


def test_ray_results_equal_local_ones_and_a_killed_worker_is_retried_once(ray_instance, work, tmp_path):
    local = tmp_path / "local.json"
    run(CFG, local, work=work, backend=LocalBackend(workers=2), **QUIET)
    killed = []

    def kill_one_busy_worker():  # a real SIGKILL of the process running a cell, mid-cell
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            pids = _busy_ray_workers()
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.02)

    killer = threading.Thread(target=kill_one_busy_worker, daemon=True)
    killer.start()
    on_ray = tmp_path / "ray.json"
    res = run(CFG, on_ray, work=work, backend=RayBackend(), **QUIET)
    killer.join(timeout=5)
    assert killed, "no Ray worker was seen running a cell"
    a, b = json.loads(local.read_text()), json.loads(on_ray.read_text())
    assert json.dumps(b["results"]) == json.dumps(a["results"])  # byte-identical table
    assert _metrics(b) == _metrics(a)
    assert sorted(b["cells"]) == sorted(a["cells"]) and len(res.cells) == len(CFG.cells())
    assert ray.is_initialized()  # a Ray instance the backend did not start is left running


def test_data_set_is_the_same_on_ray_as_locally(ray_instance, tmp_path):
    n = pdata.SHARD + 6  # two shards, the second one short
    pdata.generate(2, "pos", n, 5, tmp_path / "local", workers=1, progress=False)
    with RayBackend() as backend:
        meta = pdata.generate(2, "pos", n, 5, tmp_path / "ray", workers=1, progress=False, backend=backend)
    assert meta["backend"] == "ray" and meta["n_train_traj"] + meta["n_test_traj"] == n
    for split in ("train.npz", "test.npz"):  # the files, byte for byte
        assert (tmp_path / "local" / split).read_bytes() == (tmp_path / "ray" / split).read_bytes(), split
    with np.load(tmp_path / "ray" / "train.npz") as z:  # both shards' trajectories are in it
        ids = set(z["traj"].tolist())
    assert len(ids) == meta["n_train_traj"] and min(ids) < pdata.SHARD <= max(ids)


EVAL = ["eval", "adaptation", "--methods", "online_star", "--budgets", "0.2", "--scenes", "1", "--trials", "1"]
DATA = ["data", "generate", "--dim", "2", "--kind", "pos", "--n", "20"]


@pytest.mark.parametrize("argv, listening", [(EVAL, False), (DATA, False), (EVAL, True)],
                         ids=["eval-closed-port", "data-closed-port", "eval-port-open-but-no-ray"])
def test_unreachable_address_is_a_clear_error_within_30_s_and_writes_nothing(ray_instance, argv, listening, tmp_path,
                                                                              capsys):
    """A closed port, or a port that accepts connections and never answers (where Ray's own connect
    waits for minutes): refused with the option named, nothing written. The Ray instance this module
    started is not used: an --address given is always checked."""
    import socket

    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        port = s.getsockname()[1]
        if listening:
            s.listen(8)
        else:
            s.close()  # a port nobody listens on
        out = ["--json", str(tmp_path / "r.json")] if argv[0] == "eval" else ["--out", str(tmp_path / "d")]
        t0 = time.monotonic()
        code = main([*argv, *out, "--backend", "ray", "--address", f"127.0.0.1:{port}", "--no-progress"])
        took = time.monotonic() - t0
    err = capsys.readouterr().err
    assert code == 2 and took < 30, (code, took, err)
    assert f"--address 127.0.0.1:{port}" in err and "ray start --head" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["adaptation", "robustness"])
def test_address_without_ray_backend_is_refused(command, tmp_path, capsys):
    assert main(["eval", command, "--json", str(tmp_path / "r.json"), "--address", "auto"]) == 2
    assert "--backend ray" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_robustness_levels_on_ray_equal_local_ones(ray_instance, tmp_path):
    from opa.evaluation.robustness import grid, run_robustness

    base = EvalConfig(task="OPA-CanInspection-v1", methods=("online_star",), budgets=(0.2,), scenes=1, trials=1, seed=0,
                      steps=20)
    levels = grid((0.0,), (0.0, 20.0), (0.0,))
    local = run_robustness(base, levels, tmp_path / "local.json", backend=LocalBackend(workers=1), **QUIET)
    on_ray = run_robustness(base, levels, tmp_path / "ray.json", backend=RayBackend(), **QUIET)
    assert len(local["rows"]) == 2 and local["rows"] == on_ray["rows"]
    for label, path in local["levels"].items():
        assert json.loads(open(path).read())["results"] == json.loads(open(on_ray["levels"][label]).read())["results"]


def _ray_processes(session: int = None):
    """Pids of Ray's processes on this machine, or of every process of `session` (a session id)."""
    from pathlib import Path

    out = set()
    for d in Path("/proc").iterdir():
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] == "Z":
            continue
        if (session is not None and int(fields[3]) == session) or \
                (session is None and (b"ray::" in cmd or b"raylet" in cmd or b"gcs_server" in cmd or b"default_worker" in cmd)):
            out.add(int(d.name))
    return out


def test_ctrl_c_on_a_ray_run_keeps_finished_cells_cancels_the_rest_and_leaves_no_ray_process(ray_instance, tmp_path):
    """The CLI on a private Ray instance: the first SIGINT cancels pending cells, keeps the finished
    ones, stops the instance (no process of it left), exit 130; the same command then resumes."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "r.json"
    argv = [sys.executable, "-m", "opa.cli", "eval", "adaptation", "--methods", "online_star", "--budgets", "0.2",
            "--scenes", "1", "--trials", "6", "--steps", "10", "--json", str(out), "--backend", "ray", "--workers", "1",
            "--no-progress"]
    env = dict(os.environ, PYTHONPATH=str(root))
    before = _ray_processes()
    proc = subprocess.Popen(argv, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if json.loads(out.read_text())["cells"]:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("still running 30 s after SIGINT")
    kept = len(json.loads(out.read_text())["cells"])
    assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert f"kept {kept} finished cell(s)" in err and 1 <= kept < 6
    t0 = time.monotonic()
    while (_ray_processes(proc.pid) or _ray_processes() - before) and time.monotonic() - t0 < 15:
        time.sleep(0.2)
    assert not _ray_processes(proc.pid) and not (_ray_processes() - before)
    again = subprocess.run(argv, cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"{kept} of 6 cells already in" in again.stdout + again.stderr
    assert len(json.loads(out.read_text())["cells"]) == 6
