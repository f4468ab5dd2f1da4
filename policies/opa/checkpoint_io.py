"""Checkpoint files of the OPA policy: ``save_policy`` / ``load_policy``.

File layout (``torch.save`` of a dict, loaded with ``weights_only=True``)::

    {"format": 1, "kind": "opa_policy",
     "policy_config": PolicyConfig.to_dict(),   # architecture, checked against the weights on load
     "config": {...},                            # how it was made (training config, data seeds)
     "metrics": {...},                           # final losses, wall times, per-epoch history
     "state_dict": {...},                        # model weights (float32)
     "train_state": {...} | absent}              # optimizer + phase/epoch, for `opa train --resume`
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Union

import torch

from policies.opa.model import OPAPolicy, PolicyConfig

CHECKPOINT_FORMAT = 1
_ARCH_FIELDS = ("dim", "pos_feat_dim", "rot_feat_dim", "hidden", "layers")


def architecture_from_state(state: Dict[str, torch.Tensor]) -> Dict[str, int]:
    """The architecture fields that the weights themselves imply."""
    try:
        pos_table, rot_table, off = state["pos_table"], state["rot_table"], state["care_offset"]
        first = state["pos_net.edge.0.weight"]
    except KeyError as exc:
        raise ValueError(f"checkpoint weights lack tensor {exc.args[0]!r}; not an OPA policy checkpoint") from None
    n_linear = sum(1 for k in state if k.startswith("pos_net.edge.") and k.endswith(".weight"))
    return {"dim": 2 if off.numel() == 1 else 3, "pos_feat_dim": int(pos_table.shape[1]),
            "rot_feat_dim": int(rot_table.shape[1]), "hidden": int(first.shape[0]), "layers": n_linear - 1}


def check_config_matches(policy_config: Dict[str, Any], state: Dict[str, torch.Tensor], source: str) -> None:
    """ValueError naming the first field where the config and the weights disagree."""
    implied = architecture_from_state(state)
    for name in _ARCH_FIELDS:
        if policy_config.get(name) != implied[name]:
            raise ValueError(f"{source}: config field '{name}' is {policy_config.get(name)!r} but the weights "
                             f"are for {name}={implied[name]!r}")


def save_policy(policy: OPAPolicy, path: Union[str, Path], config: Dict[str, Any], metrics: Dict[str, Any],
                train_state: Optional[Dict[str, Any]] = None) -> Path:
    """Write `policy` with how it was made (`config`) and what it reached (`metrics`).

    Fields of `config` that name architecture parameters (dim, feature sizes, ...) must agree
    with the policy, otherwise ValueError names the field and both values."""
    for name in _ARCH_FIELDS:
        if name in config and config[name] != getattr(policy.config, name):
            raise ValueError(f"save_policy: config field '{name}' is {config[name]!r} but the policy has "
                             f"{name}={getattr(policy.config, name)!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": CHECKPOINT_FORMAT, "kind": "opa_policy", "policy_config": policy.config.to_dict(),
            "config": dict(config), "metrics": dict(metrics),
            "state_dict": {k: v.detach().clone().float() for k, v in policy.state_dict().items()}}
    if train_state is not None:
        blob["train_state"] = train_state
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)  # never leave a half-written checkpoint behind
    return path


def read_checkpoint(path: Union[str, Path]) -> Dict[str, Any]:
    """The raw checkpoint dict, after format checks (no policy built)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: say which one
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("kind") != "opa_policy":
        raise ValueError(f"{path}: not an OPA policy checkpoint (field 'kind' must be 'opa_policy')")
    if blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: field 'format' is {blob.get('format')!r}; this code reads format {CHECKPOINT_FORMAT}")
    for key in ("policy_config", "state_dict", "config", "metrics"):
        if key not in blob:
            raise ValueError(f"{path}: checkpoint is missing field '{key}'")
    return blob


def load_policy(path: Union[str, Path]) -> OPAPolicy:
    """The policy stored in `path`, in eval mode. A config that does not match the weights -> ValueError."""
    blob = read_checkpoint(path)
    check_config_matches(blob["policy_config"], blob["state_dict"], str(path))
    policy = OPAPolicy(PolicyConfig.from_dict(blob["policy_config"]))
    try:
        policy.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:  # same sizes, other layout: e.g. a file from an older architecture
        raise ValueError(f"{path}: weights do not fit this code's OPAPolicy ({str(exc).splitlines()[-1].strip()})") from None
    policy.eval()
    policy.checkpoint_info = {"path": str(path), "config": blob["config"], "metrics": blob["metrics"]}
    return policy
