"""Training configuration (no torch import, so the CLI can show its defaults cheaply)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Dict, Mapping

from policies.opa.paths import default_data_dir


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a trained checkpoint (with the data it names)."""

    dim: int = 3
    pos_data: str = ""  # "" -> runs/synthetic/{dim}d_pos
    rot_data: str = ""
    pos_epochs: int = 24  # on the 12 000 default scenes (docs/policy.md, Training)
    rot_epochs: int = 12
    batch_size: int = 128
    lr: float = 2e-3
    seed: int = 0
    hidden: int = 64
    layers: int = 2
    pos_feat_dim: int = 1
    rot_feat_dim: int = 1
    changing_fraction: float = 0.5
    # epochs with uniform attention at the start of each phase (see RelationNetwork). With 1, the
    # position attention collapsed onto the goal near small objects (attention 0.01-0.15: repel,
    # attract and none passed alike) in all 8 draws on the blended data (seeds and variants) and in
    # 1 of 2 on format-3 data; with 3 in 1 of 3 draws, with 4 in none of 3 (attention >= 0.95)
    attn_warmup_epochs: int = 4
    pos_types: int = 6  # learn the data's strong-attract, none and far-attract position types (format 3+; 3: the paper's)
    goal_radius_scale: float = 1.0  # goal node radius = this x the goal distance, as the reference code
    pos_blend: bool = True  # the data blend strong and far attract (format 4): see PolicyConfig.pos_blend
    pos_memory: bool = True  # position edges get the pass memory (format 5 data): see PolicyConfig.pos_memory
    rot_blend: bool = True  # rotation far care and care - far care blends (format 6 data): see PolicyConfig.rot_blend

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError(f"train config 'dim' must be 2 or 3, got {self.dim!r}")
        for name in ("pos_epochs", "rot_epochs"):
            if getattr(self, name) < 0:
                raise ValueError(f"train config '{name}' must be >= 0, got {getattr(self, name)!r}")
        if self.batch_size < 2:
            raise ValueError(f"train config 'batch_size' must be >= 2, got {self.batch_size!r}")
        if not 0.0 <= self.changing_fraction <= 1.0:
            raise ValueError(f"train config 'changing_fraction' must be in [0, 1], got {self.changing_fraction!r}")

    def data_dir(self, kind: str) -> Path:
        given = self.pos_data if kind == "pos" else self.rot_data
        return Path(given) if given else default_data_dir(self.dim, kind)

    def policy_config(self):
        from policies.opa.model import PolicyConfig

        return PolicyConfig(dim=self.dim, pos_feat_dim=self.pos_feat_dim, rot_feat_dim=self.rot_feat_dim,
                            hidden=self.hidden, layers=self.layers, pos_types=self.pos_types,
                            goal_radius_scale=self.goal_radius_scale, pos_blend=self.pos_blend,
                            pos_memory=self.pos_memory, rot_blend=self.rot_blend)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "TrainConfig":
        allowed = {f.name for f in fields(TrainConfig)}
        return TrainConfig(**{k: v for k, v in d.items() if k in allowed})
