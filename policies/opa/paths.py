"""Default locations of the policy's generated files (cheap to import: the CLI shows them in --help)."""
from __future__ import annotations

from pathlib import Path


def default_data_dir(dim: int, kind: str) -> Path:
    """Synthetic data set directory; runs/ is git-ignored: data are regenerated, not committed."""
    return Path("runs") / "synthetic" / f"{dim}d_{kind}"


def default_checkpoint(dim: int) -> Path:
    """Where `opa train` writes by default: never over the shipped, checksummed checkpoints/ files.
    To ship a retrained policy: `--out checkpoints/opa_3d.pt`, then `opa checkpoints register`."""
    return Path("runs") / "train" / f"opa_{dim}d.pt"
