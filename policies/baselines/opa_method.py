"""OPA (the paper's method) behind the shared method interface.

Adaptation is `policies.opa.adapt.adapt` on the carried object's frame (only per-object features
change); planning is the policy's open-loop rollout followed by the goal-reaching projection
(`policies.planning.trajopt.project_to_goal`). The harness passes the closed-loop runner's planner
(`opa.runner.Planner`, which also keeps the rollout inside the arm's workspace) so the evaluated
trajectory is exactly what the robot would execute; without one, a plain rollout + projection is used.
"""
from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any, ClassVar, Dict, List, Optional, Sequence

import numpy as np

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import SceneGraph
from policies.baselines.base import AdaptationMethod, AdaptReport, Budget, PlanningScene
from policies.opa.adapt import ADAPT_ITER_COST_S, AdaptConfig, adapt
from policies.planning.trajopt import StepLimits, Trajectory, project_to_goal, straight_line


class RolloutProjector:
    """Rollout of the agent (carried-object poses) until the goal, then `project_to_goal` (TCP out)."""

    MAX_KNOTS = 30

    def __init__(self, agent, carried_name: str, carried_offset: Pose, max_steps: int = 200) -> None:
        self.agent, self.carried_name, self.offset, self.max_steps = agent, carried_name, carried_offset, max_steps

    def plan(self, graph: SceneGraph, start_tcp: Pose, goal_tcp: Pose, q_start=None) -> List[Pose]:
        """q_start: unused (no IK here); the argument `opa.planner.Planner.plan` takes."""
        g = graph.without(self.carried_name)
        start, goal = start_tcp * self.offset, goal_tcp * self.offset
        self.agent.reset(start, goal)
        poses = [start]
        for _ in range(self.max_steps):
            poses.append(self.agent.step(poses[-1], g, goal))
            if np.linalg.norm(poses[-1].p - goal.p) < 1e-6:
                break
        stride = max(1, int(np.ceil((len(poses) - 1) / (self.MAX_KNOTS - 1))))
        knots = poses[::stride] if (len(poses) - 1) % stride == 0 else poses[::stride] + [poses[-1]]
        if len(knots) < 3:
            knots = list(straight_line(start, goal, 3).poses())
        limits = StepLimits.for_motion(start, goal, len(knots))
        dp = np.linalg.norm(np.diff([k.p for k in knots], axis=0), axis=1)
        limits = StepLimits(max(limits.translation_m, 1.1 * float(dp.max())), limits.rotation_rad)
        opt = project_to_goal(Trajectory.from_poses(knots), start, goal, limits).trajectory
        inv = self.offset.inv()
        return [c * inv for c in opt.poses()]


class OPAMethod(AdaptationMethod):
    """agent: an `OPAAgent` (its features are cleared at every `adapt`). planner: object with
    ``plan(graph, start_tcp, goal_tcp, q_start) -> [TCP Pose]`` using that agent (q_start: the
    scene's `start_qpos`, the arm's joints at the start, or None) (default `RolloutProjector`).
    adapt_config: `policies.opa.adapt.AdaptConfig` (its seed is the method's; max_iters is lifted:
    the budget alone bounds it, as every method's).
    adapt_objects: the objects the correction is about (the paper's oracle attribution, adapted
    jointly); None: adaptation attributes it itself. The report's `details` name the attributed
    object(s), the candidates, their loss decreases and the stop reason."""

    name = "opa"
    n_perturbations: ClassVar[int] = 1
    # seconds per iteration of `adapt` (all restarts, one Adam step) on the reference machine; `adapt` books them
    WORK_COST_S: ClassVar[Dict[str, float]] = {"adapt_iter": ADAPT_ITER_COST_S}

    def __init__(self, seed: int = 0, preference=None, *, agent=None, planner=None, adapt_config=None,
                 adapt_objects: Optional[Sequence[str]] = None) -> None:
        super().__init__(seed, preference)  # the preference is not used: OPA learns it from the correction
        if agent is None:
            raise ValueError("method 'opa' needs agent= (an OPAAgent, e.g. opa.runner.load_agent('opa_3d'))")
        if adapt_objects is not None:
            if isinstance(adapt_objects, str) or not all(isinstance(n, str) and n for n in adapt_objects) or not adapt_objects:
                raise ValueError(f"method 'opa' adapt_objects must be None or a non-empty sequence of object names, "
                                 f"got {adapt_objects!r}")
            adapt_objects = tuple(adapt_objects)
        self.adapt_objects = adapt_objects
        self.agent = agent
        self.planner = planner
        self.adapt_config = adapt_config
        self._adapted = False

    @classmethod
    def settings(cls) -> Dict[str, Any]:
        """The base settings and the adaptation config `adapt` runs with (`AdaptConfig`'s defaults
        but the two fields `adapt` sets: the seed is the method's and the budget alone stops it)."""
        adapt_cfg = {k: v for k, v in asdict(AdaptConfig()).items() if k not in ("seed", "max_iters")}
        return {**super().settings(), "adapt": adapt_cfg}

    def _planner(self, scene: PlanningScene):
        return self.planner or RolloutProjector(self.agent, scene.carried, scene.carried_offset)

    def adapt(self, scene: PlanningScene, perturbations: Sequence[Perturbation], budget: Budget) -> AdaptReport:
        (pert,) = self._check_perturbations(perturbations)[:1]
        budget.restart()
        start, goal = scene.start * scene.carried_offset, scene.goal * scene.carried_offset
        self.agent.reset(start, goal, forget_features=True)
        cfg = replace(self.adapt_config or AdaptConfig(), max_iters=None, seed=self.seed)  # the budget alone stops it
        graph = scene.graph.without(scene.carried)
        if self.adapt_objects is not None:
            missing = [n for n in self.adapt_objects if n not in {m.name for m in graph.nodes}]
            if missing:
                raise ValueError(f"method 'opa' adapt_objects {missing} are not in scene {scene.name!r} "
                                 f"(objects: {[m.name for m in graph.nodes]})")
        res = adapt(self.agent, graph, pert.in_carried_frame(), budget, config=cfg, names=self.adapt_objects)
        self._adapted = True
        hist = res.loss_history or [float("nan")]
        report = AdaptReport.of("opa_adapt_loss", hist[0], min(hist), res.iterations, budget)
        details = {"attributed": list(res.attributed), "candidates": list(res.candidates), "mode": res.mode,
                   "loss_decrease": {k: float(v) for k, v in res.loss_decrease.items()},
                   "stop_reason": res.stop_reason, "converged": bool(res.converged)}
        return replace(report, details=details)

    def plan(self, scene: PlanningScene) -> Trajectory:
        poses = self._planner(scene).plan(scene.graph, scene.start, scene.goal, scene.start_qpos)
        return Trajectory.from_poses(poses)
