"""One-shot adaptation from one physical correction (paper sec. V-B), as the authors ran it.

Only object features (c_P, c_R, offset) change; the core weights and the start/goal features are
frozen (their requires_grad is off while adapting).

Targets (as the authors' experiments): the perturbation's start and end position are linearly
interpolated into `waypoints` positions x*_0..x*_{T-1}; the desired orientation at every waypoint is
the *final* orientation of the correction (what the human ends with is what they want).

Losses, per candidate and random restart (the two parts are separate problems with separate restarts):
  position: the policy is rolled out open-loop from x*_0 for T-1 differentiable steps of
      |x*_{T-1} - x*_0| / (T-1); L_P = mean_t | |x_t - o| - |x*_t - o| | over the adapted object(s) o
      (the authors' distance-to-object profile: it asks for the preferred *distance*, not for the
      world-frame path, which is what carries over to a new scene). Our addition: the rollout goes on
      `hold_steps` steps past the correction's end and, for an object the correction brought the
      robot nearer to, pays | min_t |x_t - o| - |x*_{T-1} - o| | over the correction's last state
      and those steps: its closest approach should be where the human left it. (The profile alone
      does not say "stop there": an adapted pass matched it and went on into the object. Charging
      only "nearer" let the profile's approach rate pick a pass farther than the human left it:
      ScanItem 3-4 cm farther with every shipped correction.) A correction that pushes away from an
      object says nothing of this kind. Attribution compares the profile part alone.
      With `pass_hold` (the default) the closest approach is measured on the policy's *whole* pass in
      the training scene instead (from the start to the goal, every object acting, forward only):
      the short rollout starts where the human took over, and can come as near as the human left
      it while the robot's own pass from the start comes nearer (CupLowTable's start table: the
      correction drags the cup down from 0.29 m along the carry; fitted on the short rollout the
      pass from the start dived 2-3 cm deeper, through the table top).
  rotation: at the correction's states x*_0..x*_{T-2} the desired orientation should be the final
      one: L_R = mean_t rot_loss(w(x*_t), R*) (3-D: 2 - <x,x*> - <y,y*>; 2-D: 1 - <w,w*>).

Attribution (which object the correction is about): the candidates are the objects the correction
passes within NEAR_SRD size-relative distances of. Each candidate is adapted *alone* (all candidates
x restarts in one batch; the authors' inspector-only graph is the case of one candidate). A
candidate explains the correction when each part's decrease of its own loss is at least
`explain_fraction` of the best candidate's; of those, the correction is attributed to the one it
ends nearest to (size-relative). Only that object's features change. `names=` (the paper's oracle
attribution) adapts exactly those objects, jointly. No candidate -> stop_reason "no_object"; a
winner that lowers neither loss by `min_score` (relative) -> "no_improvement"; both leave every
feature unchanged and converged False.

Restarts: position (`pos_region` "trained", the default): c_P is searched over what pre-training gave
a meaning to (`OPAPolicy.trained_pos_segments`: every learned object type and, with
config.pos_blend, the strong - far attract segment): restarts at the current features, "ignore",
every learned type, then stratified along the segment, each started at the best of `line_scan`
points of its stratum, refined `line_scan_levels` - 1 times around the best (forward only, so the
result does not depend on the seed; charged to a work budget as iterations), and descended along
its own segment (with `pass_hold`, the default, not descended: the whole pass is forward only, so
the scans are the search, and every restart is scored once on the same objective). In the box
between the types the network was never trained: a c_P there could fit the training scene's
profile by an accident of extrapolation and carry nothing to new scenes. `pos_region` "box": current,
"ignore", then uniform over the learned position types' box widened by a quarter of its span on
each side. Rotation: current, then c_R uniform over the learned rotation box and offsets uniform on
SO(3) (normalised 4-D Gaussians; 2-D: uniform angles). c_P is NOT clipped to [repel, attract] (that
pinned every correction at "attract"; the segment reaches past attract's passing distance on both
sides); c_P in the box search is only held within `feature_bound` spans of its box's centre (a
generous norm bound: beyond it the network was never trained, so a feature there means nothing).
c_R: with config.rot_blend (pre-training had far care and care - far care blends, whose reaches
cover where the tasks' corrections begin) it is held in the learned types' box, ignore to far care:
past far care the network turns at every distance and holds the turn to the goal; without it (older
checkpoints) within `feature_bound` spans, as c_P. Offsets are renormalised / wrapped; a restart
that produces non-finite values goes back to its best finite state with its Adam moments reset.
Budget (seconds, or a `policies.budget.Budget`): position gets `pos_budget_fraction` of it, rotation
the rest (wall clock: time; work: iterations at ADAPT_ITER_COST_S, never more than it pays for). Each
phase also stops at `max_iters` or when every restart's best loss improved by at most `tol`
(relative) plus a small absolute floor over `patience` iterations (judged per restart: a sum over
restarts is dominated by the ones stuck on a plateau and stopped the ones still descending). The
optimiser is `torch.optim.Adam`, one over all restarts (a batch dimension).

Work: a group's restarts change only its own objects' features, so the rotation loss runs the
network on those edges alone and reuses every other node's, computed once per problem (in a task
scene one edge of up to ten per restart and state); the whole-pass scans score the fixed restarts
in the first scan's batch instead of in a separate pass. Neither changes a number: the same
adapted features, losses and iterations as computing everything afresh (`test_adapt_attribution`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import SceneGraph
from policies.opa.agent import OPAAgent
from policies.geometry import rotation_loss
from policies.opa.node_tensors import node_features, node_tensors
from policies.opa.model import ObjectFeatures, OPAPolicy
from policies.opa.encoding import SceneTensors, encode_pose_rotation, pose_position, pose_rotation
from policies.budget import Budget
from policies.units import to_units

# torch.optim.Optimizer's first construction in a process imports torch._dynamo (~1.4 s here):
# imported with this module, so that cost is never charged to an adaptation budget.
import torch._dynamo  # noqa: E402,F401

NEAR_SRD = 2.0
ADAPT_ITER_COST_S = 6.6e-3  # seconds per iteration (all restarts, one Adam step) on the reference machine
POS_REGIONS = ("trained", "box")
STOP_REASONS = ("converged", "budget", "max_iters", "no_object", "no_improvement")


@dataclass(frozen=True)
class AdaptConfig:
    restarts: int = 8  # position restarts per candidate
    rot_restarts: int = 16  # rotation restarts per candidate: offsets on SO(3) need more
    lr: float = 0.25  # Adam step, as a fraction of each feature's learned span (offsets: quaternion units / rad)
    max_iters: Optional[int] = 150  # per phase; None: only the budget and convergence stop a phase
    waypoints: int = 5  # T, as the authors
    # Steps the position rollout goes on past the correction's end, penalised for coming closer to
    # the object than the correction ended (see the module docstring); 0: the authors' loss alone.
    hold_steps: int = 4
    pos_budget_fraction: float = 0.5
    feature_bound: float = 1.5  # |c - centre| <= feature_bound * |span| of the learned types
    # where c_P is searched: "trained" (default) the learned types and the blended segment
    # (OPAPolicy.trained_pos_segments); "box": anywhere within feature_bound of the types' box
    pos_region: str = "trained"
    # points, forward only, that each blended-segment restart is started at the best of (within its
    # stratum of the segment): a random start made the adapted c_P, and the pass in new scenes,
    # depend on the seed; 0: a random point of the stratum (before the eleventh round)
    line_scan: int = 16
    line_scan_levels: int = 3  # scans of line_scan points, each across the previous best's neighbours
    # The hold term measured on the policy's whole pass in the training scene (from its start to its
    # goal, every object acting; forward only) instead of on the correction's short rollout: where the
    # robot's own pass comes nearest is what a new scene repeats. The trained-region search is then
    # scans only (no descent). False: the short rollout's hold term (before the twelfth round).
    pass_hold: bool = True
    pass_step_m: float = 0.02  # the whole pass's step when adapting a bare policy (an OPAAgent's own step_m otherwise)
    min_translation_m: float = 0.02  # shorter corrections carry no position information (one policy step)
    min_score: float = 0.05  # relative loss decrease a candidate must reach to be attributed
    explain_fraction: float = 0.25  # a candidate "explains" the correction if each part's decrease is >= this x the best
    rotation_floor_deg: float = 4.0  # a rotation decrease below this turn's loss is no evidence (attribution)
    # A phase has converged when every restart's best loss improved by at most tol (relative) plus an
    # absolute floor over `patience` iterations: position pos_atol_m of the distance profile,
    # rotation the loss of a rot_atol_deg turn (below either, a restart's remaining descent is noise;
    # a 0.5 deg floor found the same offsets on the shipped corrections at twice the iterations).
    tol: float = 5e-3
    pos_atol_m: float = 1e-4
    rot_atol_deg: float = 2.0
    patience: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("restarts", "rot_restarts", "max_iters"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"adapt {name} must be >= 1, got {getattr(self, name)}")
        for name, least in (("line_scan", 0), ("line_scan_levels", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"adapt {name} must be an integer >= {least}, got {v!r}")
        if not (isinstance(self.pass_step_m, (int, float)) and not isinstance(self.pass_step_m, bool)
                and np.isfinite(self.pass_step_m) and self.pass_step_m > 0):
            raise ValueError(f"adapt pass_step_m must be a finite number > 0 (metres), got {self.pass_step_m!r}")
        for name in ("tol", "pos_atol_m", "rot_atol_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"adapt {name} must be a finite number >= 0, got {v!r}")
        if self.hold_steps < 0:
            raise ValueError(f"adapt hold_steps must be >= 0, got {self.hold_steps}")
        if self.waypoints < 2:
            raise ValueError(f"adapt waypoints must be >= 2, got {self.waypoints}")
        if self.pos_region not in POS_REGIONS:
            raise ValueError(f"adapt pos_region must be one of {POS_REGIONS}, got {self.pos_region!r}")
        if not 0.0 < self.pos_budget_fraction < 1.0:
            raise ValueError(f"adapt pos_budget_fraction must be in (0, 1), got {self.pos_budget_fraction}")


@dataclass
class AdaptResult:
    """features: adapted features per object name; loss_history: best total loss after each
    iteration (position phase, then rotation phase); converged: every phase stopped because its loss
    stopped improving; attributed: the object(s) the correction was attributed to (() when none);
    candidates: the objects considered; loss_decrease: per candidate, the sum over position and
    rotation of its loss decrease divided by the best candidate's (oracle mode: the given group)."""

    features: Dict[str, ObjectFeatures]
    loss_history: List[float]
    wall_time_s: float
    converged: bool
    iterations: int
    restarts: int
    best_restart: tuple  # (position restart, rotation restart) of the attributed group; rotation 0 (the current features) when they were kept
    position_loss: float
    rotation_loss: float
    stop_reason: str = ""
    cpu_time_s: float = 0.0  # process CPU time: the wall time without other processes' share of the cores
    attributed: Tuple[str, ...] = ()
    candidates: Tuple[str, ...] = ()
    loss_decrease: Dict[str, float] = field(default_factory=dict)
    mode: str = "auto"  # "auto" (attribution by loss decrease) or "oracle" (names given)
    decrease_parts: Dict[str, Tuple[float, float]] = field(default_factory=dict)  # absolute (position, rotation) decrease per candidate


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


