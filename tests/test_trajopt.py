"""policies.planning.trajopt: goal-reaching projection and reward maximisation with SLSQP."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opa_tasks.poses import Pose
from policies.planning.trajopt import (StepLimits, Trajectory, _quat_to_matrix_torch, optimise_reward, project_to_goal,
                              straight_line)

START = Pose.from_rotation(Rotation.from_euler("x", np.pi), [0.0, -0.3, 0.2])
GOAL = Pose.from_rotation(Rotation.from_euler("z", 0.7) * Rotation.from_euler("x", np.pi), [0.05, 0.3, 0.25])


def _check_limits(traj: Trajectory, limits: StepLimits, slack: float = 1.02) -> None:
    dp, dr = traj.step_sizes()
    assert dp.max() <= limits.translation_m * slack + 1e-6
    assert dr.max() <= limits.rotation_rad * slack + 1e-6


def test_quaternion_to_matrix_matches_pose_convention():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    R = _quat_to_matrix_torch(torch.as_tensor(q)).numpy()
    for qi, Ri in zip(q, R):
        np.testing.assert_allclose(Ri, Pose(np.zeros(3), qi).R, atol=1e-12)


def test_projection_keeps_a_feasible_nominal_and_fixes_its_ends():
    T = 20
    line = straight_line(START, GOAL, T)
    limits = StepLimits.for_motion(START, GOAL, T)
    bulge = np.sin(np.linspace(0, np.pi, T))[:, None] * np.array([0.12, 0.0, 0.05])
    nominal = Trajectory(line.positions + bulge, line.rotations)  # feasible, already ends at the goal
    res = project_to_goal(nominal, START, GOAL, limits)
    assert res.feasible
    np.testing.assert_allclose(res.trajectory.positions, nominal.positions, atol=2e-3)
    # a nominal that misses the goal by 8 cm is bent onto it, exactly
    shifted = Trajectory(nominal.positions + np.linspace(0, 1, T)[:, None] * np.array([0.0, -0.08, 0.0]), line.rotations)
    res = project_to_goal(shifted.poses(), START, GOAL, limits)
    traj = res.trajectory
    assert res.feasible
    np.testing.assert_allclose(traj.positions[0], START.p, atol=1e-12)
    np.testing.assert_allclose(traj.positions[-1], GOAL.p, atol=1e-12)
    assert traj.poses()[-1].angle_to(GOAL) < 1e-6
    _check_limits(traj, limits)
    # closer to the nominal than the naive fix (spreading the end error linearly)
    naive = shifted.positions + np.linspace(0, 1, T)[:, None] * (GOAL.p - shifted.positions[-1])
    assert np.sum((traj.positions - shifted.positions) ** 2) <= np.sum((naive - shifted.positions) ** 2) + 1e-9


def test_projection_enforces_tight_step_limits():
    T = 25
    line = straight_line(START, GOAL, T)
    # a nominal with a 25 cm jump in the middle and a 1.5 rad twist
    jump = np.where(np.arange(T) >= T // 2, 0.25, 0.0)[:, None] * np.array([1.0, 0.0, 0.0])
    twist = Rotation.from_euler("z", np.where(np.arange(T) >= T // 2, 1.5, 0.0)[:, None])
    nominal = Trajectory(line.positions + jump, (twist * Rotation.from_matrix(line.rotations)).as_matrix())
    limits = StepLimits(0.04, 0.12)
    res = project_to_goal(nominal, START, GOAL, limits)
    assert res.feasible
    _check_limits(res.trajectory, limits)


def test_per_step_rotation_limits_let_the_plan_turn_where_the_nominal_turns():
    """A step given a larger rotation limit may turn as fast as the nominal does there; every other
    step keeps its own limit (the OPA planner slows down to turn where the policy turns)."""
    T = 25
    line = straight_line(START, Pose(GOAL.p, START.q), T)
    twist = Rotation.from_euler("z", np.where(np.arange(T) >= 1, 1.5, 0.0)[:, None])  # all in the first step
    nominal = Trajectory(line.positions, (twist * Rotation.from_matrix(line.rotations)).as_matrix())
    goal = nominal.poses()[-1]
    limits = StepLimits(0.05, 0.12)
    per_step = np.full(T - 1, 0.12)
    per_step[0] = 1.6
    fast = project_to_goal(nominal, START, goal, limits, rotation_limits=per_step)
    slow = project_to_goal(nominal, START, goal, limits)
    _, dr_fast = fast.trajectory.step_sizes()
    _, dr_slow = slow.trajectory.step_sizes()
    assert fast.feasible and slow.feasible
    assert dr_fast[0] > 1.4 and np.all(dr_fast <= per_step * 1.02 + 1e-6), dr_fast
    assert dr_slow.max() <= 0.12 * 1.02 + 1e-6 and dr_slow[0] < 0.2  # without: the twist is spread out
    with pytest.raises(ValueError, match="rotation_limits must be 24 values"):
        project_to_goal(nominal, START, goal, limits, rotation_limits=per_step[:-1])
    with pytest.raises(ValueError, match=r"rotation_limits must be .* in \(0, pi\)"):
        project_to_goal(nominal, START, goal, limits, rotation_limits=np.full(T - 1, 4.0))


def test_unreachable_goal_is_a_clear_error():
    with pytest.raises(ValueError, match="cannot reach"):
        project_to_goal(straight_line(START, GOAL, 5), START, GOAL, StepLimits(0.01, 0.5))
    with pytest.raises(ValueError, match="rotation_rad"):
        StepLimits(0.01, 0.0)


def test_reward_optimisation_detours_towards_a_point_within_limits():
    T = 20
    limits = StepLimits.for_motion(START, GOAL, T)
    target = torch.tensor([0.35, 0.0, 0.3], dtype=torch.float64)
    R_des = torch.as_tensor(Rotation.from_euler("y", 1.0).as_matrix() @ START.R)

    def reward(p, R):
        close = -((p - target) ** 2).sum(-1).min()  # be near the point once
        aligned = (R * R_des).sum((-1, -2)).max() / 3.0  # and aligned once
        return 20.0 * close + aligned

    line = straight_line(START, GOAL, T)
    res = optimise_reward(reward, START, GOAL, T, limits, smoothness=0.05)
    traj = res.trajectory
    assert res.feasible
    _check_limits(traj, limits)
    np.testing.assert_allclose(traj.positions[[0, -1]], [START.p, GOAL.p], atol=1e-12)
    d_line = np.linalg.norm(line.positions - target.numpy(), axis=1).min()
    d_opt = np.linalg.norm(traj.positions - target.numpy(), axis=1).min()
    assert d_opt < 0.5 * d_line
    with torch.no_grad():
        r_line = float(reward(torch.as_tensor(line.positions), torch.as_tensor(line.rotations)))
        r_opt = float(reward(torch.as_tensor(traj.positions), torch.as_tensor(traj.rotations)))
    assert r_opt > r_line
