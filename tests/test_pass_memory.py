"""The position network's pass memory (`PolicyConfig.pos_memory`): what the data store, what the
model computes, that the agent carries it from `reset` on, and that the shipped opa_3d uses it to
swing out to an object beyond the goal and come back (the paper's inputs cannot tell the way out
from the way back there)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import checkpoints
from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa import data as pdata
from policies.opa import synthetic as syn
from policies.opa.agent import OPAAgent
from policies.opa.model import OPAPolicy, PolicyConfig
from policies.opa.node_types import POS_TYPES
from policies.units import DEFAULT_AGENT_RADIUS


@pytest.fixture(scope="module")
def opa_3d() -> OPAPolicy:
    return checkpoints.load("opa_3d")


def test_the_data_store_each_nodes_pass_memory_zero_until_the_closest_approach():
    t = pdata.position_trajectory(3, seed=1, index=4)
    T = len(t["agent"]) // 2  # expert steps, then as many displaced copies
    path, passed = t["agent"][:T], t["node_passed"]
    assert passed.shape == t["node_type"].shape and np.all(passed >= 0) and np.all(passed[:, -1] == 0)
    for j in range(2):
        srd = np.linalg.norm(path - t["nodes_p"][0, j], axis=1) / (t["nodes_r"][0, j] + DEFAULT_AGENT_RADIUS)
        k = int(np.argmin(srd))
        assert np.allclose(passed[:k + 1, j], 0.0)  # nearing it: nothing passed
        assert np.allclose(passed[k:T, j], srd[k:] - srd[k], atol=1e-9)  # leaving it: how far back out
    assert passed[T:, :2].max() > 0  # some displaced copies lie farther out than the path had come


def test_the_model_computes_the_memory_and_ignores_it_without_pos_memory():
    pol = OPAPolicy(PolicyConfig(dim=3, goal_radius_scale=1.0, pos_memory=True), seed=0)
    nodes = torch.tensor([[[5.0, 0.0, 0.0], [9.0, 0.0, 0.0]]])  # an object, the goal (last)
    radii = torch.tensor([[1.0, 1.0]])
    goal = nodes[:, -1]
    least = None
    seen = []
    for x in (0.0, 2.0, 4.0, 5.0, 7.0, 8.0):  # toward the object, through it, beyond it
        passed, least = pol.pass_memory(torch.tensor([[x, 0.0, 0.0]]), nodes, radii, goal, least)
        seen.append(passed[0].tolist())
    assert [p[0] for p in seen[:4]] == [0.0] * 4 and 0 < seen[4][0] < seen[5][0]
    assert all(p[1] == 0.0 for p in seen)  # the goal is never "passed"
    x, c = torch.tensor([[6.0, 0.0, 0.0]]), torch.zeros(1, 2, 1)
    assert not torch.equal(pol.position_action(x, nodes, radii, c, goal, passed=torch.tensor([[0.0, 0.0]]))[0],
                           pol.position_action(x, nodes, radii, c, goal, passed=torch.tensor([[2.0, 0.0]]))[0])
    plain = OPAPolicy(PolicyConfig(dim=3), seed=0)  # the paper's inputs (checkpoints before format 5)
    assert torch.equal(plain.position_action(x, nodes, radii, c, goal)[0],
                       plain.position_action(x, nodes, radii, c, goal, passed=torch.tensor([[2.0, 0.0]]))[0])


def test_the_agent_remembers_from_reset_on_and_act_alone_does_not(opa_3d):
    agent = OPAAgent(opa_3d)
    graph = SceneGraph(nodes=(ObjectNode(0, "box", Pose(np.array([0.3, 0.1, 0.2]), [1, 0, 0, 0]), 0.1),))
    start, goal = Pose(np.array([0.0, 0.0, 0.2]), [1, 0, 0, 0]), Pose(np.array([0.6, 0.0, 0.2]), [1, 0, 0, 0])
    poses = agent.rollout(start, goal, graph, 40)
    assert agent.least_srd["box"] < agent.act(start, graph, goal).least_srd["box"]  # it came nearer than the start
    remembered = dict(agent.least_srd)
    agent.act(poses[-1], graph, goal, None)
    assert agent.least_srd == remembered  # act is a pure evaluation
    agent.reset(start, goal)
    assert agent.least_srd == {}


def _beyond_end_scenes(n: int, seed: int):
    """Held-out scenes (another seed) with one strong-attract object beside the start or beyond the
    goal, as pre-training draws them, that the expert swings out to: its closest approach (in
    reaches) is at least one reach nearer than the straight line's."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        start, goal = syn.sample_start_goal(rng, 3, syn.TRAIN_START_GOAL_DISTANCE_RANGE)
        along = pdata.BEYOND_END_ALONG[int(rng.random() < 0.5)]
        p, r = syn.sample_object_near_path(rng, start, goal, along=along,
                                           **{**pdata.OBJECT_KW, "max_lateral": pdata.BEYOND_END_LATERAL})
        reach = r + DEFAULT_AGENT_RADIUS
        if min(np.linalg.norm(p - start), np.linalg.norm(p - goal)) < 1.05 * reach:
            continue
        path = syn.elastic_band(start, goal, [syn.BandObject(p, r, "strong_attract")], shells=True)
        expert = float(np.min(np.linalg.norm(path - p, axis=1)) / reach)
        line = np.linspace(start, goal, 200)
        if expert < float(np.min(np.linalg.norm(line - p, axis=1)) / reach) - 1.0:
            out.append((start, goal, p, r, expert))
    return out


