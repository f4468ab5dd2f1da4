"""ManiSkill's conventions, checked on the OPA envs the way a ManiSkill user would use them (issue 16).

* a state from scene A restored in scene B reproduces scene A's observations (state and camera),
  through `set_state_dict`, the flat `set_state` and `reset(options={"reset_to_env_states": ...})`;
* unseeded resets draw fresh scenes from the env's RNG stream, deterministically after a seeded one;
* our env ids work in ManiSkill's own tools from a plain shell (replay tool, demo_random_action),
  with `gym.make_vec` and `mani_skill.utils.registration.make`.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import opa_tasks  # noqa: F401  (registers the tasks)
from opa_tasks.registration import TASKS

TASK_IDS = sorted(TASKS)
TINY_CAMERAS = {"width": 64, "height": 48}


def _flat(obs):
    from mani_skill.utils import common

    return common.flatten_state_dict(obs, use_torch=True)


def _scene_a_then_b(env):
    """Reset into scene A (randomised preference, a few steps so the metric has memory), take its
    state and observation, then reset into a different scene B."""
    u = env.unwrapped
    env.reset(seed=1, options={"scene": "new", "scene_seed": 11, "randomize_preference": True})
    for _ in range(3):
        env.step(_hold_action(u))
    u._pref_met_ever = torch.tensor([True])  # "preference met so far" must travel with the state
    state = u.get_state_dict()
    info_a = {k: v.clone() for k, v in u.evaluate().items()}
    obs_a = u.get_obs(u.get_info())
    a = dict(seed=u.scene_seed, pref=u.preference, goal=u.goal_tcp_pose, info=info_a)
    env.reset(seed=2, options={"scene": "new", "scene_seed": 22})
    return state, obs_a, a


def _hold_action(u):
    """pd_joint_pos action that holds the current joints (the carried object stays put)."""
    from opa.runner import gripper_action

    q = u.agent.robot.get_qpos()[0].cpu().numpy()
    return np.concatenate([q[:7], [gripper_action(u)]]).astype(np.float32)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_state_from_scene_a_restored_in_scene_b_gives_scene_a_observations(task_id, make_task_env):
    env = make_task_env(task_id, "state_dict")
    u = env.unwrapped
    try:
        state, obs_a, a = _scene_a_then_b(env)
        obs_b = u.get_obs(u.get_info())
        assert float((_flat(obs_a) - _flat(obs_b)).abs().max()) > 1e-2, "scenes A and B must differ for the test to mean anything"
        static = [o.name for o in u.catalogue.objects if o.static]
        assert static, "every OPA task has static fixtures (zones, inspector, scanner, tables)"
        assert all(f"{n}_pose" in obs_a["extra"] for n in static)

        u.set_state_dict(state)
        obs = u.get_obs(u.get_info())
        assert torch.equal(_flat(obs), _flat(obs_a))  # bit-exact, goal_pos and static poses included
        assert u.scene_seed == a["seed"] and u.preference == a["pref"]
        assert u.goal_tcp_pose.to_list() == a["goal"].to_list()
        ev = u.evaluate()
        for k in ("distance_to_goal", "distance_to_preference", "preference_met_ever", "success"):
            assert torch.equal(ev[k], a["info"][k]), k
        assert bool(ev["preference_met_ever"][0])

        # the same through ManiSkill's reset_to_env_states and through the flat state vector
        env.reset(seed=3, options={"scene": "new", "scene_seed": 33})
        obs, _ = env.reset(options={"reset_to_env_states": {"env_states": state}})
        assert torch.equal(_flat(obs), _flat(obs_a))
        # the flat vector is float32 (ManiSkill's flatten_state_dict casts), so goal and preference
        # come back to float32 precision there; the dict form above is bit-exact
        flat = u.get_state()
        env.reset(seed=4, options={"scene": "new", "scene_seed": 44})
        u.set_state(flat)
        assert torch.allclose(_flat(u.get_obs(u.get_info())), _flat(obs_a), atol=1e-6, rtol=0)
        assert u.scene_seed == a["seed"] and u.preference.target == a["pref"].target
    finally:
        env.close()


def test_restored_state_reproduces_camera_images(make_task_env):
    """Static fixtures are moved for the renderer too: scene A's images after restoring in scene B."""
    env = make_task_env("OPA-ScanItem-v1", "rgb", sensor_configs=dict(TINY_CAMERAS))
    u = env.unwrapped
    try:
        env.reset(seed=1, options={"scene": "new", "scene_seed": 11})
        state = u.get_state_dict()
        img_a = {k: v["rgb"].clone() for k, v in u.get_obs()["sensor_data"].items()}
        env.reset(seed=2, options={"scene": "new", "scene_seed": 22})
        img_b = {k: v["rgb"].clone() for k, v in u.get_obs()["sensor_data"].items()}
        assert any(not torch.equal(img_a[k], img_b[k]) for k in img_a)
        u.set_state_dict(state)
        img = {k: v["rgb"] for k, v in u.get_obs()["sensor_data"].items()}
        for k in img_a:
            assert torch.equal(img[k], img_a[k]), k
    finally:
        env.close()


