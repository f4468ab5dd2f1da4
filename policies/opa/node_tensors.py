"""Assemble the two networks' node tensors: objects (with per-object features) + goal / start + goal.

Position nodes are [objects..., goal]; rotation nodes are [objects..., start, goal]. The goal and
start nodes use the learned table features of their types and the identity offset (frozen).
All tensors carry a leading batch dimension B (1 for acting, the restarts during adaptation).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import torch

from policies.opa.model import POS_GOAL, ROT_GOAL, ROT_START, OPAPolicy
from policies.opa.encoding import SceneTensors


@dataclass
class NodeTensors:
    pos_p: torch.Tensor  # (B, N+1, d)
    pos_r: torch.Tensor  # (B, N+1)
    rot_p: torch.Tensor  # (B, N+2, d)
    rot_r: torch.Tensor  # (B, N+2)
    rot_R: torch.Tensor  # (B, N+2) angles or (B, N+2, 3, 3)
    goal: torch.Tensor  # (B, d)


def node_tensors(policy: OPAPolicy, scene: SceneTensors, start_p: torch.Tensor, start_R: torch.Tensor,
                 goal_p: torch.Tensor, goal_R: torch.Tensor, batch: int) -> NodeTensors:
    """Geometry of all nodes, repeated over the batch. start_p/goal_p (d,); start_R/goal_R angle () or (3, 3)."""
    g = policy.config.goal_radius
    gr = torch.tensor([g], dtype=torch.float32)
    pos_p = torch.cat([scene.positions, goal_p[None]], 0)
    pos_r = torch.cat([scene.radii, gr], 0)
    rot_p = torch.cat([scene.positions, start_p[None], goal_p[None]], 0)
    rot_r = torch.cat([scene.radii, gr, gr], 0)
    rot_R = torch.cat([scene.rotations, start_R[None], goal_R[None]], 0)

    def rep(t: torch.Tensor) -> torch.Tensor:
        return t.unsqueeze(0).expand((batch,) + t.shape)

    return NodeTensors(rep(pos_p), rep(pos_r), rep(rot_p), rep(rot_r), rep(rot_R), rep(goal_p))


def node_features(policy: OPAPolicy, c_p: torch.Tensor, c_r: torch.Tensor, off: torch.Tensor
                  ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Objects' features (B, N, .) + the frozen goal / start+goal features -> full node features."""
    B = c_p.shape[0]
    with torch.no_grad():
        goal_p = policy.pos_table[POS_GOAL].detach()
        sg_r = policy.rot_table[[ROT_START, ROT_GOAL]].detach()
        ident = policy.identity_offset
    full_p = torch.cat([c_p, goal_p.expand(B, 1, -1)], 1)
    full_r = torch.cat([c_r, sg_r.expand(B, 2, -1)], 1)
    full_o = torch.cat([off, ident.expand(B, 2, -1)], 1)
    return full_p, full_r, full_o
