"""`opa eval adaptation` harness: deterministic per seed, resumable, refuses foreign files and bad input."""
import json
from dataclasses import replace

import pytest

from opa.cli import main
from opa.evaluation.config import EvalConfig
from opa.evaluation.harness import prepare, run
from opa.evaluation.metrics import METRICS
from opa.evaluation.report import write_outputs

TASK = "OPA-CanInspection-v1"
CFG = EvalConfig(task=TASK, methods=("online_star", "unified"), budgets=(0.2, 0.4), scenes=1, trials=1, seed=0,
                 steps=20)  # 20 waypoints: enough to turn the can 90 deg towards the inspector and back


@pytest.fixture(scope="module")
def work():
    return prepare(CFG, None, log=lambda *_: None)


@pytest.fixture(scope="module")
def reference(work, tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.json"
    run(CFG, path, progress=False, log=lambda *_: None, work=work)
    return json.loads(path.read_text())


def test_results_shape_and_outputs(reference, tmp_path):
    res = reference["results"]
    assert set(res) == {"online_star", "unified"}
    for m in res:
        assert set(res[m]) == {"0.2", "0.4"}
        for b in res[m]:
            for kind in ("original", "new"):
                for metric in METRICS:
                    s = res[m][b][kind][metric]
                    assert set(s) == {"mean", "std", "n"} and s["n"] == 1
    outs = write_outputs(reference, tmp_path / "r.json", tmp_path / "plots", None)
    assert "| Online* | 0.2 |" in (tmp_path / "r.md").read_text()
    for p in outs["plots"]:
        assert (tmp_path / "plots" / p.split("/")[-1]).stat().st_size > 10_000


def test_misses_by_cause_account_for_every_new_scene_plan_that_fails(reference):
    """The markdown's miss breakdown counts each failed new-scene plan once, by its first cause."""
    from opa.evaluation.report import markdown_table, miss_cause, miss_causes
    from opa.evaluation.results import scene_records
    from opa_tasks.collision import PARTS

    for m, per_budget in reference["results"].items():
        for b, r in per_budget.items():
            n, by = miss_causes(reference, m, b)
            s = r["new"]["preference_success"]
            assert n == s["n"] and sum(by.values()) == round(n * (1 - s["mean"]))
            for rec in scene_records(reference["cells"].values(), m, float(b), 1, "new"):
                assert (rec["collision_part"] in PARTS) == rec["collided"]
    rec = dict(scene_records(reference["cells"].values(), "unified", 0.2, 1, "new")[0])
    rec.update(preference_success=False, collided=True, collision_object="inspector", collision_part="gripper")
    assert miss_cause(rec) == "inspector (gripper)"
    rec.update(collided=False, goal_reached=True)
    assert miss_cause(rec) == "preference not met"
    rec.pop("collision_part")  # a file written before parts were recorded
    rec.update(collided=True)
    assert miss_cause(rec) == "inspector (?)"
    table = markdown_table(reference)
    assert ("New-scene misses by cause" in table) == any(miss_causes(reference, m, b)[1] for m in reference["results"]
                                                         for b in reference["results"][m])


def test_same_seed_same_numbers(work, reference, tmp_path):
    path = tmp_path / "again.json"
    run(CFG, path, progress=False, log=lambda *_: None, work=work)
    assert json.loads(path.read_text())["results"] == reference["results"]


def test_resumed_run_matches_uninterrupted_and_skips_finished_cells(work, reference, tmp_path):
    path = tmp_path / "resumed.json"
    path.write_text(json.dumps(reference))
    doc = json.loads(path.read_text())
    lost = "unified|0.4|0"  # as if the run was killed before this cell finished
    kept = doc["cells"]["online_star|0.2|0"]
    del doc["cells"][lost]
    path.write_text(json.dumps(doc))
    run(CFG, path, progress=False, log=lambda *_: None, work=work)
    again = json.loads(path.read_text())
    assert again["results"] == reference["results"]
    assert again["cells"]["online_star|0.2|0"] == kept  # finished cells are not recomputed
    assert lost in again["cells"]


def test_results_file_of_another_configuration_is_refused_untouched(reference, tmp_path):
    path = tmp_path / "other.json"
    path.write_text(json.dumps(reference))
    before = path.read_bytes()
    for other in (replace(CFG, seed=1), replace(CFG, poses="perception"), replace(CFG, clock="wall"),
                  replace(CFG, fixture_clearance="lift"),  # lifted plans are other numbers
                  replace(CFG, hand_model="spheres")):  # so are collisions of another hand (CFG's: the hull)
        with pytest.raises(ValueError, match="another configuration"):
            run(other, path, progress=False, log=lambda *_: None)
    assert path.read_bytes() == before


def test_results_of_other_scenes_are_refused_untouched(work, reference, tmp_path):
    """A scene label names a sampler draw, not a scene: when a task's scene rules change, "new-1000" is
    another scene. The file records the digest of its scenes' contents; resuming it on other scenes
    is refused untouched, and so is merging it with a run on other scenes. A file of before the
    digest is compared by its labels, resumed, and given the digest."""
    from opa.evaluation.merge import merge
    from opa.evaluation.scenes import layouts_sha256

    digest = reference["scenes"]["layouts_sha256"]
    assert digest == layouts_sha256(list(work.scenes)) and len(digest) == 64
    moved = dict(work.scenes[1].gt_poses)
    name = sorted(moved)[0]
    moved[name] = replace(moved[name], p=moved[name].p + [1e-3, 0.0, 0.0])  # one object 1 mm away
    assert layouts_sha256([work.scenes[0], replace(work.scenes[1], gt_poses=moved)]) != digest
    moved[name] = replace(moved[name], p=moved[name].p - [1e-3 - 1e-8, 0.0, 0.0])  # float noise is not another scene
    assert layouts_sha256([work.scenes[0], replace(work.scenes[1], gt_poses=moved)]) == digest

    quiet = dict(progress=False, log=lambda *_: None, work=work)
    doc = json.loads(json.dumps(reference))
    del doc["cells"]["unified|0.4|0"]  # a cell left to run
    path = tmp_path / "older_scenes.json"
    for key, value in (("layouts_sha256", "0" * 64), ("kept", ["new-999"])):
        other = json.loads(json.dumps(doc))
        other["scenes"][key] = value  # as if written before a task's scene rules changed
        path.write_text(json.dumps(other))
        before = path.read_bytes()
        with pytest.raises(ValueError, match=rf"computed on other scenes .*differ in \['{key}'\].*Nothing was overwritten"):
            run(CFG, path, **quiet)
        assert path.read_bytes() == before
    other = json.loads(json.dumps(reference))
    other["scenes"]["layouts_sha256"] = "0" * 64
    with pytest.raises(ValueError, match="computed on different scenes"):
        merge([("a.json", reference), ("b.json", other)])
    del doc["scenes"]["layouts_sha256"]  # written before the digest was recorded
    path.write_text(json.dumps(doc))
    run(CFG, path, **quiet)
    again = json.loads(path.read_text())
    assert again["scenes"]["layouts_sha256"] == digest and again["results"] == reference["results"]


def test_results_record_method_settings_and_a_changed_method_is_refused(work, reference, tmp_path):
    """Each built-in method's settings (work costs, hyperparameters; OPA's adaptation config) are part
    of the identity: cells of a method whose settings changed are not resumed into; another
    method's run leaves them alone; a file that records none (written before) adopts this run's."""
    from policies.baselines import method_class
    from policies.baselines.opa_method import OPAMethod
    from policies.opa.adapt import AdaptConfig

    assert reference["config"]["method_settings"] == {m: method_class(m).settings() for m in CFG.methods}
    assert reference["config"]["method_settings"]["unified"]["members"] == 5
    opa = OPAMethod.settings()
    assert opa["adapt"]["line_scan"] == AdaptConfig().line_scan and "seed" not in opa["adapt"]
    assert opa["work_cost_s"] == {"adapt_iter": OPAMethod.WORK_COST_S["adapt_iter"]}
    quiet = dict(progress=False, log=lambda *_: None, work=work)
    path = tmp_path / "older_unified.json"
    doc = json.loads(json.dumps(reference))
    doc["config"]["method_settings"]["unified"]["members"] = 3  # cells of an older Unified
    path.write_text(json.dumps(doc))
    before = path.read_bytes()
    with pytest.raises(ValueError, match=r"differs in \['method_settings'\]") as err:
        run(CFG, path, **quiet)
    assert "'members': 3" in str(err.value) and "'members': 5" in str(err.value) and "--rerun" in str(err.value)
    assert path.read_bytes() == before
    run(replace(CFG, methods=("online_star",)), path, **quiet)  # its cells are done: nothing recomputed
    after = json.loads(path.read_text())
    assert after["config"]["method_settings"]["unified"]["members"] == 3  # the file still says what made them
    assert after["cells"] == reference["cells"]
    from opa.evaluation.results import forget_method_cells

    assert sorted(forget_method_cells(path, ["unified"])) == ["unified|0.2|0", "unified|0.4|0"]  # --rerun unified
    run(CFG, path, **quiet)
    again = json.loads(path.read_text())
    assert again["results"] == reference["results"]
    assert again["config"]["method_settings"] == reference["config"]["method_settings"]
    del doc["config"]["method_settings"]
    legacy = tmp_path / "legacy.json"
    legacy.write_text(json.dumps(doc))
    run(CFG, legacy, **quiet)
    assert json.loads(legacy.read_text())["config"]["method_settings"] == reference["config"]["method_settings"]


@pytest.mark.parametrize("argv, message", [
    (["--methods", "opa,bogus"], "unknown method"),
    (["--task", "OPA-Nope-v1"], "unknown task"),
    (["--budgets", "1,0"], "must be > 0"),
    (["--budgets", "-3"], "must be > 0"),
    (["--preference", '{"distance": 0.2,'], "not valid JSON"),
    (["--preference", '{"distanc": 0.2}'], "unknown preference key"),
    (["--preference", '{"target": "moon"}'], "allowed"),
    (["--methods", "online_star", "--rerun", "opa"], "not among --methods"),
])
def test_bad_input_is_a_clear_error(argv, message, tmp_path, capsys):
    out = tmp_path / "bad.json"
    assert main(["eval", "adaptation", "--json", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
