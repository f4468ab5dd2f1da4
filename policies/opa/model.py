"""The OPA graph policy (paper sections III-IV): position and rotation relation networks + aggregator.

Everything here is in normalised units (see `policies.units`). Shapes: B batch (samples, or random
restarts during adaptation), N nodes, d = 2 or 3.

Position network (nodes: objects + goal). Edge input per node i:
    unit direction agent->node (d), size-relative distance |x_i - x_r| / (s_i + s_r) (1),
    goal-relative direction <dir_i, unit(goal - x_r)> (1), with config.pos_memory the pass memory
    srd_i - min(srd_i so far) (1: 0 while the agent nears node i, > 0 once it has passed it; the
    goal's is 0), position preference c_P,i (Fp).
Rotation network (nodes: objects + start + goal). Edge input per node i:
    node orientation after its rotational offset (2-D: [cos, sin] of theta_i + dtheta_i;
    3-D: first two columns of R_i R(q_i), the offset right-multiplied), size-relative distance,
    rotation preference c_R,i (Fr). Start and goal are imaginary objects with identity offset.
Each relation network: MLP f1 -> edge feature, MLP f2 -> attention logit, softmax over nodes;
the aggregator sums the weighted edges and normalises (2-D rotation: one unit vector; 3-D: each
axis normalised, y Gram-Schmidt'ed against x). The rotation edge MLP outputs a positive magnitude
that scales the modified orientation (edges are weighted rotations), so the learned offset, not the
MLP, carries the relative rotation: a free MLP output absorbs a fixed rotation (in 2-D it is linear)
and leaves the offset meaningless.

Learned per-type tables are used in training (position: repel / attract / goal, and with
config.pos_types = 5 strong attract / none, 6 also far attract; rotation: ignore / care / start / goal, with
config.rot_blend also far care, plus one learned care offset shared by care and far care). The goal is the last position node; with config.goal_radius_scale > 0 its radius is
that times the current goal distance (as the reference code). At test time every object gets its
own adaptable (c_P, c_R, offset), initialised by `ignore_features()`:
    c_P = c_none when the table has the learned neutral type (pos_types = 5), else
    c_P = (1 - lambda_p) c_repel + lambda_p c_attract. The paper (sec. V-B) takes lambda_p = 0.5; the
    midpoint of a trained network is not neutral, though (it attracts or repels), so training ends by
    calibrating lambda_p (stored in the checkpoint) to the value whose rollouts pass an object like
    rollouts without it (`policies.opa.ignore_calibration`),
    c_R = (1 - LAMBDA_R) c_ignore + LAMBDA_R c_care with LAMBDA_R = 0 (the learned ignore value),
    offset = identity.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import nn

from policies.geometry import angle_to_vec, gram_schmidt_6d, matrix_to_6d, quat_wxyz_to_matrix, safe_normalize
from policies.opa.node_types import POS_TYPE_COUNTS, POS_TYPES, ROT_TYPES
from policies.units import DEFAULT_AGENT_RADIUS, DEFAULT_GOAL_RADIUS

REPEL, ATTRACT, POS_GOAL, STRONG_ATTRACT, POS_NONE, FAR_ATTRACT = 0, 1, 2, 3, 4, 5
IGNORE, CARE, ROT_START, ROT_GOAL, FAR_CARE = 0, 1, 2, 3, 4
LAMBDA_P = 0.5
LAMBDA_R = 0.0
_MASKED_LOGIT = -1e9  # not -inf: a softmax over a fully masked row must stay finite


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of a policy; stored in every checkpoint and checked on load."""

    dim: int = 3
    pos_feat_dim: int = 1
    rot_feat_dim: int = 1
    hidden: int = 64
    layers: int = 2  # hidden layers per MLP
    agent_radius: float = DEFAULT_AGENT_RADIUS
    goal_radius: float = DEFAULT_GOAL_RADIUS
    srd_clip: float = 10.0  # size-relative distance is clipped here: far is far
    # > 0: the goal node's radius is this times the current distance to the goal (as the reference
    # code), so the goal's size-relative distance stays ~1 however far it is; 0: fixed goal_radius.
    goal_radius_scale: float = 0.0
    pos_types: int = 3  # 3: repel / attract / goal (paper); 5: + strong_attract + none; 6: + far_attract (see POS_TYPES)
    # True: pre-training also blended strong and far attract (data format 4), so every c_P on the
    # segment between the two learned types means a long-range pull to an intermediate shell.
    pos_blend: bool = False
    # True: every position edge also gets its pass memory (srd now - the least srd so far). Not in the
    # paper: without it the position network cannot tell the way out to an object standing beyond the
    # goal from the way back (the same agent-object-goal geometry, opposite expert directions), and
    # passes such objects by (see docs/policy.md, Model).
    pos_memory: bool = False
    # True: the rotation table also has a far care type and pre-training blended care and far care
    # (data format 6), so every c_R on the care - far care segment means a turn that starts that far
    # out and ends once the object is passed (see `synthetic.care_weight`).
    rot_blend: bool = False

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError(f"policy config 'dim' must be 2 or 3, got {self.dim!r}")
        for name in ("pos_feat_dim", "rot_feat_dim", "hidden", "layers"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"policy config '{name}' must be an integer >= 1, got {v!r}")
        for name in ("agent_radius", "goal_radius", "srd_clip"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"policy config '{name}' must be a finite number > 0, got {v!r}")
        v = self.goal_radius_scale
        if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise ValueError(f"policy config 'goal_radius_scale' must be a finite number >= 0 (0: fixed goal_radius), got {v!r}")
        if self.pos_types not in POS_TYPE_COUNTS:
            raise ValueError(f"policy config 'pos_types' must be 3 (paper), 5 (+ strong_attract, none) or "
                             f"6 (+ far_attract), got {self.pos_types!r}")
        if self.pos_blend and self.pos_types < len(POS_TYPES):
            raise ValueError(f"policy config 'pos_blend' needs pos_types {len(POS_TYPES)} (strong and far attract), "
                             f"got pos_types {self.pos_types!r}")

    @property
    def n_pos_types(self) -> int:
        return self.pos_types

    @property
    def n_rot_types(self) -> int:
        return len(ROT_TYPES) if self.rot_blend else ROT_TYPES.index("far_care")

    @property
    def rot_dim(self) -> int:
        """Size of the orientation encoding: 2 ([cos, sin]) or 6 (two matrix columns)."""
        return 2 if self.dim == 2 else 6

    @property
    def offset_dim(self) -> int:
        """Size of a rotational offset parameter: 1 (angle, rad) or 4 (quaternion wxyz)."""
        return 1 if self.dim == 2 else 4

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "PolicyConfig":
        allowed = {f.name for f in fields(PolicyConfig)}
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise ValueError(f"unknown policy config key(s) {unknown}; allowed: {sorted(allowed)}")
        return PolicyConfig(**dict(d))


