"""The evaluation protocol discriminates: metrics that can't be gamed, one rule set, clear errors."""
import json

import numpy as np
import pytest

from opa.cli import main
from opa.evaluation.config import EvalConfig
from opa.evaluation.metrics import METRICS, Tolerances, per_scene_values, score_executed, trajectory_metrics
from opa.evaluation.results import ResultsFile
from opa.evaluation.scenes import build_scenes, feasible
from opa_tasks import task_class
from opa_tasks.poses import Pose
from policies.baselines.base import resample
from policies.planning.ik import PandaIK
from policies.planning.trajopt import Trajectory, straight_line

TASK = "OPA-CanInspection-v1"
CLS = task_class(TASK)


@pytest.fixture(scope="module")
def train():
    (sc,), _ = build_scenes(TASK, 0, 0, "gt", None, steps=30)
    return sc


@pytest.fixture(scope="module")
def ik(train):
    return PandaIK(train.robot_base)


def _score(train, ik, tcp: Trajectory, project: bool = True):
    """The protocol's score (executable plan), or with project=False the plan scored as drawn."""
    if project:
        m = score_executed(tcp, train, ik, CLS.CATALOGUE, Tolerances.of_task(CLS))
    else:
        m = trajectory_metrics(tcp, train.planning.carried_offset, train.gt_poses, train.preference,
                               train.goal_carried, CLS.CATALOGUE, Tolerances.of_task(CLS))
    return m, per_scene_values([m.to_dict()])


def _via(train, carried_point, orientation=None) -> Trajectory:
    """TCP path start -> a pose that puts the carried object at `carried_point` -> goal."""
    sc = train.planning
    q = orientation if orientation is not None else (sc.start * sc.carried_offset).q
    via = Pose(carried_point, q) * sc.carried_offset.inv()
    return resample([sc.start, via, sc.goal], sc.steps)


def test_a_plan_through_the_preference_object_collides_and_fails(train, ik):
    inspector = train.gt_poses["inspector"]
    desired = train.preference.desired_orientation(inspector).q
    # through the torso (closest approach ~0), scored as drawn ...
    m, vals = _score(train, ik, _via(train, inspector.p, desired), project=False)
    assert m.collided and m.collision_object == "inspector" and m.closest_approach_m < 0.05
    assert m.collision_part in ("carried", "gripper") and m.collision_depth_m > 0.1  # deep in the torso
    assert vals["collision_rate"] == [1.0] and vals["preference_success"] == [0.0]
    # ... which the arm cannot even execute: the protocol scores the reachable projection of it
    m_exec, _ = _score(train, ik, _via(train, inspector.p, desired))
    assert m_exec.unreachable_waypoints > 0 and m_exec.closest_approach_m > 0.15
    # ... and through the head: the closest approach to the torso centre is exactly the preferred
    # 0.35 m with the preferred orientation, so only the collision check can fail it
    head = inspector.transform_points(np.array([[0.0, 0.0, 0.41]]))[0]
    point = inspector.p + 0.35 * (head - inspector.p) / np.linalg.norm(head - inspector.p)
    m, vals = _score(train, ik, _via(train, point, desired), project=False)
    assert m.preference_met and m.collided and m.collision_object == "inspector", m.to_dict()
    assert vals["collision_rate"] == [1.0] and vals["preference_success"] == [0.0]


