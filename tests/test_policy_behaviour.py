"""Behaviour of the shipped OPA checkpoints (checkpoints/opa_2d.pt, opa_3d.pt): goal reaching,
attract vs repel, the learned care offset, one-shot adaptation, and what adaptation may touch."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa import synthetic as syn
from policies.opa.adapt import adapt
from policies.opa.agent import OPAAgent
from policies.opa.node_types import POS_TYPES
import checkpoints
from policies.units import to_metres, to_units

STEP = syn.DEFAULT_STEP


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def policy(request):
    torch.set_num_threads(1)
    return checkpoints.load(f"opa_{request.param}d")


@pytest.fixture(scope="module")
def policy3():
    torch.set_num_threads(1)
    return checkpoints.load("opa_3d")


def _pose(p_units, dim, rot=None):
    p = np.zeros(3)
    p[:dim] = to_metres(np.asarray(p_units, dtype=float))
    return Pose.from_rotation(rot if rot is not None else Rotation.identity(), p)


def _scene(rng, dim, policy, lateral=0.3):
    s, g = syn.sample_start_goal(rng, dim)
    p, r = syn.sample_object_near_path(rng, s, g, policy.config.agent_radius, max_lateral=lateral, along=(0.4, 0.6))
    graph = SceneGraph(nodes=(ObjectNode(0, "thing", _pose(p, dim), float(to_metres(r))),), source="synthetic")
    return s, g, p, r, graph


def _min_dist(poses, p, dim):
    return min(np.linalg.norm(to_units(q.p[:dim]) - p) for q in poses)


def _n_steps(s, g):
    return int(1.6 * np.linalg.norm(g - s) / STEP) + 10


def test_reaches_the_goal_without_objects_in_95_percent_of_scenes(policy):
    dim = policy.config.dim
    rng = np.random.default_rng(101)
    reached = 0
    n = 40
    for _ in range(n):
        s, g = syn.sample_start_goal(rng, dim)
        agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
        poses = agent.rollout(_pose(s, dim), _pose(g, dim), SceneGraph(nodes=()), _n_steps(s, g))
        reached += np.linalg.norm(to_units(poses[-1].p[:dim]) - g) < 1e-6  # the last step snaps only from within one step
    assert reached / n >= 0.95


def test_attract_brings_the_agent_closer_than_repel(policy):
    dim = policy.config.dim
    rng = np.random.default_rng(102)
    closer = 0
    n = 12
    for _ in range(n):
        s, g, p, r, graph = _scene(rng, dim, policy)
        d = {}
        for kind in ("attract", "repel"):
            agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
            agent.features["thing"] = policy.typed_features(kind, "ignore")
            d[kind] = _min_dist(agent.rollout(_pose(s, dim), _pose(g, dim), graph, _n_steps(s, g)), p, dim)
        closer += d["attract"] + 0.2 * (r + policy.config.agent_radius) < d["repel"]
    assert closer == n


def test_learned_care_offset_matches_the_true_offset_within_10_deg(policy):
    dim = policy.config.dim
    learned, true = policy.learned_care_offset(), syn.true_care_offset(dim)
    if dim == 2:
        err = abs((learned[0] - true + np.pi) % (2 * np.pi) - np.pi)
    else:
        err = (Rotation.from_quat(learned[[1, 2, 3, 0]]).inv() * true).magnitude()
    assert np.rad2deg(err) < 10.0


def test_perturbation_toward_an_object_flips_ignore_to_attract(policy):
    dim = policy.config.dim
    rng = np.random.default_rng(103)
    s, g, p, r, graph = _scene(rng, dim, policy, lateral=0.6)
    agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
    before = agent.rollout(_pose(s, dim), _pose(g, dim), graph, _n_steps(s, g))
    ign = agent.features["thing"].copy()
    # the human drags the agent from a pose on its way to the object's centre
    i = int(np.argmin([np.linalg.norm(to_units(q.p[:dim]) - p) for q in before]))
    pert = Perturbation(poses=(before[max(0, i - 8)], _pose(p, dim)), start_step=0, end_step=8)
    agent.reset(_pose(s, dim), _pose(g, dim))
    res = adapt(agent, graph, pert, budget=2.0)
    # the nearest trained object type of the adapted c_P is an attracting one (with six types on a
    # 1-D feature line their order is the training draw's, so "toward attract along repel -> attract"
    # says nothing: this draw's strong attract lies beyond repel on that line)
    types = policy.object_pos_types()
    t = policy.pos_table.detach().numpy()[[POS_TYPES.index(k) for k in types]]
    nearest = types[int(np.argmin(np.linalg.norm(t - res.features["thing"].c_p, axis=1)))]
    assert nearest in ("attract", "strong_attract", "far_attract"), nearest
    after = agent.rollout(_pose(s, dim), _pose(g, dim), graph, _n_steps(s, g))
    # relative, not by a fixed share of the reach: pre-training's attracting types pull to a shell
    # (at least 0.25 of the reach), so a drag to the centre is met by 40 % nearer or by reaching
    # the strong-attract shell, and in either case by more than eval synthetic's 5 % margin
    reach = r + policy.config.agent_radius
    d_before, d_after = _min_dist(before, p, dim), _min_dist(after, p, dim)
    assert d_after < d_before - 0.05 * reach
    assert d_after < 0.6 * d_before or d_after <= syn.ATTRACT_SHELL["strong_attract"] * reach
    assert res.loss_history[-1] <= res.loss_history[0]


def test_adaptation_only_touches_the_adaptable_features(policy3):
    dim = 3
    rng = np.random.default_rng(104)
    s, g, p, r, _ = _scene(rng, dim, policy3)
    graph = SceneGraph(nodes=(ObjectNode(0, "a", _pose(p, dim), 0.1), ObjectNode(1, "b", _pose(p + 2.0, dim), 0.1)))
    agent = OPAAgent(policy3, step_m=0.02)
    agent.reset(_pose(s, dim), _pose(g, dim))
    before_state = {k: v.clone() for k, v in policy3.state_dict().items()}
    b_before = agent.features_for(["a", "b"])[1].copy()
    seen = []

    def watched(net):  # during adaptation: weights frozen, features differentiable
        edges = net.edges

        def check(x):
            seen.append((all(not q.requires_grad for q in policy3.parameters()), x.requires_grad))
            return edges(x)
        return check

    # both networks, at `RelationNetwork.edges` (what every call runs; the rotation loss calls it
    # directly on the adapted edges): the position search is forward only since the twelfth round
    # (`pass_hold`), the rotation phase differentiates through the rotation network
    nets = (policy3.pos_net, policy3.rot_net)
    for net in nets:
        net.edges = watched(net)
    try:
        pert = Perturbation(poses=(_pose(s, dim), _pose(p, dim, Rotation.from_rotvec([0.5, 0, 0]))), start_step=0, end_step=5)
        res = adapt(agent, graph, pert, budget=1.0, names=["a"])
    finally:
        for net in nets:
            del net.edges
    assert seen and all(frozen for frozen, _ in seen) and any(grad for _, grad in seen)
    for k, v in policy3.state_dict().items():
        assert torch.equal(v, before_state[k]), k
    assert all(q.requires_grad for q in policy3.parameters())  # restored afterwards
    assert np.array_equal(agent.features["b"].c_p, b_before.c_p) and np.array_equal(agent.features["b"].offset, b_before.offset)
    assert not np.array_equal(res.features["a"].c_r, b_before.c_r) or not np.array_equal(res.features["a"].offset, b_before.offset)


def test_adapted_features_stay_finite_and_within_their_bounds(policy):
    """c_P is no longer clipped to [repel, attract] (that pinned it at "attract"); every feature stays
    finite, c_P within `feature_bound` spans of the learned types' box centre, c_R (a rot_blend
    checkpoint) inside the learned ignore - far care box."""
    from policies.opa.adapt import AdaptConfig

    dim = policy.config.dim
    rng = np.random.default_rng(105)
    s, g, p, r, graph = _scene(rng, dim, policy)
    bounds = policy.feature_bounds()
    reach = r + policy.config.agent_radius
    # an absurd correction (through the object and far beyond it, flipped orientation) pushes features to their limits
    u = (g - s) / np.linalg.norm(g - s)
    far = _pose(p + 8.0 * reach * u, dim, Rotation.from_rotvec([0, 0, np.pi * 0.99]))
    pert = Perturbation(poses=(_pose(p - reach * u, dim), far), start_step=0, end_step=1)
    res = adapt(policy, graph, pert, budget=0.5, start=_pose(s, dim), goal=_pose(g, dim), names=["thing"])
    f = res.features["thing"]
    for v in (f.c_p, f.c_r, f.offset):
        assert np.isfinite(v).all()
    k = AdaptConfig().feature_bound
    lo, hi = bounds["c_p"]
    assert np.linalg.norm(f.c_p - 0.5 * (lo + hi)) <= k * np.linalg.norm(hi - lo) + 1e-5
    lo, hi = bounds["c_r"]
    assert policy.config.rot_blend  # c_R is held in the learned box, ignore to far care
    assert np.all(f.c_r >= lo - 1e-6) and np.all(f.c_r <= hi + 1e-6)
    if dim == 3:
        assert abs(np.linalg.norm(f.offset) - 1.0) < 1e-6
    assert np.isfinite(res.loss_history).all() and res.wall_time_s > 0


def test_agent_starts_new_objects_at_ignore_and_keeps_features_by_name(policy3):
    agent = OPAAgent(policy3, step_m=0.02)
    graph = SceneGraph(nodes=(ObjectNode(0, "x", Pose(np.array([0.2, 0.0, 0.0]), [1, 0, 0, 0]), 0.1),))
    start, goal = Pose(np.zeros(3), [1, 0, 0, 0]), Pose(np.array([0.5, 0.0, 0.0]), [1, 0, 0, 0])
    poses = agent.rollout(start, goal, graph, 5)
    assert len(poses) == 6 and poses[0] is start
    ign = policy3.ignore_features()
    assert np.array_equal(agent.features["x"].c_p, ign.c_p) and np.array_equal(agent.features["x"].c_r, ign.c_r)
    step = np.linalg.norm(poses[1].p - poses[0].p)
    assert step == pytest.approx(0.02, rel=1e-4)
    with pytest.raises(ValueError, match="duplicate"):
        agent.step(start, SceneGraph(nodes=graph.nodes * 2), goal)


def test_objects_the_correction_never_comes_near_keep_their_features(policy3):
    dim = 3
    rng = np.random.default_rng(106)
    s, g, p, r, _ = _scene(rng, dim, policy3)
    far = p + np.array([0.0, 0.0, 6.0])
    graph = SceneGraph(nodes=(ObjectNode(0, "near", _pose(p, dim), float(to_metres(r))),
                              ObjectNode(1, "far", _pose(far, dim), 0.1)))
    agent = OPAAgent(policy3, step_m=0.02)
    agent.reset(_pose(s, dim), _pose(g, dim))
    far_before = agent.features_for(["near", "far"])[1].copy()
    pert = Perturbation(poses=(_pose(s + 0.5 * (p - s), dim), _pose(p, dim)), start_step=0, end_step=5)
    adapt(agent, graph, pert, budget=1.0)
    after = agent.features["far"]
    assert np.array_equal(after.c_p, far_before.c_p) and np.array_equal(after.c_r, far_before.c_r)
    assert np.array_equal(after.offset, far_before.offset)


def test_far_care_turns_from_farther_out_than_care_and_both_let_go_once_passed(policy):
    """Pre-training's care - far care continuum: 1.8 reaches before the object (outside care's
    reach, inside far care's) far care has turned toward the object's frame and care has not; 3 reaches
    past it neither holds the turn (the agent returns toward the start - goal orientation)."""
    from policies.opa.encoding import encoding_to_pose

    dim = policy.config.dim
    radius = 2.0
    reach = radius + policy.config.agent_radius
    s, g = np.zeros(dim), np.zeros(dim)
    g[0] = 20.0
    o = np.zeros(dim)
    o[0], o[1] = 8.0, 0.5 * reach
    graph = SceneGraph(nodes=(ObjectNode(0, "thing", _pose(o, dim, Rotation.from_rotvec([0, 0, 0.5])), float(to_metres(radius))),),
                       source="synthetic")
    start, goal = _pose(s, dim), _pose(g, dim)
    agent = OPAAgent(policy)

    def turn_at(kind, srd, before):
        agent.features["thing"] = policy.typed_features("none", kind)
        x = np.array(o)
        x[1] = 0.0
        x[0] += (-1 if before else 1) * np.sqrt((srd * reach) ** 2 - o[1] ** 2)
        agent.reset(start, goal)
        a = agent.act(_pose(x, dim), graph, goal)
        return np.degrees(encoding_to_pose(x, a.w, dim).angle_to(start))

    true = syn.true_care_offset(dim)
    care_frame = Rotation.from_rotvec([0, 0, 0.5]) * (Rotation.from_rotvec([0, 0, true]) if dim == 2 else true)
    target = np.degrees(Pose.from_rotation(care_frame).angle_to(start))  # the learned offset is within 10 deg of it
    assert target > 30
    assert turn_at("far_care", 1.8, True) > 0.7 * target > 3 * turn_at("care", 1.8, True)
    for kind in ("care", "far_care"):  # care lets go less crisply (10-20 deg are left at 2-3.5 reaches)
        assert turn_at(kind, 3.0, False) < 0.3 * target
