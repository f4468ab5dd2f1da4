"""One-shot adaptation from one physical correction (paper sec. V-B), with the reference code's defects fixed.

Only the adaptable objects' (c_P, c_R, offset) change; the core weights and the start/goal
features are frozen (their requires_grad is off while adapting). The perturbation's start and end
pose are linearly interpolated (slerp for the orientation) into T waypoints x*_1..x*_T
(T = length / step, clipped to [2, max_rollout_steps]). Loss per random restart:

  position: the policy is rolled out open-loop from the start pose with a differentiable step of
      |end - start| / T, so early mistakes are paid for later, and *every* object of the graph acts on
      every step (the reference code only looked at object 0):
      L_P = sum_t (t/T) |x_t - x*_t|^2 / step^2 / sum_t (t/T)
  rotation: at the correction's own states x*_{t-1} the desired orientation should be the human's at
      waypoint t: L_R = sum_t (t/T)^12 rot_loss(w(x*_{t-1}), R*_t) / sum_t (t/T)^12 (steep weights:
      what the human ends with is what they want; slerped middle orientations are only a guess).

Restarts run as one batch: restart 0 starts from the current features, restart 1 from "ignore", the
rest uniformly in the learned ranges (c_P within repel..attract; c_R within ignore..care, i.e. the
ROTATION bounds; offsets uniform on SO(3) / the circle). After every Adam step features are clipped
to their learned ranges, quaternions renormalised, angles wrapped; a restart that produces a
non-finite value goes back to its best finite state. L_P depends only on c_P and L_R only on
(c_R, offset), so each part keeps its own best restart. Stops at the time budget, at `max_iters`,
or when the restarts' summed best loss improved by less than `tol` (relative) over `patience`
iterations (converged).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import SceneGraph
from policies.agent import OPAAgent
from policies.geometry import angle_to_vec, matrix_to_6d, rotation_loss
from policies.inputs import node_features, node_tensors
from policies.model import ObjectFeatures, OPAPolicy
from policies.scene import SceneTensors, pose_position, pose_rotation, yaw_of
from policies.units import to_units


@dataclass(frozen=True)
class AdaptConfig:
    restarts: int = 8
    lr: float = 0.25  # Adam step, as a fraction of each feature's learned range (offsets: quaternion units / rad)
    max_iters: int = 150
    max_rollout_steps: int = 6
    step_m: float = 0.02  # nominal policy step, sets T; ignored when adapting an OPAAgent (its step_m is used)
    tol: float = 5e-3
    patience: int = 5
    rot_weight: float = 1.0
    rot_weight_power: float = 12.0  # waypoint t weighs (t/T)^power in the rotation loss: the end pose matters most
    seed: int = 0

    def __post_init__(self) -> None:
        if self.restarts < 1:
            raise ValueError(f"adapt restarts must be >= 1, got {self.restarts}")
        if self.max_rollout_steps < 2:
            raise ValueError(f"adapt max_rollout_steps must be >= 2, got {self.max_rollout_steps}")


@dataclass
class AdaptResult:
    """features: adapted features per object name; loss_history: best total loss after each
    iteration; wall_time_s; converged: stopped because the loss stopped improving (not budget/iters)."""

    features: Dict[str, ObjectFeatures]
    loss_history: List[float]
    wall_time_s: float
    converged: bool
    iterations: int
    restarts: int
    best_restart: tuple  # (position restart, rotation restart)
    position_loss: float
    rotation_loss: float
    stop_reason: str = ""
    cpu_time_s: float = 0.0  # process CPU time: the wall time without other processes' share of the cores


def validate_perturbation(perturbation: Perturbation) -> None:
    """Reject perturbations that cannot define a correction (fewer than two poses, non-finite values)."""
    poses = getattr(perturbation, "poses", None)
    if poses is None or len(poses) < 2:
        n = 0 if poses is None else len(poses)
        raise ValueError(f"perturbation needs at least two poses (start and end of the correction), got {n}")
    for i, p in enumerate(poses):
        if not isinstance(p, Pose):
            raise ValueError(f"perturbation pose {i} is a {type(p).__name__}, expected opa_tasks.poses.Pose")
        if not (np.isfinite(p.p).all() and np.isfinite(p.q).all()):
            raise ValueError(f"perturbation pose {i} contains NaN or infinite values: {p.to_list()}")


def _targets(perturbation: Perturbation, dim: int, step_units: float, max_steps: int):
    p0, p1 = perturbation.start, perturbation.end
    x0, x1 = pose_position(p0, dim), pose_position(p1, dim)
    length = float(np.linalg.norm(x1 - x0))
    T = int(np.clip(np.ceil(length / step_units), 2, max_steps))
    s = np.arange(1, T + 1) / T
    xs = x0[None] + s[:, None] * (x1 - x0)[None]
    if dim == 2:
        a0, a1 = yaw_of(p0.R), yaw_of(p1.R)
        da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        enc = np.stack([np.cos(a0 + s * da), np.sin(a0 + s * da)], 1)
    else:
        rots = Slerp([0.0, 1.0], Rotation.concatenate([p0.rotation, p1.rotation]))(s).as_matrix()
        enc = np.concatenate([rots[:, :, 0], rots[:, :, 1]], 1)
    return x0, xs, enc, length, T


class _Adam:
    """Adam on a few tensors (plain, so the first call costs nothing extra and per-restart state can be reset)."""

    def __init__(self, params, lrs, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> None:
        self.params, self.lrs, self.b1, self.b2, self.eps, self.t = params, lrs, b1, b2, eps, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    def step(self) -> None:
        self.t += 1
        c1, c2 = 1 - self.b1 ** self.t, 1 - self.b2 ** self.t
        for p, m, v, lr in zip(self.params, self.m, self.v, self.lrs):
            if p.grad is None:
                continue
            g = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            p.sub_(lr * (m / c1) / ((v / c2).sqrt() + self.eps))

    def reset(self, rows: torch.Tensor) -> None:
        for m, v in zip(self.m, self.v):
            m[rows] = 0.0
            v[rows] = 0.0


def _random_offsets(gen: torch.Generator, shape, dim: int) -> torch.Tensor:
    if dim == 2:
        return (torch.rand(shape + (1,), generator=gen) * 2 - 1) * np.pi
    q = torch.randn(shape + (4,), generator=gen)
    return q / q.norm(dim=-1, keepdim=True)


NEAR_SRD = 2.0


def objects_near_correction(policy: OPAPolicy, scene: SceneTensors, perturbation: Perturbation) -> List[str]:
    """Objects the correction passes within NEAR_SRD size-relative distance of (else the nearest one).

    Only these are adapted by default: an object the correction never comes near gets (almost) no
    gradient, and Adam, which normalises step sizes, would still walk its features to random values."""
    dim = policy.config.dim
    pts = np.array([pose_position(p, dim) for p in perturbation.poses])
    x0, x1 = pts[0], pts[-1]
    pts = np.concatenate([pts, x0[None] + np.linspace(0, 1, 11)[:, None] * (x1 - x0)[None]])
    d = np.linalg.norm(pts[:, None] - scene.positions.numpy()[None].astype(float), axis=-1)
    srd = (d / (scene.radii.numpy()[None].astype(float) + policy.config.agent_radius)).min(0)
    near = [n for n, v in zip(scene.names, srd) if v < NEAR_SRD]
    return near or [scene.names[int(np.argmin(srd))]]


def adapt(agent_or_policy: Union[OPAAgent, OPAPolicy], graph: SceneGraph, perturbation: Perturbation,
          budget_s: float = 1.0, *, start: Optional[Pose] = None, goal: Optional[Pose] = None,
          names: Optional[Sequence[str]] = None, config: Optional[AdaptConfig] = None,
          initial: Optional[Dict[str, ObjectFeatures]] = None) -> AdaptResult:
    """Adapt the objects' features to one perturbation (poses in the frame of the agent pose).

    agent_or_policy: an `OPAAgent` (its features are the starting point and are updated in place;
        start/goal default to the agent's) or an `OPAPolicy` (start and goal must be given).
    names: objects to adapt (default: `objects_near_correction`, those the correction passes within
        2 size-relative distances of, else the nearest); the others keep their features.
    initial: starting features per name when adapting a bare policy (default "ignore")."""
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    validate_perturbation(perturbation)
    if not (np.isfinite(budget_s) and budget_s > 0):
        raise ValueError(f"adapt budget_s must be a finite number > 0 (seconds), got {budget_s!r}")
    cfg = config or AdaptConfig()
    agent = agent_or_policy if isinstance(agent_or_policy, OPAAgent) else None
    policy = agent.policy if agent else agent_or_policy
    if not isinstance(policy, OPAPolicy):
        raise ValueError(f"adapt needs an OPAAgent or OPAPolicy, got {type(agent_or_policy).__name__}")
    start = start or (agent.start if agent else None)
    goal = goal or (agent.goal if agent else None)
    if start is None or goal is None:
        raise ValueError("adapt needs the motion's start and goal poses: pass start= and goal= "
                         "(or an OPAAgent that has acted / been reset)")
    dim = policy.config.dim
    scene = SceneTensors.from_graph(graph, dim)
    if len(scene.names) == 0:
        raise ValueError("adapt: the scene graph has no objects, so there is nothing to adapt")
    if names is None:
        names = objects_near_correction(policy, scene, perturbation)
    names = list(names)
    unknown = [n for n in names if n not in scene.names]
    if unknown:
        raise ValueError(f"adapt names {unknown} are not in the scene graph (objects: {list(scene.names)})")
    if not names:
        raise ValueError("adapt names is empty: nothing to adapt")
    if agent:
        current = {n: f.copy() for n, f in zip(scene.names, agent.features_for(scene.names))}
    else:
        ign = policy.ignore_features()
        current = {n: (initial or {}).get(n, ign).copy() for n in scene.names}
    step_units = to_units(agent.step_m if agent else cfg.step_m)
    x0, xs, enc, length, T = _targets(perturbation, dim, step_units, cfg.max_rollout_steps)
    step = length / T

    R, N = cfg.restarts, len(scene.names)
    adapt_mask = torch.tensor([n in names for n in scene.names])
    idx = torch.tensor([names.index(n) if n in names else 0 for n in scene.names])
    fixed_p = torch.tensor(np.array([current[n].c_p for n in scene.names]), dtype=torch.float32)[None].expand(R, -1, -1)
    fixed_r = torch.tensor(np.array([current[n].c_r for n in scene.names]), dtype=torch.float32)[None].expand(R, -1, -1)
    fixed_o = torch.tensor(np.array([current[n].offset for n in scene.names]), dtype=torch.float32)[None].expand(R, -1, -1)

    bounds = policy.feature_bounds()
    lo_p, hi_p = (torch.tensor(b, dtype=torch.float32) for b in bounds["c_p"])
    lo_r, hi_r = (torch.tensor(b, dtype=torch.float32) for b in bounds["c_r"])
    gen = torch.Generator().manual_seed(cfg.seed)
    A = len(names)
    ign = policy.ignore_features()
    cur_p = torch.tensor(np.array([current[n].c_p for n in names]), dtype=torch.float32)
    cur_r = torch.tensor(np.array([current[n].c_r for n in names]), dtype=torch.float32)
    cur_o = torch.tensor(np.array([current[n].offset for n in names]), dtype=torch.float32)
    c_p = lo_p + (hi_p - lo_p) * torch.rand((R, A, len(lo_p)), generator=gen)
    c_r = lo_r + (hi_r - lo_r) * torch.rand((R, A, len(lo_r)), generator=gen)  # from the ROTATION bounds
    off = _random_offsets(gen, (R, A), dim)
    c_p[0], c_r[0], off[0] = cur_p, cur_r, cur_o
    if R > 1:
        c_p[1], c_r[1], off[1] = (torch.tensor(v, dtype=torch.float32) for v in (ign.c_p, ign.c_r, ign.offset))
    c_p, c_r, off = (t.clone().requires_grad_(True) for t in (c_p, c_r, off))
    # Adam steps are ~lr in parameter units whatever the gradient scale, so lr is scaled by each range.
    lrs = (cfg.lr * float((hi_p - lo_p).clamp(min=1e-3).mean()), cfg.lr * float((hi_r - lo_r).clamp(min=1e-3).mean()), cfg.lr)
    opt = _Adam((c_p, c_r, off), lrs)
    f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))
    nt = node_tensors(policy, scene, f32(pose_position(start, dim)), f32(pose_rotation(start, dim)),
                      f32(pose_position(goal, dim)), f32(pose_rotation(goal, dim)), batch=R)
    x_star = f32(xs)[None]
    wt_p = torch.arange(1, T + 1, dtype=torch.float32) / T
    wt_p = wt_p / wt_p.sum()
    # Rotation is evaluated at the correction's own states (known up front, so all T at once): the
    # orientation the policy asks for at waypoint t-1 should be the human's at waypoint t.
    rot_states = torch.cat([f32(x0)[None], x_star[0, :-1]], 0)  # (T, d)
    wt_r = (torch.arange(1, T + 1, dtype=torch.float32) / T) ** cfg.rot_weight_power
    wt_r = wt_r / wt_r.sum()
    w_star = f32(enc)[None].expand(R, -1, -1).reshape(R * T, -1)
    rep_t = lambda t: t.unsqueeze(1).expand((R, T) + t.shape[1:]).reshape((R * T,) + t.shape[1:])
    rot_p, rot_r, rot_R = rep_t(nt.rot_p), rep_t(nt.rot_r), rep_t(nt.rot_R)
    agent_r = rot_states[None].expand(R, -1, -1).reshape(R * T, dim)
    move = length > 1e-6

    def losses():
        lp = torch.zeros(R)
        if move:
            full_p = torch.where(adapt_mask[None, :, None], c_p[:, idx], fixed_p)
            fp, _, _ = node_features(policy, full_p, fixed_r, fixed_o)
            x = f32(x0)[None].expand(R, -1)
            for t in range(T):  # open-loop, differentiable rollout: every object acts on every step
                v, _ = policy.position_action(x, nt.pos_p, nt.pos_r, fp, nt.goal)
                x = x + step * v
                lp = lp + wt_p[t] * ((x - x_star[:, t]) ** 2).sum(-1) / (step * step)
        full_r = torch.where(adapt_mask[None, :, None], c_r[:, idx], fixed_r)
        full_o = torch.where(adapt_mask[None, :, None], off[:, idx], fixed_o)
        _, fr, fo = node_features(policy, fixed_p, full_r, full_o)
        w, _ = policy.rotation_action(agent_r, rot_p, rot_r, rot_R, rep_t(fo), rep_t(fr))
        lr_ = (rotation_loss(w, w_star).reshape(R, T) * wt_r).sum(-1)
        return lp, lr_

    history: List[float] = []
    sums: List[float] = []
    best_p = torch.full((R,), float("inf"))
    best_r = torch.full((R,), float("inf"))
    best = (c_p.detach().clone(), c_r.detach().clone(), off.detach().clone())
    stop, it = "max_iters", 0
    params_frozen = [p.requires_grad for p in policy.parameters()]
    for p in policy.parameters():
        p.requires_grad_(False)  # core weights and start/goal tables frozen: gradients reach only c_P, c_R, offsets
    try:
        for it in range(1, cfg.max_iters + 1):
            lp, lr_ = losses()
            fin_p, fin_r = torch.isfinite(lp), torch.isfinite(lr_)
            with torch.no_grad():
                imp_p = fin_p & (lp < best_p)
                imp_r = fin_r & (lr_ < best_r)
                best_p = torch.where(imp_p, lp.detach(), best_p)
                best_r = torch.where(imp_r, lr_.detach(), best_r)
                best[0][imp_p] = c_p.detach()[imp_p]
                best[1][imp_r] = c_r.detach()[imp_r]
                best[2][imp_r] = off.detach()[imp_r]
            history.append(float(best_p.min() + cfg.rot_weight * best_r.min()))
            sums.append(float(best_p.sum() + cfg.rot_weight * best_r.sum()))  # every restart settled?
            if time.perf_counter() - t_start >= budget_s:
                stop = "budget"
                break
            if len(sums) > cfg.patience:
                old = sums[-1 - cfg.patience]
                if old - sums[-1] <= cfg.tol * max(abs(old), 1e-6):
                    stop = "converged"
                    break
            for g in (c_p, c_r, off):
                g.grad = None
            (lp[fin_p].sum() + cfg.rot_weight * lr_[fin_r].sum()).backward()
            with torch.no_grad():
                opt.step()  # then project back into the learned ranges
                c_p.copy_(torch.maximum(torch.minimum(c_p, hi_p), lo_p))
                c_r.copy_(torch.maximum(torch.minimum(c_r, hi_r), lo_r))
                if dim == 3:
                    off.copy_(off / off.norm(dim=-1, keepdim=True).clamp(min=1e-6))
                else:
                    off.copy_(torch.remainder(off + np.pi, 2 * np.pi) - np.pi)
                bad = ~(torch.isfinite(c_p).all(-1).all(-1) & torch.isfinite(c_r).all(-1).all(-1) & torch.isfinite(off).all(-1).all(-1))
                if bad.any():  # back to the restart's best finite state
                    for b, cur in zip(best, (c_p, c_r, off)):
                        cur[bad] = b[bad]
                    opt.reset(bad)
    finally:
        for p, rg in zip(policy.parameters(), params_frozen):
            p.requires_grad_(rg)
    # Position and rotation features are independent (c_P drives the rollout, c_R/offset only the
    # orientation at the correction's states), so each takes its own best restart.
    kp = int(torch.argmin(best_p)) if torch.isfinite(best_p).any() else 0
    kr = int(torch.argmin(best_r)) if torch.isfinite(best_r).any() else 0
    out = {n: current[n].copy() for n in scene.names}
    for j, n in enumerate(names):
        o = best[2][kr, j].numpy().astype(np.float64)
        if dim == 3:
            o = o / np.linalg.norm(o)
            o = o if o[0] >= 0 else -o
        out[n] = ObjectFeatures(best[0][kp, j].numpy().astype(np.float64).copy(),
                                best[1][kr, j].numpy().astype(np.float64).copy(), o.copy())
    if agent:
        agent.features.update(out)
    return AdaptResult(out, history, time.perf_counter() - t_start, stop == "converged", it, R, (kp, kr),
                       float(best_p[kp]), float(best_r[kr]), stop, time.process_time() - cpu_start)
