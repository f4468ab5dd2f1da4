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