def random_offsets(gen: torch.Generator, shape: tuple, dim: int) -> torch.Tensor:
    """Offsets uniform on SO(3) (unit quaternions from normalised 4-D Gaussians, wxyz) or on the circle."""
    if dim == 2:
        return (torch.rand(shape + (1,), generator=gen) * 2 - 1) * np.pi
    q = torch.randn(shape + (4,), generator=gen)
    return q / q.norm(dim=-1, keepdim=True)


def objects_near_correction(policy: OPAPolicy, scene: SceneTensors, perturbation: Perturbation) -> List[str]:
    """Objects the correction (its poses and the straight start-end segment) passes within NEAR_SRD
    size-relative distance of; [] when it is far from every object (nothing to attribute it to)."""
    if len(scene.names) == 0:
        return []
    dim = policy.config.dim
    pts = np.array([pose_position(p, dim) for p in perturbation.poses])
    pts = np.concatenate([pts, pts[0] + np.linspace(0, 1, 11)[:, None] * (pts[-1] - pts[0])[None]])
    d = np.linalg.norm(pts[:, None] - scene.positions.numpy()[None].astype(float), axis=-1)
    srd = (d / (scene.radii.numpy()[None].astype(float) + policy.config.agent_radius)).min(0)
    return [n for n, v in zip(scene.names, srd) if v < NEAR_SRD]


def _f32(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float32))


def _bounded(c: torch.Tensor, centre: torch.Tensor, radius: float) -> torch.Tensor:
    """c held within `radius` (norm) of `centre`: the generous bound of the trained feature region."""
    rel = c - centre
    n = rel.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    return centre + rel * torch.clamp(radius / n, max=1.0)


