"""Unified learning from corrections (Mehta & Losey 2023), the correction-as-preference part.

An ensemble of small reward networks r_k(s) over the raw state; a trajectory's reward is the mean
over its waypoints. Each human-corrected trajectory xi_H is taken to be preferred over many
deformed copies of it (smooth random bumps in position and orientation) and over the robot's
uncorrected plan, with a Bradley-Terry likelihood: loss = softplus(R(xi') - R(xi_H)). Every
member draws its own deformations (its own seed), which is what makes the ensemble disagree
where the data say nothing. The robot then replans to maximise the ensemble's mean reward.
Own objective: the Bradley-Terry loss on a fixed, seeded set of held-out deformations.
"""
from __future__ import annotations

from typing import ClassVar, Dict, List, Optional, Sequence

import numpy as np
import torch

from opa_tasks.feedback import Perturbation
from policies.baselines.base import AdaptationMethod, AdaptReport, Budget, PlanningScene, corrected_trajectory
from policies.baselines.features import object_state, raw_state
from policies.baselines.mlp import Standardiser, mlp
from policies.baselines.online import LinearRewardPlanner
from policies.planning.trajopt import Trajectory, straight_line


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.float64)


def _so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from rotation vectors (...,3), Rodrigues' formula."""
    th = torch.linalg.norm(w, dim=-1, keepdim=True).clamp_min(1e-12)
    k = w / th
    z = torch.zeros_like(k[..., 0])
    K = torch.stack([z, -k[..., 2], k[..., 1], k[..., 2], z, -k[..., 0], -k[..., 1], k[..., 0], z],
                    dim=-1).reshape(w.shape[:-1] + (3, 3))
    s, c = torch.sin(th)[..., None], torch.cos(th)[..., None]
    return torch.eye(3, dtype=w.dtype) + s * K + (1 - c) * K @ K


def deform(p: torch.Tensor, R: torch.Tensor, n: int, gen: torch.Generator, pos_std_m: float = 0.12,
           rot_std_rad: float = 0.6) -> tuple:
    """`n` smooth deformations of each trajectory p (P,T,3), R (P,T,3,3), ends kept: (P,n,T,3), (P,n,T,3,3)."""
    P, T = p.shape[0], p.shape[1]
    s = torch.linspace(0, 1, T, dtype=torch.float64)
    c = torch.rand(P, n, 1, generator=gen, dtype=torch.float64)
    w = 0.1 + 0.4 * torch.rand(P, n, 1, generator=gen, dtype=torch.float64)
    bump = torch.exp(-(((s - c) / w) ** 2)) * torch.sin(np.pi * s)  # (P,n,T), zero at both ends
    dp = torch.randn(P, n, 1, 3, generator=gen, dtype=torch.float64) * pos_std_m * bump[..., None]
    dw = torch.randn(P, n, 1, 3, generator=gen, dtype=torch.float64) * rot_std_rad * bump[..., None]
    return p[:, None] + dp, _so3_exp(dw) @ R[:, None]


