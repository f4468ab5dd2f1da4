"""Outside methods and pose estimators (`opa.evaluation.plugins`): the example package through the
CLI by import path and by entry point, into the merged report; bad plug-ins refused before any
cell; a method that raises or returns NaN fails its cell only."""
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from opa.cli import main
from opa.evaluation.config import EvalConfig
from opa.evaluation.harness import prepare, run
from opa.evaluation.report import markdown_table
from opa.evaluation.results import forget_failed_cells

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "my_method"
TASK = "OPA-CanInspection-v1"
SMALL = ["--budgets", "0.2", "--scenes", "1", "--trials", "1", "--steps", "20", "--seed", "0", "--no-progress"]


def _cli(argv, pythonpath, cwd):
    """`opa` in a fresh interpreter with `pythonpath` first: what an outside user runs."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([*map(str, pythonpath), str(ROOT)]), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "opa.cli", *argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The example installed with pip into a private folder (its dist-info carries the entry
    points); nothing goes into the shared environment, and the source tree stays clean (built from
    a copy)."""
    tmp = tmp_path_factory.mktemp("plugin")
    src = tmp / "src"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    target = tmp / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                           "--quiet", "--target", str(target), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    eps = next(target.glob("opa_my_method-*.dist-info")) / "entry_points.txt"
    assert "my_straight" in eps.read_text() and "my_noisy_gt" in eps.read_text()
    return target


def test_example_package_by_import_path_and_entry_point_appears_in_the_merged_report(installed, tmp_path):
    by_path, by_ep, gt = tmp_path / "by_path.json", tmp_path / "by_ep.json", tmp_path / "gt.json"
    # import path: the source folder on PYTHONPATH, nothing installed
    _cli(["eval", "adaptation", "--methods", "online_star,my_method.methods:StraightLine",
          "--poses", "my_method.perception:NoisyGroundTruth", "--json", str(by_path), *SMALL], [EXAMPLE], tmp_path)
    # entry points: only the pip-installed dist-info knows the names my_straight / my_noisy_gt
    _cli(["eval", "adaptation", "--methods", "my_straight", "--poses", "my_noisy_gt", "--json", str(by_ep), *SMALL],
         [installed], tmp_path)
    _cli(["eval", "adaptation", "--methods", "online_star", "--json", str(gt), *SMALL], [], tmp_path)
    a, b = json.loads(by_path.read_text()), json.loads(by_ep.read_text())
    # the same code found two ways gives the same numbers (the estimator's noise is seeded per scene)
    assert a["results"]["my_method.methods:StraightLine"] == b["results"]["my_straight"]
    # ... and each file records which code it ran
    assert a["config"]["plugins"]["my_method.methods:StraightLine"]["origin"] == "import path"
    assert b["config"]["plugins"]["my_straight"] == {**b["config"]["plugins"]["my_straight"],
                                                     "origin": "entry point opa.methods", "version": "0.1.0",
                                                     "target": "my_method.methods:StraightLine"}
    assert b["config"]["poses"]["target"] == "my_method.perception:NoisyGroundTruth"
    assert a["config"]["poses"]["sha256"] == b["config"]["poses"]["sha256"]
    # the noisy estimator moved what online_star saw: its training-scene loss is no longer ~0
    g = json.loads(gt.read_text())
    assert a["results"]["online_star"] != g["results"]["online_star"]

    md, plots = tmp_path / "board.md", tmp_path / "board"
    out = _cli(["eval", "report", str(by_path), str(by_ep), str(gt), "--markdown", str(md), "--plots", str(plots)],
               [installed], tmp_path)
    table = md.read_text()
    for row in ("| my_method.methods:StraightLine @ my_method.perception:NoisyGroundTruth | 0.2 |",
                "| my_straight @ my_noisy_gt | 0.2 |", "| Online* | 0.2 |",
                "| online_star @ my_method.perception:NoisyGroundTruth | 0.2 |"):
        assert row in table, table
    assert table.count("## ") == 1 and "loss_vs_time.png" in out
    assert (plots / TASK / "loss_vs_time.png").stat().st_size > 10_000


BAD = '''
from policies.baselines import AdaptReport


class NoPlan:
    n_perturbations = 1

    def __init__(self, seed=0, preference=None):
        pass

    def adapt(self, scene, perturbations, budget):
        return AdaptReport.of("none", 0.0, 0.0, 0, budget)


class NoEstimate:
    pass


class BadGraph:
    uses_cameras = False

    def estimate(self, observation, catalogue):
        return {name: pose for name, pose in observation.ground_truth.items()}
'''


