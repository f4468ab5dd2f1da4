"""`opa eval report`: results files of one protocol merged per task; other protocols, the same cells
twice and foreign files refused before anything is written."""
import json

import pytest

from opa.cli import main
from opa.evaluation.config import EvalConfig
from opa.evaluation.harness import prepare, run
from opa.evaluation.report import markdown_table

TASK = "OPA-CanInspection-v1"


def _run(tmp_path, name, **kw):
    cfg = EvalConfig(**{"task": TASK, "methods": ("online_star",), "budgets": (0.2,), "scenes": 1, "trials": 1,
                        "steps": 20, **kw})
    path = tmp_path / f"{name}.json"
    run(cfg, path, progress=False, log=lambda *_: None, work=prepare(cfg, None, log=lambda *_: None))
    return path


def _file(files, which, tmp_path):
    """A fixture file, or "<name> copy": the same cells in another file."""
    if not which.endswith(" copy"):
        return files[which]
    copy = tmp_path / f"{which.replace(' ', '_')}.json"
    copy.write_bytes(files[which.split()[0]].read_bytes())
    return copy


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("merge")
    return {"star": _run(tmp, "star"), "unified": _run(tmp, "unified", methods=("unified",)),
            "seed1": _run(tmp, "seed1", seed=1),
            "lift": _run(tmp, "lift", methods=("unified",), fixture_clearance="lift"),
            "spheres": _run(tmp, "spheres", methods=("unified",), hand_model="spheres"),
            "scan": _run(tmp, "scan", task="OPA-ScanItem-v1")}


def test_runs_of_one_protocol_merge_into_one_table_per_task(files, tmp_path, capsys):
    md = tmp_path / "board.md"
    assert main(["eval", "report", str(files["star"]), str(files["unified"]), str(files["scan"]),
                 "--markdown", str(md), "--plots", str(tmp_path / "plots")]) == 0
    text = md.read_text()
    can, scan = text.split(f"## OPA-ScanItem-v1 (merged)")
    assert f"## {TASK} (merged)" in can and "| Online* | 0.2 |" in can and "| Unified | 0.2 |" in can
    assert "| Online* | 0.2 |" in scan and "Unified" not in scan.split("rows from")[0]
    # a merged row is the file's own row: the same cells, the same aggregation
    own = markdown_table(json.loads(files["star"].read_text()))
    row = next(line for line in own.splitlines() if line.startswith("| Online* |"))
    assert row in can
    for task in (TASK, "OPA-ScanItem-v1"):
        assert (tmp_path / "plots" / task / "generalization.png").stat().st_size > 10_000


