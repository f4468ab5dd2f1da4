"""The closed loop on the simulated Panda: obs -> scene graph -> OPA rollout -> goal-enforcing trajopt -> IK -> env.step.

One episode (`run_episode`):

1. reset; build the scene graph from the observation (perception) or from simulator state
   (`RunnerConfig.perception=False`, a ground-truth graph flagged ``source="ground_truth"``);
2. plan: the OPA agent rolls its policy out open loop from the current TCP pose (step size in metres
   set once on the agent), the rollout is projected onto what the arm can reach (IK), and
   `policies.planning.trajopt.project_to_goal` returns the trajectory closest to it that ends exactly at the
   task's goal with per-step translation/rotation limits (the paper's goal guarantee);
3. every control step: the next waypoint -> mink IK -> ``pd_joint_pos`` action -> env.step;
   perception runs every `perception_every` steps and the plan is redone from the current pose when
   an object moved by more than `replan_move_m` (or after a human perturbation);
4. the episode ends when the plan is exhausted and the TCP is at the goal, or at `max_steps`.

Metrics are the task's own `evaluate()` per step: position loss = the smallest
|distance(carried, preference object) - preferred distance| over the episode, rotation loss = the
smallest angle to the preferred orientation (as in the paper's evaluation). Robot contacts are the
simulator's (`OPATaskEnv.robot_contacts`: a link pushing against an object or the scenery), per
step: an episode that presses the hand against an object says so, since the arm is stopped there
and that episode's position loss is then the blocked arm's, not the plan's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from opa_tasks.arrays import to_numpy
from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from opa.planner import CONTROL_STEP_M, Planner  # noqa: F401  (re-exported: the loop's planner)
from perception.scene_graph import SceneGraph


@dataclass(frozen=True)
class RunnerConfig:
    """perception: scene graph from the cameras (True) or from simulator state (False).
    perception_every: control steps between scene-graph updates (1 = every step).
    max_steps: timeout in control steps. replan_move_m: replan when an object moved this much.
    goal_pos_tol_m / goal_rot_tol_rad: TCP this close to the goal pose ends the episode.
    plan_steps: length cap of the policy's open-loop rollout (control steps)."""

    perception: bool = True
    perception_every: int = 1
    max_steps: int = 200  # the tasks' max_episode_steps
    replan_move_m: float = 0.02
    goal_pos_tol_m: float = 0.01
    goal_rot_tol_rad: float = 0.05
    plan_steps: int = 150  # control steps; < max_steps leaves room to settle at the goal
    settle_steps: int = 2
    ik_iters: int = 20  # per control step: the waypoint is one step away, so 1-2 iterations is the norm
    stuck_steps: int = 3  # consecutive unreached IK steps before reconfiguring in joint space
    reconfigure_ahead: int = 5  # ... to the plan's waypoint this many steps further on
    max_reconfigurations: int = 3  # then straight to the goal in joint space
    # A waypoint the IK cannot meet exactly (a joint at its limit) is followed with the position kept
    # and the orientation given up first, while that stays within these; only beyond them does the
    # arm reconfigure in joint space (a detour that had cost whole episodes for the last few degrees).
    follow_pos_tol_m: float = 0.005
    follow_rot_tol_rad: float = 0.2

    def __post_init__(self) -> None:
        if self.perception_every < 1:
            raise ValueError(f"perception_every must be >= 1 (control steps), got {self.perception_every}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        for name in ("follow_pos_tol_m", "follow_rot_tol_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 (0: reconfigure whenever a waypoint is missed), got {v!r}")


@dataclass
class EpisodeResult:
    """What one episode did. Per-step lists include the state after reset (index 0)."""

    tcp_poses: List[Pose]
    carried_poses: List[Pose]
    distance_to_preference: List[float]
    distance_error: List[float]
    angle_error: List[float]
    goal_reached: bool
    timed_out: bool
    steps: int
    sim_time_s: float
    wall_time_s: float
    plans: int
    ik_unreached_steps: int
    timings_ms: Dict[str, List[float]] = field(default_factory=dict)
    perturbation: Optional[Perturbation] = None
    graph_source: str = "ground_truth"
    scene_seed: Optional[int] = None
    initial_graph: Optional[SceneGraph] = None  # the scene graph the first plan was made from
    joint_space_escapes: int = 0  # joint-space reconfigurations (the Cartesian plan was not followable there)
    robot_contacts: List[tuple] = field(default_factory=list)  # per step: what the arm pushed against (names)

    @property
    def contact_steps(self) -> int:
        return sum(1 for c in self.robot_contacts if c)

    @property
    def contact_objects(self) -> List[str]:
        return sorted({name for c in self.robot_contacts for name in c})

    @property
    def position_loss_m(self) -> float:
        """|closest approach - preferred distance| (the protocol's metric, opa.evaluation.metrics):
        the distance error at the step of closest approach, so crossing the preferred shell on the
        way in does not count."""
        k = min(range(len(self.distance_to_preference)), key=self.distance_to_preference.__getitem__)
        return float(self.distance_error[k])

    @property
    def rotation_loss_rad(self) -> float:
        return float(min(self.angle_error))

    @property
    def min_distance_m(self) -> float:
        return float(min(self.distance_to_preference))

    @property
    def realtime_factor(self) -> float:
        return self.sim_time_s / max(self.wall_time_s, 1e-9)

    def metrics(self) -> dict:
        return {"position_loss_m": self.position_loss_m, "rotation_loss_rad": self.rotation_loss_rad,
                "min_distance_m": self.min_distance_m, "goal_reached": bool(self.goal_reached),
                "steps": self.steps, "timed_out": self.timed_out, "wall_time_s": self.wall_time_s,
                "joint_space_reconfigurations": self.joint_space_escapes, "contact_steps": self.contact_steps,
                "contact_objects": self.contact_objects}


POSITION_FIRST = 0.1  # the IK's orientation weight when a waypoint is followed position first
STEP_M = 0.02  # the OPA agent's step (set once, here); its rollout is resampled to CONTROL_STEP_M


def load_agent(checkpoint: str = "opa_3d", step_m: float = STEP_M):
    """The pretrained OPA policy from `checkpoints.load` wrapped in an `OPAAgent` (step size set once here)."""
    import checkpoints
    from policies.opa.agent import OPAAgent

    return OPAAgent(checkpoints.load(checkpoint), step_m=step_m)


def gripper_action(env) -> float:
    """Normalised ``pd_joint_pos`` gripper action that keeps the fingers at the task's grip width."""
    u = env.unwrapped
    ctrl = u.agent.controller.controllers["gripper"]
    lo, hi = float(np.ravel(ctrl.config.lower)[0]), float(np.ravel(ctrl.config.upper)[0])
    width = float(getattr(u, "GRIP_WIDTH", 0.0)) / 2.0
    return float(np.clip(2.0 * (width - lo) / (hi - lo) - 1.0, -1.0, 1.0))


def robot_qpos(env) -> np.ndarray:
    return env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy()


def camera_observation(env) -> dict:
    """Render the task cameras now: ``{"sensor_data": {cam: {rgb, depth}}, "sensor_param": {...}}``.

    The loop steps the env in ``obs_mode="state"`` and renders the three RGB-D cameras only when
    perception runs: in ``rgbd`` mode ManiSkill renders them on every step (~0.25 s here), which
    would make a perception rate below 1 pointless. ``_get_obs_sensor_data`` is ManiSkill's own
    sensor read-out (it hides what must be hidden and updates the render first).
    """
    u = env.unwrapped
    return {"sensor_data": u._get_obs_sensor_data(), "sensor_param": u.get_sensor_params()}


class GraphSource:
    """Scene graphs for the loop: perception (with a tracker kept across steps) or ground truth."""

    def __init__(self, env, perception: bool) -> None:
        self.env = env
        self.perception = perception
        self.tracker = None
        if perception:
            from perception.tracker import Tracker

            self.tracker = Tracker()

    def __call__(self, step: int) -> SceneGraph:
        from perception.pipeline import ground_truth_scene_graph, scene_graph_from_observation

        if not self.perception:
            return ground_truth_scene_graph(self.env, step)
        obs = camera_observation(self.env)
        return scene_graph_from_observation(obs, self.env.unwrapped.catalogue, self.tracker, step=step)


def _max_move(a: SceneGraph, b: SceneGraph, ignore: str) -> float:
    """Largest displacement of any object between two graphs (the carried object excluded: it moves with the TCP)."""
    pa, pb = a.poses(), b.poses()
    pa.pop(ignore, None)
    pb.pop(ignore, None)
    common = set(pa) & set(pb)
    if set(pa) != set(pb):
        return np.inf
    return max((pa[n].distance_to(pb[n]) for n in common), default=0.0)


def joint_path_to(ik, q_from: np.ndarray, target: Pose, seeds, dt: float, speed: float = 0.6):
    """Straight line in joint space from `q_from` to an IK solution of `target` (the one nearest
    `q_from` among the seeds' solutions), each joint at most `speed` x its speed limit.

    Joint limits are a box, so the line stays within them: this is how the loop gets past a
    Cartesian stretch it cannot follow on the current joint branch (typically the wrist at its
    limit). Returns (joint waypoints, whether the target was reached)."""
    from policies.planning.panda_model import VELOCITY_LIMITS

    sols = [ik.solve(target, s, 200) for s in seeds]
    reached = [r for r in sols if r.reached]
    best = min(reached or sols, key=(lambda r: float(np.abs(r.q - q_from).max())) if reached else (lambda r: r.pos_err_m))
    n = max(1, int(np.ceil(float(np.max(np.abs(best.q - q_from) / (speed * VELOCITY_LIMITS * dt))))))
    return [q_from + (k / n) * (best.q - q_from) for k in range(1, n + 1)], bool(best.reached)


def run_episode(env, agent, ik, config: RunnerConfig = RunnerConfig(), *, reset_kwargs: Optional[dict] = None,
                human=None, perturb_at: Optional[int] = None, on_step: Optional[Callable] = None,
                stop_after_perturbation: bool = False) -> EpisodeResult:
    """Run one episode; see the module docstring.

    human / perturb_at: a `opa_tasks.human.SimulatedHuman` that takes over at control step
    `perturb_at`; with `stop_after_perturbation` the episode ends when the human lets go (that is
    how the dataset is recorded). on_step(obs, action, info): called after every env.step.
    """
    return _Episode(env, agent, ik, config, human, perturb_at, on_step, stop_after_perturbation).run(reset_kwargs)


@dataclass
class _Track:
    """The per-step record of an episode (index 0: the state after reset)."""

    tcp: List[Pose] = field(default_factory=list)
    carried: List[Pose] = field(default_factory=list)
    d_pref: List[float] = field(default_factory=list)
    d_err: List[float] = field(default_factory=list)
    ang: List[float] = field(default_factory=list)
    contacts: List[tuple] = field(default_factory=list)

    def record(self, u, ev: dict) -> None:
        """Append the current poses, the task's evaluate() `ev` of this state and the arm's contacts."""
        self.contacts.append(u.robot_contacts())
        self.tcp.append(u.tcp_pose())
        self.carried.append(u.carried_pose())
        self.d_pref.append(float(to_numpy(ev["distance_to_preference"]).reshape(-1)[0]))
        self.d_err.append(float(to_numpy(ev["distance_error"]).reshape(-1)[0]))
        self.ang.append(float(to_numpy(ev["angle_error"]).reshape(-1)[0]))


@dataclass
class _Escape:
    """A joint-space reconfiguration in progress: its joint waypoints, the next one to command, and
    the plan waypoint it rejoins the Cartesian plan at (None: it goes to the goal and stays there)."""

    path: List[np.ndarray]
    resume: Optional[int]
    i: int = 0

    @property
    def done(self) -> bool:
        return self.i >= len(self.path)


class _Episode:
    """One episode as a small controller. Its state: the plan and the cursor on it, the graph it was
    made from, the commanded joints, the joint-space escape in progress (if any) and the record.
    Per control step: perturb (the human takes over once) or perceive (and replan when an object
    moved), then command (follow the plan through IK, or the escape), execute, and check the goal."""

    def __init__(self, env, agent, ik, config: RunnerConfig, human, perturb_at: Optional[int],
                 on_step: Optional[Callable], stop_after_perturbation: bool) -> None:
        self.env, self.u, self.agent, self.ik, self.config = env, env.unwrapped, agent, ik, config
        self.human, self.perturb_at, self.on_step, self.stop_after_perturbation = human, perturb_at, on_step, stop_after_perturbation
        self.timings: Dict[str, List[float]] = {"perception": [], "plan": [], "ik": [], "env_step": [], "control_step": []}
        self.track = _Track()
        self.pert: Optional[Perturbation] = None
        self.step = self.n_plans = self.unreached = self.at_goal_for = self.fail_run = self.escapes = 0
        self.q_cmd: Optional[np.ndarray] = None
        self.escape: Optional[_Escape] = None
        self.finished = False

    def timed(self, key: str, fn, *a, **k):
        t0 = time.perf_counter()
        out = fn(*a, **k)
        self.timings[key].append((time.perf_counter() - t0) * 1e3)
        return out

    def run(self, reset_kwargs: Optional[dict]) -> EpisodeResult:
        t_wall = time.perf_counter()
        self.start(reset_kwargs)
        while self.step < self.config.max_steps:
            if self.human is not None and self.pert is None and self.perturb_at is not None and self.step == self.perturb_at:
                if self.perturb():
                    break
                continue
            if self.step > 0 and self.step % self.config.perception_every == 0:
                self.perceive()
            action = self.timed("control_step", lambda: self.ik.joint_action(self.command(), self.grip))
            if self.execute(action):
                self.finished = True
                break
        return self.finish(t_wall)

    def start(self, reset_kwargs: Optional[dict]) -> None:
        """Reset, the first scene graph and the first plan."""
        env, u = self.env, self.u
        env.reset(**(reset_kwargs or {}))
        self.graphs = GraphSource(env, self.config.perception)
        self.planner = Planner(self.agent, self.ik, u.carried_name, u.carried_offset, self.config.plan_steps)
        self.grip = gripper_action(env)
        self.goal = u.goal_tcp_pose
        self.graph = self.first_graph = self.timed("perception", self.graphs, 0)
        self.replan()
        self.track.record(u, u.evaluate())
        self.q_start = robot_qpos(env)[:7]
        self.dt = 1.0 / float(u.control_freq)

    def replan(self) -> None:
        """A new plan from the current TCP pose and graph; the cursor goes to its first step."""
        self.plan = self.timed("plan", self.planner.plan, self.graph, self.u.tcp_pose(), self.goal, robot_qpos(self.env))
        self.plan_graph, self.cursor, self.n_plans, self.escape = self.graph, 1, self.n_plans + 1, None

    def after_step(self, obs, action, info) -> None:
        self.track.record(self.u, info)  # the step's info is the task's evaluate() of the new state
        if self.on_step is not None:
            self.on_step(obs, action, info)

    def perturb(self) -> bool:
        """The human takes over until they let go; True when that ends the episode."""
        self.pert = self.human.perturb(self.env, self.ik, self.step, on_step=self.after_step)
        self.step = self.pert.end_step
        if self.stop_after_perturbation:
            self.finished = True
            return True
        self.graph = self.timed("perception", self.graphs, self.step)
        self.replan()
        self.q_cmd = None
        return False

    def perceive(self) -> None:
        """A new scene graph; replan when an object moved by more than `replan_move_m`."""
        self.graph = self.timed("perception", self.graphs, self.step)
        if _max_move(self.graph, self.plan_graph, self.u.carried_name) > self.config.replan_move_m:
            self.replan()

    def command(self) -> np.ndarray:
        """The joints to command this step: the plan's next waypoint through IK, or the escape's."""
        if self.escape is None:
            self.follow_plan()
        esc = self.escape
        if esc is not None:
            self.q_cmd = esc.path[min(esc.i, len(esc.path) - 1)]
            esc.i += 1
            if esc.done and esc.resume is not None:  # back on the Cartesian plan
                self.escape, self.cursor = None, esc.resume
        return self.q_cmd

    def follow_plan(self) -> None:
        cfg, plan = self.config, self.plan
        waypoint = plan[min(self.cursor, len(plan) - 1)]
        # Warm start from the last commanded joints: they solve the previous waypoint, one step away.
        q_from = self.q_cmd if self.q_cmd is not None else robot_qpos(self.env)
        res = self.timed("ik", self.ik.solve, waypoint, q_from, cfg.ik_iters)
        followed = res.reached
        if not res.reached:
            alt = self.timed("ik", self.ik.solve, waypoint, q_from, cfg.ik_iters, POSITION_FIRST)
            followed = alt.pos_err_m <= cfg.follow_pos_tol_m and alt.rot_err_rad <= cfg.follow_rot_tol_rad
            res = alt if followed else res
        self.q_cmd = res.q
        self.unreached += 0 if res.reached else 1
        self.fail_run = 0 if followed else self.fail_run + 1
        if self.fail_run >= cfg.stuck_steps or (self.cursor >= len(plan) - 1 and not followed):
            self.reconfigure()

    def reconfigure(self) -> None:
        """The plan cannot be followed on this joint branch: reconfigure in joint space to a waypoint
        a little further on (another branch), or, after `max_reconfigurations` or when that fails, to
        the goal itself."""
        cfg, plan, ik = self.config, self.plan, self.ik
        seeds = (ik.rest_qpos, self.q_start, self.q_cmd)
        resume = min(self.cursor + cfg.reconfigure_ahead, len(plan) - 1)
        path, ok = None, False
        if self.escapes < cfg.max_reconfigurations and resume < len(plan) - 1:
            path, ok = joint_path_to(ik, self.q_cmd, plan[resume], seeds, self.dt)
        if not ok:
            path, _ = joint_path_to(ik, self.q_cmd, self.goal, seeds, self.dt)
            resume = None
        self.escape, self.escapes, self.fail_run = _Escape(path, resume), self.escapes + 1, 0

    def execute(self, action) -> bool:
        """env.step; True when the plan (or escape) is done and the TCP has settled at the goal."""
        obs, _, _, _, info = self.timed("env_step", self.env.step, action)
        self.cursor += 1
        self.step += 1
        self.after_step(obs, action, info)
        here, cfg = self.track.tcp[-1], self.config
        plan_done = self.escape.done if self.escape is not None else self.cursor >= len(self.plan)
        if plan_done and here.distance_to(self.goal) < cfg.goal_pos_tol_m and here.angle_to(self.goal) < cfg.goal_rot_tol_rad:
            self.at_goal_for += 1
            return self.at_goal_for >= cfg.settle_steps
        return False

    def finish(self, t_wall: float) -> EpisodeResult:
        u, t = self.u, self.track
        goal_reached = bool(np.asarray(u.evaluate()["goal_reached"]).reshape(-1)[0])
        return EpisodeResult(
            tcp_poses=t.tcp, carried_poses=t.carried, distance_to_preference=t.d_pref, distance_error=t.d_err,
            angle_error=t.ang, goal_reached=goal_reached, timed_out=not self.finished, steps=self.step,
            sim_time_s=self.step / float(u.control_freq), wall_time_s=time.perf_counter() - t_wall, plans=self.n_plans,
            ik_unreached_steps=self.unreached, timings_ms=self.timings, perturbation=self.pert,
            graph_source=self.graph.source, scene_seed=u.scene_seed, initial_graph=self.first_graph,
            joint_space_escapes=self.escapes, robot_contacts=t.contacts)