@pytest.mark.parametrize("argv, message", [
    (["--methods", "nosuchpkg.methods:Mine"], "cannot import module 'nosuchpkg.methods'"),
    (["--methods", "badplugins:Missing"], "module 'badplugins' has no attribute 'Missing'"),
    (["--methods", "online_star,badplugins:NoPlan"], "does not satisfy the adaptation-method contract: it has no method plan()"),
    (["--methods", "not_installed_name"], "unknown method"),
    (["--poses", "badplugins:NoEstimate"], "does not satisfy the pose-estimator contract"),
    (["--poses", "nosuch_estimator"], "not a built-in name (gt, perception)"),
    # what the estimator returns is checked on the first scene, before any cell
    (["--methods", "online_star", "--poses", "badplugins:BadGraph"],
     "--poses badplugins:BadGraph, scene original: estimate() returned dict, expected perception.scene_graph.SceneGraph"),
])
def test_bad_plugins_are_clear_errors_before_anything_runs(argv, message, tmp_path, capsys, monkeypatch):
    (tmp_path / "badplugins.py").write_text(BAD)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out" / "bad.json"
    assert main(["eval", "adaptation", "--json", str(out), *SMALL, *argv]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob("out/*.json"))


FLAKY = '''
import numpy as np

from policies.baselines import AdaptationMethod, AdaptReport
from policies.planning.trajopt import Trajectory, straight_line


class Flaky(AdaptationMethod):
    """Raises at budget 0.2 s, plans NaN at 0.3 s, works at 0.4 s."""
    n_perturbations = 1

    def adapt(self, scene, perturbations, budget):
        if budget.seconds == 0.2:
            raise RuntimeError("boom at 0.2 s")
        self.nan = budget.seconds == 0.3
        return AdaptReport.of("none", 0.0, 0.0, 0, budget)

    def plan(self, scene):
        t = straight_line(scene.start, scene.goal, scene.steps)
        return Trajectory(t.positions * np.nan, t.rotations) if self.nan else t
'''


def test_a_failing_cell_is_recorded_and_the_run_goes_on(tmp_path, monkeypatch):
    (tmp_path / "flakyplugin.py").write_text(FLAKY)
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = EvalConfig(task=TASK, methods=("online_star", "flakyplugin:Flaky"), budgets=(0.2, 0.3, 0.4), scenes=1,
                     trials=1, steps=20)
    work = prepare(cfg, None, log=lambda *_: None)
    path = tmp_path / "flaky.json"
    run(cfg, path, progress=False, log=lambda *_: None, work=work)
    doc = json.loads(path.read_text())
    assert doc["failed"] == {"flakyplugin:Flaky|0.2|0": "RuntimeError: boom at 0.2 s",
                             "flakyplugin:Flaky|0.3|0": "CellFailed: plan() returned a trajectory with non-finite "
                                                        "values (NaN/inf) in scene original"}
    assert "boom at 0.2 s" in doc["cells"]["flakyplugin:Flaky|0.2|0"]["traceback"]
    res = doc["results"]
    assert res["flakyplugin:Flaky"]["0.2"]["new"]["preference_success"]["n"] == 0  # skipped, not counted as 0
    assert res["flakyplugin:Flaky"]["0.4"]["new"]["preference_success"]["n"] == 1
    assert all(res["online_star"][b]["new"]["preference_success"]["n"] == 1 for b in ("0.2", "0.3", "0.4"))
    assert "2 failed cell(s)" in markdown_table(doc) and "`flakyplugin:Flaky|0.2|0`: RuntimeError" in markdown_table(doc)

    # resuming keeps failed cells as they are (the same seed fails the same way) ...
    logs = []
    run(cfg, path, progress=False, log=logs.append, work=work)
    assert "6 of 6 cells already in" in logs[0]
    # ... --retry-failed forgets them first, and they are computed (and fail) again
    assert forget_failed_cells(path) == 2
    assert set(json.loads(path.read_text())["failed"]) == set()
    run(cfg, path, progress=False, log=lambda *_: None, work=work)
    assert set(json.loads(path.read_text())["failed"]) == set(doc["failed"])


def test_changed_plugin_code_is_refused_on_resume(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg"
    shutil.copytree(EXAMPLE / "my_method", pkg / "my_method")
    monkeypatch.syspath_prepend(str(pkg))
    cfg = EvalConfig(task=TASK, methods=("my_method.methods:StraightLine",), budgets=(0.2,), scenes=0, trials=1,
                     steps=20)
    work = prepare(cfg, None, log=lambda *_: None)
    path = tmp_path / "r.json"
    run(cfg, path, progress=False, log=lambda *_: None, work=work)
    before = path.read_bytes()
    src = pkg / "my_method" / "methods.py"
    src.write_text(src.read_text() + textwrap.dedent("""
        # a changed method: its earlier numbers are no longer its numbers
        """))
    with pytest.raises(ValueError, match=r"another configuration \(differs in \['plugins'\]"):
        run(cfg, path, progress=False, log=lambda *_: None, work=work)
    assert path.read_bytes() == before
