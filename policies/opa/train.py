"""Two-phase training (paper sec. V-A): position network on elastic-band data, then rotation network.

Adam; position loss 1 - <v, v*>, rotation loss 2 - <x,x*> - <y,y*> (2-D: 1 - <w,w*>). Rotation
batches are balanced: half of every batch is drawn from steps under a care object's influence
(`changing`), half from the others, so the rare care steps are not drowned. Train/test loss is
logged per epoch; training ends by calibrating where "ignore" sits between repel and attract
(`policies.opa.ignore_calibration`). The checkpoint (with optimizer state) is written after every epoch, so
`resume` continues exactly where a run stopped. Shuffles are seeded per (seed, phase, epoch).
"""
from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Union

import numpy as np
import torch

from policies.opa.ignore_calibration import calibrate_ignore
from policies.opa.checkpoint_io import read_checkpoint, save_policy
from policies.opa.data import load
from policies.geometry import rotation_loss, translation_loss
from policies.opa.model import OPAPolicy
from policies.opa.train_config import TrainConfig

PHASES = ("pos", "rot")


def _tensors(arrays: Dict[str, np.ndarray]) -> Dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v) for k, v in arrays.items() if isinstance(v, np.ndarray)}


def position_loss(policy: OPAPolicy, b: Dict[str, torch.Tensor]) -> torch.Tensor:
    c_p = policy.typed_pos_features(b["node_type"], b.get("node_mix_type"), b.get("node_mix"))
    v, _ = policy.position_action(b["agent"], b["nodes_p"], b["nodes_r"], c_p, b["goal"], passed=b.get("node_passed"))
    return translation_loss(v, b["label"]).mean()


def orientation_loss(policy: OPAPolicy, b: Dict[str, torch.Tensor]) -> torch.Tensor:
    c_r, off = policy.typed_rot_features(b["node_type"], b.get("node_mix_type"), b.get("node_mix"))
    w, _ = policy.rotation_action(b["agent"], b["nodes_p"], b["nodes_r"], b["nodes_rot"], off, c_r)
    return rotation_loss(w, b["label"]).mean()


