"""The closed loop with the pretrained policy: goal reaching, and one-shot adaptation from a shipped perturbation."""
import json

import numpy as np
import pytest

from opa_tasks.poses import Pose

TASK = "OPA-CanInspection-v1"
NEW_SCENES = (101, 102, 103, 104, 105)


@pytest.fixture(scope="module")
def loop():
    import torch

    from opa_tasks import make as make_env
    from policies.planning.ik import PandaIK

    torch.set_num_threads(1)
    env = make_env(TASK)
    ik = PandaIK(Pose.from_sapien(env.unwrapped.agent.robot.pose))
    yield env, ik
    env.close()


def _agent():
    from opa.runner import load_agent

    return load_agent("opa_3d")  # through checkpoints.load, as `opa demo` does


def _run(env, agent, ik, scene_seed=None, **cfg):
    from opa.runner import RunnerConfig, run_episode

    opts = {"scene": "train"} if scene_seed is None else {"scene": "new", "scene_seed": scene_seed}
    return run_episode(env, agent, ik, RunnerConfig(**{"perception": False, **cfg}), reset_kwargs=dict(seed=0, options=opts))


def test_plan_ends_exactly_at_the_goal_within_step_limits(loop):
    from opa.planner import Planner
    from perception.pipeline import ground_truth_scene_graph

    env, ik = loop
    agent = _agent()
    u = env.unwrapped
    env.reset(seed=0, options={"scene": "new", "scene_seed": 7})
    plan = Planner(agent, ik, u.carried_name, u.carried_offset, 150).plan(ground_truth_scene_graph(env), u.tcp_pose(), u.goal_tcp_pose)
    assert plan[0].distance_to(u.tcp_pose()) < 1e-6
    assert plan[-1].distance_to(u.goal_tcp_pose) < 1e-6 and plan[-1].angle_to(u.goal_tcp_pose) < 1e-6
    steps = np.array([a.distance_to(b) for a, b in zip(plan[:-1], plan[1:])])
    assert steps.max() < 3 * agent.step_m
    assert all(ik.solve(p, ik.solve(plan[0], env.unwrapped.agent.robot.get_qpos()[0].numpy()).q).reached for p in plan[::10])


def test_unadapted_policy_reaches_the_goal_in_every_new_scene(loop):
    env, ik = loop
    agent = _agent()
    for s in NEW_SCENES:
        r = _run(env, agent, ik, s)
        assert r.goal_reached and not r.timed_out, (s, r.metrics())
        assert r.ik_unreached_steps <= 2, (s, r.ik_unreached_steps)


def test_adapting_from_a_shipped_perturbation_helps_in_training_and_new_scenes(loop):
    from opa.dataset.format import load_dataset
    from opa_tasks import shipped_dataset
    from perception.pipeline import ground_truth_scene_graph
    from policies.opa.adapt import adapt

    env, ik = loop
    u = env.unwrapped
    agent = _agent()
    scenes = (None,) + NEW_SCENES[:3]
    before = [_run(env, agent, ik, s) for s in scenes]
    pert = load_dataset(shipped_dataset(TASK), TASK).episodes[0].perturbation
    env.reset(seed=0, options={"scene": "train"})
    graph = ground_truth_scene_graph(env).without(u.carried_name)
    res = adapt(agent, graph, pert.in_carried_frame(), budget=1.0, start=u.carried_pose(), goal=u.goal_carried_pose)
    assert res.wall_time_s < 1.5
    after = [_run(env, agent, ik, s) for s in scenes]
    b_train, a_train = before[0], after[0]
    assert a_train.min_distance_m < b_train.min_distance_m - 0.02
    assert a_train.rotation_loss_rad < b_train.rotation_loss_rad - 0.1
    mean = lambda rs, k: float(np.mean([getattr(r, k) for r in rs]))  # noqa: E731
    assert mean(after[1:], "min_distance_m") < mean(before[1:], "min_distance_m") - 0.02
    assert mean(after[1:], "rotation_loss_rad") < mean(before[1:], "rotation_loss_rad") - 0.1
    assert all(r.goal_reached for r in after)


def test_perception_in_the_loop_reaches_the_goal(loop):
    env, ik = loop
    r = _run(env, _agent(), ik, NEW_SCENES[0], perception=True, perception_every=20)
    assert r.graph_source == "perception"
    assert r.goal_reached and not r.timed_out, r.metrics()


def test_bad_runner_settings_are_refused():
    from opa.runner import RunnerConfig

    with pytest.raises(ValueError, match="perception_every"):
        RunnerConfig(perception_every=0)


def test_demo_refuses_a_bad_preference(capsys):
    from opa.cli import main

    assert main(["demo", "--preference", '{"distanse": 0.3}', "--out", "/nonexistent/never"]) == 2
    assert "distanse" in capsys.readouterr().err


def test_demo_refuses_a_clock_it_does_not_know(capsys):
    """Refused by the parser and by DemoConfig, before any episode runs (not at adaptation)."""
    from opa.cli import main
    from opa.cli.framework import CLOCKS as CLI_CLOCKS
    from opa.demo import DemoConfig
    from policies.budget import CLOCKS

    assert CLI_CLOCKS == CLOCKS  # the parsers' copy (kept free of numpy) is the budget's own list
    with pytest.raises(SystemExit) as exit_:  # argparse's usage error
        main(["demo", "--clock", "cpu", "--out", "/nonexistent/never"])
    assert exit_.value.code == 2 and "--clock" in capsys.readouterr().err
    with pytest.raises(ValueError, match="demo clock must be one of"):
        DemoConfig(clock="cpu")