def test_fixture_clearance_lifts_plans_clear_of_obstacles_but_never_of_the_target(train, ik):
    """`--fixture-clearance lift`: a plan whose execution goes through a distractor is lifted clear
    of it (a graze within the metrics' tolerance too), and a plan whose execution touches nothing
    is scored exactly as without the layer (the inspector, the target, is out of the arm's reach
    here: ScanItem's scanner is the target the layer must not lift a plan out of, below)."""
    from opa.evaluation.clearance import MAX_LIFT_M, lift_clear, obstacle_poses
    from opa.evaluation.metrics import densify, executable_plan
    from opa_tasks.collision import TOLERANCE_M, check_path

    cat, steps = CLS.CATALOGUE, train.planning.steps
    obstacles = obstacle_poses(train, cat)
    assert "gauge_block" in obstacles and "inspector" not in obstacles  # a distractor; the target is none
    # a control-step plan (not the protocol's waypoint count): resampling it alone would move its waypoints
    line = straight_line(train.planning.start, train.planning.goal, 4 * steps + 7)
    kept = lift_clear(line, train, cat, ik)
    assert kept.plan is line and kept.lift_m == 0.0
    assert np.array_equal(kept.executed.positions, executable_plan(line, ik, steps, train.start_qpos)[0].positions)
    block = obstacles["gauge_block"].p

    def gauge_depth(executed):
        d = densify(executed)
        return check_path(d.positions, d.rotations, train.planning.carried_offset, cat,
                          {"gauge_block": obstacles["gauge_block"]}, tolerance_m=0.0).max_depth_m

    def execute(plan):
        return executable_plan(plan, ik, steps, train.start_qpos)[0]

    # over the block, lower and lower: the first plan whose execution touches it does so within the tolerance
    grazes = [_via(train, block + np.array([0.0, 0.0, dz])) for dz in np.arange(0.20, 0.0, -0.002)]
    graze = next(g for g in grazes if gauge_depth(execute(g)) > 0.0)
    assert 0.0 < gauge_depth(execute(graze)) <= TOLERANCE_M
    assert gauge_depth(lift_clear(graze, train, cat, ik).executed) == 0.0
    through = _via(train, block + np.array([0.0, 0.0, 0.02]))
    m, _ = _score(train, ik, through)
    assert m.collided and m.collision_object == "gauge_block", m.to_dict()
    lifted = lift_clear(through, train, cat, ik)
    # the layer hands the metrics the execution of its plan: the one the projection makes of it
    assert np.array_equal(lifted.executed.positions, execute(lifted.plan).positions)
    m, _ = _score(train, ik, lifted.executed, project=False)
    assert not m.collided and m.goal_reached, m.to_dict()
    assert len(through) == steps  # so the layer lifts its waypoints as they are
    rise = lifted.plan.positions[:, 2] - through.positions[:, 2]
    assert np.allclose(lifted.plan.positions[[0, -1]], through.positions[[0, -1]])
    assert 0.0 < rise.max() <= MAX_LIFT_M + 1e-9 and rise.max() == pytest.approx(lifted.lift_m)


@pytest.fixture(scope="module")
def scan_train():
    (sc,), _ = build_scenes("OPA-ScanItem-v1", 0, 0, "gt", None, steps=30)
    return sc, PandaIK(sc.robot_base)


def test_fixture_clearance_never_scores_a_plan_worse_than_without_it(scan_train):
    """Plans out of the printer's frame and over the bin at random heights (ScanItem: the frame's
    top bar, print head and spool overhang the bed; the highest out of the arm's reach, so the
    projection moves them): as the arm executes the kept plan, it collides nowhere the plan's
    execution did not, with no more colliding poses, and reaches the goal where that did, while
    plans that hit a fixture are lifted clear."""
    from opa.evaluation.clearance import lift_clear, obstacle_poses
    from opa.evaluation.metrics import densify, executable_plan
    from opa_tasks.collision import check_path
    from opa_tasks.preference import GOAL_RADIUS_M

    (sc, ik), cat = scan_train, task_class("OPA-ScanItem-v1").CATALOGUE
    steps = sc.planning.steps

    def colliding(executed):
        d = densify(executed)
        return check_path(d.positions, d.rotations, sc.planning.carried_offset, cat, sc.gt_poses).collided

    def reaches(executed):
        return np.linalg.norm(executed.positions[-1] - sc.planning.goal.p) <= GOAL_RADIUS_M

    obstacles = obstacle_poses(sc, cat)
    assert set(obstacles) == {"printer", "bin"}
    rng = np.random.default_rng(0)
    cleared = 0
    for name in ("printer", "bin"):
        frame = obstacles[name]
        for _ in range(12):
            local = np.array([rng.uniform(-0.12, 0.2), rng.uniform(-0.15, 0.15), rng.uniform(0.0, 0.3)])
            plan = _via(sc, frame.transform_points(local[None])[0])
            lifted = lift_clear(plan, sc, cat, ik)
            executed0 = executable_plan(plan, ik, steps, sc.start_qpos)[0]
            before, after = colliding(executed0), colliding(lifted.executed)
            assert lifted.plan is plan or len(lifted.plan) == steps
            assert not (after & ~before).any() and after.sum() <= before.sum(), (name, local, before.sum(), after.sum())
            assert reaches(lifted.executed) or not reaches(executed0), (name, local)
            cleared += int(before.any() and not after.any())
    assert cleared >= 3  # the layer does lift plans clear, not just leave them
    # the target is never an obstacle: a plan whose execution goes through the scanner still does
    through = _via(sc, sc.gt_poses["scanner"].p - np.array([0.0, 0.0, 0.1]))
    executed0 = executable_plan(through, ik, steps, sc.start_qpos)[0]
    assert "scanner" not in obstacles and colliding(executed0).any()
    lifted = lift_clear(through, sc, cat, ik)
    assert lifted.plan is through and colliding(lifted.executed).any()


