"""The simulated human drags the real simulated robot to the hidden preference."""
import numpy as np
import pytest

from opa_tasks.human import HumanNoise, SimulatedHuman, min_jerk, preferred_carried_pose
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference


@pytest.fixture(scope="module")
def env():
    from opa_tasks import make as make_env

    e = make_env("OPA-CanInspection-v1")
    yield e
    e.close()


@pytest.fixture(scope="module")
def ik(env):
    from policies.planning.ik import PandaIK

    return PandaIK(Pose.from_sapien(env.unwrapped.agent.robot.pose))


def _drag(env, ik, noise, seed, options=None):
    from opa.runner import gripper_action

    env.reset(seed=0, options=options or {"scene": "train"})
    human = SimulatedHuman(noise=noise, seed=seed, gripper=gripper_action(env))
    return human, human.perturb(env, ik, start_step=0)


def test_noise_free_human_reaches_the_preference_in_the_simulator(env, ik):
    u = env.unwrapped
    _, pert = _drag(env, ik, HumanNoise.none(), seed=0)
    ev = u.evaluate()
    # The robot physically followed: the task's own metrics say the preference is met.
    assert float(ev["distance_error"][0]) < 0.005
    assert float(ev["angle_error"][0]) < np.deg2rad(2.0)
    # Recorded poses are the simulator's TCP, one per control step, start and end included.
    assert pert.end.distance_to(u.tcp_pose()) < 1e-6
    assert len(pert.poses) == pert.end_step - pert.start_step + 1
    assert pert.preference == u.preference and pert.carried_offset == u.carried_offset
    steps = np.linalg.norm(np.diff(pert.positions(), axis=0), axis=1)
    assert steps.max() < 0.03  # a drag, not a teleport: <= 0.6 m/s at 20 Hz


def test_noisy_human_stops_near_the_preference_along_a_curved_path(env, ik):
    u = env.unwrapped
    noise = HumanNoise(path_bow_m=0.03, final_pos_noise_m=0.005, final_rot_noise_rad=np.deg2rad(2.0))
    human, pert = _drag(env, ik, noise, seed=3)
    ev = u.evaluate()
    # within ~4 sigma of the documented final-pose noise
    assert float(ev["distance_error"][0]) < 4 * np.sqrt(3) * noise.final_pos_noise_m
    assert float(ev["angle_error"][0]) < 4 * noise.final_rot_noise_rad + np.deg2rad(1.0)
    line = pert.end.p - pert.start.p
    off_line = [np.linalg.norm(np.cross(p - pert.start.p, line)) / np.linalg.norm(line) for p in pert.positions()]
    assert max(off_line) > 1e-3  # not a straight line
    assert pert.noise["path_bow_m"] == noise.path_bow_m and pert.noise["seed"] == 3


def test_same_seed_same_path_different_seed_different_path(env, ik):
    _, a = _drag(env, ik, HumanNoise(), seed=7)
    _, b = _drag(env, ik, HumanNoise(), seed=7)
    _, c = _drag(env, ik, HumanNoise(), seed=8)
    assert len(a.poses) == len(b.poses)
    assert np.abs(a.positions() - b.positions()).max() < 1e-4
    assert np.abs(a.end.p - c.end.p).max() > 1e-4


def test_custom_preference(env, ik):
    u = env.unwrapped
    half = np.deg2rad(150.0) / 2  # label turned 150 deg about the inspector's vertical
    pref = {"distance": 0.3, "relative_orientation_wxyz": [float(np.cos(half)), 0.0, 0.0, float(np.sin(half))]}
    _drag(env, ik, HumanNoise.none(), seed=0, options={"scene": "train", "preference": pref})
    assert u.preference.distance == 0.3
    ev = u.evaluate()
    assert float(ev["distance_error"][0]) < 0.005
    assert float(ev["angle_error"][0]) < np.deg2rad(2.0)


def test_preferred_pose_is_on_the_sphere_nearest_the_object():
    pref = Preference("inspector", 0.35, (0.0, 0.0, 0.0, 1.0))
    target = Pose(np.array([0.4, 0.0, 0.4]), np.array([0.0, 0.0, 0.0, 1.0]))
    now = Pose(np.array([0.0, -0.3, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]))
    want = preferred_carried_pose(pref, target, now)
    assert abs(want.distance_to(target) - 0.35) < 1e-9
    direction = (now.p - target.p) / np.linalg.norm(now.p - target.p)
    assert np.allclose(want.p, target.p + 0.35 * direction)
    assert want.angle_to(pref.desired_orientation(target)) < 1e-9
    s = np.linspace(0, 1, 11)
    assert min_jerk(s)[0] == 0 and min_jerk(s)[-1] == 1 and np.all(np.diff(min_jerk(s)) >= 0)


def test_bad_noise_is_refused():
    with pytest.raises(ValueError, match="tremor_m"):
        HumanNoise(tremor_m=-1.0)
