"""CLI of the policy package: `opa data generate`, `opa train`, `opa eval synthetic`, `opa bench policy`, `opa viz [policy]`.

Defaults reproduce the shipped checkpoints:
    opa data generate --dim 3 && opa train --dim 3      # -> runs/train/opa_3d.pt (+ .train.json), same weights as checkpoints/opa_3d.pt
    opa data generate --dim 2 && opa train --dim 2      # -> runs/train/opa_2d.pt
"""
from __future__ import annotations

import argparse
from pathlib import Path

from opa.cli.framework import MAX_SEED, Command, add_backend_arguments, add_checkpoint_argument, Interrupted, check_int, check_output_dir, check_output_file, write_json


def _data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dim", type=int, choices=(2, 3), default=3)
    p.add_argument("--kind", choices=("pos", "rot", "all"), default="all",
                   help="pos: elastic-band position data; rot: rotation data; all: both (default)")
    p.add_argument("--n", type=int, default=None, help="trajectories (default 2000 per kind)")
    p.add_argument("--seed", type=int, default=None, help="default: 1 for pos, 2 for rot (with --kind all, rot uses seed+1)")
    p.add_argument("--out", type=Path, default=None, help="directory (default runs/synthetic/{dim}d_{kind}); with --kind all a parent "
                   "directory that gets {dim}d_pos and {dim}d_rot")
    p.add_argument("--workers", type=int, default=2, help="processes (the data do not depend on it); with --backend ray "
                   "and no --address: the CPUs of the private local Ray instance")
    add_backend_arguments(p, "shard of 64 trajectories", "the data")
    p.add_argument("--no-progress", action="store_true")


def _data_run(args: argparse.Namespace) -> int:
    from opa.backends import make_backend

    check_int(args.n, "--n", 1, 1_000_000)
    check_int(args.seed, "--seed", 0, MAX_SEED - 1)
    check_int(args.workers, "--workers", 1, 256)
    backend = make_backend(args.backend, args.address, args.workers)
    check_output_dir(args.out, "--out")
    kinds = ("pos", "rot") if args.kind == "all" else (args.kind,)
    with backend:  # Ray: connected (or refused) before anything is generated or written
        _generate_kinds(args, kinds, None if args.backend == "local" else backend)
    return 0


def _generate_kinds(args: argparse.Namespace, kinds, backend) -> None:
    from policies.opa.data import DEFAULT_N, DEFAULT_SEED, default_data_dir, generate

    for i, kind in enumerate(kinds):
        seed = DEFAULT_SEED[kind] if args.seed is None else args.seed + (i if args.kind == "all" else 0)
        if args.out is None:
            out = default_data_dir(args.dim, kind)
        else:
            out = args.out / f"{args.dim}d_{kind}" if args.kind == "all" else args.out
        try:
            meta = generate(args.dim, kind, DEFAULT_N[kind] if args.n is None else args.n, seed, out,
                            workers=args.workers, progress=not args.no_progress, backend=backend)
        except Interrupted as exc:
            done = [str(default_data_dir(args.dim, k) if args.out is None else
                        (args.out / f"{args.dim}d_{k}" if args.kind == "all" else args.out)) for k in kinds[:i]]
            raise exc.with_kept(f"{kind} data not written to {out} (data are written only once all trajectories are "
                                f"generated){'; complete: ' + ', '.join(done) if done else ''}. Run the same command "
                                "again to generate them") from None
        print(f"{out}: {meta['n_train']} train / {meta['n_test']} test steps from {meta['n']} trajectories "
              f"(seed {seed}) in {meta['wall_time_s']:.1f} s")