@torch.no_grad()
def _closest_approaches(policy: OPAPolicy, scenes, memory: bool, steps: int = 200):
    B = len(scenes)
    x = torch.tensor(np.array([s[0] for s in scenes]), dtype=torch.float32)
    goal = torch.tensor(np.array([s[1] for s in scenes]), dtype=torch.float32)
    nodes_p = torch.stack([torch.tensor(np.array([s[2] for s in scenes]), dtype=torch.float32), goal], 1)
    nodes_r = torch.tensor([[s[3], policy.config.goal_radius] for s in scenes], dtype=torch.float32)
    c_p = policy.pos_table[[POS_TYPES.index("strong_attract"), POS_TYPES.index("goal")]].expand(B, -1, -1)
    reach = nodes_r[:, 0] + policy.config.agent_radius
    least, best = None, torch.full((B,), float("inf"))
    for _ in range(steps):
        passed, least = policy.pass_memory(x, nodes_p, nodes_r, goal, least)
        v, _ = policy.position_action(x, nodes_p, nodes_r, c_p, goal, passed=passed if memory else None)
        far = (goal - x).norm(dim=-1, keepdim=True) > syn.DEFAULT_STEP
        x = torch.where(far, x + syn.DEFAULT_STEP * v, goal)
        best = torch.minimum(best, (x - nodes_p[:, 0]).norm(dim=-1) / reach)
    return best.numpy(), (goal - x).norm(dim=-1).numpy() < 1e-6


def test_the_shipped_policy_swings_out_to_an_object_beyond_the_goal_and_comes_back(opa_3d):
    assert opa_3d.config.pos_memory
    scenes = _beyond_end_scenes(30, seed=2024)
    expert = np.array([s[4] for s in scenes])
    near, reached = _closest_approaches(opa_3d, scenes, memory=True)
    _, reached_without = _closest_approaches(opa_3d, scenes, memory=False)
    # with its memory the rollout comes as near as the expert and then goes to the goal; with the
    # memory held at "nothing passed" it goes out too but stays there in many scenes
    assert np.median(np.abs(near - expert)) <= 0.15 and reached.mean() >= 0.9
    assert reached_without.mean() <= reached.mean() - 0.2
