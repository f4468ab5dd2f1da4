"""Each baseline improves its own objective after adapting, in the CanInspection training scene."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from opa.evaluation.metrics import trajectory_metrics
from opa.evaluation.perturbations import kinematic_trials
from opa.evaluation.scenes import build_scenes
from policies.baselines import METHODS, Budget, make_method
from policies.planning.trajopt import carried_poses_torch, straight_line

TASK = "OPA-CanInspection-v1"


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(1)
    (train,), _ = build_scenes(TASK, 0, 0, "gt", None, steps=16)
    perts = kinematic_trials(train, 1, 0, TASK)[0]
    return train, perts


def _metrics(train, traj):
    from opa_tasks import task_class

    return trajectory_metrics(traj, train.planning.carried_offset, train.gt_poses, train.preference, train.goal_carried,
                              task_class(TASK).CATALOGUE)


@pytest.mark.parametrize("name", ["online_star", "online", "ferl", "unified"])
def test_baseline_improves_its_objective(setup, name):
    train, perts = setup
    m = make_method(name, seed=0, preference=train.preference)
    rep = m.adapt(train.planning, perts[: m.n_perturbations], Budget(1.0))
    assert np.isfinite(rep.objective_before) and np.isfinite(rep.objective_after)
    assert rep.objective_after < rep.objective_before, rep.to_dict()
    assert rep.work_s > 0
    if name == "unified":  # learns until the budget is spent (never stops short of it)
        assert rep.work_s >= 1.0
    if name in ("online_star", "online"):  # Bajcsy et al.'s one-shot update
        assert rep.iterations == 1
    traj = m.plan(train.planning)
    line = straight_line(train.planning.start, train.planning.goal, train.planning.steps)
    np.testing.assert_allclose(traj.positions[[0, -1]], line.positions[[0, -1]], atol=1e-9)
    if name == "online_star":  # the right features: the plan is much closer to the preference than no adaptation
        got, base = _metrics(train, traj), _metrics(train, line)
        assert got.position_loss_m < 0.5 * base.position_loss_m
        assert got.rotation_loss_rad < 0.5 * base.rotation_loss_rad
    if name == "unified":  # the learned reward prefers its plan to the unadapted straight line
        r = m.reward(train.planning)
        off = train.planning.carried_offset
        with torch.no_grad():
            val = lambda t: float(r(*carried_poses_torch(torch.as_tensor(t.positions), torch.as_tensor(t.rotations), off)))
            assert val(traj) > val(line)


def test_adaptation_is_deterministic_for_a_seed(setup):
    train, perts = setup
    plans = []
    for _ in range(2):
        m = make_method("ferl", seed=3, preference=train.preference)
        m.adapt(train.planning, perts, Budget(0.2))
        plans.append(m.plan(train.planning).positions)
    np.testing.assert_array_equal(plans[0], plans[1])


def test_bad_method_and_budget_are_clear_errors(setup):
    train, _ = setup
    with pytest.raises(ValueError, match="unknown method 'bogus'; allowed"):
        make_method("bogus")
    for b in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="budget must be"):
            Budget(b)
    with pytest.raises(ValueError, match="at least one perturbation"):
        make_method("online", preference=train.preference).adapt(train.planning, [], Budget(0.1))
    assert set(METHODS) == {"opa", "online_star", "online", "unified", "ferl"}