class Unified(AdaptationMethod):
    name = "unified"
    n_perturbations: ClassVar[int] = 10
    WORK_COST_S: ClassVar[Dict[str, float]] = {"train_step": 60e-3}

    def __init__(self, seed: int = 0, preference=None, *, members: int = 5, hidden: int = 32, lr: float = 3e-3,
                 deformations: int = 16, reward_scale: float = 1.0, disagreement: float = 1.0, smoothness: float = 0.2,
                 max_iter: int = 60) -> None:
        super().__init__(seed, preference)  # the preference is not used: rewards are learned from raw states
        self.members, self.hidden, self.lr, self.deformations = members, hidden, lr, deformations
        self.reward_scale, self.disagreement = reward_scale, disagreement
        self.planner = LinearRewardPlanner(smoothness, max_iter)
        self.nets: List[torch.nn.Module] = []

    @staticmethod
    def _traj_reward(net, states: torch.Tensor) -> torch.Tensor:
        """Mean per-waypoint reward of trajectories of raw states (..., T, D) -> (...)."""
        return net(states).squeeze(-1).mean(-1)

    def _bt_loss(self, net, pos_states: torch.Tensor, neg_states: torch.Tensor) -> torch.Tensor:
        """pos_states (P,T,D) preferred over each of neg_states (P,M,T,D)."""
        r_pos = self._traj_reward(net, pos_states)
        r_neg = self._traj_reward(net, neg_states)
        return torch.nn.functional.softplus(r_neg - r_pos[:, None]).mean()

    def adapt(self, scene: PlanningScene, perturbations: Sequence[Perturbation], budget: Budget) -> AdaptReport:
        perts = self._check_perturbations(perturbations)
        budget.restart()
        torch.manual_seed(self.seed)
        objects = scene.objects()
        off = scene.carried_offset
        robot = straight_line(scene.start, scene.goal, scene.steps).transformed(off)
        obj = object_state(objects, scene.object_names())
        corrections = [corrected_trajectory(scene, p) for p in perts]
        self.planner.remember(corrections, scene)
        positives = [c.transformed(off) for c in corrections]
        pos_p = _t(np.stack([c.positions for c in positives]))
        pos_R = _t(np.stack([c.rotations for c in positives]))
        pos_states = raw_state(pos_p, pos_R, obj)  # (P,T,D)
        robot_p, robot_R = _t(robot.positions), _t(robot.rotations)
        robot_states = raw_state(robot_p, robot_R, obj)  # (T,D)
        all_states = pos_states.reshape(-1, pos_states.shape[-1])

        def negatives(gen: torch.Generator) -> torch.Tensor:
            """(P, M+1, T, D): M deformations of each correction, and the robot's own plan."""
            dP, dR = deform(pos_p, pos_R, self.deformations, gen)
            rP, rR = deform(robot_p[None], robot_R[None], len(positives), gen)  # the robot's plan, deformed
            robot = raw_state(rP, rR, obj).reshape((len(positives), 1) + robot_states.shape)
            return torch.cat([raw_state(dP, dR, obj), robot], dim=1)

        held_out = negatives(torch.Generator().manual_seed(self.seed + 10_000))
        gens = [torch.Generator().manual_seed(self.seed * 100 + k) for k in range(self.members)]
        self.nets = [torch.nn.Sequential(Standardiser(all_states), mlp(all_states.shape[1], self.hidden))
                     for _ in range(self.members)]
        opts = [torch.optim.Adam(n.parameters(), lr=self.lr) for n in self.nets]

        def held_out_loss() -> float:
            with torch.no_grad():
                return float(np.mean([float(self._bt_loss(n, pos_states, held_out)) for n in self.nets]))

        before = held_out_loss()
        steps = 0
        while not budget.exhausted():
            for net, opt, gen in zip(self.nets, opts, gens):  # one step of every member = one unit
                opt.zero_grad()
                self._bt_loss(net, pos_states, negatives(gen)).backward()
                opt.step()
            steps += 1
            budget.spend("train_step", 1, self.WORK_COST_S["train_step"])
        for n in self.nets:
            for prm in n.parameters():
                prm.requires_grad_(False)
        return AdaptReport.of("bradley_terry_loss", before, held_out_loss(), steps, budget)

    def reward(self, scene: PlanningScene):
        obj = object_state(scene.objects(), scene.object_names())
        scale = self.reward_scale

        kappa = self.disagreement

        def r(cp: torch.Tensor, cR: torch.Tensor) -> torch.Tensor:
            states = raw_state(cp, cR, obj)
            rs = torch.stack([self._traj_reward(n, states) for n in self.nets])
            # pessimistic: where the members disagree the data said nothing, so do not trust the reward
            return scale * (rs.mean() - kappa * rs.std())

        return r

    def plan(self, scene: PlanningScene) -> Trajectory:
        if not self.nets:
            return straight_line(scene.start, scene.goal, scene.steps)
        return self.planner.plan(scene, self.reward(scene)).trajectory