def test_demo_cli_writes_the_table(tmp_path, capsys):
    from opa.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--no-perception", "--new-scenes", "1", "--no-video", "--out", str(out), "--json", str(tmp_path / "t.json")]) == 0
    printed = capsys.readouterr().out
    assert "before" in printed and "after" in printed and "wall time" in printed
    table = json.loads((tmp_path / "t.json").read_text())
    for when in ("before", "after"):
        for scene in ("train_scene", "new_scenes"):
            assert set(table[when][scene]) >= {"position_loss_m", "rotation_loss_rad", "goal_reached_rate", "contact_rate"}
        for r in table["per_scene"][when]:  # what the arm pushed against, per episode (the simulator's contacts)
            assert (r["contact_steps"] > 0) == bool(r["contact_objects"]) and r["contact_steps"] <= r["steps"] + 1
    assert "arm contact" in printed
    assert table["after"]["train_scene"]["position_loss_m"] < table["before"]["train_scene"]["position_loss_m"]
    assert table["new_scene_seeds"] == [101] and table["new_scenes_rejected"] == []  # 101 is feasible
    # the harness's clock by default: 1 s of work at the reference machine's cost per iteration
    assert table["adapt_clock"] == "work" and table["adapt_budget_s"] == 1.0
    assert "new scenes: seeds [101]" in printed
    assert (out / "paths.png").stat().st_size > 10_000


def test_demo_with_a_custom_preference_uses_a_fresh_correction(tmp_path, capsys):
    from opa.cli import main

    pref = '{"distance": 0.3}'
    assert main(["demo", "--no-perception", "--new-scenes", "1", "--no-video", "--out", str(tmp_path), "--preference", pref,
                 "--clock", "wall"]) == 0
    table = json.loads((tmp_path / "demo.json").read_text())
    assert table["adapt_clock"] == "wall"
    assert table["preference"]["distance"] == 0.3 and table["preference"]["target"] == "inspector"
    assert table["perturbation"].startswith("fresh")
    assert table["after"]["train_scene"]["position_loss_m"] < table["before"]["train_scene"]["position_loss_m"]


def test_joint_space_reconfiguration_reaches_the_target_within_limits():
    from opa.runner import joint_path_to
    from policies.planning.ik import PandaIK
    from policies.planning.panda_model import REST_QPOS, VELOCITY_LIMITS

    ik = PandaIK()
    q_from = np.array(REST_QPOS)
    q_from[6] = ik.upper[6] - 1e-3  # wrist at its limit, as when a Cartesian plan gets stuck
    target = ik.fk(np.clip(REST_QPOS + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, -2.0]), ik.lower, ik.upper))
    path, ok = joint_path_to(ik, q_from, target, (ik.rest_qpos, q_from), dt=0.05)
    assert ok
    assert ik.fk(path[-1]).distance_to(target) < 1e-3
    steps = np.abs(np.diff(np.vstack([q_from] + path), axis=0))
    assert np.all(steps <= 0.6 * VELOCITY_LIMITS * 0.05 + 1e-9)
    assert all(np.all(q >= ik.lower - 1e-9) and np.all(q <= ik.upper + 1e-9) for q in path)


def test_a_waypoint_past_the_wrists_limit_is_followed_position_first_not_reconfigured(loop, monkeypatch):
    """After adapting to the shipped correction (work budget: deterministic), the plan in new scene 106
    turns the can ~3 degrees past what joint 7 reaches (-2.90 rad). Reconfiguring in joint space
    whenever the IK misses a waypoint (follow tolerances 0, the old runner) spends the episode on
    detours (it runs out of steps); following the position-first best effort (orientation short by
    at most 0.2 rad) reaches the goal in time without any reconfiguration.

    The plan is made with the full-speed turn to the goal's orientation (`TASK_TURN_SLOWDOWN` 1, as
    before the fourteenth round): with the half-speed turn scene 106's plan turns farther past the
    wrist's limit, the runner reconfigures once and the episode times out, ending within the goal
    radius (docs/policy.md, Known limits). This test is about the runner's follow rule, so it keeps the plan
    it was written for."""
    from opa.dataset.format import load_dataset
    from opa.planner import Planner
    from opa.runner import RunnerConfig
    from opa_tasks import shipped_dataset
    from perception.pipeline import ground_truth_scene_graph
    from policies.budget import Budget
    from policies.opa.adapt import adapt

    env, ik = loop
    u = env.unwrapped
    agent = _agent()
    env.reset(seed=0, options={"scene": "train"})
    graph = ground_truth_scene_graph(env).without(u.carried_name)
    pert = load_dataset(shipped_dataset(TASK), TASK).episodes[0].perturbation
    adapt(agent, graph, pert.in_carried_frame(), Budget(1.0, "work"), start=u.start_tcp_pose * u.carried_offset,
          goal=u.goal_carried_pose)
    monkeypatch.setattr(Planner, "TASK_TURN_SLOWDOWN", 1.0)
    old = _run(env, agent, ik, 106, follow_pos_tol_m=0.0, follow_rot_tol_rad=0.0)
    assert old.timed_out and old.joint_space_escapes >= 1
    new = _run(env, agent, ik, 106)
    assert new.goal_reached and not new.timed_out and new.joint_space_escapes == 0
    assert new.ik_unreached_steps > 0  # the limit was met: some waypoints were followed short of them
    with pytest.raises(ValueError, match="follow_rot_tol_rad"):
        RunnerConfig(follow_rot_tol_rad=float("nan"))
