"""FERL, feature-expansive reward learning (Bobu et al. 2021).

The robot starts with a linear reward over hand-designed distance features (the preference object
and up to 5 others, as Online). The human's perturbations serve as *feature traces*: each moves the
carried object from where the missing feature is high to where it is low. A new feature
phi(s) = MLP(raw state) is trained so that along every trace earlier states score higher than later
ones, and every trace's start higher than every trace's end (Bradley-Terry on ordered pairs). The
learned feature, normalised to [0, 1] over the traces, joins the linear reward, whose weights are
then learned by one Online update (to the corrected trajectories' mean features) and the robot
replans. Budget: 75 % for feature learning; the weight update follows.
Own objective: the trace-ordering loss of the feature network.
"""
from __future__ import annotations

from typing import ClassVar, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from opa_tasks.feedback import Perturbation
from policies.baselines.base import AdaptationMethod, AdaptReport, Budget, PlanningScene, corrected_trajectory, resample
from policies.baselines.features import FeatureSet, candidate_features, object_state, raw_state
from policies.baselines.mlp import Standardiser, mlp
from policies.baselines.online import LinearRewardPlanner, match_features
from policies.planning.trajopt import Trajectory, straight_line


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.float64)


class FERL(AdaptationMethod):
    name = "ferl"
    n_perturbations: ClassVar[int] = 10
    WORK_COST_S: ClassVar[Dict[str, float]] = {"train_step": 2.9e-3, "plan_eval": 2.7e-3}
    FEATURE_SHARE = 0.75

    def __init__(self, seed: int = 0, preference=None, *, hidden: int = 64, lr: float = 3e-3,
                 weight_lr: float = 60.0, smoothness: float = 0.2, trace_points: int = 12, max_iter: int = 60) -> None:
        super().__init__(seed, preference)
        if preference is None:
            raise ValueError("method 'ferl' starts from Online's distance features: pass preference= (its target is used)")
        self.hidden, self.lr, self.weight_lr, self.trace_points = hidden, lr, weight_lr, trace_points
        self.planner = LinearRewardPlanner(smoothness, max_iter)
        self.net: Optional[torch.nn.Module] = None
        self.norm: Tuple[float, float] = (0.0, 1.0)
        self.theta: Optional[np.ndarray] = None

    # --- features ---------------------------------------------------------------------------
    def _base(self, scene: PlanningScene) -> FeatureSet:
        return candidate_features(scene.objects(), self.preference.target, n_offsets=0, roles=scene.roles,
                                  all_names=scene.object_names())

    def _learned(self, cp: torch.Tensor, cR: torch.Tensor, objects) -> torch.Tensor:
        lo, hi = self.norm
        return ((self.net(raw_state(cp, cR, objects)).squeeze(-1) - lo) / (hi - lo)).mean()

    def features(self, scene: PlanningScene):
        base = self._base(scene)
        objects = object_state(scene.objects(), scene.object_names())

        def phi(cp: torch.Tensor, cR: torch.Tensor) -> torch.Tensor:
            parts = [base(cp, cR)]
            if self.net is not None:
                parts.append(self._learned(cp, cR, objects)[None])
            return torch.cat(parts)

        return phi

    def _phi_of(self, phi, traj: Trajectory) -> np.ndarray:
        with torch.no_grad():
            return phi(_t(traj.positions), _t(traj.rotations)).numpy()

    # --- feature learning -------------------------------------------------------------------
    def _trace_loss(self, states: List[torch.Tensor]) -> torch.Tensor:
        vals = [self.net(s).squeeze(-1) for s in states]
        loss = []
        for v in vals:  # earlier > later along each trace
            diff = v[:, None] - v[None, :]
            mask = torch.triu(torch.ones_like(diff, dtype=torch.bool), diagonal=1)
            loss.append(torch.nn.functional.softplus(-diff[mask]).mean())
        starts = torch.stack([v[0] for v in vals])
        ends = torch.stack([v[-1] for v in vals])
        loss.append(torch.nn.functional.softplus(-(starts[:, None] - ends[None, :])).mean())
        return torch.stack(loss).mean()

    def adapt(self, scene: PlanningScene, perturbations: Sequence[Perturbation], budget: Budget) -> AdaptReport:
        perts = self._check_perturbations(perturbations)
        budget.restart()
        torch.manual_seed(self.seed)
        objects = object_state(scene.objects(), scene.object_names())
        off = scene.carried_offset
        traces = []
        for p in perts:
            tr = resample(p.poses, self.trace_points).transformed(p.carried_offset)
            traces.append(raw_state(_t(tr.positions), _t(tr.rotations), objects))
        net = mlp(traces[0].shape[1], self.hidden)
        self.net = torch.nn.Sequential(Standardiser(torch.cat(traces)), net)
        opt = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        with torch.no_grad():
            before = float(self._trace_loss(traces))
        steps = 0
        feature_budget = self.FEATURE_SHARE * budget.seconds
        while budget.used() < feature_budget:
            opt.zero_grad()
            loss = self._trace_loss(traces)
            loss.backward()
            opt.step()
            steps += 1
            budget.spend("train_step", 1, self.WORK_COST_S["train_step"])
        with torch.no_grad():
            after = float(self._trace_loss(traces))
            vals = torch.cat([self.net(s).squeeze(-1) for s in traces])
            lo, hi = float(vals.min()), float(vals.max())
        self.norm = (lo, hi if hi - lo > 1e-9 else lo + 1.0)
        for prm in self.net.parameters():
            prm.requires_grad_(False)

        # weights of [base features, learned feature] by the Online update, averaged over corrections
        phi = self.features(scene)
        corrections = [corrected_trajectory(scene, p) for p in perts]
        self.planner.remember(corrections, scene)
        phi_h = np.mean([self._phi_of(phi, c.transformed(off)) for c in corrections], axis=0)
        self.theta, _, _, k = match_features(self.planner, scene, phi, phi_h, budget, self.weight_lr,
                                             self.WORK_COST_S["plan_eval"], max_updates=1)
        return AdaptReport.of("trace_ordering_loss", before, after, steps + k, budget)

    def plan(self, scene: PlanningScene) -> Trajectory:
        if self.theta is None:
            return straight_line(scene.start, scene.goal, scene.steps)
        phi = self.features(scene)
        th = _t(self.theta)
        return self.planner.plan(scene, lambda cp, cR: -(th * phi(cp, cR)).sum()).trajectory
