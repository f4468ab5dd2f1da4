"""`--checkpoint` values: a file path, or a registry name resolved through `checkpoints.path(name)`."""
from __future__ import annotations

import sys
from pathlib import Path

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


def resolve_checkpoint(name_or_path: str) -> Path:
    """A local checkpoint file for `name_or_path` (an existing file wins over a registry name)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == ".pt" or "/" in name_or_path:
        raise FileNotFoundError(f"--checkpoint: file {name_or_path} not found")
    try:
        import checkpoints

        return Path(checkpoints.path(name_or_path))
    except (ImportError, AttributeError, ValueError) as exc:
        # Not (yet) in the manifest: a file shipped under that name is still usable, unverified.
        shipped = SHIPPED_DIR / f"{name_or_path}.pt"
        if shipped.is_file():
            print(f"opa: note: checkpoint {name_or_path!r} is not in the registry ({exc}); using {shipped} unverified",
                  file=sys.stderr)
            return shipped
        raise ValueError(f"--checkpoint {name_or_path!r} is neither a file nor a known checkpoint name ({exc})") from None


def load_checkpoint(name_or_path: str):
    from policies.checkpoint_io import load_policy

    return load_policy(resolve_checkpoint(name_or_path))