class AdaptationProblem:
    """What is optimised, apart from how: the targets, node geometry, fixed features and candidate
    groups shared by both phases, and their losses (`position_losses`, `rotation_losses`); the
    loop (`_descend`, torch.optim.Adam) only sees parameters and a loss function.

    Batch layout: B = G groups x R restarts, row g * R + r. A group is the set of objects adapted
    together (auto mode: one candidate each; oracle mode: one group of the given names)."""

    def __init__(self, policy: OPAPolicy, scene: SceneTensors, current: Dict[str, ObjectFeatures],
                 groups: List[List[str]], perturbation: Perturbation, start: Pose, goal: Pose, cfg: AdaptConfig,
                 pass_step_m: Optional[float] = None) -> None:
        self.policy, self.scene, self.cfg, self.dim = policy, scene, cfg, policy.config.dim
        names = list(scene.names)
        self.G, self.N = len(groups), len(names)
        self.mask = torch.tensor([[n in g for n in names] for g in groups])  # (G, N)
        sizes = set(self.mask.sum(1).tolist())
        if len(sizes) != 1:
            raise ValueError(f"adaptation groups must all have the same number of objects, got groups {groups}")
        self.members = self.mask.nonzero()[:, 1].reshape(self.G, -1)  # (G, k): each group's objects, in scene order
        self.fixed = [_f32(np.array([getattr(current[n], k) for n in names])) for k in ("c_p", "c_r", "offset")]
        x0, x1 = pose_position(perturbation.start, self.dim), pose_position(perturbation.end, self.dim)
        T = cfg.waypoints
        self.xs = _f32(x0[None] + np.linspace(0, 1, T)[:, None] * (x1 - x0)[None])  # (T, d)
        self.length = float(np.linalg.norm(x1 - x0))
        self.step = self.length / (T - 1)
        self.w_star = _f32(encode_pose_rotation(perturbation.end, self.dim))
        self.obj_p = scene.positions
        self.gt_dist = (self.xs[1:, None] - self.obj_p[None]).norm(dim=-1)  # (T-1, N)
        # objects the correction brought the robot nearer to: where it ends is how near (the hold term)
        self.approached = (self.gt_dist[-1] < (self.xs[0] - self.obj_p).norm(dim=-1)).float()  # (N,)
        srd = self.gt_dist[-1] / (scene.radii + policy.config.agent_radius)  # the correction's end, per object
        self.srd_end = torch.stack([srd[self.mask[g]].min() for g in range(self.G)])  # per group (its nearest member)
        self.nt_args = (_f32(pose_position(start, self.dim)), _f32(pose_rotation(start, self.dim)),
                        _f32(pose_position(goal, self.dim)), _f32(pose_rotation(goal, self.dim)))
        # the whole pass: the agent's step, and steps enough for a detour (as `opa eval synthetic`'s rollouts)
        self.pass_step = float(to_units(pass_step_m if pass_step_m is not None else cfg.pass_step_m))
        carry = float((self.nt_args[2] - self.nt_args[0]).norm())
        self.pass_steps = int(np.ceil(1.6 * carry / self.pass_step)) + 10
        self._rotation_constants()

    def _rotation_constants(self) -> None:
        """What the rotation loss needs that no restart changes, computed once: at the correction's
        states x*_0..x*_{T-2} (T1 of them), every node's size-relative distance (T1, N+2), and with
        the fixed features its offset orientation and rotation-network outputs (`rotation_edges`).
        A group's restarts change only its own objects' edges; the others' (every other object, the
        start and the goal) are these, in every restart and iteration."""
        T1 = len(self.xs) - 1
        with torch.no_grad():
            nt = node_tensors(self.policy, self.scene, *self.nt_args, batch=T1)
            _, _, srd = self.policy.size_relative_distance(self.xs[:-1], nt.rot_p, nt.rot_r)
            _, fr, fo = node_features(self.policy, self.fixed[0][None], self.fixed[1][None], self.fixed[2][None])
            mod = self.policy.modified_orientation(nt.rot_R[:1], fo).expand(T1, -1, -1)
            gain, logit = self.policy.rotation_edges(srd, mod, fr.expand(T1, -1, -1))
        self.rot_srd, self.rot_fixed = srd, (mod, gain, logit)
        self.member_rot = self.scene.rotations[self.members][:, None, None]  # (G, 1, 1, k[, 3, 3])

    def full(self, k: int, own: torch.Tensor) -> torch.Tensor:
        """(G, R, N, F) group parameters -> (G*R, N, F) features of every object (others fixed)."""
        G, R = own.shape[:2]
        f = torch.where(self.mask[:, None, :, None], own, self.fixed[k][None, None])
        return f.reshape(G * R, self.N, -1)

    def _position_nodes(self, c_p: torch.Tensor):
        """Node tensors and position node features of (G, R, N, F) group parameters, batch G*R."""
        B = c_p.shape[0] * c_p.shape[1]
        nt = node_tensors(self.policy, self.scene, *self.nt_args, batch=B)
        fp, _, _ = node_features(self.policy, self.full(0, c_p), self.fixed[1][None].expand(B, -1, -1),
                                 self.fixed[2][None].expand(B, -1, -1))
        return nt, fp

    def pass_closest(self, c_p: torch.Tensor, nodes=None) -> torch.Tensor:
        """The policy's whole pass in the training scene, forward only: from the start, `pass_steps`
        steps of `pass_step` (the last one snaps onto the goal, as `OPAAgent.step`), every object
        acting. Per group and restart, the closest approach to each object (G*R, N). nodes:
        `_position_nodes(c_p)` when the caller has them."""
        B = c_p.shape[0] * c_p.shape[1]
        with torch.no_grad():
            nt, fp = nodes if nodes is not None else self._position_nodes(c_p)
            start, goal = self.nt_args[0], self.nt_args[2]
            x = start[None].expand(B, -1)
            closest = (x[:, None] - self.obj_p[None]).norm(dim=-1)
            least = None
            for _ in range(self.pass_steps):
                v, _, least = self.policy.position_step(x, nt.pos_p, nt.pos_r, fp, nt.goal, least)
                there = (goal[None] - x).norm(dim=-1, keepdim=True) <= self.pass_step
                x = torch.where(there, goal[None].expand_as(x), x + self.pass_step * v)
                closest = torch.minimum(closest, (x[:, None] - self.obj_p[None]).norm(dim=-1))
                if bool(there.all()):  # every pass is at its goal, where it stays: nothing comes nearer
                    break
        return closest

    def position_losses(self, c_p: torch.Tensor, whole_pass: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
        """Rollout from x*_0; per group and restart (G, R): the objective (the distance-profile loss of
        the group's own object(s) plus the hold term) and the profile loss alone (what attribution
        compares: the hold term is paid only for objects the correction approached, so it would
        favour the others). whole_pass: the hold term on `pass_closest` (forward only)."""
        G, R = c_p.shape[:2]
        nt, fp = self._position_nodes(c_p)
        x = self.xs[0][None].expand(G * R, -1)
        T1 = len(self.xs) - 1
        prof = 0.0
        # open-loop, differentiable rollout (every object acts on every step): T-1 steps along the
        # correction, then hold_steps past its end; from its end on, the rollout's closest approach
        # should be where the human left it
        least = closest = None
        for t in range(T1 + (0 if whole_pass else self.cfg.hold_steps)):
            v, _, least = self.policy.position_step(x, nt.pos_p, nt.pos_r, fp, nt.goal, least)
            x = x + self.step * v
            d = (x[:, None] - self.obj_p[None]).norm(dim=-1)  # (B, N)
            if t < T1:
                prof = prof + (d - self.gt_dist[t][None]).abs()
            if t >= T1 - 1:
                closest = d if closest is None else torch.minimum(closest, d)
        prof = prof / T1
        if whole_pass:
            hold = (self.pass_closest(c_p, (nt, fp)) - self.gt_dist[-1][None]).abs()
        else:
            hold = (closest - self.gt_dist[-1][None]).abs() if self.cfg.hold_steps > 0 else 0.0
        m = self.mask.float()[:, None].expand(G, R, self.N).reshape(G * R, self.N)
        per_group = lambda per_object: ((per_object * m).sum(-1) / m.sum(-1)).reshape(G, R)
        return per_group(prof + self.approached * hold), per_group(prof)

    def rotation_losses(self, c_r: torch.Tensor, off: torch.Tensor) -> torch.Tensor:
        """Desired orientation at x*_0..x*_{T-2} vs the final orientation; (G, R). c_r, off: (G, R, N, F)
        group parameters (only the group's own objects' entries are read). The network runs on the
        group's own edges alone; every other node's are `_rotation_constants` (the same numbers as
        the whole graph's, at a fraction of the work: in a task scene 1 edge of up to 10)."""
        G, R = c_r.shape[:2]
        T1 = len(self.xs) - 1
        at = self.members[:, None, None].expand(-1, R, T1, -1)  # (G, R, T1, k)

        def own(p: torch.Tensor) -> torch.Tensor:  # (G, R, N, F) -> the group's objects at every state (G, R, T1, k, F)
            idx = self.members[:, None, :, None].expand(-1, R, -1, p.shape[-1])
            return torch.gather(p, 2, idx)[:, :, None].expand(-1, -1, T1, -1, -1)

        def put(fixed: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:  # the group's edges into every node's
            idx = at.reshape(at.shape + (1,) * (mine.dim() - 4)).expand(mine.shape)
            return torch.scatter(fixed.expand((G, R) + fixed.shape), 3, idx, mine)

        mod = self.policy.modified_orientation(self.member_rot, own(off))
        srd = self.rot_srd[:, self.members].permute(1, 0, 2)[:, None].expand(-1, R, -1, -1)  # (G, R, T1, k)
        gain, logit = self.policy.rotation_edges(srd, mod, own(c_r))
        fmod, fgain, flogit = self.rot_fixed
        w, _ = self.policy.rotation_combine(put(fmod, mod), put(fgain, gain), put(flogit, logit))
        return rotation_loss(w, self.w_star).mean(-1)


@dataclass(frozen=True)
class _PhaseLimit:
    """When a phase stops, besides convergence: at `deadline` (time.perf_counter, wall clock) or after
    `iters` iterations (None: no cap), which is `AdaptConfig.max_iters` ("max_iters") or what a work
    budget pays for ("budget"). `paid`: on a work budget, the iterations the whole budget pays for,
    which the two phases share."""

    deadline: float
    iters: Optional[int]
    iters_reason: str
    paid: Optional[int] = None

    def after(self, used: int) -> "_PhaseLimit":
        """This (rotation) limit once the position phase has done `used` iterations: on a work budget,
        what is left of it, so both phases together never do more work than the budget pays for."""
        if self.paid is None:
            return self
        return _capped(self.deadline, max(1, self.paid - used), self.iters, self.paid)

    def spent(self, used: int) -> "_PhaseLimit":
        """This limit after `used` iterations of work done before the phase's descent (its iteration
        cap lowered; the deadline is a time and already counts it)."""
        if self.iters is None:
            return self
        return _PhaseLimit(self.deadline, max(1, self.iters - used), self.iters_reason, self.paid)


def _capped(deadline: float, paid_iters: int, max_iters: Optional[int], paid: int) -> _PhaseLimit:
    if max_iters is not None and max_iters <= paid_iters:
        return _PhaseLimit(deadline, max_iters, "max_iters", paid)
    return _PhaseLimit(deadline, paid_iters, "budget", paid)


def _phase_limits(budget: Budget, cfg: AdaptConfig, t0: float) -> Tuple[_PhaseLimit, _PhaseLimit]:
    """Position and rotation limits, the same split on both clocks: position may use
    `pos_budget_fraction` of the budget, rotation what is left. Wall clock: deadlines. Work clock:
    iterations at ADAPT_ITER_COST_S each (deterministic); the rotation limit is cut to what the
    position phase left (`_PhaseLimit.after`)."""
    if budget.clock == "work":
        paid = max(1, int(budget.left() / ADAPT_ITER_COST_S))
        return (_capped(np.inf, max(1, int(cfg.pos_budget_fraction * paid)), cfg.max_iters, paid),
                _capped(np.inf, paid, cfg.max_iters, paid))
    left = budget.left()
    return (_PhaseLimit(t0 + cfg.pos_budget_fraction * left, cfg.max_iters, "max_iters"),
            _PhaseLimit(t0 + left, cfg.max_iters, "max_iters"))


def _adam(params: List[torch.Tensor], lrs: List[float]) -> torch.optim.Adam:
    """One Adam over every restart: the restarts are a batch dimension of each parameter and Adam's
    moments are elementwise, so each restart keeps its own (the shared step count only sets the
    bias correction)."""
    return torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(params, lrs)], betas=(0.9, 0.999), eps=1e-8)