def test_bad_task_state_raises_value_error_naming_the_field(make_task_env):
    env = make_task_env("OPA-CanInspection-v1", "state")
    u = env.unwrapped
    try:
        env.reset(seed=0)
        state = u.get_state_dict()
        bad = dict(state, opa_task=dict(state["opa_task"], version=torch.tensor([[7.0]], dtype=torch.float64)))
        with pytest.raises(ValueError, match=r"opa_task/version' is 7.*version 1"):
            u.set_state_dict(bad)
        layout = dict(state["opa_task"]["layout"])
        layout.pop("inspector")
        with pytest.raises(ValueError, match=r"opa_task/layout' must place exactly \[.*'inspector'"):
            u.set_state_dict(dict(state, opa_task=dict(state["opa_task"], layout=layout)))
        with pytest.raises(ValueError, match="flat env state has 3 values"):
            u.set_state(torch.zeros(1, 3))
        # a state without the task part (datasets recorded before task-state version 1) restores the sim only
        old = {k: v for k, v in state.items() if k != "opa_task"}
        u.set_state_dict(old)
        assert u.scene_seed is None
    finally:
        env.close()


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_unseeded_resets_draw_fresh_scenes_deterministically(task_id, make_task_env):
    env = make_task_env(task_id, "state")
    u = env.unwrapped
    try:
        def three():
            out = []
            for _ in range(3):
                obs, _ = env.reset(options={"scene": "new", "randomize_preference": True})
                out.append((u.scene_seed, u.preference, obs.clone()))
            return out

        env.reset(seed=5, options={"scene": "new"})
        first = three()
        seeds = [s for s, _, _ in first]
        assert len(set(seeds)) == 3, seeds
        assert len({p.distance for _, p, _ in first}) == 3
        for i in range(3):
            for j in range(i):
                assert not torch.allclose(first[i][2], first[j][2]), "three unseeded resets must give three different scenes"
        env.reset(seed=5, options={"scene": "new"})  # the same seeded reset -> the same stream
        again = three()
        assert [s for s, _, _ in again] == seeds
        assert all(torch.equal(a[2], b[2]) and a[1] == b[1] for a, b in zip(first, again))
        env.reset(seed=6, options={"scene": "new"})
        assert [s for s, _, _ in three()] != seeds
    finally:
        env.close()


# --- ManiSkill's tools, run the way a ManiSkill user runs them: a plain `python -m` subprocess -----
def _plain_env():
    """The environment of a plain shell: no `import opa_tasks` anywhere. PYTHONPATH is kept only
    so the subprocess runs this checkout (it does not import anything by itself)."""
    import os

    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _hook_installed() -> bool:
    import site
    from pathlib import Path

    return any((Path(d) / "opa_maniskill_gym_envs.pth").is_file() for d in site.getsitepackages())


