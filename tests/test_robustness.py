"""`opa eval robustness`: zero noise is the gt run exactly; large noise costs OPA its success; the
noise model; bad grids refused."""
import json
import numpy as np
import pytest

from opa.cli import main
from opa.evaluation.noise import noised_graph
from opa.evaluation.robustness import NoiseLevel, level_path
from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph

# ScanItem, OPA at 1 s on 4 new scenes, seeds 0 / 1 / 2, with the shipped opa_3d (sha256 fffa0595…,
# issue 11's fourth round): success 0.50 / 0.75 / 0.75 without noise, 0.00 / 0.25 / 0.00 at 20 deg
# rotation noise, combined loss 0.230 -> 0.650, 0.091 -> 0.551, 0.076 -> 0.937: the scanner's
# orientation preference breaks. (Third round: 0.50 / 0.75 / 0.75 -> 0.00 / 0.00 / 0.00; second
# round 0.25 / 0.50 / 0.75 -> 0.00; with an earlier checkpoint 1.00 / 0.50 / 1.00 -> 0.00, when this
# test used seed 0.)
COMMON = ["--task", "OPA-ScanItem-v1", "--methods", "opa", "--budgets", "1", "--scenes", "4", "--trials", "1",
          "--steps", "20", "--seed", "2", "--no-progress"]


def test_zero_noise_is_the_gt_run_exactly_and_rotation_noise_breaks_opa(tmp_path, capsys):
    summary_path, gt_path = tmp_path / "rob.json", tmp_path / "gt.json"
    assert main(["eval", "robustness", *COMMON, "--noise-pos-mm", "0", "--noise-rot-deg", "0,20",
                 "--json", str(summary_path), "--plots", str(tmp_path / "plots")]) == 0
    assert main(["eval", "adaptation", *COMMON, "--poses", "gt", "--json", str(gt_path)]) == 0
    summary = json.loads(summary_path.read_text())
    zero = json.loads(level_path(summary_path, NoiseLevel(0, 0, 0)).read_text())
    gt = json.loads(gt_path.read_text())
    assert zero["results"] == gt["results"] and zero["config"] == gt["config"]  # the same run, the same identity

    rows = {(r["noise_pos_mm"], r["noise_rot_deg"], r["drop_rate"]): r for r in summary["rows"]}
    assert set(rows) == {(0.0, 0.0, 0.0), (0.0, 20.0, 0.0)}
    for r in rows.values():
        assert set(r) >= {"method", "noise_pos_mm", "noise_rot_deg", "drop_rate", "preference_success",
                          "combined_loss", "n"} and r["method"] == "opa" and r["n"] == 4
    clean, noisy = rows[(0.0, 0.0, 0.0)], rows[(0.0, 20.0, 0.0)]
    assert clean["preference_success"] == gt["results"]["opa"]["1"]["new"]["preference_success"]["mean"]
    assert clean["preference_success"] >= 0.5 and noisy["preference_success"] <= clean["preference_success"] - 0.5
    assert noisy["combined_loss"] > clean["combined_loss"] + 0.1
    noisy_file = json.loads(level_path(summary_path, NoiseLevel(0, 20, 0)).read_text())
    assert noisy_file["config"]["pose_noise"] == {"noise_pos_mm": 0.0, "noise_rot_deg": 20.0, "drop_rate": 0.0}
    assert summary["config"]["noise_rot_deg"] == [0.0, 20.0] and summary["config"]["methods"] == ["opa"]
    assert (tmp_path / "plots" / "robustness.png").stat().st_size > 10_000
    assert "| opa | 1 | 0 | 20 | 0 |" in (tmp_path / "rob.md").read_text()


def _graph():
    def node(i, name, p):
        return ObjectNode(i, name, Pose(np.array(p, float), np.array([1.0, 0, 0, 0])), 0.1)

    return SceneGraph((node(0, "can", [0, 0, 0.5]), node(1, "a", [0.4, 0, 0.1]), node(2, "b", [0.4, 0.3, 0.1]),
                       node(3, "c", [0.2, -0.3, 0.1])), source="ground_truth")


def test_noise_model_scales_one_draw_spares_the_carried_object_and_drops():
    g = _graph()
    small = noised_graph(g, "can", (5.0, 2.0, 0.0), seed=0, scene="new-1000")
    big = noised_graph(g, "can", (50.0, 20.0, 0.0), seed=0, scene="new-1000")
    assert small.get("can") is g.get("can") and big.get("can") is g.get("can")
    for name in ("a", "b", "c"):
        d_small = small.get(name).pose.p - g.get(name).pose.p
        d_big = big.get(name).pose.p - g.get(name).pose.p
        np.testing.assert_allclose(d_big, 10 * d_small, atol=1e-12)  # common random numbers: one draw, scaled
        assert np.linalg.norm(d_small) > 0
        assert abs(big.get(name).pose.angle_to(g.get(name).pose) - 10 * small.get(name).pose.angle_to(g.get(name).pose)) < 1e-7
    other = noised_graph(g, "can", (5.0, 2.0, 0.0), seed=1, scene="new-1000")  # seeded by the run seed
    assert not np.allclose(other.get("a").pose.p, small.get("a").pose.p)
    gone = noised_graph(g, "can", (0.0, 0.0, 1.0), seed=0, scene="new-1000")
    assert gone.names() == ("can",) and set(gone.missing) == {"a", "b", "c"}


@pytest.mark.parametrize("argv, message", [
    (["--noise-pos-mm", "0,-5"], "--noise-pos-mm: every value must be in [0, 1000] mm"),
    (["--noise-rot-deg", "x"], "--noise-rot-deg: 'x' is not a number"),
    (["--drop-rate", "0,1.5"], "--drop-rate: every value must be in [0, 1]"),
    (["--methods", "opa,nosuchpkg:M"], "cannot import module 'nosuchpkg'"),
    (["--budgets", "0"], "must be > 0"),
])
def test_bad_robustness_input_is_a_clear_error_and_writes_nothing(argv, message, tmp_path, capsys):
    out = tmp_path / "out" / "rob.json"
    assert main(["eval", "robustness", "--json", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