def _batches(data: Dict[str, torch.Tensor], kind: str, cfg: TrainConfig, gen: torch.Generator):
    n = len(data["agent"])
    if kind == "rot" and cfg.changing_fraction > 0:
        ch = torch.nonzero(data["changing"]).squeeze(1)
        st = torch.nonzero(~data["changing"]).squeeze(1)
        n_ch = int(round(cfg.batch_size * cfg.changing_fraction))
        if len(ch) and len(st):
            for _ in range(n // cfg.batch_size):
                idx = torch.cat([ch[torch.randint(len(ch), (n_ch,), generator=gen)],
                                 st[torch.randint(len(st), (cfg.batch_size - n_ch,), generator=gen)]])
                yield {k: v[idx] for k, v in data.items()}
            return
    perm = torch.randperm(n, generator=gen)
    for i in range(0, n - cfg.batch_size + 1, cfg.batch_size):
        idx = perm[i:i + cfg.batch_size]
        yield {k: v[idx] for k, v in data.items()}


@torch.no_grad()
def evaluate(policy: OPAPolicy, data: Dict[str, torch.Tensor], kind: str, chunk: int = 8192) -> float:
    fn = position_loss if kind == "pos" else orientation_loss
    n = len(data["agent"])
    total = 0.0
    for i in range(0, n, chunk):
        b = {k: v[i:i + chunk] for k, v in data.items()}
        total += float(fn(policy, b)) * len(b["agent"])
    return total / max(n, 1)


def _phase_params(policy: OPAPolicy, kind: str) -> List[torch.nn.Parameter]:
    if kind == "pos":
        return list(policy.pos_net.parameters()) + [policy.pos_table]
    return list(policy.rot_net.parameters()) + [policy.rot_table, policy.care_offset]


def _resume_state(cfg: TrainConfig, policy: OPAPolicy, resume: Optional[Union[str, Path]]) -> Dict[str, Any]:
    """Where training stands: fresh, or the `resume` checkpoint's weights (loaded into `policy`) and train state."""
    state = {"phase": 0, "epoch": 0, "history": {"pos": [], "rot": []}, "elapsed_s": 0.0, "opt": None}
    if resume is not None:
        blob = read_checkpoint(resume)
        old = TrainConfig.from_dict(blob["config"].get("train", {}))
        if old.policy_config() != cfg.policy_config():
            raise ValueError(f"--resume {resume}: its architecture {old.policy_config()} differs from {cfg.policy_config()}")
        policy.load_state_dict(blob["state_dict"])
        ts = blob.get("train_state") or {}
        state.update({k: ts[k] for k in ("phase", "epoch", "history", "elapsed_s", "opt") if k in ts})
    return state


def _load_data(cfg: TrainConfig):
    """Per phase (train, test) tensors, checked against the config; and each train set's meta.json."""
    data, data_meta = {}, {}
    for kind in PHASES:
        d = cfg.data_dir(kind)
        tr, te = load(d, "train"), load(d, "test")
        if tr["meta"]["dim"] != cfg.dim or tr["meta"]["kind"] != kind:
            raise ValueError(f"{d}/meta.json: data set is dim={tr['meta']['dim']} kind={tr['meta']['kind']!r}, "
                             f"expected dim={cfg.dim} kind={kind!r}")
        data_meta[kind] = tr.pop("meta")
        te.pop("meta")
        pc = cfg.policy_config()
        n_types = pc.n_pos_types if kind == "pos" else pc.n_rot_types
        top = max(int(tr[k].max()) for k in ("node_type", "node_mix_type") if k in tr)
        if top >= n_types:
            name = "pos_types" if kind == "pos" else "rot_blend"
            raise ValueError(f"{d}: data hold node type {top} but the policy has {n_types} "
                             f"{kind} types ({name}={getattr(cfg, name)}); regenerate the data or set {name}")
        data[kind] = (_tensors(tr), _tensors(te))
    return data, data_meta


def _phase_optimizer(policy: OPAPolicy, cfg: TrainConfig, kind: str, phase_i: int, start_epoch: int, epochs: int,
                     state: Dict[str, Any]):
    """Adam + cosine schedule for a phase, restored from the saved state if this phase was
    interrupted at `start_epoch`, else with the schedule fast-forwarded to it."""
    opt = torch.optim.Adam(_phase_params(policy, kind), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    if state["opt"] is not None and phase_i == int(state["phase"]) and start_epoch == int(state["epoch"]):
        opt.load_state_dict(state["opt"]["opt"])
        sched.load_state_dict(state["opt"]["sched"])
    else:
        with warnings.catch_warnings():  # fast-forwarding the schedule before any optimizer step is intended
            warnings.simplefilter("ignore", UserWarning)
            for _ in range(start_epoch):
                sched.step()
    return opt, sched


def _train_epoch(policy: OPAPolicy, cfg: TrainConfig, kind: str, phase_i: int, epoch: int, opt, sched,
                 train_d: Dict[str, torch.Tensor], test_d: Dict[str, torch.Tensor]) -> Dict[str, float]:
    """One epoch of one phase; returns its history record."""
    gen = torch.Generator().manual_seed(cfg.seed * 100_003 + phase_i * 1009 + epoch)
    policy.train()
    net = policy.pos_net if kind == "pos" else policy.rot_net
    net.attn_scale = 0.0 if epoch < cfg.attn_warmup_epochs else 1.0
    losses = []
    for b in _batches(train_d, kind, cfg, gen):
        loss = (position_loss if kind == "pos" else orientation_loss)(policy, b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    sched.step()
    net.attn_scale = 1.0
    policy.eval()
    return {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "test_loss": evaluate(policy, test_d, kind)}


def train(cfg: TrainConfig, out: Union[str, Path], resume: Optional[Union[str, Path]] = None,
          progress: bool = True, log: Callable[[str], None] = print) -> Dict[str, Any]:
    """Train (or resume) and write the checkpoint `out` after every epoch; returns the metrics."""
    from tqdm import tqdm

    torch.set_num_threads(1)  # the machine's cores are shared: one thread, and it is not slower for MLPs this small
    out = Path(out)
    policy = OPAPolicy(cfg.policy_config(), seed=cfg.seed)
    state = _resume_state(cfg, policy, resume)
    data, data_meta = _load_data(cfg)
    t0 = time.perf_counter() - float(state["elapsed_s"])
    epochs = {"pos": cfg.pos_epochs, "rot": cfg.rot_epochs}
    for phase_i, kind in enumerate(PHASES):
        # Where to (re)start: the epochs already in the history count as done, so a resumed run with
        # more epochs continues the phase it stopped in (or a finished one), with the saved
        # optimizer state if that phase was interrupted mid-way.
        start_epoch = len(state["history"][kind])
        if start_epoch >= epochs[kind]:
            continue
        opt, sched = _phase_optimizer(policy, cfg, kind, phase_i, start_epoch, epochs[kind], state)
        bar = tqdm(range(start_epoch, epochs[kind]), desc=f"train {cfg.dim}d {kind}", disable=not progress,
                   initial=start_epoch, total=epochs[kind])
        for epoch in bar:
            rec = _train_epoch(policy, cfg, kind, phase_i, epoch, opt, sched, *data[kind])
            state["history"][kind].append(rec)
            bar.set_postfix(train=f"{rec['train_loss']:.4f}", test=f"{rec['test_loss']:.4f}")
            if not progress:
                log(f"{cfg.dim}d {kind} epoch {epoch + 1}/{epochs[kind]}: train {rec['train_loss']:.4f} test {rec['test_loss']:.4f}")
            last = epoch + 1 == epochs[kind]
            ts = {"phase": phase_i + 1 if last else phase_i, "epoch": 0 if last else epoch + 1,
                  "history": state["history"], "elapsed_s": time.perf_counter() - t0,
                  "opt": None if last else {"opt": opt.state_dict(), "sched": sched.state_dict()}}
            save_policy(policy, out, _config(cfg, data_meta), _metrics(policy, state["history"], time.perf_counter() - t0),
                        train_state=ts)
        bar.close()
        state["opt"] = None
    calib = calibrate_ignore(policy, seed=cfg.seed)
    metrics = _metrics(policy, state["history"], time.perf_counter() - t0)
    metrics["ignore_calibration"] = calib
    log(f"{cfg.dim}d ignore calibration: lambda_p = {calib['lambda_p']:.3f} (mean |deviation| / reach "
        f"{calib['deviation']:.3f}; {calib['deviation_at_midpoint']:.3f} at the paper's midpoint)")
    save_policy(policy, out, _config(cfg, data_meta), metrics, train_state={
        "phase": len(PHASES), "epoch": 0, "history": state["history"], "elapsed_s": metrics["train_wall_time_s"], "opt": None})
    return metrics


def _config(cfg: TrainConfig, data_meta: Dict[str, Dict]) -> Dict[str, Any]:
    arch = cfg.policy_config().to_dict()
    return {**{k: arch[k] for k in ("dim", "pos_feat_dim", "rot_feat_dim", "hidden", "layers")},
            "train": cfg.to_dict(),
            "data": {k: {f: m[f] for f in ("n", "seed", "step", "n_train", "n_test", "wall_time_s") if f in m} for k, m in data_meta.items()},
            "data_seed": {k: m["seed"] for k, m in data_meta.items()}}


def _metrics(policy: OPAPolicy, history: Dict[str, List[Dict]], wall: float) -> Dict[str, Any]:
    m: Dict[str, Any] = {"train_wall_time_s": round(wall, 2), "history": history}
    for kind in PHASES:
        if history[kind]:
            m[f"{kind}_train_loss"] = history[kind][-1]["train_loss"]
            m[f"{kind}_test_loss"] = history[kind][-1]["test_loss"]
    off = policy.learned_care_offset()
    m["learned_care_offset"] = off.tolist()
    return m


def write_train_record(checkpoint: Union[str, Path]) -> Path:
    """`<checkpoint>.train.json` next to the checkpoint: name, file, config, data seeds, final losses, wall times.

    The checkpoints package adds sha256 / size / URLs into the manifest from it."""
    import json

    checkpoint = Path(checkpoint)
    blob = read_checkpoint(checkpoint)
    m = blob["metrics"]
    rec = {"name": checkpoint.stem, "file": checkpoint.name, "config": blob["config"]["train"],
           "policy_config": blob["policy_config"], "data": blob["config"]["data"], "data_seed": blob["config"]["data_seed"],
           "final_losses": {k: m[k] for k in ("pos_train_loss", "pos_test_loss", "rot_train_loss", "rot_test_loss") if k in m},
           "train_wall_time_s": m["train_wall_time_s"],
           "data_wall_time_s": {k: v.get("wall_time_s") for k, v in blob["config"]["data"].items()},
           "ignore_calibration": m.get("ignore_calibration"), "learned_care_offset": m.get("learned_care_offset"),
           "reproduce": [f"opa data generate --dim {blob['policy_config']['dim']}",
                         f"opa train --dim {blob['policy_config']['dim']}"]}
    path = checkpoint.with_suffix(".train.json")
    path.write_text(json.dumps(rec, indent=2) + "\n")
    return path
