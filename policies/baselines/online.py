"""Online* and Online: learning a linear reward from physical corrections (Bajcsy et al. 2017).

Reward r(xi) = -theta . Phi(xi) over hand-designed cost features Phi of the carried object's
trajectory. Each update moves the weights by the difference between the features of the robot's
current plan and of the human's corrected trajectory, theta += alpha (Phi(xi_R) - Phi(xi_H)),
then the robot replans with the new reward. Bajcsy et al. make one such update per correction,
and so do we by default (`updates=1`): a longer budget is not used. `updates=None` repeats
update-and-replan (`match_features`, step alpha / sqrt(k)) until the budget is spent — that
matches the human's *average* features ever better, which made the min-distance / min-angle losses
*worse* at 120 s in our runs (the human's corrected trajectory is close to the preference only
briefly). Own objective: the feature gap of `match_features` (how much of what the human
corrected the plan still has).

* Online*: exactly the true features (distance error to the preference object, orientation error
  to its desired relative orientation).
* Online: distance to the preference object and 5 distractors, and orientation error to each of
  those objects under 30 random SO(3) offsets (6 + 180 features).
"""
from __future__ import annotations

from dataclasses import replace
from typing import ClassVar, Dict, List, Optional, Sequence

import numpy as np
import torch

from opa_tasks.feedback import Perturbation
from policies.baselines.base import (AdaptationMethod, AdaptReport, Budget, PlanningScene, corrected_trajectory,
                                     resample, retarget)
from policies.baselines.features import FeatureSet, candidate_features, true_features
from policies.planning.trajopt import TrajOptResult, Trajectory, carried_poses_torch, optimise_reward, straight_line