def _run_tool(args, cwd, timeout=600):
    import subprocess
    import sys

    assert _hook_installed(), ("the start-up hook opa_maniskill_gym_envs.pth is not in site-packages: "
                               "re-install the package (pip install --no-deps --no-build-isolation -e .)")
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=_plain_env(), capture_output=True, text=True,
                          timeout=timeout)


def _copy_shipped(task_id, dst, count=None):
    """A copy of the shipped dataset (optionally its first `count` episodes, to keep the test short)."""
    import json
    import shutil

    from opa_tasks import shipped_dataset

    src = shipped_dataset(task_id)
    h5, js = dst / src.name, dst / src.with_suffix(".json").name
    shutil.copy(src, h5)
    meta = json.loads(src.with_suffix(".json").read_text())
    if count is not None:
        meta["episodes"] = meta["episodes"][:count]
    js.write_text(json.dumps(meta))
    return h5, meta


def _saved(out_h5):
    import h5py

    with h5py.File(out_h5, "r") as f:
        return {k: bool(f[k]["success"][-1]) for k in f}


@pytest.mark.slow
@pytest.mark.parametrize("task_id", TASK_IDS)
def test_replay_tool_from_a_plain_shell_saves_every_successful_episode(task_id, tmp_path):
    """`python -m mani_skill.trajectory.replay_trajectory --traj-path <copy> --use-env-states --save-traj
    -o state`: no --allow-failure, every shipped episode succeeded, so every one must be saved."""
    h5, meta = _copy_shipped(task_id, tmp_path)
    assert all(e["success"] for e in meta["episodes"]), "the shipped episodes succeed under the task's condition"
    r = _run_tool(["mani_skill.trajectory.replay_trajectory", "--traj-path", str(h5), "--use-env-states", "--save-traj",
                   "-o", "state"], tmp_path)
    n = len(meta["episodes"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"Replayed {n} episodes, {n}/{n}=100.00% demos saved" in r.stdout + r.stderr, (r.stdout + r.stderr)[-3000:]
    (out,) = tmp_path.glob("*.state.pd_joint_pos.physx_cpu.h5")
    saved = _saved(out)
    assert len(saved) == n and all(saved.values())
    # the replayed states carry the task state too (so the output replays in its own scene)
    import h5py

    with h5py.File(out, "r") as f:
        assert "opa_task" in f["traj_0"]["env_states"]


@pytest.mark.slow
def test_replay_tool_converts_to_pd_ee_delta_pose_from_a_plain_shell(tmp_path):
    """`-c pd_ee_delta_pose` (replays the actions through ManiSkill's controller conversion, no env
    states): the converted episodes reach the goal with the preference met, so they are saved."""
    task_id = "OPA-CanInspection-v1"
    h5, meta = _copy_shipped(task_id, tmp_path, count=3)
    r = _run_tool(["mani_skill.trajectory.replay_trajectory", "--traj-path", str(h5), "--save-traj",
                   "-c", "pd_ee_delta_pose", "-o", "state"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Replayed 3 episodes, 3/3=100.00% demos saved" in r.stdout + r.stderr, (r.stdout + r.stderr)[-3000:]
    (out,) = tmp_path.glob("*.state.pd_ee_delta_pose.physx_cpu.h5")
    saved = _saved(out)
    assert len(saved) == 3 and all(saved.values())
    import json

    assert json.loads(out.with_suffix(".json").read_text())["episodes"][0]["control_mode"] == "pd_ee_delta_pose"


def test_demo_random_action_from_a_plain_shell(tmp_path):
    r = _run_tool(["mani_skill.examples.demo_random_action", "-e", "OPA-CupLowTable-v1", "--render-backend", "cpu",
                   "-o", "state"], tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "truncated tensor([True])" in r.stdout  # ran its 200 steps to the time limit


def test_maniskill_trajectory_dataset_success_only_reads_the_shipped_dataset():
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset

    from opa_tasks import shipped_dataset

    for task_id in TASK_IDS:
        ds = ManiSkillTrajectoryDataset(str(shipped_dataset(task_id)), success_only=True)
        assert len(ds) > 0 and ds.success is not None and ds.fail is not None
        assert bool(ds.success.any()) and not bool(ds.fail.any())


def test_plain_gymnasium_import_knows_the_ids_without_the_simulator(tmp_path):
    """Only `import gymnasium` in a fresh interpreter: the ids are there (start-up hook), nothing heavy is imported."""
    import subprocess
    import sys

    assert _hook_installed(), "the start-up hook is not installed (pip install --no-deps --no-build-isolation -e .)"
    code = ("import sys, gymnasium as gym; ids = sorted(k for k in gym.registry if k.startswith('OPA-')); "
            "print(ids, 'mani_skill' in sys.modules, 'sapien' in sys.modules, 'torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], env=_plain_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"{TASK_IDS} False False False"


def test_maniskill_registry_and_make_vec_before_the_first_make():
    """Lazy entries behave like ManiSkill's own: `mani_skill.utils.registration.make` works before
    any task module is imported, and `gym.make_vec` gives the same answer as for PickCube-v1."""
    import subprocess
    import sys

    code = """
import gymnasium as gym, opa_tasks
from mani_skill.utils.registration import REGISTERED_ENVS, make
import mani_skill.envs  # PickCube-v1, for comparison
assert "opa_tasks.scan_item" not in __import__("sys").modules
env = make("OPA-ScanItem-v1", obs_mode="state")
print(type(env).__name__, type(REGISTERED_ENVS["OPA-ScanItem-v1"]).__name__)
env.close()
def vec(i):
    try:
        v = gym.make_vec(i, obs_mode="state"); out = type(v).__name__; v.close(); return out
    except gym.error.Error as e:
        return "Error: " + str(e)[:60]
print(vec("OPA-CanInspection-v1") == vec("PickCube-v1"), vec("OPA-CanInspection-v1"))
from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv
v = ManiSkillVectorEnv(gym.make("OPA-CupLowTable-v1", obs_mode="state"))
print(type(v).__name__, v.num_envs, tuple(v.reset(seed=0)[0].shape))
"""
    r = subprocess.run([sys.executable, "-c", code], env=_plain_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "ScanItemEnv EnvSpec"  # made through ManiSkill's registry; the real spec replaced the lazy one
    assert lines[1].startswith("True Error: Cannot use `vector_entry_point`"), lines[1]
    assert lines[2].startswith("ManiSkillVectorEnv 1 (1,")


def test_old_format_datasets_still_load_and_replay_newer_ones_are_refused(tmp_path):
    """A format-1 dataset (env states without the task state) loads and replays with our tools; a
    format this code does not know is refused with the version named."""
    import h5py

    from opa.dataset.format import load_dataset
    from opa.dataset.record import replay_dataset

    h5, meta = _copy_shipped("OPA-CupLowTable-v1", tmp_path, count=1)
    with h5py.File(h5, "a") as f:
        for k in list(f):
            if k != "traj_0":
                del f[k]
        del f["traj_0/env_states/opa_task"]
        f["traj_0/perturbation"].attrs["format_version"] = 1
    rep = replay_dataset(h5, "OPA-CupLowTable-v1")
    assert rep.ok and rep.episodes == 1, rep.to_dict()
    with h5py.File(h5, "a") as f:
        f["traj_0/perturbation"].attrs["format_version"] = 3
    with pytest.raises(ValueError, match=r"traj_0/perturbation\.format_version is 3; this opa reads format versions \[1, 2\]"):
        load_dataset(h5)
