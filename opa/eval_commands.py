"""`opa eval adaptation`: the paper's comparison of adaptation methods (docs/baselines.md)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from opa.commands import MAX_SEED, Command, check_int, check_output_dir, check_output_file


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="OPA-CanInspection-v1", help="task id (default OPA-CanInspection-v1)")
    p.add_argument("--methods", default="opa,online_star,online,unified,ferl",
                   help="comma-separated methods: opa, online_star, online, unified, ferl")
    p.add_argument("--budgets", default="1,10,30,60,120", help="adaptation budgets in seconds, comma-separated")
    p.add_argument("--scenes", type=int, default=5, help="number of new seeded scenes (besides the training scene)")
    p.add_argument("--trials", type=int, default=3, help="trials per (method, budget): different corrections and seeds")
    p.add_argument("--seed", type=int, default=0, help="run seed (scenes, corrections, method seeds)")
    p.add_argument("--poses", default="gt", choices=("gt", "perception"),
                   help="object poses the methods see: ground truth or the perception pipeline (metrics: always ground truth)")
    p.add_argument("--preference", default=None,
                   help='hidden preference as JSON, e.g. \'{"distance": 0.2, "relative_orientation_wxyz": [1, 0, 0, 0]}\' '
                        "(missing keys from the task's default)")
    p.add_argument("--perturbations", default="auto",
                   help="'auto' (shipped dataset if it matches the preference, else kinematic), 'kinematic', or a dataset PATH.h5")
    p.add_argument("--clock", default="work", choices=("work", "wall"),
                   help="budget clock: 'work' (deterministic, calibrated seconds; default) or 'wall' (wall-clock time)")
    p.add_argument("--steps", type=int, default=30, help="waypoints of a baseline's planned trajectory")
    p.add_argument("--checkpoint", default="opa_3d", help="OPA policy checkpoint (manifest name or file)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (each single-threaded)")
    p.add_argument("--json", required=True, help="results file (resumed if it exists with the same configuration)")
    p.add_argument("--plots", default=None, help="folder for generalization.png and loss_vs_time.png")
    p.add_argument("--markdown", default=None, help="markdown table (default: the --json path with .md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


MAX_STEPS = 500  # waypoints of a planned baseline trajectory (memory grows quickly with it)
MAX_PREFERENCE_DISTANCE_M = 2.0  # the tasks' check_preference bound, checked here before any cell runs


def check_args(args: argparse.Namespace) -> None:
    """Every argument and output path of `opa eval adaptation`, before the scenes are built."""
    check_int(args.steps, "--steps", 3, MAX_STEPS)
    check_int(args.seed, "--seed", 0, MAX_SEED)
    check_int(args.scenes, "--scenes", 0, 1000)
    check_int(args.trials, "--trials", 1, 1000)
    check_int(args.workers, "--workers", 1, 256)
    check_output_file(args.json, "--json")
    md = args.markdown if args.markdown else str(Path(args.json).with_suffix(".md"))
    check_output_file(md, "--markdown")
    check_output_file(Path(args.json).with_name(Path(args.json).stem + ".perturbations.json"), "--json (its .perturbations.json)")
    if args.plots:
        check_output_dir(args.plots, "--plots")


def _run(args: argparse.Namespace) -> int:
    import os

    check_args(args)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from opa.evaluation.config import EvalConfig, parse_budgets, parse_methods, parse_preference_json
    from opa.evaluation.harness import run
    from opa.evaluation.report import write_outputs
    from opa.evaluation.scenes import task_class

    task_class(args.task)  # unknown task -> ValueError listing the known ones
    methods = parse_methods(args.methods)
    budgets = parse_budgets(args.budgets)
    pref = parse_preference_json(args.preference, args.task)
    if pref is not None and pref.distance > MAX_PREFERENCE_DISTANCE_M:
        raise ValueError(f"--preference 'distance' must be in [0, {MAX_PREFERENCE_DISTANCE_M}] m, got {pref.distance}")
    cfg = EvalConfig(task=args.task, methods=methods, budgets=budgets, scenes=args.scenes, trials=args.trials,
                     seed=args.seed, poses=args.poses, preference=pref.to_dict() if pref is not None else None,
                     clock=args.clock, perturbations=args.perturbations, steps=args.steps, checkpoint=args.checkpoint,
                     workers=args.workers)
    res = run(cfg, Path(args.json), progress=not args.no_progress)
    doc = json.loads(Path(args.json).read_text())
    outs = write_outputs(doc, Path(args.json), Path(args.plots) if args.plots else None,
                         Path(args.markdown) if args.markdown else None,
                         title=f"{args.task}, {args.poses} poses")
    print(Path(outs["markdown"]).read_text())
    print(f"results: {args.json}; " + "; ".join(f"{k}: {v}" for k, v in outs.items()))
    print(f"wall time of the cells run so far: {res.wall_time_s:.0f} s")
    return 0


COMMANDS = [
    Command("eval", "adaptation", "compare adaptation methods (OPA, Online*, Online, Unified, FERL) across budgets and scenes",
            _args, _run),
]
