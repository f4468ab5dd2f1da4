"""Adaptation as the authors ran it, with the shipped opa_3d checkpoint: c_P is not pinned at the
attract bound, the correction is attributed to the right object, rotation restarts cover SO(3),
and a correction far from every object changes nothing (and says so)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import checkpoints
from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa import synthetic as syn
from policies.opa.adapt import AdaptConfig, adapt, random_offsets
from policies.opa.agent import OPAAgent
from policies.units import to_metres, to_units

STEP = syn.DEFAULT_STEP
DIM = 3


@pytest.fixture(scope="module")
def policy():
    torch.set_num_threads(1)
    return checkpoints.load("opa_3d")


def _pose(p_units, rot=None):
    p = np.zeros(3)
    p[:DIM] = to_metres(np.asarray(p_units, dtype=float))
    return Pose.from_rotation(rot if rot is not None else Rotation.identity(), p)


def _closest(poses, p):
    return min(np.linalg.norm(to_units(q.p[:DIM]) - p) for q in poses)


def _steps(s, g):
    return int(1.6 * np.linalg.norm(g - s) / STEP) + 10


def test_adaptation_recovers_a_distance_beyond_the_attract_bound(policy):
    """The nominal line passes near the edge of a large object's influence; the human pulls the
    agent to half the distance at which the attract type passes it. c_P clipped to [repel,
    attract] (the old defect) cannot pass closer than about that distance; the unclipped adaptation
    must pass well inside it and nearer the target, in most scenes. (It can overshoot: the
    correction's distance profile ends at the target but does not say "stop there"; measured
    |error| 0-0.35 reach with the shipped opa_3d, see docs/policy.md.)"""
    ra = policy.config.agent_radius
    ok, n = 0, 6
    for i in range(n):
        rng = np.random.default_rng([11, i])
        s = np.zeros(DIM)
        g = np.array([8.0, 0.0, 0.0])
        radius = rng.uniform(2.5, 4.0)
        reach = radius + ra
        side = syn.random_unit(rng, DIM) * np.array([0.0, 1.0, 1.0])
        side /= np.linalg.norm(side)
        p = np.array([4.0, 0.0, 0.0]) + 1.1 * reach * side  # the line passes 1.1 reaches off: the edge of influence
        graph = SceneGraph(nodes=(ObjectNode(0, "big", _pose(p), float(to_metres(radius))),), source="synthetic")
        agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
        agent.features["big"] = policy.typed_features("attract", "ignore")
        d_attract = _closest(agent.rollout(_pose(s), _pose(g), graph, _steps(s, g)), p)
        target = 0.5 * d_attract
        agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
        before = agent.rollout(_pose(s), _pose(g), graph, _steps(s, g))
        k = int(np.argmin([np.linalg.norm(to_units(q.p[:DIM]) - p) for q in before]))
        i0 = max(0, k - int(1.0 * reach / STEP))
        end = p - side * target  # on the line's side of the object, at the preferred distance
        pert = Perturbation(poses=(before[i0], _pose(end)), start_step=i0, end_step=i0 + 1)
        agent.reset(_pose(s), _pose(g))
        res = adapt(agent, graph, pert, budget=1.0)
        assert res.attributed == ("big",)
        d_after = _closest(agent.rollout(_pose(s), _pose(g), graph, _steps(s, g)), p)
        ok += d_after < d_attract - 0.2 * reach and abs(d_after - target) < abs(d_attract - target) - 0.1 * reach
    assert ok >= n - 1, ok


def _four_object_scene(rng, policy):
    """Start/goal 8 units apart; four objects in a 2 x 2 block around the middle of the line (both
    sides, a reach off it), close enough that a correction toward one has all four as candidates."""
    ra = policy.config.agent_radius
    s, g = np.zeros(DIM), np.array([8.0, 0.0, 0.0])
    objs = []
    for j, (f, y) in enumerate(((0.42, 1.0), (0.42, -1.0), (0.58, 1.0), (0.58, -1.0))):
        r = rng.uniform(0.7, 0.9)
        side = np.array([0.0, y, rng.uniform(-0.3, 0.3)])
        side /= np.linalg.norm(side)
        objs.append((s + f * (g - s) + side * rng.uniform(0.9, 1.1) * (r + ra), r, Rotation.random(random_state=int(rng.integers(1 << 30)))))
    graph = SceneGraph(nodes=tuple(ObjectNode(j, f"obj{j}", _pose(p, R), float(to_metres(r))) for j, (p, r, R) in enumerate(objs)),
                       source="synthetic")
    return s, g, objs, graph


def test_attribution_picks_the_corrected_object_among_four_in_90_percent_of_seeds(policy):
    ra = policy.config.agent_radius
    hits, n = 0, 20
    for seed in range(n):
        rng = np.random.default_rng([23, seed])
        s, g, objs, graph = _four_object_scene(rng, policy)
        k = int(rng.integers(4))
        p, r, R = objs[k]
        reach = r + ra
        agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
        before = agent.rollout(_pose(s), _pose(g), graph, _steps(s, g))
        i = int(np.argmin([np.linalg.norm(to_units(q.p[:DIM]) - p) for q in before]))
        i0 = max(0, i - int(1.2 * reach / STEP))
        x_end = p + 0.6 * reach * (to_units(before[i].p[:DIM]) - p) / (np.linalg.norm(to_units(before[i].p[:DIM]) - p) + 1e-9)
        desired = R * Rotation.random(random_state=int(rng.integers(1 << 30)))  # the object's frame times an arbitrary offset
        pert = Perturbation(poses=(before[i0], _pose(x_end, desired)), start_step=i0, end_step=i0 + 1)
        agent.reset(_pose(s), _pose(g))
        res = adapt(agent, graph, pert, budget=1.0)
        assert len(res.candidates) >= 4, res.candidates
        hits += res.attributed == (f"obj{k}",)
    assert hits / n >= 0.9, hits


def test_rotation_restart_offsets_are_uniform_on_so3():
    q = random_offsets(torch.Generator().manual_seed(0), (4000,), 3).numpy()
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    rots = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    # Haar measure: E[R] = 0 and the rotation angle has CDF (t - sin t) / pi on [0, pi]
    assert np.abs(rots.as_matrix().mean(0)).max() < 0.05
    ang = np.sort(rots.magnitude())
    cdf = (ang - np.sin(ang)) / np.pi
    ks = np.max(np.abs(cdf - np.arange(1, len(ang) + 1) / len(ang)))
    assert ks < 0.03, ks
    assert np.mean(ang > np.deg2rad(150)) > 0.03  # far from identity too, not a box around it
    a = random_offsets(torch.Generator().manual_seed(0), (4000,), 2).numpy()[:, 0]
    assert a.min() < -3.0 and a.max() > 3.0 and abs(a.mean()) < 0.1


def test_a_correction_far_from_every_object_is_not_attributed_and_changes_nothing(policy):
    rng = np.random.default_rng(5)
    s, g, objs, graph = _four_object_scene(rng, policy)
    agent = OPAAgent(policy, step_m=0.02)
    agent.reset(_pose(s), _pose(g))
    before = {n: f.copy() for n, f in zip([n.name for n in graph.nodes], agent.features_for([n.name for n in graph.nodes]))}
    far = np.array([5.0, 30.0, 0.0])
    pert = Perturbation(poses=(_pose(far), _pose(far + np.array([1.0, 0.0, 0.0]), Rotation.from_rotvec([0, 0, 2.0]))),
                        start_step=0, end_step=1)
    res = adapt(agent, graph, pert, budget=1.0)
    assert res.stop_reason == "no_object" and res.attributed == () and not res.converged
    for n, f in before.items():
        for k in ("c_p", "c_r", "offset"):
            assert np.array_equal(getattr(agent.features[n], k), getattr(f, k)), (n, k)
            assert np.array_equal(getattr(res.features[n], k), getattr(f, k)), (n, k)
    with pytest.raises(ValueError, match="finite|NaN"):
        adapt(agent, graph, Perturbation(poses=(_pose(s), Pose(np.array([np.nan, 0, 0]), [1, 0, 0, 0])), start_step=0, end_step=1))
    with pytest.raises(ValueError, match="names is empty"):
        adapt(agent, graph, pert, names=[])


def test_oracle_names_adapt_only_those_objects(policy):
    rng = np.random.default_rng(6)
    s, g, objs, graph = _four_object_scene(rng, policy)
    agent = OPAAgent(policy, step_m=0.02)
    agent.reset(_pose(s), _pose(g))
    names = [n.name for n in graph.nodes]
    before = {n: f.copy() for n, f in zip(names, agent.features_for(names))}
    p = objs[1][0]
    pert = Perturbation(poses=(_pose(p - np.array([2.0, 0, 0])), _pose(p, Rotation.from_rotvec([0, 2.0, 0]))), start_step=0, end_step=1)
    res = adapt(agent, graph, pert, budget=0.5, names=["obj2"], config=AdaptConfig(seed=1))
    assert res.mode == "oracle" and res.attributed == ("obj2",) and res.candidates == ("obj2",)
    for n in ("obj0", "obj1", "obj3"):
        assert np.array_equal(agent.features[n].offset, before[n].offset) and np.array_equal(agent.features[n].c_p, before[n].c_p)
    assert not np.array_equal(agent.features["obj2"].offset, before["obj2"].offset)


def test_a_work_budget_is_split_between_the_phases_and_never_overspent(policy):
    from policies.budget import Budget
    from policies.opa.adapt import ADAPT_ITER_COST_S

    rng = np.random.default_rng(6)
    s, g, objs, graph = _four_object_scene(rng, policy)
    p = objs[1][0]
    pert = Perturbation(poses=(_pose(p - np.array([2.0, 0, 0])), _pose(p, Rotation.from_rotvec([0, 2.0, 0]))), start_step=0, end_step=1)
    paid = 8  # too few iterations for either phase to converge (patience 5): both run into the budget
    budget = Budget(paid * ADAPT_ITER_COST_S + 1e-6, "work")
    agent = OPAAgent(policy, step_m=0.02)
    agent.reset(_pose(s), _pose(g))
    res = adapt(agent, graph, pert, budget, names=["obj2"], config=AdaptConfig(max_iters=None, seed=1))
    # position may use half (pos_budget_fraction) of what the budget pays for, rotation the rest:
    # together exactly the paid iterations, never one per phase more
    assert res.iterations == paid and res.stop_reason == "budget", (res.iterations, res.stop_reason)
    assert budget.units == {"adapt_iter": paid} and budget.used() <= budget.seconds
    for bad in (0.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="budget must be"):
            adapt(agent, graph, pert, bad)


def test_opa_method_reports_the_attributed_object_and_takes_oracle_names():
    from opa.evaluation.perturbations import kinematic_trials
    from opa.evaluation.scenes import build_scenes
    from opa.runner import load_agent
    from policies.baselines import Budget, make_method

    task = "OPA-CanInspection-v1"
    (train,), _ = build_scenes(task, 0, 0, "gt", None, steps=16)
    perts = kinematic_trials(train, 1, 0, task)[0]
    for objects, mode in ((None, "auto"), (("inspector",), "oracle")):
        m = make_method("opa", seed=0, agent=load_agent("opa_3d"), adapt_objects=objects)
        rep = m.adapt(train.planning, perts, Budget(1.0))
        d = rep.to_dict()["details"]
        assert d["mode"] == mode and d["attributed"] == ["inspector"], d
        assert "inspector" in d["candidates"] and d["stop_reason"] in ("converged", "budget", "max_iters")
    with pytest.raises(ValueError, match="adapt_objects"):
        make_method("opa", seed=0, agent=load_agent("opa_3d"), adapt_objects="inspector")
    with pytest.raises(ValueError, match="not in scene"):
        make_method("opa", seed=0, agent=load_agent("opa_3d"), adapt_objects=["nobody"]).adapt(train.planning, perts, Budget(0.2))


def test_demo_prints_and_records_the_attributed_object(tmp_path, capsys):
    import json

    from opa.cli import main

    assert main(["demo", "--no-perception", "--new-scenes", "1", "--no-video", "--out", str(tmp_path),
                 "--adapt-objects", "inspector"]) == 0
    printed = capsys.readouterr().out
    assert "correction about: inspector (given by --adapt-objects" in printed
    table = json.loads((tmp_path / "demo.json").read_text())
    assert table["adapt_mode"] == "oracle" and table["adapt_attributed"] == ["inspector"]
    assert main(["demo", "--no-perception", "--new-scenes", "1", "--no-video", "--out", str(tmp_path), "--adapt-objects", " , "]) == 2


def test_hold_term_charges_a_closest_approach_other_than_where_the_correction_ended(policy):
    """AdaptConfig.hold_steps: from the correction's end on, the rollout's closest approach to the
    object should be where the human left it. Off (0, the authors' loss) it adds nothing; on, a
    feature that passes deeper (strong attract, shell 0.25 reach) pays for it, and so does one that
    stays outside the end distance (repel, >= 1 reach; the end is at 0.7); a correction that pushes
    away from the object has no hold."""
    from policies.opa.adapt import AdaptationProblem
    from policies.opa.encoding import SceneTensors

    ra = policy.config.agent_radius
    radius = 3.0
    reach = radius + ra
    p = np.array([4.0, 1.1 * reach, 0.0])
    graph = SceneGraph(nodes=(ObjectNode(0, "big", _pose(p), float(to_metres(radius))),), source="synthetic")
    scene = SceneTensors.from_graph(graph, DIM)
    s, g = np.zeros(DIM), np.array([8.0, 0.0, 0.0])
    toward = Perturbation(poses=(_pose([2.0, 0.0, 0.0]), _pose(p - np.array([0.0, 0.7 * reach, 0.0]))), start_step=0, end_step=1)
    away = Perturbation(poses=(_pose([2.0, 0.0, 0.0]), _pose([2.0, -1.0, 0.0])), start_step=0, end_step=1)
    current = {"big": policy.ignore_features()}
    c_p = {k: torch.tensor(policy.typed_features(k, "ignore").c_p, dtype=torch.float32).view(1, 1, 1, -1)
           for k in ("strong_attract", "repel")}

    def loss(pert, hold, kind):
        pb = AdaptationProblem(policy, scene, current, [["big"]], pert, _pose(s), _pose(g), AdaptConfig(hold_steps=hold))
        with torch.no_grad():
            objective, profile = pb.position_losses(c_p[kind])
        # attribution compares the profile alone; the objective adds the hold term (none when off)
        assert float(objective) >= float(profile) - 1e-6
        if hold == 0:
            assert float(objective) == pytest.approx(float(profile), abs=1e-6)
        return float(objective)

    assert loss(toward, 4, "strong_attract") > loss(toward, 0, "strong_attract") + 1e-3
    assert loss(toward, 4, "repel") > loss(toward, 0, "repel") + 1e-3
    for kind in c_p:
        assert loss(away, 4, kind) == pytest.approx(loss(away, 0, kind), abs=1e-6)
    with pytest.raises(ValueError, match="hold_steps"):
        AdaptConfig(hold_steps=-1)


def test_the_adapted_pass_comes_as_near_as_the_human_left_it():
    """ScanItem's training scene with every shipped correction (the human lets go 0.25 m from the
    scanner): the adapted policy's own rollout passes where the correction ended, not farther. With
    the hold charging only "nearer", the profile's approach rate picked the far end of the long-range
    segment and every pass was 2.7-4.3 cm farther."""
    from opa.evaluation.perturbations import dataset_trials, resolve_source
    from opa.evaluation.scenes import build_scenes
    from opa.runner import load_agent
    from policies.budget import Budget

    task = "OPA-ScanItem-v1"
    (train,), _ = build_scenes(task, 0, 0, "gt", None, steps=16)
    ps = train.planning
    trials = dataset_trials(resolve_source("auto", task, train.preference), task, 3, train.preference)
    agent = load_agent("opa_3d")
    graph = ps.graph.without(ps.carried)
    scanner = next(n for n in graph.nodes if n.name == "scanner").pose.p
    start, goal = ps.start * ps.carried_offset, ps.goal * ps.carried_offset
    gaps = []
    for t in range(3):
        pert = trials[t][0].in_carried_frame()
        agent.reset(start, goal, forget_features=True)
        res = adapt(agent, graph, pert, Budget(1.0, "work"))
        assert res.attributed == ("scanner",), res.attributed
        passed = min(np.linalg.norm(q.p - scanner) for q in agent.rollout(start, goal, graph, 150))
        gaps.append(passed - np.linalg.norm(pert.end.p - scanner))
    assert max(gaps) < 0.015 and min(gaps) > -0.04, gaps


def test_the_whole_pass_is_the_agents_own_rollout(policy):
    """`AdaptationProblem.pass_closest` (the hold term's pass with `pass_hold`, batched, forward only)
    is the agent's rollout from the training start: the same closest approach to every object, for
    every restart's features."""
    from policies.opa.adapt import AdaptationProblem
    from policies.opa.encoding import SceneTensors
    from policies.opa.model import ObjectFeatures

    s, g = np.zeros(DIM), np.array([8.0, 0.0, 0.0])
    nodes = (ObjectNode(0, "a", _pose([3.0, 2.0, 0.0]), float(to_metres(1.5))),
             ObjectNode(1, "b", _pose([6.0, -1.5, 1.0]), float(to_metres(1.0))))
    graph = SceneGraph(nodes=nodes, source="synthetic")
    scene = SceneTensors.from_graph(graph, DIM)
    pert = Perturbation(poses=(_pose([1.0, 0.0, 0.0]), _pose([2.5, 1.0, 0.0])), start_step=0, end_step=1)
    kinds = ("strong_attract", "attract", "repel")
    current = {n: policy.ignore_features() for n in ("a", "b")}
    pb = AdaptationProblem(policy, scene, current, [["a"]], pert, _pose(s), _pose(g), AdaptConfig(), pass_step_m=0.02)
    c_p = torch.stack([torch.tensor(policy.typed_features(k, "ignore").c_p, dtype=torch.float32) for k in kinds])
    closest = pb.pass_closest(c_p[None, :, None].expand(1, 3, 2, -1))  # group ["a"]: b keeps its features
    for r, k in enumerate(kinds):
        agent = OPAAgent(policy, step_m=0.02)
        agent.features.update({"a": ObjectFeatures(policy.typed_features(k, "ignore").c_p, current["a"].c_r,
                                                   current["a"].offset), "b": current["b"]})
        poses = agent.rollout(_pose(s), _pose(g), graph, pb.pass_steps)
        for j, node in enumerate(nodes):
            want = _closest(poses, to_units(node.pose.p[:DIM]))
            assert float(closest[r, j]) == pytest.approx(want, abs=1e-4), (k, node.name)
    for bad in (0.0, -0.02, float("nan"), True):
        with pytest.raises(ValueError, match="pass_step_m"):
            AdaptConfig(pass_step_m=bad)


def test_the_adapted_pass_comes_as_near_as_the_human_left_it_near_the_start():
    """CupLowTable, a preferred distance of 0.104 m from the start table's centre (the start is above
    it): the human drags the cup down from 0.29 m along the carry. Fitted on the correction's short
    rollout, the strong-attract end fitted best and the robot's own pass dived 2-3 cm deeper than
    the human left it, through the table top, in every new scene (`pass_hold=False` shows the test
    can tell). With the hold term on the whole pass it passes where the human let go."""
    from opa.evaluation.perturbations import kinematic_trials
    from opa.evaluation.scenes import build_scenes
    from opa.runner import load_agent
    from opa_tasks.preference import Preference
    from policies.budget import Budget

    task = "OPA-CupLowTable-v1"
    pref = Preference("start_table", 0.104, care_orientation=False)
    (train,), _ = build_scenes(task, 0, 0, "gt", pref, steps=16)
    ps = train.planning
    trials = kinematic_trials(train, 2, 40, task)
    agent = load_agent("opa_3d")
    graph = ps.graph.without(ps.carried)
    table = next(n for n in graph.nodes if n.name == "start_table").pose.p
    start, goal = ps.start * ps.carried_offset, ps.goal * ps.carried_offset
    gaps = {}
    for whole in (True, False):
        for t in range(2):
            pert = trials[t][0].in_carried_frame()
            agent.reset(start, goal, forget_features=True)
            res = adapt(agent, graph, pert, Budget(1.0, "work"), config=AdaptConfig(pass_hold=whole))
            assert res.attributed == ("start_table",), res.attributed
            passed = min(np.linalg.norm(q.p - table) for q in agent.rollout(start, goal, graph, 150))
            gaps[whole, t] = passed - np.linalg.norm(pert.end.p - table)
    assert all(abs(gaps[True, t]) < 0.01 for t in range(2)), gaps
    assert min(gaps[False, t] for t in range(2)) < -0.015, gaps


def test_a_correction_that_asks_no_orientation_leaves_the_rotation_features(policy):
    """The human moves the agent nearer an object without turning it: the rotation decrease is below
    the floor (no evidence), so the object keeps its "ignore" rotation features, and in a new scene
    where the object stands rotated the carried object is not turned with it."""
    ra = policy.config.agent_radius
    for i in range(4):
        rng = np.random.default_rng([31, i])
        s, g = np.zeros(DIM), np.array([8.0, 0.0, 0.0])
        radius = rng.uniform(1.0, 3.0)
        side = syn.random_unit(rng, DIM) * np.array([0.0, 1.0, 1.0])
        side /= np.linalg.norm(side)
        p = np.array([4.0, 0.0, 0.0]) + 1.0 * (radius + ra) * side
        graph = SceneGraph(nodes=(ObjectNode(0, "obj", _pose(p, Rotation.random(random_state=i)), float(to_metres(radius))),),
                           source="synthetic")
        agent = OPAAgent(policy, step_m=float(to_metres(STEP)))
        before = agent.rollout(_pose(s), _pose(g), graph, _steps(s, g))
        k = int(np.argmin([np.linalg.norm(to_units(q.p[:DIM]) - p) for q in before]))
        i0 = max(0, k - int(1.0 * (radius + ra) / STEP))
        pert = Perturbation(poses=(before[i0], _pose(p - side * 0.6 * (radius + ra), before[i0].rotation)),
                            start_step=i0, end_step=i0 + 1)
        initial = policy.ignore_features()
        agent.reset(_pose(s), _pose(g))
        res = adapt(agent, graph, pert, budget=1.0)
        assert res.attributed == ("obj",)
        f = res.features["obj"]
        assert np.array_equal(f.c_r, initial.c_r) and np.array_equal(f.offset, initial.offset)
        assert res.best_restart[1] == 0  # the rotation restart reported is the kept (current) features
        assert not np.array_equal(f.c_p, initial.c_p)  # the position part was adapted
        turned = SceneGraph(nodes=(ObjectNode(0, "obj", _pose(p, Rotation.random(random_state=100 + i)), float(to_metres(radius))),),
                            source="synthetic")
        new = agent.rollout(_pose(s), _pose(g), turned, _steps(s, g))
        angles = [np.degrees(q.angle_to(new[0])) for q in new]
        assert max(angles) < 15.0, (i, max(angles))


def test_adapted_c_p_lies_on_what_pre_training_gave_a_meaning_to(policy):
    """pos_region "trained" (default): the adapted c_P is one of the learned types or on the
    strong - far attract segment, never in the untrained gaps of the type box (a c_P there fitted a
    training scene by accident and carried nothing to new scenes); "box" (the ablation) searches
    the whole box and is still reachable."""
    assert policy.config.pos_blend
    segs = policy.trained_pos_segments()
    t = policy.pos_table.detach().numpy()
    assert len(segs) == len(policy.object_pos_types()) + 1
    assert np.allclose(segs[-1], [t[3], t[5]])  # strong attract -> far attract

    def off_segments(c):
        a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
        u = np.clip(((c - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
        return float(np.min(np.linalg.norm(c - (a + u[:, None] * d), axis=-1)))

    off = {"trained": [], "box": []}
    # corrections to ~1 reach of an object 0.6-1.5 reaches off the line: the box search fits
    # them with c_P beyond far attract, beyond none, or in the gap between strong attract and repel
    for lateral, end_reach in ((0.6, 1.0), (1.0, 1.0), (1.5, 1.0), (1.5, 1.4)):
        s, g = np.zeros(DIM), np.array([8.0, 0.0, 0.0])
        radius = 2.0
        reach = radius + policy.config.agent_radius
        p = np.array([4.0, lateral * reach, 0.0])
        end = np.array([3.5, p[1] - end_reach * reach, 0.0])
        graph = SceneGraph(nodes=(ObjectNode(0, "o", _pose(p), float(to_metres(radius))),), source="synthetic")
        pert = Perturbation(poses=(_pose([1.5, 0.0, 0.0]), _pose(end)), start_step=7, end_step=8)
        for region in off:
            res = adapt(policy, graph, pert, budget=0.5, start=_pose(s), goal=_pose(g), names=["o"],
                        config=AdaptConfig(pos_region=region))
            assert np.isfinite(res.features["o"].c_p).all()
            off[region].append(off_segments(res.features["o"].c_p))
    assert max(off["trained"]) < 1e-5, off
    assert max(off["box"]) > 1e-3, off  # the box search does leave the trained set: the test can tell them apart
    with pytest.raises(ValueError, match="pos_region"):
        AdaptConfig(pos_region="anywhere")


def test_the_adapted_c_p_does_not_depend_on_the_method_seed(policy):
    """The blended-segment restart starts at the best of `line_scan` points of the segment, not at
    a random one: the same correction gives the same c_P under every seed (a random start made the
    ScanItem pass in new scenes depend on the run seed, docs/policy.md "Eleventh round"), and the
    scan is charged to a work budget. line_scan=0 (the random start) shows the test can tell."""
    from policies.budget import Budget

    s, g = np.zeros(DIM), np.array([8.0, 0.0, 0.0])
    radius = 2.0
    reach = radius + policy.config.agent_radius
    p = np.array([4.0, 1.2 * reach, 0.0])
    graph = SceneGraph(nodes=(ObjectNode(0, "o", _pose(p), float(to_metres(radius))),), source="synthetic")
    pert = Perturbation(poses=(_pose([1.5, 0.0, 0.0]), _pose([3.5, p[1] - 0.8 * reach, 0.0])), start_step=7, end_step=8)
    c_p = {}
    for scan in (16, 0):
        for seed in range(4):
            budget = Budget(0.5, "work")
            res = adapt(policy, graph, pert, budget, start=_pose(s), goal=_pose(g), names=["o"],
                        config=AdaptConfig(line_scan=scan, max_iters=None, seed=seed))
            assert budget.used() <= budget.seconds and budget.units == {"adapt_iter": res.iterations}
            c_p[scan, seed] = res.features["o"].c_p
    assert all(np.array_equal(c_p[16, 0], c_p[16, k]) for k in range(1, 4)), c_p
    assert not all(np.array_equal(c_p[0, 0], c_p[0, k]) for k in range(1, 4)), c_p
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="line_scan"):
            AdaptConfig(line_scan=bad)
    with pytest.raises(ValueError, match="line_scan_levels must be an integer >= 1"):
        AdaptConfig(line_scan_levels=0)


def test_rotation_converges_per_restart_and_recovers_the_preferred_offset(policy):
    """A phase has converged only when every restart has: judged on the restarts' summed loss, the
    rotation restarts stuck where the object is ignored (loss ~2, flat) hid the ones still
    descending, the phase stopped after ~30 iterations, and 3 of the 10 shipped CanInspection
    corrections kept a c_R ~ 0 restart whose offset was 16-18 deg off the preferred one (it
    compensated the goal's share of the blend in the training scene, and missed in new scenes).
    Real env, shipped dataset and checkpoint; a work budget, so the result does not depend on load."""
    from opa.dataset.format import load_dataset
    from opa_tasks import make, shipped_dataset
    from perception.pipeline import ground_truth_scene_graph
    from policies.budget import Budget
    from policies.opa.adapt import _all_converged

    plateau_and_descending = torch.tensor([[1.96, 0.0030]]), torch.tensor([[1.96, 0.0007]])
    assert not _all_converged(*plateau_and_descending, tol=5e-3, atol=1e-5)
    assert _all_converged(torch.tensor([[1.96, 0.0030]]), torch.tensor([[1.9599, 0.002999]]), tol=5e-3, atol=1e-5)

    task = "OPA-CanInspection-v1"
    env = make(task, obs_mode="state")
    try:
        u = env.unwrapped
        env.reset(seed=0, options={"scene": "train"})
        graph = ground_truth_scene_graph(env).without(u.carried_name)
        start, goal = u.start_tcp_pose * u.carried_offset, u.goal_carried_pose
    finally:
        env.close()
    errors = []
    for ep in load_dataset(shipped_dataset(task), task).episodes:
        pert = ep.perturbation
        res = adapt(OPAAgent(policy), graph, pert.in_carried_frame(), Budget(1.0, "work"), start=start, goal=goal)
        assert res.attributed == (pert.preference.target,)
        off = res.features[pert.preference.target].offset
        rel = np.asarray(pert.preference.relative_orientation_wxyz)
        errors.append(2 * np.degrees(np.arccos(min(1.0, abs(float(off @ rel))))))
    assert len(errors) == 10 and max(errors) < 5.0, np.round(errors, 1)


def test_the_rotation_loss_is_the_whole_graphs_for_every_group(policy):
    """`AdaptationProblem.rotation_losses` runs the network on each group's own edges and reuses the
    others' (computed once): its losses and gradients are those of `rotation_action` on the whole
    graph with the group's features put in (auto mode: one group per object; oracle: two objects)."""
    from policies.opa.adapt import AdaptationProblem
    from policies.opa.encoding import SceneTensors
    from policies.opa.node_tensors import node_features, node_tensors
    from policies.geometry import rotation_loss

    s, g, _, graph = _four_object_scene(np.random.default_rng(5), policy)
    scene = SceneTensors.from_graph(graph, DIM)
    names = list(scene.names)
    pert = Perturbation(poses=(_pose([2.0, 0.3, 0.0]), _pose([3.4, 1.2, 0.2], Rotation.from_rotvec([0.3, -0.5, 1.0]))),
                        start_step=0, end_step=1)
    gen = torch.Generator().manual_seed(0)
    current = {n: policy.typed_features(k, r) for n, k, r in zip(names, ("repel", "attract", "repel", "attract"),
                                                                   ("ignore", "care", "care", "ignore"))}
    for groups in ([[n] for n in names], [["obj1", "obj2"]]):
        pb = AdaptationProblem(policy, scene, current, groups, pert, _pose(s), _pose(g), AdaptConfig())
        G, R, N = len(groups), 5, len(names)
        c_r = (pb.fixed[1] + 0.5 * torch.randn((G, R, N, pb.fixed[1].shape[-1]), generator=gen)).requires_grad_(True)
        off = random_offsets(gen, (G, R, N), DIM).requires_grad_(True)
        got = pb.rotation_losses(c_r, off)
        got.sum().backward()
        grads = c_r.grad.clone(), off.grad.clone()
        c_r.grad = off.grad = None
        # the whole graph, as the agent acts: every node's edge computed, the group's features in place
        T1 = len(pb.xs) - 1
        B = G * R
        nt = node_tensors(policy, scene, *pb.nt_args, batch=B * T1)
        mine = lambda k, p: torch.where(pb.mask[:, None, :, None], p, pb.fixed[k][None, None]).reshape(B, N, -1)
        _, fr, fo = node_features(policy, pb.fixed[0][None].expand(B, -1, -1), mine(1, c_r), mine(2, off))
        rep = lambda t: t.unsqueeze(1).expand((B, T1) + t.shape[1:]).reshape((B * T1,) + t.shape[1:])
        agent = pb.xs[:-1][None].expand(B, -1, -1).reshape(B * T1, DIM)
        w, _ = policy.rotation_action(agent, nt.rot_p, nt.rot_r, nt.rot_R, rep(fo), rep(fr))
        want = rotation_loss(w, pb.w_star[None]).reshape(G, R, T1).mean(-1)
        want.sum().backward()
        assert torch.allclose(got, want, rtol=1e-6, atol=1e-7), (groups, got, want)
        assert float(want.std()) > 1e-3  # the restarts differ: the comparison is not of one number
        outside = ~pb.mask[:, None, :, None]  # other objects' entries get no gradient in either
        for mine_g, want_g in zip(grads, (c_r.grad, off.grad)):
            scale = float(want_g.abs().max())  # float32 sums in another order: agreement to its rounding
            assert float((mine_g - want_g).abs().max()) <= 1e-5 * scale, groups
            assert float(mine_g.masked_select(outside).abs().max()) == 0.0
            assert scale > 0.0
    with pytest.raises(ValueError, match="same number of objects"):
        AdaptationProblem(policy, scene, current, [["obj0"], ["obj1", "obj2"]], pert, _pose(s), _pose(g), AdaptConfig())


def test_the_whole_pass_search_scores_every_restart_where_it_ends(policy):
    """With `pass_hold` the position search is the scans, and each restart's objective is the one
    the scans computed (the fixed restarts' with the first scan): exactly what scoring the found
    features afresh gives."""
    from policies.opa.adapt import AdaptationProblem, _PhaseLimit, _position_phase
    from policies.opa.encoding import SceneTensors

    s, g, _, graph = _four_object_scene(np.random.default_rng(2), policy)
    scene = SceneTensors.from_graph(graph, DIM)
    names = list(scene.names)
    pert = Perturbation(poses=(_pose([2.0, 0.3, 0.0]), _pose([3.4, 1.4, 0.2])), start_step=0, end_step=1)
    current = {n: policy.ignore_features() for n in names}
    pb = AdaptationProblem(policy, scene, current, [[n] for n in names], pert, _pose(s), _pose(g), AdaptConfig())
    res = _position_phase(pb, current, policy.ignore_features(), _PhaseLimit(np.inf, None, "max_iters"),
                          torch.Generator().manual_seed(0))
    assert res.stop_reason == "converged" and res.best[0].shape[:2] == (len(names), AdaptConfig().restarts)
    with torch.no_grad():
        obj, side = pb.position_losses(res.best[0], whole_pass=True)
    assert torch.equal(obj, res.loss) and torch.equal(side, res.side)


def test_a_restart_that_goes_non_finite_returns_to_its_best_state_and_the_others_descend():
    """`_descend` on a loss of its own: restart 1's step lands on inf at the third iteration; it goes
    back to its best finite state (with fresh Adam moments) while restart 0 descends to its
    minimum, and its best stays finite. A non-finite loss is neither "best" nor a reason that
    convergence is not reached."""
    from policies.opa.adapt import _all_converged, _descend, _PhaseLimit

    assert _all_converged(torch.tensor([[1.0, float("nan")]]), torch.tensor([[1.0, 0.5]]), tol=0.0, atol=0.0)
    assert not _all_converged(torch.tensor([[1.0, float("nan")]]), torch.tensor([[0.5, 0.5]]), tol=0.0, atol=0.0)
    p = torch.tensor([[[[3.0]], [[2.0]]]], requires_grad=True)  # (G, R, N, F) = (1, 2, 1, 1)
    calls = {"n": 0}

    def losses():
        obj = ((p - 1.0) ** 2).sum((-1, -2))
        return obj, obj

    def project():
        calls["n"] += 1
        if calls["n"] == 3:
            p[0, 1] = float("inf")

    res = _descend([p], [0.2], losses, project, _PhaseLimit(float("inf"), 400, "max_iters"), AdaptConfig(), 1e-8)
    best = res.best[0]
    assert torch.isfinite(best).all() and torch.isfinite(res.loss).all()
    assert abs(float(best[0, 0]) - 1.0) < 0.05 and float(res.loss[0, 0]) < 2.5e-3
    assert torch.isfinite(p).all()  # the inf went back to restart 1's best state and descended from there
    assert abs(float(best[0, 1]) - 1.0) < 0.05