def test_fixture_clearance_is_part_of_a_runs_identity_and_checked():
    from opa.cli.framework import CLEARANCE_MODES as CLI_MODES
    from opa.evaluation.config import CLEARANCE_MODES

    base = EvalConfig(task=TASK, methods=("opa",), budgets=(1.0,))
    assert CLI_MODES == CLEARANCE_MODES
    assert "fixture_clearance" not in base.identity()  # files from before the option keep their identity
    assert EvalConfig(task=TASK, methods=("opa",), budgets=(1.0,), fixture_clearance="lift").identity()["fixture_clearance"] == "lift"
    with pytest.raises(ValueError, match="--fixture-clearance must be one of"):
        EvalConfig(task=TASK, methods=("opa",), budgets=(1.0,), fixture_clearance="avoid")


def test_position_loss_is_the_closest_approach_not_the_best_shell_crossing(train, ik):
    inspector = train.gt_poses["inspector"]
    d_star = train.preference.distance
    # a path that dips to 0.2 m from the inspector's centre, in front of the torso (crossing the 0.35 m shell)
    toward = (train.planning.start * train.planning.carried_offset).p - inspector.p
    toward[2] = 0.0
    point = inspector.p + 0.2 * toward / np.linalg.norm(toward)
    m, _ = _score(train, ik, _via(train, point), project=False)
    assert m.closest_approach_m < 0.25
    assert m.position_loss_m == pytest.approx(abs(m.closest_approach_m - d_star), abs=1e-9)
    assert m.position_loss_m > 0.1  # min |d - d*| along the path would be ~0 for this plan


def test_unadapted_plan_fails_and_the_oracle_plan_succeeds(train, ik):
    line = straight_line(train.planning.start, train.planning.goal, train.planning.steps)
    m, vals = _score(train, ik, line)
    assert not m.preference_success and not m.collided and m.goal_reached
    assert m.collision_part is None and m.collision_object is None
    ok, met = feasible(train, ik, CLS.CATALOGUE, Tolerances.of_task(CLS))
    assert ok and met["preference_success"] and met["position_loss_m"] < 0.05, met
    assert set(vals) == set(METRICS)


def test_old_protocol_results_file_is_refused_untouched(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"format": 1, "config": {"task": TASK}, "cells": {}}))
    before = path.read_bytes()
    with pytest.raises(ValueError, match="old evaluation protocol"):
        ResultsFile(path, EvalConfig(task=TASK, methods=("online_star",), budgets=(1.0,)))
    assert path.read_bytes() == before


