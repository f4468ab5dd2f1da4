"""The policy's CLI commands on the shipped checkpoints: eval synthetic JSON keys, bench keys, viz PNGs, bad input."""
from __future__ import annotations

import json

import pytest

from opa.cli import main
from checkpoints import DEFAULT_MANIFEST

SHIPPED_DIR = DEFAULT_MANIFEST.parent

CK3 = str(SHIPPED_DIR / "opa_3d.pt")
CK2 = str(SHIPPED_DIR / "opa_2d.pt")


def test_eval_synthetic_writes_before_and_after_metrics(tmp_path):
    out = tmp_path / "eval.json"
    assert main(["eval", "synthetic", "--checkpoint", CK3, "--n", "6", "--seed", "5", "--budget", "1.0",
                 "--json", str(out), "--no-progress"]) == 0
    res = json.loads(out.read_text())
    for block in ("before", "after"):
        for key in ("position_correct_rate", "rotation_error_deg_median", "rotation_error_deg_p90"):
            assert isinstance(res[block][key], float)
    assert 0.0 <= res["after"]["position_correct_rate"] <= 1.0
    assert res["after"]["rotation_error_deg_median"] < res["before"]["rotation_error_deg_median"]
    assert 0 < res["adapt_time_s_median"] <= 1.5  # the budget is 1 s (+ one iteration)
    assert len(res["scenes"]) == 6 and {r["kind"] for r in res["scenes"]} <= {"attract", "repel"}


def test_eval_synthetic_is_deterministic_per_seed(tmp_path):
    rows = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.json"
        main(["eval", "synthetic", "--checkpoint", CK2, "--n", "3", "--seed", "9", "--budget", "5",
              "--json", str(out), "--no-progress"])
        rows.append([(r["kind"], round(r["min_dist_before"], 6)) for r in json.loads(out.read_text())["scenes"]])
    assert rows[0] == rows[1]


def test_bench_policy_reports_forward_time_per_object_count(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "policy", "--checkpoint", CK3, "--json", str(out), "--repeats", "5", "--scenes", "1"]) == 0
    res = json.loads(out.read_text())
    assert set(res["forward_ms_median"]) == {"1", "4", "8", "16"}
    assert all(v > 0 for v in res["forward_ms_median"].values())
    # the forward is many tiny ops: in those units it is the ms figure over the host's op time
    assert res["torch_op_us_median"] > 0 and set(res["forward_in_torch_ops"]) == set(res["forward_ms_median"])
    for n, ms in res["forward_ms_median"].items():
        assert res["forward_in_torch_ops"][n] == pytest.approx(1e3 * ms / res["torch_op_us_median"])
        assert res["forward_in_torch_ops"][n] > 10  # two relation networks are far more than ten small ops
    assert set(res["adapt_s_median_vs_restarts"]) == {"1", "2", "4", "8", "16"}


def test_viz_writes_the_rollout_and_sweep_pngs(tmp_path):
    assert main(["viz", "--checkpoint", CK2, "--out", str(tmp_path)]) == 0
    for name in ("policy_rollouts.png", "policy_feature_sweep.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_bad_input_is_reported_with_exit_code_2(tmp_path, capsys):
    assert main(["viz", "--checkpoint", CK3, "--out", str(tmp_path)]) == 2
    assert "2-D policy" in capsys.readouterr().err
    assert main(["eval", "synthetic", "--checkpoint", str(tmp_path / "nope.pt")]) == 2
    assert main(["eval", "synthetic", "--checkpoint", CK3, "--n", "0"]) == 2
    # an explicit --n 0 is an error, not the default size
    assert main(["data", "generate", "--n", "0", "--out", str(tmp_path / "data"), "--no-progress"]) == 2
    assert not (tmp_path / "data").exists()