@dataclass
class ObjectFeatures:
    """One object's adaptable features (numpy, normalised units): c_p (Fp,), c_r (Fr,), offset
    (2-D: (1,) angle in rad; 3-D: (4,) unit quaternion wxyz, right-multiplied onto the object's rotation)."""

    c_p: np.ndarray
    c_r: np.ndarray
    offset: np.ndarray

    def copy(self) -> "ObjectFeatures":
        return ObjectFeatures(self.c_p.copy(), self.c_r.copy(), self.offset.copy())

    def to_dict(self) -> Dict[str, list]:
        return {"c_p": self.c_p.tolist(), "c_r": self.c_r.tolist(), "offset": self.offset.tolist()}


def _mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    mods = []
    d = n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.SiLU()]  # smooth, so adaptation gradients are smooth in c
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


class RelationNetwork(nn.Module):
    """f1 (edge feature) and f2 (attention logit) over the same edge input; softmax over nodes."""

    def __init__(self, n_in: int, n_out: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.edge = _mlp(n_in, n_out, hidden, layers)
        self.attn = _mlp(n_in, 1, hidden, layers)
        # Logits start at exactly 0 (uniform attention) and are scaled by `attn_scale`, which
        # training holds at 0 for a warm-up: otherwise the softmax shuts a node off before its edge
        # has learned anything useful, and no gradient ever reaches that edge again.
        nn.init.zeros_(self.attn[-1].weight)
        nn.init.zeros_(self.attn[-1].bias)
        self.attn_scale = 1.0
        self._fused: Optional[Tuple[tuple, list]] = None  # (weight versions, fused layers): see _fused_layers
        self._weight_list: Optional[List[torch.Tensor]] = None  # see _weights

    def _linear_pairs(self) -> List[Tuple[nn.Linear, nn.Linear]]:
        return [(a, b) for a, b in zip(self.edge, self.attn) if isinstance(a, nn.Linear)]

    def _weights(self) -> List[torch.Tensor]:
        # Listed once (not self.parameters() or a walk of the layers at every call: ~10 us, paid at every
        # step of every rollout). The Parameter objects outlive load_state_dict and .to(), which change
        # their data in place; replacing a layer is not supported after the first call.
        if self._weight_list is None:
            self._weight_list = [t for a, b in self._linear_pairs() for t in (a.weight, a.bias, b.weight, b.bias)]
        return self._weight_list

    def _frozen(self, weights: List[torch.Tensor]) -> bool:
        """No gradient can reach the weights: acting, evaluating, adapting (features only)."""
        return not torch.is_grad_enabled() or not any(w.requires_grad for w in weights)

    def _fused_layers(self, weights: List[torch.Tensor]) -> list:
        """f1 and f2 as one MLP, each layer's weights stacked (block-diagonal past the first): half the
        small matmuls per call, the same function. Rebuilt whenever a weight changes (its version)."""
        key = tuple((w.data_ptr(), w._version) for w in weights)
        if self._fused is None or self._fused[0] != key:
            # plain tensors even when first called under inference_mode: adaptation differentiates through them
            with torch.inference_mode(False), torch.no_grad():
                lins = self._linear_pairs()
                layers = [(torch.cat([lins[0][0].weight, lins[0][1].weight]), torch.cat([lins[0][0].bias, lins[0][1].bias]))]
                layers += [(torch.block_diag(a.weight, b.weight), torch.cat([a.bias, b.bias])) for a, b in lins[1:]]
            self._fused = (key, layers)
        return self._fused[1]

    def edges(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Per edge, on its own: the edge feature (..., N, n_out) and the (scaled) attention logit (..., N).
        Each edge's output depends on its input alone, so edges that do not change can be computed once."""
        weights = self._weights()
        if self._frozen(weights):
            layers = self._fused_layers(weights)
            h = x
            for w, b in layers[:-1]:
                h = nn.functional.silu(nn.functional.linear(h, w, b))
            out = nn.functional.linear(h, *layers[-1])
            e, logit = out[..., :-1], out[..., -1]
        else:
            e, logit = self.edge(x), self.attn(x).squeeze(-1)
        if self.attn_scale != 1.0:
            logit = logit * self.attn_scale
        return e, logit

    @staticmethod
    def attention(logit: torch.Tensor, mask: Optional[torch.Tensor]) -> torch.Tensor:
        """Softmax of the logits over the nodes (masked nodes get none)."""
        if mask is not None:
            logit = logit.masked_fill(~mask, _MASKED_LOGIT)
        return torch.softmax(logit, dim=-1)

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        e, logit = self.edges(x)
        return e, self.attention(logit, mask)


def _typed_rows(table: torch.Tensor, types: torch.Tensor, mix_types: Optional[torch.Tensor],
                mix: Optional[torch.Tensor]) -> torch.Tensor:
    """Rows of a type table; with mix_types / mix, (1 - mix) * table[types] + mix * table[mix_types]."""
    if mix_types is None:
        return table[types]
    w = mix.to(table.dtype).unsqueeze(-1)
    return (1 - w) * table[types] + w * table[mix_types]


class OPAPolicy(nn.Module):
    """The graph policy. See the module docstring for the edge inputs and aggregation."""

    def __init__(self, config: PolicyConfig, seed: int = 0) -> None:
        super().__init__()
        self.config = config
        c = config
        gen = torch.Generator().manual_seed(seed)
        with torch.random.fork_rng(devices=[]):  # seeded MLP initialisation without touching the caller's RNG
            torch.manual_seed(seed)
            self.pos_net = RelationNetwork(c.dim + 2 + int(c.pos_memory) + c.pos_feat_dim, c.dim, c.hidden, c.layers)
            self.rot_net = RelationNetwork(c.rot_dim + 1 + c.rot_feat_dim, 1, c.hidden, c.layers)
        self.pos_table = nn.Parameter(0.1 * torch.randn(c.n_pos_types, c.pos_feat_dim, generator=gen))
        self.rot_table = nn.Parameter(0.1 * torch.randn(c.n_rot_types, c.rot_feat_dim, generator=gen))
        # Starts at identity: the offset is then pulled straight toward the true one (no 180-deg saddle).
        self.care_offset = nn.Parameter(torch.tensor([0.0] if c.dim == 2 else [1.0, 0.0, 0.0, 0.0]))
        # Where "ignore" sits between repel (0) and attract (1); calibrated after training (see
        # `policies.opa.ignore_calibration`), 0.5 (the paper's midpoint) until then.
        self.register_buffer("lambda_p", torch.tensor(LAMBDA_P))
        self.register_buffer("identity_offset", torch.tensor([0.0] if c.dim == 2 else [1.0, 0.0, 0.0, 0.0]))

    # --- geometry -------------------------------------------------------------------------------
    def size_relative_distance(self, agent: torch.Tensor, nodes_p: torch.Tensor, nodes_r: torch.Tensor):
        """(offsets to the nodes (..., N, d), distances (..., N), size-relative distances (..., N), clipped)."""
        rel = nodes_p - agent.unsqueeze(-2)
        dist = torch.sqrt((rel * rel).sum(-1) + 1e-12)
        srd = (dist / (nodes_r + self.config.agent_radius)).clamp(max=self.config.srd_clip)
        return rel, dist, srd

    def modified_orientation(self, nodes_rot: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Node orientation with its offset applied, encoded (B, N, rot_dim).
        2-D: nodes_rot (B, N) angles, offsets (B, N, 1). 3-D: nodes_rot (B, N, 3, 3), offsets (B, N, 4)."""
        if self.config.dim == 2:
            return angle_to_vec(nodes_rot + offsets[..., 0])
        return matrix_to_6d(nodes_rot @ quat_wxyz_to_matrix(offsets))

    # --- the two networks -----------------------------------------------------------------------
    def _pos_srd(self, agent, nodes_p, nodes_r, goal):
        """Offsets, distances and size-relative distances to the position nodes (the goal LAST, its
        radius scaled with the goal distance when `goal_radius_scale` > 0), and the unit direction to
        the goal (..., 1, d) for the edge input (from the same difference: each small op costs µs)."""
        to_goal = goal - agent
        sq = (to_goal * to_goal).sum(-1, keepdim=True)
        if self.config.goal_radius_scale > 0:
            nodes_r = torch.cat([nodes_r[..., :-1], self.config.goal_radius_scale * torch.sqrt(sq + 1e-12)], dim=-1)
        rel, dist, srd = self.size_relative_distance(agent, nodes_p, nodes_r)
        return rel, dist, srd, safe_normalize(to_goal, sq=sq).unsqueeze(-2)

    @staticmethod
    def _passed(srd, least_srd):
        """(pass memory, least srd so far including this state) from the state's srd (goal LAST: its 0)."""
        least = srd if least_srd is None else torch.minimum(least_srd, srd)
        passed = srd - least
        return torch.cat([passed[..., :-1], torch.zeros_like(passed[..., -1:])], dim=-1), least

    def pass_memory(self, agent, nodes_p, nodes_r, goal, least_srd=None):
        """One step of the pass memory: (passed (B, N), least srd so far including this state (B, N)).

        least_srd: the least size-relative distance to each position node before this state (None: a
        rollout's first state). passed = srd - least srd is 0 while the agent nears a node, > 0 once it
        has passed it; the goal's is 0 (the goal is where the motion ends, not an object to pass)."""
        return self._passed(self._pos_srd(agent, nodes_p, nodes_r, goal)[2], least_srd)

    def position_action(self, agent, nodes_p, nodes_r, c_p, goal, mask=None, passed=None):
        """Unit translation direction (B, d) and attention (B, N).

        agent (B, d); nodes_p (B, N, d); nodes_r (B, N) radii; c_p (B, N, Fp); goal (B, d); mask (B, N) bool;
        passed (B, N): the pass memory (`pass_memory`), used with config.pos_memory (None: nothing passed yet).
        The goal is the LAST node; with `goal_radius_scale` > 0 its radius is scaled with the goal distance."""
        return self._position(*self._pos_srd(agent, nodes_p, nodes_r, goal), c_p, mask, passed)

    def position_step(self, agent, nodes_p, nodes_r, c_p, goal, least_srd=None, mask=None):
        """A rollout's step: `position_action` with the pass memory carried along, from one distance
        computation. least_srd: as in `pass_memory` (None: the first state). Returns (direction (B, d),
        attention (B, N), least srd so far including this state (B, N))."""
        rel, dist, srd, to_goal = self._pos_srd(agent, nodes_p, nodes_r, goal)
        passed, least = self._passed(srd, least_srd)
        v, a = self._position(rel, dist, srd, to_goal, c_p, mask, passed)
        return v, a, least

    def _position(self, rel, dist, srd, to_goal, c_p, mask, passed):
        direction = rel / (dist.unsqueeze(-1) + 1e-9)
        goal_rel = (direction * to_goal).sum(-1)
        scalars = [srd, goal_rel]  # one stack, not an unsqueeze each
        if self.config.pos_memory:
            scalars.append(torch.zeros_like(srd) if passed is None else passed.to(srd.dtype).clamp(0.0, self.config.srd_clip))
        x = torch.cat([direction, torch.stack(scalars, dim=-1), c_p], dim=-1)
        e, a = self.pos_net(x, mask)
        v = (a.unsqueeze(-1) * e).sum(-2)
        return safe_normalize(v), a

    def rotation_action(self, agent, nodes_p, nodes_r, nodes_rot, offsets, c_r, mask=None):
        """Desired orientation at the next step, encoded (B, rot_dim), and attention (B, N)."""
        _, _, srd = self.size_relative_distance(agent, nodes_p, nodes_r)
        mod = self.modified_orientation(nodes_rot, offsets)
        return self.rotation_combine(mod, *self.rotation_edges(srd, mod, c_r), mask)

    def rotation_edges(self, srd: torch.Tensor, mod: torch.Tensor, c_r: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The rotation network on each node alone: (gain (..., N, 1), attention logit (..., N)) from
        the node's size-relative distance (..., N), offset orientation (`modified_orientation`) and c_R."""
        return self.rot_net.edges(torch.cat([mod, srd.unsqueeze(-1), c_r], dim=-1))

    def rotation_combine(self, mod: torch.Tensor, gain: torch.Tensor, logit: torch.Tensor, mask=None):
        """`rotation_edges`' outputs of every node -> (desired orientation (..., rot_dim), attention (..., N))."""
        a = self.rot_net.attention(logit, mask)
        # The edge is the node's (offset) orientation times a positive learned magnitude: edges are
        # weighted rotations, so only the offset can rotate (an MLP could absorb a fixed rotation,
        # which in 2-D is linear, and the learned offset would then mean nothing).
        e = nn.functional.softplus(gain + 1.0) * mod
        w = (a.unsqueeze(-1) * e).sum(-2)
        return (safe_normalize(w) if self.config.dim == 2 else gram_schmidt_6d(w)), a

    # --- per-type features (training) -----------------------------------------------------------
    def typed_pos_features(self, types: torch.Tensor, mix_types: Optional[torch.Tensor] = None,
                           mix: Optional[torch.Tensor] = None) -> torch.Tensor:
        """c_P of position node types; with mix_types / mix, (1 - mix) * c(types) + mix * c(mix_types)."""
        return _typed_rows(self.pos_table, types, mix_types, mix)

    def typed_rot_features(self, types: torch.Tensor, mix_types: Optional[torch.Tensor] = None,
                           mix: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """(c_R, offsets) for rotation node types: only care and far care nodes get the learned offset;
        with mix_types / mix, c_R = (1 - mix) * c(types) + mix * c(mix_types)."""
        care = ((types == CARE) | (types == FAR_CARE)).unsqueeze(-1)
        off = torch.where(care, self.care_offset.expand(types.shape + (-1,)), self.identity_offset.expand(types.shape + (-1,)))
        return _typed_rows(self.rot_table, types, mix_types, mix), off

    # --- test-time features ---------------------------------------------------------------------
    def ignore_features(self) -> ObjectFeatures:
        """Initial features of a new object ("ignore"; see the module docstring)."""
        with torch.no_grad():
            t = self.pos_table.detach()
            lam = float(self.lambda_p)
            # a learned neutral type if the data had one; else the calibrated repel-attract mix
            c_p = t[POS_NONE] if self.config.pos_types > POS_NONE else (1 - lam) * t[REPEL] + lam * t[ATTRACT]
            r = self.rot_table.detach()
            c_r = (1 - LAMBDA_R) * r[IGNORE] + LAMBDA_R * r[CARE]
        return ObjectFeatures(c_p.numpy().astype(np.float64), c_r.numpy().astype(np.float64),
                              self.identity_offset.numpy().astype(np.float64))

    def typed_features(self, pos_type: str, rot_type: str) -> ObjectFeatures:
        """The learned training-table features of a type pair, e.g. ("attract", "care")."""
        allowed, rot_allowed = self.object_pos_types(), self.object_rot_types()
        if pos_type not in allowed or rot_type not in rot_allowed:
            raise ValueError(f"typed_features: pos_type must be one of {allowed} and rot_type one of "
                             f"{rot_allowed}, got {pos_type!r}, {rot_type!r}")
        with torch.no_grad():
            c_p = self.pos_table[POS_TYPES.index(pos_type)].numpy().astype(np.float64)
            c_r = self.rot_table[ROT_TYPES.index(rot_type)].numpy().astype(np.float64)
            off = (self.identity_offset if rot_type == "ignore" else self.care_offset).detach().numpy().astype(np.float64)
        if self.config.dim == 3:
            off = off / np.linalg.norm(off)
        return ObjectFeatures(c_p.copy(), c_r.copy(), off.copy())

    def object_pos_types(self) -> Tuple[str, ...]:
        """The position types an object can have in training (all but the goal)."""
        return tuple(t for t in POS_TYPES[: self.config.n_pos_types] if t != "goal")

    def object_rot_types(self) -> Tuple[str, ...]:
        """The rotation types an object can have in training (all but start and goal)."""
        return tuple(t for t in ROT_TYPES[: self.config.n_rot_types] if t not in ("start", "goal"))

    def trained_pos_segments(self) -> np.ndarray:
        """(S, 2, Fp) segments of c_P that pre-training gave a meaning to: each object type's learned
        c_P (a segment of length 0) and, with config.pos_blend, the strong - far attract segment."""
        with torch.no_grad():
            t = self.pos_table.detach().numpy().astype(np.float64)
        segs = [(t[POS_TYPES.index(k)], t[POS_TYPES.index(k)]) for k in self.object_pos_types()]
        if self.config.pos_blend:
            segs.append((t[POS_TYPES.index("strong_attract")], t[POS_TYPES.index("far_attract")]))
        return np.array(segs)

    def feature_bounds(self) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
        """Box of the learned object types: c_P over the object position types, c_R over ignore / care
        (/ far care)."""
        with torch.no_grad():
            p = self.pos_table[[POS_TYPES.index(t) for t in self.object_pos_types()]].numpy().astype(np.float64)
            r = self.rot_table[[ROT_TYPES.index(t) for t in self.object_rot_types()]].numpy().astype(np.float64)
        return {"c_p": (p.min(0), p.max(0)), "c_r": (r.min(0), r.max(0))}

    def learned_care_offset(self) -> np.ndarray:
        """The training-table care offset: angle (rad) in 2-D, unit quaternion wxyz in 3-D."""
        off = self.care_offset.detach().numpy().astype(np.float64)
        if self.config.dim == 3:
            off = off / np.linalg.norm(off)
            off = off if off[0] >= 0 else -off
        return off
