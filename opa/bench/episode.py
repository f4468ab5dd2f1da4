"""`opa bench episode`: what the closed loop costs on this machine.

* ``ik_ms_median``: one mink IK solve as the loop makes it (every control step of the
  ground-truth episodes, warm-started from the previous command).
* ``control_step_ms_median``: policy + IK per control step: one OPA step (the agent's next
  carried-object pose from the scene graph, 2 control steps long) and the IK of its control-step
  waypoints, divided by the control steps it covers.
* ``realtime_factor_gt``: simulated time / wall time of whole episodes (reset, planning, IK,
  physics) with the ground-truth scene graph; median over the episodes.
* ``realtime_factor_perception``: the same with the cameras rendered and perception run on every
  control step.
"""
from __future__ import annotations

import time
from typing import List, Sequence

import numpy as np

from opa_tasks.poses import Pose

BENCH_SCENE_SEEDS = (201, 202, 203)


def control_step_times(env, agent, ik, planner, graph, steps: int = 40, ik_iters: int = 20) -> List[float]:
    """Time (ms) per control step of the closed loop along the policy's own rollout in the current scene.

    One policy step (`agent.step`, `planner.sub` control steps long) is rate-limited in rotation as
    the plan is, split into `planner.sub` TCP waypoints and each solved by the IK (warm-started, at
    most `ik_iters` iterations, as in the loop); the time of all that divided by `planner.sub` is
    one sample. (The interpolation uses mink's numpy SE3/SO3: wxyz, via `Pose.to_mink`.)"""
    import mink

    from opa.runner import robot_qpos

    u = env.unwrapped
    g = planner.policy_graph(graph)
    offset_inv = mink.SE3(u.carried_offset.inv().to_mink())
    pose, goal = u.carried_pose(), u.goal_carried_pose
    agent.reset(pose, goal)
    q = robot_qpos(env)
    max_turn = planner.sub * planner.ROT_STEP_RAD
    out = []
    for _ in range(steps):
        t0 = time.perf_counter()
        nxt = agent.step(pose, g, goal)
        T0, T1 = mink.SE3(pose.to_mink()), mink.SE3(nxt.to_mink())
        omega = (T0.rotation().inverse() @ T1.rotation()).log()
        turn = float(np.linalg.norm(omega))
        if turn > max_turn:  # the plan never turns faster than this either
            omega = omega * (max_turn / turn)
        p0, p1 = T0.translation(), T1.translation()
        for k in range(1, planner.sub + 1):
            s = k / planner.sub
            wp = mink.SE3.from_rotation_and_translation(T0.rotation() @ mink.SO3.exp(s * omega), p0 + s * (p1 - p0))
            q = ik.solve(Pose.from_mink((wp @ offset_inv).wxyz_xyz), q, ik_iters).q
        out.append((time.perf_counter() - t0) * 1e3 / planner.sub)
        pose = Pose.from_mink(wp.wxyz_xyz)
    return out


def run_bench(task: str, agent, seeds: Sequence[int] = BENCH_SCENE_SEEDS, perception_episodes: int = 1) -> dict:
    import torch

    from opa_tasks import make as make_env
    from opa.planner import Planner
    from opa.runner import RunnerConfig, run_episode
    from perception.pipeline import ground_truth_scene_graph
    from policies.planning.ik import PandaIK

    torch.set_num_threads(1)
    env = make_env(task)
    u = env.unwrapped
    ik = PandaIK(Pose.from_sapien(u.agent.robot.pose))
    planner = Planner(agent, ik, u.carried_name, u.carried_offset, 1)
    gt, ik_ms, ctrl_ms = [], [], []
    # one warm-up episode: first-call costs (allocations, caches) are not what a loop pays per step
    run_episode(env, agent, ik, RunnerConfig(perception=False), reset_kwargs=dict(seed=0, options={"scene": "train"}))
    for s in seeds:
        r = run_episode(env, agent, ik, RunnerConfig(perception=False), reset_kwargs=dict(seed=0, options={"scene": "new", "scene_seed": int(s)}))
        gt.append(r)
        ik_ms += r.timings_ms["ik"]
        env.reset(seed=0, options={"scene": "new", "scene_seed": int(s)})
        ctrl_ms += control_step_times(env, agent, ik, planner, ground_truth_scene_graph(env))
    perc = []
    for s in list(seeds)[:perception_episodes]:
        perc.append(run_episode(env, agent, ik, RunnerConfig(perception=True, perception_every=1),
                                reset_kwargs=dict(seed=0, options={"scene": "new", "scene_seed": int(s)})))
    env.close()
    med = lambda xs: float(np.median(xs)) if len(xs) else float("nan")  # noqa: E731
    return {
        "task": task,
        "ik_ms_median": med(ik_ms),
        "control_step_ms_median": med(ctrl_ms),
        "realtime_factor_gt": med([r.realtime_factor for r in gt]),
        "realtime_factor_perception": med([r.realtime_factor for r in perc]),
        "ik_ms_p90": float(np.percentile(ik_ms, 90)) if ik_ms else float("nan"),
        "env_step_ms_median": med([t for r in gt for t in r.timings_ms["env_step"]]),
        "plan_ms_median": med([t for r in gt for t in r.timings_ms["plan"]]),
        "perception_ms_median": med([t for r in perc for t in r.timings_ms["perception"]]),
        "episodes_gt": len(gt),
        "episodes_perception": len(perc),
        "goal_reached_rate_gt": float(np.mean([r.goal_reached for r in gt])),
        "goal_reached_rate_perception": float(np.mean([r.goal_reached for r in perc])) if perc else float("nan"),
        "ik_unreached_steps": int(sum(r.ik_unreached_steps for r in gt + perc)),
        "steps_gt": [r.steps for r in gt],
        "wall_time_s_gt": [r.wall_time_s for r in gt],
        "wall_time_s_perception": [r.wall_time_s for r in perc],
        "scene_seeds": [int(s) for s in seeds],
        "threads": torch.get_num_threads(),
    }