class LinearRewardPlanner:
    """Plans by maximising a reward of the carried object's trajectory with the project's optimiser.

    Learned rewards are not concave, so a plan is solved from several starts: the given `init`
    (else the straight line) and, if `remember` was called, each remembered path (the human's
    corrected trajectories) — but only in the scene where they were recorded: in any other scene
    every method plans from its own nominal start (the straight line), never from the training
    scene's corrected path (one rule for all methods, docs/baselines.md). The best objective wins.
    """

    def __init__(self, smoothness: float, max_iter: int, max_seeds: int = 1) -> None:
        self.smoothness = smoothness
        self.max_iter = max_iter
        self.max_seeds = max_seeds
        self.seed_paths: List[Trajectory] = []
        self.seed_scene: Optional[str] = None

    def remember(self, paths: Sequence[Trajectory], scene: PlanningScene) -> None:
        """Corrected paths recorded in `scene`: extra starts when planning in that scene only."""
        self.seed_paths = list(paths)[: self.max_seeds]
        self.seed_scene = scene.name

    def plan(self, scene: PlanningScene, extra_reward, init: Optional[Trajectory] = None,
             multi_start: bool = True) -> TrajOptResult:
        """`extra_reward(carried_p, carried_R) -> scalar`; returns the best of the optimiser's results,
        with `evaluations` summed over all starts (`multi_start=False`: only `init`, for warm-started
        replanning inside an adaptation loop)."""
        off = scene.carried_offset

        def reward(p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
            cp, cR = carried_poses_torch(p, R, off)
            return extra_reward(cp, cR)

        inits = [init if init is not None else straight_line(scene.start, scene.goal, scene.steps)]
        seeds = self.seed_paths if (multi_start and scene.name == self.seed_scene) else []
        inits += [retarget(resample(t.poses(), scene.steps), scene.start, scene.goal) for t in seeds]
        results = [optimise_reward(reward, scene.start, scene.goal, scene.steps, scene.step_limits(), init=i,
                                   smoothness=self.smoothness, max_iter=self.max_iter) for i in inits]
        ok = [r for r in results if r.feasible] or results
        best = min(ok, key=lambda r: r.objective)
        return replace(best, evaluations=sum(r.evaluations for r in results))


def match_features(planner: LinearRewardPlanner, scene: PlanningScene, phi, phi_h: np.ndarray, budget: Budget,
                   learning_rate: float, eval_cost_s: float, max_updates: Optional[int] = None):
    """Bajcsy et al.'s update (update, replan), `max_updates` times at most (None: until the budget
    is spent).

    phi(carried_p, carried_R) -> cost features (torch); phi_h: the human's features. Update k:
    theta += learning_rate / sqrt(k) * (Phi(xi_R) - Phi(xi_H)), then replan (warm start). The
    weights whose plan came closest to the human's features are kept. Returns (theta, gap before,
    gap after, updates made), where gap = u . (Phi(plan) - Phi(xi_H)) with u the unit direction
    Phi(xi_0) - Phi(xi_H) in which the correction lowered the features (xi_0: the unadapted plan):
    how much more of the corrected features the plan still has than the human's trajectory."""
    off = scene.carried_offset

    def feats(traj: Trajectory) -> np.ndarray:
        with torch.no_grad():
            t = traj.transformed(off)
            return phi(torch.as_tensor(t.positions), torch.as_tensor(t.rotations)).numpy()

    xi = straight_line(scene.start, scene.goal, scene.steps)  # the unadapted plan (theta = 0)
    phi_r = feats(xi)
    theta = np.zeros(len(phi_r))
    u = (phi_r - phi_h) / max(float(np.linalg.norm(phi_r - phi_h)), 1e-12)
    before = float(u @ (phi_r - phi_h))
    best, best_theta, best_phi, k = np.inf, theta, phi_r, 0
    while k == 0 or (not budget.exhausted() and (max_updates is None or k < max_updates)):
        k += 1  # at least one update: the one-shot rule of Bajcsy et al.
        theta = theta + learning_rate / np.sqrt(k) * (phi_r - phi_h)
        th = torch.as_tensor(theta, dtype=torch.float64)
        res = planner.plan(scene, lambda cp, cR: -(th * phi(cp, cR)).sum(), init=xi, multi_start=False)
        budget.spend("plan_eval", max(res.evaluations, 1), eval_cost_s)
        xi, phi_r = res.trajectory, feats(res.trajectory)
        mismatch = float(np.linalg.norm(phi_r - phi_h))
        if mismatch < best:
            best, best_theta, best_phi = mismatch, theta.copy(), phi_r
    return best_theta, before, float(u @ (best_phi - phi_h)), k


class _LinearOnline(AdaptationMethod):
    n_perturbations: ClassVar[int] = 1
    # seconds per cost evaluation of the optimiser on the reference machine (docs/baselines.md)
    WORK_COST_S: ClassVar[Dict[str, float]] = {"plan_eval": 2.0e-3}

    def __init__(self, seed: int = 0, preference=None, *, learning_rate: float = 60.0, updates: Optional[int] = 1,
                 smoothness: float = 0.2, max_iter: int = 60) -> None:
        super().__init__(seed, preference)
        if preference is None:
            raise ValueError(f"method {self.name!r} is given hand-designed features of the preference: pass preference=")
        self.learning_rate = learning_rate
        self.updates = updates
        self.theta: Optional[np.ndarray] = None
        self.planner = LinearRewardPlanner(smoothness, max_iter)

    def features(self, scene: PlanningScene) -> FeatureSet:
        raise NotImplementedError

    def _reward(self, fs: FeatureSet, theta: np.ndarray):
        th = torch.as_tensor(theta, dtype=torch.float64)
        return lambda cp, cR: -(th * fs(cp, cR)).sum()

    def adapt(self, scene: PlanningScene, perturbations: Sequence[Perturbation], budget: Budget) -> AdaptReport:
        (pert,) = self._check_perturbations(perturbations)[:1]
        budget.restart()
        fs = self.features(scene)
        xi_h = corrected_trajectory(scene, pert)
        self.planner.remember([xi_h], scene)
        phi_h = fs.of(xi_h.transformed(scene.carried_offset))
        self.theta, before, after, k = match_features(self.planner, scene, fs, phi_h, budget, self.learning_rate,
                                                      self.WORK_COST_S["plan_eval"], self.updates)
        return AdaptReport.of("correction_feature_gap", before, after, k, budget)

    def plan(self, scene: PlanningScene) -> Trajectory:
        if self.theta is None:
            return straight_line(scene.start, scene.goal, scene.steps)
        fs = self.features(scene)
        return self.planner.plan(scene, self._reward(fs, self.theta)).trajectory


class OnlineStar(_LinearOnline):
    """Online with exactly the right features (a lower bound on the achievable loss)."""

    name = "online_star"

    def features(self, scene: PlanningScene) -> FeatureSet:
        p = self.preference
        return true_features(scene.objects(), p.target, p.distance, p.relative_orientation_wxyz)


class Online(_LinearOnline):
    """Online with distance features to 6 objects and 180 random-offset orientation features."""

    name = "online"

    def features(self, scene: PlanningScene) -> FeatureSet:
        # the offsets are one fixed draw per method instance, the same in every scene
        return candidate_features(scene.objects(), self.preference.target, offsets_seed=self.seed, roles=scene.roles,
                                  all_names=scene.object_names())