def _train_args(p: argparse.ArgumentParser) -> None:
    from policies.opa.train_config import TrainConfig

    d = TrainConfig()
    p.add_argument("--dim", type=int, choices=(2, 3), default=3)
    p.add_argument("--pos-data", default="", help="position data directory (default runs/synthetic/{dim}d_pos)")
    p.add_argument("--rot-data", default="", help="rotation data directory (default runs/synthetic/{dim}d_rot)")
    p.add_argument("--out", type=Path, default=None, help="checkpoint file (default runs/train/opa_{dim}d.pt; the shipped checkpoints/ files are never overwritten by default)")
    p.add_argument("--pos-epochs", type=int, default=d.pos_epochs)
    p.add_argument("--rot-epochs", type=int, default=d.rot_epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--resume", type=Path, default=None, help="continue from this checkpoint (its epoch / phase / optimizer)")
    p.add_argument("--no-progress", action="store_true")


def _train_run(args: argparse.Namespace) -> int:
    from policies.opa.paths import default_checkpoint
    from policies.opa.train import TrainConfig, train, write_train_record

    check_output_file(args.out, "--out")
    check_int(args.seed, "--seed", 0, MAX_SEED)
    cfg = TrainConfig(dim=args.dim, pos_data=args.pos_data, rot_data=args.rot_data, pos_epochs=args.pos_epochs,
                      rot_epochs=args.rot_epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    out = args.out or default_checkpoint(args.dim)
    existed = Path(out).exists()
    mtime = Path(out).stat().st_mtime if existed else None
    try:
        metrics = train(cfg, out, resume=args.resume, progress=not args.no_progress)
    except Interrupted as exc:  # the checkpoint is written (atomically) after every epoch
        if Path(out).exists() and (not existed or Path(out).stat().st_mtime != mtime):
            kept = (f"{out} holds the last finished epoch; continue with the same options plus --resume {out}")
        else:
            kept = f"no epoch finished in this run, {out} not written" + (" (left as it was)" if existed else "")
        raise exc.with_kept(kept) from None
    record = write_train_record(out)
    print(f"{out}: pos train/test {metrics['pos_train_loss']:.4f}/{metrics['pos_test_loss']:.4f}, "
          f"rot train/test {metrics['rot_train_loss']:.4f}/{metrics['rot_test_loss']:.4f}, "
          f"{metrics['train_wall_time_s']:.1f} s; record {record}")
    return 0


def _eval_args(p: argparse.ArgumentParser) -> None:
    add_checkpoint_argument(p, "opa_3d", "registry name (opa_3d, opa_2d) or checkpoint file")
    p.add_argument("--n", type=int, default=200, help="held-out scenes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=float, default=1.0, help="adaptation time budget per scene (s)")
    p.add_argument("--json", type=Path, default=None, help="write the metrics (and per-scene rows) here")
    p.add_argument("--no-progress", action="store_true")


def _eval_run(args: argparse.Namespace) -> int:
    import torch

    from policies.opa.eval_synthetic import evaluate
    import checkpoints

    check_output_file(args.json, "--json")  # before the scenes are run, not after
    check_int(args.n, "--n", 1, 100_000)
    check_int(args.seed, "--seed", 0, MAX_SEED)
    torch.set_num_threads(1)
    policy = checkpoints.load(args.checkpoint)
    res = evaluate(policy, args.n, args.seed, args.budget, progress=not args.no_progress)
    b, a = res["before"], res["after"]
    print(f"{'':28s}{'before':>10s}{'after':>10s}")
    print(f"{'position correct rate':28s}{b['position_correct_rate']:>10.3f}{a['position_correct_rate']:>10.3f}")
    print(f"{'rotation error median (deg)':28s}{b['rotation_error_deg_median']:>10.2f}{a['rotation_error_deg_median']:>10.2f}")
    print(f"{'rotation error p90 (deg)':28s}{b['rotation_error_deg_p90']:>10.2f}{a['rotation_error_deg_p90']:>10.2f}")
    print(f"adaptation time median {res['adapt_time_s_median']:.3f} s wall (p90 {res['adapt_time_s_p90']:.3f} s), "
          f"{res['adapt_cpu_time_s_median']:.3f} s CPU, "
          f"converged {res['converged_rate']:.2f}, n={res['n']}, seed={args.seed}")
    if args.json:
        write_json(args.json, res)
    return 0


def _bench_args(p: argparse.ArgumentParser) -> None:
    add_checkpoint_argument(p, "opa_3d", "registry name or checkpoint file")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--repeats", type=int, default=200, help="forward calls per object count")
    p.add_argument("--scenes", type=int, default=10, help="synthetic scenes per restart count for the adaptation timing")


def _bench_run(args: argparse.Namespace) -> int:
    from opa.bench.policy import run_bench
    import checkpoints

    check_output_file(args.json, "--json")
    if args.repeats < 1 or args.scenes < 1:
        raise ValueError(f"--repeats and --scenes must be >= 1, got {args.repeats} and {args.scenes}")
    res = run_bench(checkpoints.load(args.checkpoint), repeats=args.repeats, scenes=args.scenes)
    print("forward ms (median):", {k: round(v, 4) for k, v in res["forward_ms_median"].items()},
          f"(a tiny torch op, tensor + 1.0: {res['torch_op_us_median']:.1f} us on this host now)")
    print("agent step ms (median):", {k: round(v, 4) for k, v in res["agent_step_ms_median"].items()})
    print("adaptation s vs restarts (median wall):", {k: round(v, 4) for k, v in res["adapt_s_median_vs_restarts"].items()})
    print("adaptation s vs restarts (median CPU):", {k: round(v, 4) for k, v in res["adapt_cpu_s_median_vs_restarts"].items()})
    if args.json:
        write_json(args.json, res)
    return 0


def _viz_args(p: argparse.ArgumentParser) -> None:
    add_checkpoint_argument(p, "opa_2d", "a 2-D checkpoint (registry name or file)")
    p.add_argument("--out", type=Path, default=Path("runs/viz"), help="directory for the PNGs")
    p.add_argument("--seed", type=int, default=0)


def _viz_run(args: argparse.Namespace) -> int:
    import checkpoints
    from policies.opa.viz import write_all

    check_output_dir(args.out, "--out")
    for path in write_all(checkpoints.load(args.checkpoint), args.out, seed=args.seed):
        print(path)
    return 0


COMMANDS = [
    Command("data", "generate", "synthetic pre-training data (elastic bands / rotation expert) for the OPA policy",
            _data_args, _data_run),
    Command("train", None, "train the OPA policy (position phase, then rotation) and write the checkpoint",
            _train_args, _train_run),
    Command("eval", "synthetic", "one-shot adaptation on held-out synthetic scenes: before/after metrics",
            _eval_args, _eval_run),
    Command("bench", "policy", "policy forward time vs object count, adaptation time vs restarts", _bench_args, _bench_run),
    Command("viz", "policy", "PNGs: 2-D rollouts with attention arrows, and the c_P repel->attract sweep (paper Fig. 4)",
            _viz_args, _viz_run, default=True),
]