@pytest.mark.parametrize("which, message", [
    (("star", "seed1"), "are results of different protocols of OPA-CanInspection-v1 (differ in ['seed']"),
    (("star", "lift"), "differ in ['fixture_clearance', 'clearance_rule']: {'fixture_clearance': 'lift', 'clearance_rule': 3} "
                       "vs {'fixture_clearance': 'none', 'clearance_rule': None}"),
    (("star", "spheres"), "differ in ['hand_model']: {'hand_model': 'spheres'} vs {'hand_model': 'hull'}"),
    (("star", "star copy"), "is in both"),
])
def test_other_protocols_and_the_same_cells_twice_are_refused(files, which, message, tmp_path, capsys):
    md = tmp_path / "out" / "board.md"
    assert main(["eval", "report", *(str(_file(files, w, tmp_path)) for w in which), "--markdown", str(md)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("which, said, by_default", [
    ("lift", "fixture clearance `lift`", None),  # the default clearance goes unsaid
    ("spheres", "hand model `spheres`", "hand model `hull`"),  # the hand is always named
])
def test_a_merged_table_says_which_rules_scored_it(files, which, said, by_default, tmp_path):
    md = tmp_path / f"{which}.md"
    assert main(["eval", "report", str(files[which]), "--markdown", str(md)]) == 0
    assert said in md.read_text()
    assert main(["eval", "report", str(files["star"]), "--markdown", str(md)]) == 0
    text = md.read_text()
    assert said not in text
    if by_default:
        assert by_default in text
    else:
        assert said.split(" `")[0] not in text


@pytest.mark.parametrize("rule", [None, 1, 2])
def test_a_lift_file_of_an_earlier_lift_rule_is_refused_on_resume_and_in_a_merge(files, rule, tmp_path, capsys):
    """The lift rule changed (issue 11's twenty-third and twenty-fourth rounds): a lift file of an
    earlier rule (one that names none was scored by the first) is refused on resume, and so is
    merging it with one of the rule of now; the file is left as it was."""
    from opa.evaluation.config import CLEARANCE_RULE

    assert json.loads(files["lift"].read_text())["config"]["clearance_rule"] == CLEARANCE_RULE == 3
    old = tmp_path / "old_lift.json"
    doc = json.loads(files["lift"].read_text())
    if rule is None:
        del doc["config"]["clearance_rule"]
    else:
        doc["config"]["clearance_rule"] = rule
    old.write_text(json.dumps(doc))
    before = old.read_bytes()
    cfg = EvalConfig(task=TASK, methods=("unified",), budgets=(0.2,), scenes=1, trials=1, steps=20, fixture_clearance="lift")
    with pytest.raises(ValueError, match="another configuration"):
        run(cfg, old, progress=False, log=lambda *_: None)
    assert old.read_bytes() == before
    md = tmp_path / "out" / "board.md"
    assert main(["eval", "report", str(files["lift"]), str(old), "--markdown", str(md)]) == 2
    assert f"differ in ['clearance_rule']: {{'clearance_rule': {rule or 1}}} vs {{'clearance_rule': 3}}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["report", "seeds"])
def test_a_runs_folder_glob_counts_each_file_once_and_leaves_out_perturbation_records(files, command, tmp_path, capsys):
    """`runs/name*.json` matches a --task all run's combined file, its per-task files and their
    `.perturbations.json` records: each results file is read once, the records are left out (and
    said so), and the table is the one of the per-task file alone."""
    from pathlib import Path

    star = files["star"]
    pert = tmp_path / "star.perturbations.json"  # a record the harness wrote (docs/results), beside the run
    pert.write_bytes((Path(__file__).parents[1] / "docs/results/gt_hull_can_inspection.perturbations.json").read_bytes())
    combined = tmp_path / "star_all.json"  # what `--task all` writes beside its per-task files
    combined.write_text(json.dumps({"format": 2, "kind": "combined", "tasks": {TASK: {"json": str(star)}}}))
    alone, globbed = tmp_path / "alone.md", tmp_path / "globbed.md"
    assert main(["eval", command, str(star), "--markdown", str(alone)]) == 0
    capsys.readouterr()
    assert main(["eval", command, str(combined), str(star), str(star), str(pert), "--markdown", str(globbed)]) == 0
    assert f"left out 1 perturbation record(s), not results files: {pert}" in capsys.readouterr().out
    assert globbed.read_text() == alone.read_text()


def test_a_file_that_is_not_a_results_file_is_refused(tmp_path, capsys):
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": 1, "rows": []}))
    assert main(["eval", "report", str(other), "--markdown", str(tmp_path / "b.md")]) == 2
    assert "is not a results file of `opa eval adaptation`" in capsys.readouterr().err
    assert not (tmp_path / "b.md").exists()


def _new_scene_successes(path):
    """(successes, plans) of a file's new scenes, counted from its cells directly."""
    recs = [s for c in json.loads(path.read_text())["cells"].values() for s in c["scenes"] if s["kind"] == "new"]
    return sum(bool(s["preference_success"]) for s in recs), len(recs)


@pytest.mark.parametrize("goal", [0.5, 1.0])
def test_a_seed_spread_counts_every_seeds_new_scenes(files, goal, tmp_path, capsys):
    md, js = tmp_path / "seeds.md", tmp_path / "seeds.json"
    assert main(["eval", "seeds", str(files["star"]), str(files["seed1"]), "--markdown", str(md), "--json", str(js),
                 "--goal", str(goal)]) == 0
    got = json.loads(js.read_text())["tasks"][TASK]
    assert got["seeds"] == [0, 1] and got["protocol"]["hand_model"] == "hull" and "seed" not in got["protocol"]
    (row,) = got["rows"]
    counts = {0: _new_scene_successes(files["star"]), 1: _new_scene_successes(files["seed1"])}
    assert {int(s): (v["successes"], v["plans"]) for s, v in row["per_seed"].items()} == counts
    assert (row["successes"], row["plans"]) == tuple(map(sum, zip(*counts.values())))
    rates = {s: ok / n for s, (ok, n) in counts.items()}
    assert row["lowest_rate"] == min(rates.values()) and rates[row["lowest_seed"]] == row["lowest_rate"]
    assert row["seeds_below_goal"] == [s for s in (0, 1) if rates[s] < goal]
    text = md.read_text()
    assert f"## {TASK} over run seeds 0, 1" in text
    assert f"| Online* | 0.2 | 2 | {row['successes']} / {row['plans']} = " in text
    assert f"| Online* | 0.2 | {counts[0][0]} / {counts[0][1]} | {counts[1][0]} / {counts[1][1]} |" in text


@pytest.mark.parametrize("which, args, message", [
    (("star", "lift"), [], "only the run seed may differ between the files of one spread"),
    (("seed1", "spheres"), [], "differ in ['hand_model']: {'hand_model': 'hull'} vs {'hand_model': 'spheres'}"),
    (("star", "star copy"), [], "is in both"),  # one seed's cells twice: `opa eval report`'s rule
    (("star", "seed1"), ["--goal", "80"], "--goal 80.0: expected a success rate in [0, 1]"),
])
def test_a_seed_spread_of_other_protocols_is_refused(files, which, args, message, tmp_path, capsys):
    md = tmp_path / "out" / "seeds.md"
    assert main(["eval", "seeds", *(str(_file(files, w, tmp_path)) for w in which), "--markdown", str(md), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
