"""mink IK on ManiSkill's Panda: FK equals ManiSkill's TCP, reachable targets are met, unreachable ones flagged."""
import numpy as np
import pytest

from opa_tasks.poses import Pose
from policies.planning.ik import PandaIK
from policies.planning.panda_model import REST_QPOS


def _random_arm_q(ik: PandaIK, rng: np.random.Generator) -> np.ndarray:
    # Around the rest pose: the part of joint space the tasks use, away from singular stretches.
    return np.clip(REST_QPOS + rng.uniform(-0.7, 0.7, 7), ik.lower + 0.05, ik.upper - 0.05)


@pytest.fixture(scope="module")
def maniskill_env():
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers PickCube-v1)

    env = gym.make("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos", render_backend="cpu", sim_backend="cpu")
    env.reset(seed=0)
    yield env
    env.close()


def test_fk_matches_maniskill_tcp(maniskill_env):
    import torch

    agent = maniskill_env.unwrapped.agent
    ik = PandaIK(Pose.from_sapien(agent.robot.pose))
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = _random_arm_q(ik, rng)
        agent.robot.set_qpos(torch.tensor(np.r_[q, 0.04, 0.04][None], dtype=torch.float32))
        tcp = Pose.from_sapien(agent.tcp.pose)
        fk = ik.fk(q)
        assert fk.distance_to(tcp) < 1e-5
        assert fk.angle_to(tcp) < 1e-4


def test_ik_action_moves_maniskill_tcp_to_target(maniskill_env):
    env = maniskill_env
    env.reset(seed=3)
    agent = env.unwrapped.agent
    ik = PandaIK(Pose.from_sapien(agent.robot.pose))
    start = Pose.from_sapien(agent.tcp.pose)
    target = Pose(start.p + np.array([0.05, -0.04, 0.08]), start.q)
    res = ik.solve(target, agent.robot.get_qpos()[0].numpy())
    assert res.reached
    for _ in range(30):
        env.step(ik.joint_action(res.q, gripper=1.0))
    assert Pose.from_sapien(agent.tcp.pose).distance_to(target) < 2e-3


def test_random_reachable_targets_within_1mm_half_degree():
    ik = PandaIK(Pose(np.array([-0.615, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])))
    rng = np.random.default_rng(0)
    for _ in range(40):
        target = ik.fk(_random_arm_q(ik, rng))
        res = ik.solve(target, REST_QPOS)
        assert res.reached, (res.pos_err_m, np.rad2deg(res.rot_err_rad))
        # Check the answer independently of the solver's own error bookkeeping.
        got = ik.fk(res.q)
        assert got.distance_to(target) <= 1e-3
        assert np.rad2deg(got.angle_to(target)) <= 0.5
        assert np.all(res.q >= ik.lower - 1e-9) and np.all(res.q <= ik.upper + 1e-9)


def test_unreachable_target_is_flagged_with_best_effort():
    ik = PandaIK()
    far = Pose(np.array([1.6, 0.0, 0.4]), np.array([0.0, 1.0, 0.0, 0.0]))  # 1.6 m: beyond the arm's ~0.85 m reach
    res = ik.solve(far, REST_QPOS)
    assert not res.reached
    assert res.pos_err_m > 0.5
    got = ik.fk(res.q)
    assert abs(got.distance_to(far) - res.pos_err_m) < 1e-9  # the reported error is the true one
    assert np.all(res.q >= ik.lower - 1e-9) and np.all(res.q <= ik.upper + 1e-9)


def test_a_pose_missed_with_the_wrist_at_its_limit_keeps_its_position_with_the_fallback_weight():
    """`reachable_poses(orientation_cost=)`: from joints with the wrist near its limit, a turn about
    the tool axis is not reached; solved as usual (one radian weighed like one metre) the pose gives
    up 6 cm of position to keep the orientation; solved again with orientation weighed 0.1 it keeps
    the position within a few mm, and is the better pose by the solver's own score."""
    from scipy.spatial.transform import Rotation

    from policies.planning.ik import RETRY_ITERS, reachable_poses

    ik = PandaIK(Pose(np.array([-0.615, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])))
    q = np.array(REST_QPOS, dtype=float)
    q[6] = 2.6  # joint 7's upper limit is 2.9
    start = ik.fk(q)
    target = start * Pose.from_rotation(Rotation.from_rotvec([0.0, 0.0, 1.2]), np.zeros(3))
    plain, moved = reachable_poses(ik, [start, target], q, project_ends=True, retry_iters=RETRY_ITERS)
    assert moved == 1 and plain[1].distance_to(target) > 0.03  # the case this test is about
    kept, moved = reachable_poses(ik, [start, target], q, project_ends=True, retry_iters=RETRY_ITERS, orientation_cost=0.1)
    assert moved == 1 and kept[1].distance_to(target) < 0.005
    score = lambda p: p.distance_to(target) + 0.1 * p.angle_to(target)
    assert score(kept[1]) < score(plain[1])
    # a pose that is reached is kept exactly, whatever the fallback weight
    same, moved = reachable_poses(ik, [start, start], q, project_ends=True, orientation_cost=0.1)
    assert moved == 0 and same[1].distance_to(start) < 1e-12


def test_bad_joint_vector_is_refused():
    ik = PandaIK()
    with pytest.raises(ValueError, match="7 finite arm angles"):
        ik.solve(Pose.identity(), [0.0, 1.0])
