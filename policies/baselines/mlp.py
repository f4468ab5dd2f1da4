"""Small MLPs shared by the learned-reward baselines (FERL, Unified)."""
from __future__ import annotations

import torch
from torch import nn


def mlp(in_dim: int, hidden: int = 64, depth: int = 2) -> nn.Module:
    """in_dim -> hidden (x depth, tanh: smooth, so the trajectory optimiser gets useful gradients) -> 1."""
    layers, d = [], in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.Tanh()]
        d = hidden
    layers.append(nn.Linear(d, 1))
    return nn.Sequential(*layers).double()


class Standardiser(nn.Module):
    """Fixed input standardisation from the training states (constant dimensions pass unchanged)."""

    def __init__(self, states: torch.Tensor) -> None:
        super().__init__()
        std = states.std(0)
        self.register_buffer("mean", states.mean(0))
        self.register_buffer("scale", torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.scale
