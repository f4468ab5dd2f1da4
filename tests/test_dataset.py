"""Perturbation-replay dataset: ManiSkill trajectory format + perturbation group; record, replay, bad files."""
import hashlib
import json
import shutil

import h5py
import pytest

from opa.dataset.format import load_dataset
from opa_tasks import shipped_dataset

TASK = "OPA-CanInspection-v1"
TASKS = ("OPA-CanInspection-v1", "OPA-ScanItem-v1", "OPA-CupLowTable-v1")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two freshly recorded episodes. The policy that drives the robot before the human steps in
    is a fixed-seed OPA network (any driver will do: the file format is under test here)."""
    import torch

    from opa.dataset.record import record_dataset
    from policies.opa.agent import OPAAgent
    from policies.opa.model import OPAPolicy, PolicyConfig

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("ds") / "can.h5"
    record_dataset(TASK, 2, 5, out, agent=OPAAgent(OPAPolicy(PolicyConfig(), seed=0), step_m=0.01))
    return out


def _copy(src, dst_dir, name="copy.h5"):
    dst = dst_dir / name
    shutil.copy(src, dst)
    shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_record_then_replay_reproduces_states(recorded):
    from opa.dataset.record import replay_dataset

    ds = load_dataset(recorded, TASK)
    assert len(ds.episodes) == 2 and ds.env_id == TASK
    for e in ds.episodes:
        p = e.perturbation
        assert e.reset_kwargs["options"] == {"scene": "train"}
        assert 0 < p.start_step < p.end_step < e.elapsed_steps  # after the correction the policy carries on to the goal
        assert p.preference is not None and p.preference.target == "inspector"
    rep = replay_dataset(recorded)
    assert rep.ok, rep.to_dict()
    assert rep.steps == sum(e.elapsed_steps for e in ds.episodes)


def test_maniskill_reads_the_file(recorded):
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset

    d = ManiSkillTrajectoryDataset(str(recorded))
    ds = load_dataset(recorded)
    assert len(d) == sum(e.elapsed_steps for e in ds.episodes)
    assert d.env_id == TASK
    assert tuple(d[0]["action"].shape) == (8,)


def test_replay_detects_a_tampered_action(recorded, tmp_path):
    from opa.dataset.record import replay_dataset

    bad = _copy(recorded, tmp_path)
    with h5py.File(bad, "a") as f:
        f["traj_0/actions"][3, 1] += 0.3  # joint 2 target off by 0.3 rad
    assert not replay_dataset(bad).ok


def test_truncated_or_corrupted_files_are_refused(recorded, tmp_path):
    trunc = _copy(recorded, tmp_path, "trunc.h5")
    data = trunc.read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="trunc.h5"):
        load_dataset(trunc)
    broken = _copy(recorded, tmp_path, "broken.h5")
    broken.with_suffix(".json").write_text('{"env_info": {"env_id": ')
    with pytest.raises(ValueError, match=r"broken\.json.*not valid JSON"):
        load_dataset(broken)


def test_record_never_overwrites_without_permission(recorded, tmp_path):
    from opa.dataset.record import record_dataset

    target = _copy(recorded, tmp_path, "keep.h5")
    before = (_sha(target), _sha(target.with_suffix(".json")))
    with pytest.raises(ValueError, match="keep.h5.*already exists"):
        record_dataset(TASK, 1, 0, target, agent=None)
    assert (_sha(target), _sha(target.with_suffix(".json"))) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.h5", "keep.json"]  # no temp leftovers


def test_dataset_of_another_task_is_refused(recorded):
    with pytest.raises(ValueError, match="env_info.env_id.*OPA-CanInspection-v1.*OPA-ScanItem-v1"):
        load_dataset(recorded, "OPA-ScanItem-v1")


def test_missing_perturbation_group_is_refused(recorded, tmp_path):
    bad = _copy(recorded, tmp_path)
    with h5py.File(bad, "a") as f:
        del f["traj_1/perturbation"]
    with pytest.raises(ValueError, match=r"copy\.h5.*traj_1/perturbation missing"):
        load_dataset(bad)


def test_perturbation_outside_workspace_is_refused(recorded, tmp_path):
    bad = _copy(recorded, tmp_path)
    with h5py.File(bad, "a") as f:
        f["traj_0/perturbation/poses"][-1, :3] = [2.0, 0.0, 0.3]  # 2.6 m from the robot's shoulder
    with pytest.raises(ValueError, match=r"copy\.h5.*traj_0/perturbation/poses.*outside the Panda's workspace"):
        load_dataset(bad)


@pytest.mark.parametrize("task", TASKS)
def test_shipped_dataset(task):
    ds = load_dataset(shipped_dataset(task), task)
    assert len(ds.episodes) >= 10
    assert all(e.reset_kwargs["options"]["scene"] == "train" for e in ds.episodes)
    assert all(e.perturbation.scene_seed is None for e in ds.episodes)
    assert len({e.perturbation.preference for e in ds.episodes}) == 1
    # corrections go somewhere: start and end differ
    assert min(e.perturbation.start.distance_to(e.perturbation.end) + e.perturbation.start.angle_to(e.perturbation.end)
               for e in ds.episodes) > 0.01


def test_shipped_dataset_replays():
    from opa.dataset.record import replay_dataset

    rep = replay_dataset(shipped_dataset(TASK), TASK)
    assert rep.ok, rep.to_dict()


def test_cli_info_and_clear_error(recorded, tmp_path, capsys):
    from opa.cli import main

    assert main(["dataset", "info", str(recorded), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 2 and info["env_id"] == TASK
    trunc = _copy(recorded, tmp_path, "t.h5")
    trunc.write_bytes(trunc.read_bytes()[:1000])
    assert main(["dataset", "info", str(trunc)]) == 2
    assert "t.h5" in capsys.readouterr().err


def test_record_with_a_custom_preference(tmp_path, capsys):
    """`opa dataset record --preference` takes the same JSON as `opa demo`; the human corrects toward it."""
    import torch

    from opa.cli import main
    from opa.dataset.record import record_dataset
    from opa_tasks.preference import Preference
    from policies.opa.agent import OPAAgent
    from policies.opa.model import OPAPolicy, PolicyConfig

    out = tmp_path / "pref.h5"
    assert main(["dataset", "record", "--task", TASK, "--n", "1", "--out", str(out), "--preference", '{"distanse": 0.25}']) == 2
    assert "distanse" in capsys.readouterr().err and not out.exists()
    torch.manual_seed(0)
    pref = Preference.from_json('{"distance": 0.25}', base=load_dataset(shipped_dataset(TASK), TASK).episodes[0].perturbation.preference)
    record_dataset(TASK, 1, 5, out, agent=OPAAgent(OPAPolicy(PolicyConfig(), seed=0), step_m=0.01), preference=pref)
    (ep,) = load_dataset(out, TASK).episodes
    assert ep.perturbation.preference == pref and ep.perturbation.preference.distance == 0.25
    assert ep.reset_kwargs["options"]["preference"]["distance"] == 0.25  # so a replay resets to the same preference
