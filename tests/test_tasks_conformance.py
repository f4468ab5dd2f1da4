"""Conformance tests run on every registered OPA-* env: a new task is checked with no extra code."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import opa_tasks  # noqa: F401  (registers the tasks)
from opa_tasks.visibility import expected_visible
from perception.marker_detection import detect_markers

TASK_IDS = sorted(k for k in gym.registry if k.startswith("OPA-"))
EVAL_KEYS = ("distance_to_preference", "angle_error", "goal_reached", "success")


@pytest.fixture(scope="module", params=TASK_IDS)
def envs(request, make_task_env):
    """(rgbd env at the default 640x480, state env) for one task, built once per task."""
    rgbd = make_task_env(request.param, "rgbd", sensor_configs={})
    state = make_task_env(request.param, "state")
    yield rgbd, state
    rgbd.close()
    state.close()


def test_all_three_tasks_registered():
    assert {"OPA-CanInspection-v1", "OPA-ScanItem-v1", "OPA-CupLowTable-v1"} <= set(TASK_IDS)


def test_seeded_reset_is_deterministic(envs):
    _, env = envs
    u = env.unwrapped
    obs_a, _ = env.reset(seed=7, options={"scene": "new", "scene_seed": 11})
    poses_a = u.ground_truth_poses()
    env.reset(seed=1)  # something else in between
    train = u.ground_truth_poses()
    obs_b, _ = env.reset(seed=7, options={"scene": "new", "scene_seed": 11})
    poses_b = u.ground_truth_poses()
    assert torch.equal(obs_a, obs_b)
    for name in poses_a:
        assert np.allclose(poses_a[name].to_list(), poses_b[name].to_list(), atol=1e-6), name
    assert u.scene_seed == 11
    moved = [n for n in poses_a if n != u.carried_name and poses_a[n].distance_to(train[n]) > 1e-3]
    assert moved, "a new scene must move something relative to the training scene"
    env.reset(seed=2, options={"scene": "new", "scene_seed": 12})
    other = u.ground_truth_poses()
    assert any(other[n].distance_to(poses_a[n]) > 1e-3 for n in moved)


def test_state_obs_shapes_and_dtypes(envs):
    _, env = envs
    obs, info = env.reset(seed=0)
    assert obs.dtype == torch.float32 and obs.ndim == 2 and obs.shape[0] == 1
    assert obs.shape[1:] == env.observation_space.shape[1:]
    assert torch.isfinite(obs).all()


def test_rgbd_obs_shapes_and_dtypes(envs):
    env, _ = envs
    obs, _ = env.reset(seed=0)
    cams = obs["sensor_data"]
    assert len(cams) >= 2
    for cam, data in cams.items():
        assert data["rgb"].shape == (1, 480, 640, 3) and data["rgb"].dtype == torch.uint8, cam
        assert data["depth"].shape == (1, 480, 640, 1) and data["depth"].dtype == torch.int16, cam
        assert (data["depth"] > 0).float().mean() > 0.9, f"{cam} sees mostly nothing"
        p = obs["sensor_param"][cam]
        assert p["intrinsic_cv"].shape == (1, 3, 3) and p["extrinsic_cv"].shape == (1, 3, 4)


def test_random_actions_no_nan_and_metrics(envs):
    _, env = envs
    env.reset(seed=3, options={"scene": "new", "scene_seed": 3})
    env.action_space.seed(0)
    for _ in range(8):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert torch.isfinite(obs).all()
        for k in EVAL_KEYS:
            assert k in info, k
            assert info[k].shape == (1,)
        assert np.isfinite(float(info["distance_to_preference"])) and 0 <= float(info["angle_error"]) <= np.pi + 1e-6
        assert info["success"].dtype == torch.bool and info["goal_reached"].dtype == torch.bool


def test_carried_object_stays_in_hand_through_scripted_move(envs):
    _, env = envs
    u = env.unwrapped
    env.reset(seed=0)
    q_start = u.agent.robot.get_qpos()[0, :7].numpy()
    q_goal = u._ik(u.goal_tcp_pose)[:7]
    start_tcp = u.tcp_pose()
    errs = []
    for i in range(1, 41):
        q = q_start + (q_goal - q_start) * min(1.0, i / 30)
        env.step(np.concatenate([q, [-0.01]]).astype(np.float32))  # gripper squeezing: must not matter
        rel = u.tcp_pose().inv() * u.carried_pose()
        errs.append(max(rel.distance_to(u.carried_offset), rel.angle_to(u.carried_offset)))
    assert u.tcp_pose().distance_to(start_tcp) > 0.3, "the scripted move did not move the arm"
    assert max(errs) < 1e-4
    info = u.evaluate()
    assert bool(info["goal_reached"]), f"scripted move ended {float(info['distance_to_goal']):.3f} m from the goal"


def test_every_visible_marker_is_detected_at_reset(envs):
    env, _ = envs
    u = env.unwrapped
    for seed, options in ((0, None), (1, {"scene": "new", "scene_seed": 101}), (2, {"scene": "new", "scene_seed": 202})):
        obs, _ = env.reset(seed=seed, options=options)
        expected = expected_visible(env, obs)
        assert expected, "no marker is clearly visible in any camera"
        by_cam = {cam: {d.tag_id: d for d in detect_markers(obs["sensor_data"][cam]["rgb"][0].numpy())} for cam in obs["sensor_data"]}
        detected_anywhere = {t for dets in by_cam.values() for t in dets}
        missed = sorted({e.tag_id for e in expected} - detected_anywhere)
        assert not missed, f"seed {seed}: markers {missed} should be visible but were not detected"
        for e in expected:  # where detected, corners must match ground truth (not mirrored, not rotated)
            d = by_cam[e.camera].get(e.tag_id)
            if d is not None:
                assert np.abs(d.corners - e.corners_px).max() < 3.0, (e.camera, e.tag_id)
        assert detected_anywhere <= set(u.catalogue.tag_ids())


def test_bad_reset_options_raise_value_error(envs):
    _, env = envs
    u = env.unwrapped
    with pytest.raises(ValueError, match="scen"):
        env.reset(options={"scen": "new"})
    with pytest.raises(ValueError, match="'train', 'new'"):
        env.reset(options={"scene": "moon"})
    with pytest.raises(ValueError, match="scene_seed"):
        env.reset(options={"scene": "new", "scene_seed": -1})
    with pytest.raises(ValueError, match=f"unicorn.*{u.DEFAULT_PREFERENCE.target}"):
        env.reset(options={"preference": {"target": "unicorn"}})
    with pytest.raises(ValueError, match="distance"):
        env.reset(options={"preference": {"distance": -0.1}})


def test_preference_options(envs):
    _, env = envs
    u = env.unwrapped
    target = [o.name for o in u.catalogue.objects if o.role == "preference"][0]
    env.reset(options={"preference": {"target": target, "distance": 0.123}})
    assert u.preference.distance == pytest.approx(0.123) and u.preference_target == target
    env.reset()
    assert u.preference == u.DEFAULT_PREFERENCE
    seen = set()
    for s in range(4):
        env.reset(seed=s, options={"randomize_preference": True})
        seen.add(round(u.preference.distance, 6))
        assert u.preference.target in u.catalogue.names()
    assert len(seen) > 1