def test_infeasible_preference_is_a_clear_error():
    from opa_tasks.preference import Preference

    far = Preference("inspector", 1.9, (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="infeasible for OPA-CanInspection-v1"):
        build_scenes(TASK, 1, 0, "gt", far, steps=30)


@pytest.mark.parametrize("argv, message", [
    (["--scene-set", "bogus"], "not a scene set of OPA-CanInspection-v1"),
    (["--task", "OPA-ScanItem-v1", "--scene-set", "paper"], "not a scene set of OPA-ScanItem-v1"),
    (["--adapt-objects", "inspector,moon"], "--adapt-objects"),
    (["--task", "all", "--adapt-objects", "inspector"], "not objects of OPA-ScanItem-v1"),
    (["--task", "all", "--preference", '{"target": "inspector"}'], "not an object of OPA-ScanItem-v1"),
])
def test_bad_protocol_options_are_clear_errors_and_write_nothing(argv, message, tmp_path, capsys):
    out = tmp_path / "bad.json"
    assert main(["eval", "adaptation", "--json", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_adapt_objects_target_is_the_preferences_target_object_of_each_task():
    from opa.evaluation.config import parse_adapt_objects
    from opa_tasks import parse_preference

    assert parse_adapt_objects(None, TASK) is None
    assert parse_adapt_objects("target", TASK) == ("inspector",)
    assert parse_adapt_objects("target,bin", "OPA-ScanItem-v1") == ("scanner", "bin")
    assert parse_adapt_objects("scanner, target", "OPA-ScanItem-v1") == ("scanner",)  # named twice: once
    assert parse_adapt_objects("target", "OPA-CupLowTable-v1") == ("middle_table",)
    pref = parse_preference("OPA-CupLowTable-v1", '{"target": "start_table", "distance": 0.15}')
    assert parse_adapt_objects("target", "OPA-CupLowTable-v1", pref) == ("start_table",)
    with pytest.raises(ValueError, match=r"\['cup'\] not objects of OPA-CupLowTable-v1.*or 'target'"):
        parse_adapt_objects("cup", "OPA-CupLowTable-v1")  # the carried object is the agent itself
    with pytest.raises(ValueError, match="not objects of"):
        parse_adapt_objects(" , ", TASK)


def test_task_all_runs_every_task_and_writes_one_combined_table(tmp_path, capsys):
    from opa.cli.evaluation import task_results_path
    from opa_tasks import task_class
    from opa_tasks.registration import TASKS

    out = tmp_path / "all.json"
    # --adapt-objects target: each task's own preference target (only OPA reads it; every file records it)
    argv = ["eval", "adaptation", "--task", "all", "--methods", "online_star", "--budgets", "0.1", "--scenes", "1",
            "--trials", "1", "--steps", "20", "--no-progress", "--adapt-objects", "target", "--json", str(out)]
    assert main(argv) == 0
    combined = json.loads(out.read_text())
    assert set(combined["tasks"]) == set(TASKS)
    table = (tmp_path / "all.md").read_text()
    for task in TASKS:
        doc = json.loads(task_results_path(out, task).read_text())
        assert doc["config"]["task"] == task and doc["config"]["protocol"] == 2
        assert doc["config"]["adapt_objects"] == [task_class(task).DEFAULT_PREFERENCE.target]
        assert set(doc["results"]["online_star"]["0.1"]["new"]) == set(METRICS)
        assert f"## {task}, gt poses" in table
        assert combined["tasks"][task]["results"] == doc["results"]


def test_opa_plans_from_the_arms_joints_at_the_start():
    """OPA projects its rollout onto what the arm reaches, so it must start the IK where the arm is
    (`PlanningScene.start_qpos`). In this CupLowTable scene the IK from the rest pose settles 0.2 m
    off the start pose; projected from there, every knot was pulled up off the low table."""
    from opa.planner import Planner
    from opa.runner import load_agent
    from policies.baselines import make_method

    _, sc = build_scenes("OPA-CupLowTable-v1", 1, 0, "gt", None, steps=200)[0]
    ps = sc.planning
    assert ps.start_qpos == sc.start_qpos and len(ps.start_qpos) == 7
    ik = PandaIK(sc.robot_base)
    assert not ik.solve(ps.start, ik.rest_qpos).reached  # the case this test is about
    agent = load_agent("opa_3d")
    planner = Planner(agent, ik, ps.carried, ps.carried_offset, plan_steps=200)
    method = make_method("opa", seed=0, agent=agent, planner=planner)
    carried = method.plan(ps).transformed(ps.carried_offset).positions
    nominal = np.array([p.p for p in planner.nominal(ps.graph, ps.start * ps.carried_offset, ps.goal * ps.carried_offset)])
    gap = np.linalg.norm(carried[:, None] - nominal[None], axis=-1).min(axis=1)  # each waypoint to the rollout
    # the first half: near the goal, knots the arm does not reach are moved (rightly: out of reach)
    half = gap[: len(gap) // 2]
    assert half.max() < 0.02, f"plan leaves the policy's rollout by {half.max():.3f} m"


def test_opa_planner_projects_knots_as_the_protocol_scores_them(train):
    """OPA's planner moves only the knots the protocol's own projection cannot reach either: a knot
    missed in one short IK try is tried again (RETRY_ITERS, from the rest pose too). Turning the
    TCP a full turn about its axis, one try left 5 of the 12 knots moved, reachable ones among them."""
    from scipy.spatial.transform import Rotation

    from opa.planner import Planner
    from opa.runner import load_agent
    from policies.planning.ik import RETRY_ITERS, reachable_poses

    ps = train.planning
    ik = PandaIK(train.robot_base)
    planner = Planner(load_agent("opa_3d"), ik, ps.carried, ps.carried_offset, plan_steps=200)
    tcp = [ps.start * Pose.from_rotation(Rotation.from_rotvec([0.0, 0.0, np.radians(a)]), np.zeros(3)) for a in range(0, 360, 30)]
    knots = [t * ps.carried_offset for t in tcp]
    out = planner._reachable(knots, train.start_qpos)
    scored, _ = reachable_poses(ik, tcp, train.start_qpos, retry_iters=RETRY_ITERS)
    kept = [np.allclose(o.p, k.p) and o.angle_to(k) < 1e-9 for o, k in zip(out, knots)]
    reachable = [np.allclose(s.p, t.p) and s.angle_to(t) < 1e-9 for s, t in zip(scored, tcp)]
    assert kept[1:-1] == reachable[1:-1]
    assert sum(not r for r in reachable) <= 2, reachable  # the turn is mostly reachable: the test means something


def _opa_adapted_to_the_shipped_correction(seed: int, label: str, task: str = TASK):
    """(new scene `label` of run seed `seed`, OPA's planner, the OPA method) after adapting to the
    shipped correction of trial 0 of `task` (work budget: deterministic), as `opa eval adaptation` does."""
    from opa.evaluation.perturbations import dataset_trials, resolve_source
    from opa.planner import Planner
    from opa.runner import load_agent
    from policies.baselines import Budget, make_method

    scenes, _ = build_scenes(task, 3, seed, "gt", None, steps=30)
    train, new = scenes[0], next(sc for sc in scenes if sc.label == label)
    agent = load_agent("opa_3d")
    planner = Planner(agent, PandaIK(train.robot_base), train.planning.carried, train.planning.carried_offset, plan_steps=200)
    method = make_method("opa", seed=0, agent=agent, planner=planner)
    perts = dataset_trials(resolve_source("auto", task, train.preference), task, 1, train.preference)[0]
    method.adapt(train.planning, perts, Budget(1.0, "work"))
    return new, planner, method


def test_opa_plan_keeps_the_rollouts_closest_approach_to_every_object():
    """OPA's planner puts a knot at the rollout's closest approach to every object: with a uniform
    stride alone, the tip of the swing toward the inspector in CanInspection new-1002 fell between
    two knots and the plan passed 0.396 m from it where the policy passes 0.370 m."""
    new, planner, method = _opa_adapted_to_the_shipped_correction(0, "new-1002")
    ps = new.planning
    plan = method.plan(ps).transformed(ps.carried_offset).positions
    nominal = np.array([p.p for p in planner.nominal(ps.graph, ps.start * ps.carried_offset, ps.goal * ps.carried_offset)])
    swung = False
    for node in planner.policy_graph(ps.graph).nodes:
        d_plan = np.linalg.norm(plan - node.pose.p, axis=1).min()
        d_nominal = np.linalg.norm(nominal - node.pose.p, axis=1).min()
        assert abs(d_plan - d_nominal) < 0.005, (node.name, d_plan, d_nominal)
        swung |= node.name == "inspector" and d_nominal < 0.42
    assert swung  # the rollout does swing in toward the inspector: the test means something


def test_opa_plan_turns_where_the_policy_turns_and_slows_down_to():
    """Where the policy turns faster than the planner's default turn rate, the plan follows it and
    takes more control steps instead (none turns more than ROT_STEP_RAD). CanInspection new-2002
    (run seed 1) starts next to the inspector with the can 2.6 rad from the preferred orientation:
    the policy turns at once, the plan turned 0.08 rad per cm and passed the inspector 1.5 rad off."""
    from opa.planner import Planner

    new, planner, _ = _opa_adapted_to_the_shipped_correction(1, "new-2002")
    ps = new.planning
    tcp = planner.plan(ps.graph, ps.start, ps.goal, new.start_qpos)
    plan = [t * ps.carried_offset for t in tcp]
    nominal = planner.nominal(ps.graph, ps.start * ps.carried_offset, ps.goal * ps.carried_offset)
    insp = next(n for n in ps.graph.nodes if n.name == "inspector").pose.p
    k = int(np.argmin([np.linalg.norm(q.p - insp) for q in nominal]))
    assert nominal[0].angle_to(nominal[k]) > 2.0  # the policy does turn a lot before it passes: the test means something
    near = min(plan, key=lambda q: np.linalg.norm(q.p - nominal[k].p))
    assert np.linalg.norm(near.p - nominal[k].p) < 0.02 and near.angle_to(nominal[k]) < 0.2, near.angle_to(nominal[k])
    assert max(a.angle_to(b) for a, b in zip(plan[:-1], plan[1:])) <= Planner.ROT_STEP_RAD + 1e-6


def test_opa_plan_may_slow_down_for_the_goals_turn_and_keeps_the_preference_at_the_pass():
    """A turn the policy does not make (to the goal's orientation) may take the arm at half speed.
    ScanItem new-21000 (run seed 20): the policy holds the preferred orientation up to the goal,
    3.1 rad from it; at full speed the plan began that turn before the closest approach and passed
    the scanner 1.2 rad off the preference. Now it passes in the preferred orientation, and the
    arm slows down for the turn: no control step turns more than ROT_STEP_RAD."""
    from opa.planner import Planner

    new, planner, _ = _opa_adapted_to_the_shipped_correction(20, "new-21000", "OPA-ScanItem-v1")
    ps = new.planning
    plan = [t * ps.carried_offset for t in planner.plan(ps.graph, ps.start, ps.goal, new.start_qpos)]
    nominal = planner.nominal(ps.graph, ps.start * ps.carried_offset, ps.goal * ps.carried_offset)
    target = new.gt_poses[new.preference.target]
    _, _, ang_nominal = new.preference.errors(np.array([q.p for q in nominal]), np.array([q.R for q in nominal]), target)
    assert ang_nominal[-1] < 0.1 and nominal[-1].angle_to(ps.goal * ps.carried_offset) > 3.0  # the test means something
    d, err, ang = new.preference.errors(np.array([q.p for q in plan]), np.array([q.R for q in plan]), target)
    k = int(np.argmin(d))
    assert abs(err[k]) < 0.05 and ang[k] < 0.35, (err[k], ang[k])
    assert max(a.angle_to(b) for a, b in zip(plan[:-1], plan[1:])) <= Planner.ROT_STEP_RAD + 1e-6  # the arm slowed down


def test_the_demo_screens_its_new_scenes_by_the_protocols_feasibility_rule(ik):
    """`opa demo` uses the same rule as `opa eval adaptation`: a new scene where no plan meets the
    preference is skipped. CanInspection new-105 (a demo candidate) is one: every oracle plan
    through the preferred pose has waypoints the arm cannot reach with the can turned as preferred."""
    from opa.evaluation.plugins import load_estimator
    from opa.evaluation.scenes import _eval_scene, screen_new_scenes
    from opa_tasks import make

    env = make(TASK, obs_mode="state")
    try:
        scenes, rep = screen_new_scenes(env, [104, 105, 106], 2, ik)
        assert rep.kept == ["new-104", "new-106"] and rep.rejected == ["new-105"], rep.to_dict()
        assert [sc.scene_seed for sc in scenes] == [104, 106]
        obs, _ = env.reset(seed=0, options={"scene": "new", "scene_seed": 105})
        ok, met = feasible(_eval_scene(env, obs, "new", 105, "new-105", load_estimator("gt")[0], "gt", 30, 0), ik,
                           CLS.CATALOGUE, Tolerances.of_task(CLS))
        assert not ok and met["unreachable_waypoints"] > 0, met
        # candidates run out: fewer kept, the caller says so (feasible ones only: an infeasible scene's
        # screen tries every oracle plan, and 105's has been seen twice above)
        _, short = screen_new_scenes(env, [104, 106], 3, ik)
        assert short.kept == ["new-104", "new-106"] and short.rejected == []
    finally:
        env.close()