def _reset_moments(opt: torch.optim.Adam, rows: torch.Tensor) -> None:
    """Fresh Adam moments for the restarts in `rows` ((G, R) mask): they went back to their best state."""
    for group in opt.param_groups:
        for p in group["params"]:
            state = opt.state.get(p, {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in state:
                    state[key][rows] = 0.0


class _Descent(NamedTuple):
    """What one phase's descent found: per parameter the best values, their objective (G, R) and
    side loss, the history of the best objective, the iterations done and why it stopped."""

    best: List[torch.Tensor]
    loss: torch.Tensor
    side: torch.Tensor
    history: List[float]
    iterations: int
    stop_reason: str


def _all_converged(old: torch.Tensor, new: torch.Tensor, tol: float, atol: float) -> bool:
    """Every restart's best objective improved by at most tol * |old| + atol since `old`.
    Judged per restart: a sum over restarts is dominated by those stuck on a plateau (the rotation
    restarts that start where the object is ignored sit at ~2 and never move), and declared
    convergence while the restarts that were still descending 10x had not reached their minimum."""
    ok = (old - new <= tol * old.abs() + atol) | ~(torch.isfinite(old) & torch.isfinite(new))
    return bool(ok.all())


def _descend(params: List[torch.Tensor], lrs: List[float], loss_fn, project, limit: _PhaseLimit, cfg: AdaptConfig,
             atol: float) -> _Descent:
    """Batched Adam over restarts. loss_fn() -> (objective (G, R), side (G, R)); project() after each
    step; atol: the phase's absolute convergence tolerance (see `_all_converged`). Returns the `_Descent`."""
    # The bookkeeping below runs at every iteration beside a forward and backward of ~1 ms: it uses
    # torch.where rather than boolean-mask indexing (a nonzero and a scatter each), the same values.
    opt = _adam(params, lrs)
    best = [p.detach().clone() for p in params]
    rows = lambda m, p: m.reshape(m.shape + (1,) * (p.dim() - m.dim()))  # a (G, R) mask against p
    best_l = best_side = None
    history: List[float] = []
    bests: List[torch.Tensor] = []  # every restart's best objective after each iteration
    it = 0
    while True:
        it += 1
        obj, side = loss_fn()
        fin = torch.isfinite(obj)
        with torch.no_grad():
            if best_l is None:
                best_l, best_side = torch.full_like(obj, float("inf")), side.detach().clone()
            imp = fin & (obj < best_l)
            best_l = torch.where(imp, obj.detach(), best_l)  # a new tensor: `bests` keeps it as it is
            best_side = torch.where(imp, side.detach(), best_side)
            for b, p in zip(best, params):
                b.copy_(torch.where(rows(imp, p), p.detach(), b))
        history.append(float(best_l.min()))
        bests.append(best_l)
        if time.perf_counter() >= limit.deadline:
            return _Descent(best, best_l, best_side, history, it, "budget")
        if len(bests) > cfg.patience and _all_converged(bests[-1 - cfg.patience], best_l, cfg.tol, atol):
            return _Descent(best, best_l, best_side, history, it, "converged")
        if limit.iters is not None and it >= limit.iters:
            return _Descent(best, best_l, best_side, history, it, limit.iters_reason)
        for p in params:
            p.grad = None
        torch.where(fin, obj, 0.0).sum().backward()  # a non-finite restart gets no gradient from its loss
        with torch.no_grad():
            for p in params:  # one bad restart must not poison the rest
                if p.grad is not None:
                    p.grad.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()
        with torch.no_grad():
            project()
            bad = ~torch.stack([torch.isfinite(p).flatten(2).all(-1) for p in params]).all(0)
            if bool(bad.any()):  # back to the restart's best finite state, with fresh Adam moments
                for b, p in zip(best, params):
                    p.copy_(torch.where(rows(bad, p), b, p))
                _reset_moments(opt, bad)


def _feature_box(policy: OPAPolicy, key: str):
    lo, hi = (torch.tensor(b, dtype=torch.float32) for b in policy.feature_bounds()[key])
    span = (hi - lo).clamp(min=1e-3)
    return lo, span, 0.5 * (lo + hi), float(span.norm())


def _position_phase(pb: AdaptationProblem, current: Dict[str, ObjectFeatures], ign: ObjectFeatures, limit: _PhaseLimit, gen):
    if pb.cfg.pos_region == "trained":
        return _trained_position_phase(pb, ign, limit, gen)
    cfg, R, G, N = pb.cfg, pb.cfg.restarts, pb.G, pb.N
    lo, span, centre, radius = _feature_box(pb.policy, "c_p")
    c_p = lo + span * (torch.rand((G, R, N, len(lo)), generator=gen) * 1.5 - 0.25)
    c_p[:, 0] = pb.fixed[0]
    if R > 1:
        c_p[:, 1] = torch.tensor(ign.c_p, dtype=torch.float32)
    c_p.requires_grad_(True)
    proj = lambda: c_p.copy_(_bounded(c_p, centre, cfg.feature_bound * radius))
    def losses():
        return pb.position_losses(c_p)

    return _descend([c_p], [cfg.lr * float(span.mean())], losses, proj, limit, cfg, to_units(cfg.pos_atol_m))


def _trained_position_phase(pb: AdaptationProblem, ign: ObjectFeatures, limit: _PhaseLimit, gen):
    """c_P searched over what pre-training gave a meaning to (`OPAPolicy.trained_pos_segments`):
    restart r is a point c = a_r + t (b_r - a_r) of one segment, t in [0, 1] descended. Restarts:
    the current features, "ignore", every learned type, then the blended segments, each restart at
    the best t of its stratum (`_scan_lines`; `line_scan` 0: a random t of it).
    (In the box between the types the network was never trained: a c_P there fitted the training
    scene's profile by an accident of extrapolation and carried nothing to new scenes.)"""
    cfg, R, G, N = pb.cfg, pb.cfg.restarts, pb.G, pb.N
    segs = _f32(pb.policy.trained_pos_segments())  # (S, 2, F)
    points = [s[0] for s in segs if float((s[1] - s[0]).norm()) < 1e-9]
    lines = [s for s in segs if float((s[1] - s[0]).norm()) >= 1e-9]
    a = [pb.fixed[0], _f32(ign.c_p).expand(N, -1)] + [p.expand(N, -1) for p in points]
    a, b = a[:R], list(a[:R])
    t0 = [torch.zeros(N, 1)] * len(a)
    n_line = R - len(a)
    per_line = -(-n_line // len(lines)) if lines else 0  # restarts per blended segment (ceil)
    for k in range(n_line if lines else 0):  # stratified along the blended segments, in turn
        s = lines[k % len(lines)]
        a.append(s[0].expand(N, -1))
        b.append(s[1].expand(N, -1))
        t0.append((k // len(lines) + torch.rand(N, 1, generator=gen)) / per_line)
    for k in range(R - len(a)):  # no segment to spread over: the remaining restarts repeat the types
        a.append(a[k]), b.append(b[k]), t0.append(t0[k])
    A, B = torch.stack(a)[None].expand(G, -1, -1, -1), torch.stack(b)[None].expand(G, -1, -1, -1)  # (G, R, N, F)
    t = torch.stack(t0)[None].repeat(G, 1, 1, 1)  # (G, R, N, 1)
    c_of = lambda tt: A + tt * (B - A)
    scanned = R - n_line if lines and cfg.line_scan > 0 else R  # first blended-segment restart
    charge = 0
    if scanned < R:  # (their random t0 were still drawn: the rotation phase's restarts stay the same)
        stratum = torch.arange(n_line) // len(lines)  # of each blended restart, as above
        # each scan is charged as if its K restarts per segment restart were full restarts of an
        # iteration, and with the whole pass its rollout's steps (forward only: a third of a forward
        # + backward step) as that many iterations' steps: upper bounds of its work (measured on
        # `opa eval synthetic` scenes: a whole-pass scan costs 0.9-2.4 iterations, charged 4-8)
        T1 = cfg.waypoints - 1
        factor = -(-(pb.pass_steps + T1) // (3 * (T1 + cfg.hold_steps)))
        per_level = -(-n_line * cfg.line_scan // R)
        whole = cfg.pass_hold and (limit.iters is None or limit.iters >= factor * (per_level + 1))
        if whole:  # scans and every restart's score (the fixed ones' with the first scan); no descent
            per_level *= factor
            left = None if limit.iters is None else limit.iters - factor
        else:  # the scan levels the phase's iteration cap pays for, one iteration left for the descent
            left = None if limit.iters is None else limit.iters - 1
        levels = cfg.line_scan_levels if left is None else min(cfg.line_scan_levels, left // per_level)
        if levels > 0:
            scan = _scan_lines(pb, A[:, scanned:], B[:, scanned:], stratum, per_line, cfg.line_scan, levels, whole,
                               also=c_of(t)[:, :scanned] if whole else None)
            start = scan.t
            charge = levels * per_level
            limit = limit.spent(charge)
        else:  # too small a budget to scan: the strata's centres (still no seed in it)
            start = ((stratum + 0.5) / per_line)[None].expand(G, -1)
        t[:, scanned:] = start[..., None, None].expand(-1, -1, N, 1)
        if whole:  # (whole pays for at least one level) the scans scored every restart where it ends
            obj, side = torch.cat([scan.also_obj, scan.obj], 1), torch.cat([scan.also_side, scan.side], 1)
            stop = "converged" if levels == cfg.line_scan_levels else "budget"
            # charged as the separate scoring of every restart it replaces (up to R more rows in the first scan)
            return _Descent([c_of(t).detach()], obj, side, [float(obj.min())], charge + factor, stop)
    t.requires_grad_(True)
    res = _descend([t], [cfg.lr], lambda: pb.position_losses(c_of(t)), lambda: t.clamp_(0.0, 1.0), limit, cfg,
                   to_units(cfg.pos_atol_m))
    return res._replace(best=[c_of(res.best[0]).detach()], iterations=res.iterations + charge)


class _Scan(NamedTuple):
    """What `_scan_lines` found: per restart the best t (G, L) and its objective and side loss
    (G, L); `also_obj` / `also_side` (G, E): those of the features scored with the first scan."""

    t: torch.Tensor
    obj: torch.Tensor
    side: torch.Tensor
    also_obj: Optional[torch.Tensor]
    also_side: Optional[torch.Tensor]


def _scan_lines(pb: AdaptationProblem, A: torch.Tensor, B: torch.Tensor, stratum: torch.Tensor, per_line: int,
                K: int, levels: int, whole_pass: bool = False, also: Optional[torch.Tensor] = None) -> _Scan:
    """The best t by the position objective of each blended-segment restart k (A[:, k] + t (B[:, k] -
    A[:, k])): K evenly spaced points of its stratum [j, j + 1] / per_line (j = stratum[k]), then
    `levels` - 1 times K points across the two spacings around the best so far (each level one
    forward-only batch; the search along a segment is 1-D, and its minimum is a narrow V that Adam's
    fixed step circles). also: (G, E, N, F) more features, scored in the first level's batch (a
    whole pass costs about as much for a few rows more as for none: one batch, not two)."""
    G, L = A.shape[:2]
    spacing = 1.0 / (per_line * K)
    tk = ((stratum[:, None] + (torch.arange(K)[None] + 0.5) / K) / per_line).expand(G, -1, -1)  # (G, L, K)
    also_obj = also_side = None
    for level in range(levels):
        if level:  # K points across [best - spacing, best + spacing]
            tk = (best_t[..., None] + (2 * torch.arange(K) + 1 - K) / K * spacing).clamp(0.0, 1.0)
            spacing = 2 * spacing / K
        extra = also if level == 0 else None
        with torch.no_grad():
            c = A[:, :, None] + tk[..., None, None] * (B - A)[:, :, None]  # (G, L, K, N, F)
            c = c.reshape((G, L * K) + c.shape[3:])
            obj, side = pb.position_losses(c if extra is None else torch.cat([c, extra], 1), whole_pass)
            if extra is not None:
                also_obj, also_side = obj[:, L * K:], side[:, L * K:]
            obj, side = obj[:, :L * K].reshape(G, L, K), side[:, :L * K].reshape(G, L, K)
            best = torch.argmin(torch.nan_to_num(obj, nan=float("inf")), dim=-1)[..., None]  # (G, L, 1)
        best_t = torch.gather(tk, 2, best)[..., 0]
    return _Scan(best_t, torch.gather(obj, 2, best)[..., 0], torch.gather(side, 2, best)[..., 0], also_obj, also_side)


def _rotation_phase(pb: AdaptationProblem, limit: _PhaseLimit, gen):
    cfg, R, G, N, dim = pb.cfg, pb.cfg.rot_restarts, pb.G, pb.N, pb.dim
    lo, span, centre, radius = _feature_box(pb.policy, "c_r")
    c_r = lo + span * torch.rand((G, R, N, len(lo)), generator=gen)  # the ROTATION box, not the position one
    off = random_offsets(gen, (G, R, N), dim)
    c_r[:, 0], off[:, 0] = pb.fixed[1], pb.fixed[2]
    c_r.requires_grad_(True)
    off.requires_grad_(True)

    # With far care in pre-training (config.rot_blend) the learned types span the reaches the tasks'
    # corrections need, so c_R stays on them: past far care the network turns at every distance.
    hold = (lambda c: torch.clamp(c, lo, lo + span)) if pb.policy.config.rot_blend \
        else (lambda c: _bounded(c, centre, cfg.feature_bound * radius))

    def proj():
        c_r.copy_(hold(c_r))
        if dim == 3:
            off.copy_(off / off.norm(dim=-1, keepdim=True).clamp(min=1e-6))
        else:
            off.copy_(torch.remainder(off + np.pi, 2 * np.pi) - np.pi)

    def losses():
        lr_ = pb.rotation_losses(c_r, off)
        return lr_, lr_

    return _descend([c_r, off], [cfg.lr * float(span.mean()), cfg.lr], losses, proj, limit, cfg, turn_loss(dim, cfg.rot_atol_deg))


def _as_budget(budget: Union[float, Budget]) -> Budget:
    """A `Budget` as given, or seconds of wall-clock time as one (started now)."""
    if isinstance(budget, Budget):
        return budget
    if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not (np.isfinite(budget) and budget > 0):
        raise ValueError(f"adapt budget must be a finite number of seconds > 0 or a policies.budget.Budget, got {budget!r}")
    return Budget(float(budget), "wall")


def _setup(agent_or_policy, graph: SceneGraph, perturbation: Perturbation,
           start: Optional[Pose], goal: Optional[Pose], initial: Optional[Dict[str, ObjectFeatures]]):
    """Checks the arguments; returns (agent or None, policy, scene, start, goal, current features)."""
    validate_perturbation(perturbation)
    agent = agent_or_policy if isinstance(agent_or_policy, OPAAgent) else None
    policy = agent.policy if agent else agent_or_policy
    if not isinstance(policy, OPAPolicy):
        raise ValueError(f"adapt needs an OPAAgent or OPAPolicy, got {type(agent_or_policy).__name__}")
    start = start or (agent.start if agent else None)
    goal = goal or (agent.goal if agent else None)
    if start is None or goal is None:
        raise ValueError("adapt needs the motion's start and goal poses: pass start= and goal= "
                         "(or an OPAAgent that has acted / been reset)")
    scene = SceneTensors.from_graph(graph, policy.config.dim)
    if len(scene.names) == 0:
        raise ValueError("adapt: the scene graph has no objects, so there is nothing to adapt")
    if agent:
        current = {n: f.copy() for n, f in zip(scene.names, agent.features_for(scene.names))}
    else:
        ign = policy.ignore_features()
        current = {n: (initial or {}).get(n, ign).copy() for n in scene.names}
    return agent, policy, scene, start, goal, current


def _groups(policy: OPAPolicy, scene: SceneTensors, perturbation: Perturbation, names: Optional[Sequence[str]]):
    """Candidate groups: oracle mode one group of `names`; auto mode one group per nearby object."""
    if names is None:
        return [[n] for n in objects_near_correction(policy, scene, perturbation)], "auto"
    names = list(names)
    unknown = [n for n in names if n not in scene.names]
    if unknown:
        raise ValueError(f"adapt names {unknown} are not in the scene graph (objects: {list(scene.names)})")
    if not names:
        raise ValueError("adapt names is empty: nothing to adapt (pass None to let adaptation attribute the correction)")
    return [names], "oracle"


def adapt(agent_or_policy: Union[OPAAgent, OPAPolicy], graph: SceneGraph, perturbation: Perturbation,
          budget: Union[float, Budget] = 1.0, *, start: Optional[Pose] = None, goal: Optional[Pose] = None,
          names: Optional[Sequence[str]] = None, config: Optional[AdaptConfig] = None,
          initial: Optional[Dict[str, ObjectFeatures]] = None) -> AdaptResult:
    """Adapt object features to one perturbation (poses in the frame of the agent pose).

    agent_or_policy: an `OPAAgent` (its features are the starting point and are updated in place;
        start/goal default to the agent's) or an `OPAPolicy` (start and goal must be given).
    names: the objects the correction is about (the paper's oracle attribution), adapted jointly;
        None: attribute it (see the module docstring). Objects not attributed keep their features.
    initial: starting features per name when adapting a bare policy (default "ignore").
    budget: seconds of wall-clock time, or a `policies.budget.Budget` (wall clock, or work: the
        iterations the work left pays for at ADAPT_ITER_COST_S, `pos_budget_fraction` of them at most
        for position, the rest for rotation); the iterations done are booked to it as "adapt_iter" work."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    budget = _as_budget(budget)
    cfg = config or AdaptConfig()
    limits = _phase_limits(budget, cfg, t0)  # now: the setup below is charged to the wall clock too
    res = _run(agent_or_policy, graph, perturbation, limits, start, goal, names, cfg, initial, t0, cpu0)
    budget.spend("adapt_iter", res.iterations, ADAPT_ITER_COST_S)
    return res


def _run(agent_or_policy, graph: SceneGraph, perturbation: Perturbation, limits: Tuple[_PhaseLimit, _PhaseLimit],
         start: Optional[Pose], goal: Optional[Pose], names: Optional[Sequence[str]], cfg: AdaptConfig,
         initial: Optional[Dict[str, ObjectFeatures]], t0: float, cpu0: float) -> AdaptResult:
    """`adapt` within the phase limits (t0 / cpu0: its start, for the result's times)."""
    agent, policy, scene, start, goal, current = _setup(agent_or_policy, graph, perturbation, start, goal, initial)
    groups, mode = _groups(policy, scene, perturbation, names)
    unchanged = lambda reason, cands=(), dec=None: AdaptResult(
        {n: f.copy() for n, f in current.items()}, [], time.perf_counter() - t0, False, 0, 0, (0, 0), float("nan"),
        float("nan"), reason, time.process_time() - cpu0, (), tuple(cands), dict(dec or {}), mode)
    if not groups:
        return unchanged("no_object")
    frozen = [p.requires_grad for p in policy.parameters()]
    for p in policy.parameters():
        p.requires_grad_(False)  # core weights and start/goal tables frozen: gradients reach only object features
    try:
        pb = AdaptationProblem(policy, scene, current, groups, perturbation, start, goal, cfg,
                               agent.step_m if agent else None)
        gen = torch.Generator().manual_seed(cfg.seed)
        moved = pb.length >= to_units(cfg.min_translation_m)
        with torch.no_grad():
            own = lambda k: pb.fixed[k][None, None].expand(pb.G, 1, -1, -1)
            base_p = pb.position_losses(own(0))[1][:, 0] if moved else torch.zeros(pb.G)  # own-object profile per group
            base_r = float(pb.rotation_losses(own(1), own(2))[0, 0])
        pos = None
        if moved:
            pos = _position_phase(pb, current, policy.ignore_features(), limits[0], gen)
        rot = _rotation_phase(pb, limits[1].after(pos.iterations if pos is not None else 0), gen)
    finally:
        for p, rg in zip(policy.parameters(), frozen):
            p.requires_grad_(rg)
    return _finish(agent, scene, current, groups, mode, pos, rot, base_p, base_r, pb.srd_end, cfg, t0, cpu0)


def turn_loss(dim: int, degrees: float) -> float:
    """The rotation loss (`policies.geometry.rotation_loss`) of a turn by `degrees` about one axis:
    2 (1 - cos) in 3-D (two frame axes turn), 1 - cos in 2-D."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    w, w_star = ([c, s, 0.0, -s, c, 0.0], [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]) if dim == 3 else ([c, s], [1.0, 0.0])
    return float(rotation_loss(torch.tensor(w, dtype=torch.float64), torch.tensor(w_star, dtype=torch.float64)))


def _finish(agent, scene, current, groups, mode, pos, rot, base_p, base_r, srd_end, cfg, t0, cpu0) -> AdaptResult:
    """Score the groups, pick the attributed one, write its features (agent updated in place).

    Per part, a group's decrease of its own loss (position: the profile of distances to ITS object,
    so the object whose distance the correction changed most, and that the policy can reproduce,
    gains most) is divided by the best group's; the two shares and a proximity prior are summed. A
    part no group improves is left out; a winner that lowers neither part by `min_score` (relative)
    is no attribution."""
    G = len(groups)
    ar = torch.arange(G)
    kr = torch.argmin(rot.loss, dim=1)  # best rotation restart per group
    lr_best = rot.loss[ar, kr]
    d_r = (base_r - lr_best).clamp(min=0.0)
    kp = torch.argmin(pos.loss, dim=1) if pos is not None else torch.zeros(G, dtype=torch.long)
    d_p = (base_p - pos.side[ar, kp]).clamp(min=0.0) if pos is not None else torch.zeros(G)  # profile decrease
    d_p, d_r = torch.nan_to_num(d_p), torch.nan_to_num(d_r)
    share = lambda d, floor: d / d.max() if float(d.max()) > floor else torch.ones_like(d)
    # A part no group lowers by more than its floor says nothing about which object is meant (it
    # must not gate attribution): position 1e-3 units; rotation the loss of a `rotation_floor_deg`
    # turn (the cup's correction asks for no new orientation: its ~1-deg decreases were noise).
    r_floor = turn_loss(int(scene.positions.shape[-1]), cfg.rotation_floor_deg)
    s_p, s_r = share(d_p, 1e-3), share(d_r, r_floor)
    dec = s_p + s_r
    # Groups that explain the correction (each part lowered by >= explain_fraction of the best
    # group's decrease); of those, the one the correction ends nearest to, size-relative: a loss
    # decrease alone cannot tell neighbours apart (a nearby object with adapted features can turn
    # the carried object too), the human brings the carried object to the object they mean.
    explains = (s_p >= cfg.explain_fraction) & (s_r >= cfg.explain_fraction)
    g = int(torch.argmin(torch.where(explains, srd_end, torch.full_like(srd_end, float("inf")))))
    rel = torch.maximum(d_p / (base_p + 1e-6), d_r / (base_r + 1e-6))
    scores = {n: float(dec[i]) for i, grp in enumerate(groups) for n in grp}
    parts = {n: (float(d_p[i]), float(d_r[i])) for i, grp in enumerate(groups) for n in grp}
    pos_hist = pos.history if pos is not None else []
    history = [h + base_r for h in pos_hist] + [(pos_hist[-1] if pos_hist else 0.0) + h for h in rot.history]
    iters = (pos.iterations if pos is not None else 0) + rot.iterations
    reasons = ([pos.stop_reason] if pos is not None else []) + [rot.stop_reason]
    if mode == "auto" and float(rel[g]) < cfg.min_score:
        res = AdaptResult({n: f.copy() for n, f in current.items()}, history, time.perf_counter() - t0, False, iters,
                          cfg.restarts, (0, 0), float("nan"), float("nan"), "no_improvement",
                          time.process_time() - cpu0, (), tuple(n for grp in groups for n in grp), scores, mode, parts)
        return res
    out = {n: f.copy() for n, f in current.items()}
    names = list(scene.names)
    # A rotation decrease below the floor is no evidence of a rotation preference: the group keeps
    # its rotation features. Adapted to that noise, c_R could become "care" with an arbitrary
    # offset, which turns the carried object with the object in a new scene (the cup, whose
    # correction asks no orientation, was flipped 170 deg in new scenes, out of the arm's reach).
    keep_rot = float(d_r[g]) <= r_floor
    for n in groups[g]:
        j = names.index(n)
        c_p = pos.best[0][g, int(kp[g]), j].numpy().astype(np.float64) if pos is not None else current[n].c_p.copy()
        if keep_rot:
            c_r, o = current[n].c_r.copy(), current[n].offset.copy()
        else:
            c_r = rot.best[0][g, int(kr[g]), j].numpy().astype(np.float64).copy()
            o = rot.best[1][g, int(kr[g]), j].numpy().astype(np.float64)
            if len(o) == 4:
                o = o / np.linalg.norm(o)
                o = o if o[0] >= 0 else -o
        out[n] = ObjectFeatures(c_p.copy(), c_r, o.copy())
    if agent:
        agent.features.update({n: out[n] for n in groups[g]})
    stop = next((r for r in reasons if r != "converged"), "converged")
    p_loss = float(pos.loss[g, int(kp[g])]) if pos is not None else 0.0
    return AdaptResult(out, history, time.perf_counter() - t0, stop == "converged", iters, cfg.restarts,
                       (int(kp[g]), 0 if keep_rot else int(kr[g])), p_loss, base_r if keep_rot else float(lr_best[g]), stop, time.process_time() - cpu0,
                       tuple(groups[g]), tuple(n for grp in groups for n in grp), scores, mode, parts)
