"""Env interface details that the other packages rely on, and the `opa render` command."""
from __future__ import annotations

import pytest

from opa.cli import main as opa_main
from opa_tasks.preference import Preference

TASK = "OPA-CanInspection-v1"


@pytest.fixture(scope="module")
def env(env_factory):
    return env_factory(TASK, "rgbd", sensor_configs={"width": 160, "height": 120})


def test_camera_resolution_is_configurable(env):
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    assert set(u.camera_names()) == {"cam_left", "cam_right", "cam_overhead"}
    for cam in u.camera_names():
        assert obs["sensor_data"][cam]["rgb"].shape == (1, 120, 160, 3)
        K = obs["sensor_param"][cam]["intrinsic_cv"][0].numpy()
        assert K[0, 2] == pytest.approx(80) and K[1, 2] == pytest.approx(60)


def test_interface_poses_are_consistent(env):
    env.reset(seed=0)
    u = env.unwrapped
    gt = u.ground_truth_poses()
    assert list(gt) == list(u.catalogue.names())
    assert u.tcp_pose().distance_to(u.start_tcp_pose) < 2e-3
    assert u.tcp_pose().angle_to(u.start_tcp_pose) < 1e-2
    carried = u.tcp_pose() * u.carried_offset
    assert carried.distance_to(gt[u.carried_name]) < 1e-5 and carried.distance_to(u.carried_pose()) < 1e-5
    assert u.scene_seed is None and u.preference_target == u.preference.target
    assert u.goal_carried_pose.distance_to(u.goal_tcp_pose * u.carried_offset) < 1e-9
    # evaluate() agrees with a recomputation from the public poses
    info = u.evaluate()
    target = gt[u.preference.target]
    assert float(info["distance_to_preference"]) == pytest.approx(u.carried_pose().distance_to(target), abs=1e-5)
    desired = u.preference.desired_orientation(target)
    assert float(info["angle_error"]) == pytest.approx(u.carried_pose().angle_to(desired), abs=1e-4)


def test_preference_object_and_option_errors(env):
    u = env.unwrapped
    p = Preference("toolbox", 0.3)
    env.reset(options={"preference": p})
    assert u.preference is p
    with pytest.raises(ValueError, match="scene_seed"):
        env.reset(options={"scene_seed": 3})
    with pytest.raises(ValueError, match="exclude"):
        env.reset(options={"preference": p, "randomize_preference": True})
    with pytest.raises(ValueError, match="randomize_preference"):
        env.reset(options={"randomize_preference": "yes"})
    with pytest.raises(ValueError, match="allowed"):
        env.reset(options={"preference": {"target": u.carried_name}})
    env.reset(seed=4, options={"scene": "new"})
    assert isinstance(u.scene_seed, int)


def test_opa_render_writes_every_camera(tmp_path, capsys):
    rc = opa_main(["render", "--task", TASK, "--out", str(tmp_path), "--camera-size", "96x72", "--scene", "new", "--scene-seed", "5"])
    assert rc == 0
    import imageio.v2 as imageio

    folder = tmp_path / TASK
    names = sorted(p.name for p in folder.glob("*.png"))
    assert names == ["cam_left.png", "cam_overhead.png", "cam_right.png", "render_camera.png"]
    img = imageio.imread(folder / "cam_left.png")
    assert img.shape == (72, 96, 3) and img.std() > 5  # a real picture, not a blank frame
    assert str(folder) in capsys.readouterr().out


def test_opa_render_bad_task(capsys):
    assert opa_main(["render", "--task", "OPA-Nope-v1"]) == 2
    assert "OPA-CanInspection-v1" in capsys.readouterr().err


def test_opa_bench_tasks_json(tmp_path):
    out = tmp_path / "bench.json"
    assert opa_main(["bench", "tasks", "--task", "OPA-CupLowTable-v1", "--runs", "1", "--seeds", "1", "--json", str(out)]) == 0
    import json

    r = json.loads(out.read_text())["OPA-CupLowTable-v1"]
    assert set(r["timings_s"]) == {"state", "rgbd"} and all(v > 0 for m in r["timings_s"].values() for v in m.values())
    assert 0 <= r["markers"]["visible_detected_rate"] <= 1 and r["markers"]["visible_total"] > 0
    assert set(r["markers"]["object_detected_rate"]) == {"cup", "start_table", "middle_table", "end_table"}


def test_front_door_task_class_dataset_and_preference():
    """`opa_tasks.task_class` / `shipped_dataset` / `parse_preference`: the one rule per question,
    a clear ValueError naming the task ids or the allowed targets for bad input."""
    import opa_tasks
    from opa_tasks.can_inspection import CanInspectionEnv

    assert opa_tasks.task_class(TASK) is CanInspectionEnv
    with pytest.raises(ValueError, match=r"unknown task 'OPA-Nope-v1'.*OPA-CanInspection-v1"):
        opa_tasks.task_class("OPA-Nope-v1")
    path = opa_tasks.shipped_dataset(TASK)
    assert path.name == f"{TASK}.h5" and path.is_file()
    with pytest.raises(ValueError, match="unknown task"):
        opa_tasks.shipped_dataset("OPA-CanInspection")  # exact ids only, no fuzzy match
    pref = opa_tasks.parse_preference(TASK, '{"distance": 0.3}')
    default = CanInspectionEnv.DEFAULT_PREFERENCE
    assert pref.distance == 0.3 and pref.target == default.target
    assert pref.relative_orientation_wxyz == default.relative_orientation_wxyz
    with pytest.raises(ValueError, match=r"'target' 'can' is not an object of .*allowed: \['inspector'"):
        opa_tasks.parse_preference(TASK, '{"target": "can"}')  # the carried object cannot be the target


def test_front_door_make_refuses_an_unknown_camera():
    import opa_tasks

    with pytest.raises(ValueError, match=r"has no camera .*cam_nope.*cameras: \[.*cam_left"):
        opa_tasks.make(TASK, obs_mode="rgbd", sensor_configs={"cam_nope": {"width": 64}})


def test_robot_contacts_name_what_the_arm_pushes_against(env_factory):
    """`robot_contacts()` is the simulator's contacts of the arm with the scene: none while the gripper
    only holds the carried can (that is the grip), the bodies under the hand once it is driven 0.4 m
    below its start, into the workbench."""
    import numpy as np

    from opa.runner import gripper_action, robot_qpos
    from opa_tasks.poses import Pose
    from policies.planning.ik import PandaIK

    env = env_factory(TASK, "state")
    u = env.unwrapped
    env.reset(seed=0, options={"scene": "train"})
    q, grip = robot_qpos(env)[:7], gripper_action(env)
    env.step(np.concatenate([q, [grip]]))
    assert u.robot_contacts() == ()
    tcp = u.tcp_pose()
    down = PandaIK(Pose.from_sapien(u.agent.robot.pose)).solve(Pose(tcp.p - [0.0, 0.0, 0.4], tcp.q), q, 200)
    seen = []
    for _ in range(20):
        env.step(np.concatenate([down.q, [grip]]))
        seen.append(u.robot_contacts())
    hit = {name for step in seen for name in step}
    assert hit and hit <= set(u.catalogue.names()) | {"workbench", "floor"}, hit
    assert u.carried_name not in hit
    assert u.tcp_pose().p[2] > tcp.p[2] - 0.4 + 0.05  # the bench stopped the hand well above its target
