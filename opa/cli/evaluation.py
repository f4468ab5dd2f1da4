"""`opa eval adaptation` (the paper's comparison of adaptation methods, docs/baselines.md), `opa eval
robustness`, `opa eval report` and `opa eval seeds` (docs/benchmark.md)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from opa.cli.framework import CLEARANCE_MODES, CLOCKS, DEFAULT_HAND_MODEL, HAND_MODELS, MAX_SEED, Command, add_backend_arguments, add_checkpoint_argument, check_int, check_output_dir, check_output_file


def _execution_args(p: argparse.ArgumentParser) -> None:
    """How the cells run, shared by `eval adaptation` and `eval robustness`: plan size, policy, workers, backend."""
    p.add_argument("--steps", type=int, default=30, help="waypoints of a baseline's planned trajectory")
    add_checkpoint_argument(p, "opa_3d", "OPA policy checkpoint (manifest name or file)")
    p.add_argument("--workers", type=int, default=1,
                   help="parallel worker processes (each single-threaded); with --backend ray and no --address: "
                        "the CPUs of the private local Ray instance")
    add_backend_arguments(p, "cell", "the numbers")


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="OPA-CanInspection-v1",
                   help="task id, or 'all': the three tasks, one results file each (<json stem>_<task>.json) "
                        "and one combined table (default OPA-CanInspection-v1)")
    p.add_argument("--scene-set", default="random",
                   help="new scenes: 'random' (seeded paper-scale scenes, each checked feasible) or a fixed set of the "
                        "task, e.g. 'paper' (the authors' five CanInspection test scenes)")
    p.add_argument("--adapt-objects", default=None,
                   help="OPA only: comma-separated objects the correction is attributed to (the paper's oracle "
                        "attribution), or 'target': the preference's target object of each task (so --task all "
                        "takes it); default: OPA attributes it itself")
    p.add_argument("--methods", default="opa,online_star,online,unified,ferl",
                   help="comma-separated methods: opa, online_star, online, unified, ferl, an outside method as a "
                        "'module:attr' import path, or an installed entry point of group opa.methods (docs/benchmark.md)")
    p.add_argument("--budgets", default="1,10,30,60,120", help="adaptation budgets in seconds, comma-separated")
    p.add_argument("--scenes", type=int, default=5, help="number of new seeded scenes (besides the training scene)")
    p.add_argument("--trials", type=int, default=3, help="trials per (method, budget): different corrections and seeds")
    p.add_argument("--seed", type=int, default=0, help="run seed (scenes, corrections, method seeds)")
    p.add_argument("--poses", default="gt",
                   help="object poses the methods see: 'gt' (ground truth), 'perception' (the marker + ICP pipeline), or "
                        "an outside estimator as 'module:attr' or an entry point of group opa.perception "
                        "(metrics: always ground truth)")
    p.add_argument("--preference", default=None,
                   help='hidden preference as JSON, e.g. \'{"distance": 0.2, "relative_orientation_wxyz": [1, 0, 0, 0]}\' '
                        "(missing keys from the task's default)")
    p.add_argument("--perturbations", default="auto",
                   help="'auto' (shipped dataset if it matches the preference, else kinematic), 'kinematic', or a dataset PATH.h5")
    p.add_argument("--clock", default="work", choices=CLOCKS,
                   help="budget clock: 'work' (deterministic, calibrated seconds; default) or 'wall' (wall-clock time)")
    p.add_argument("--fixture-clearance", default="none", choices=CLEARANCE_MODES,
                   help="'lift': every method's plan whose execution (the executability projection) touches an "
                        "object the preference is not about (a fixture or distractor) is lifted clear of it before "
                        "it is scored, the same rule for all, keeping the plan as it was where no lift executes "
                        "better, and a plan whose execution touches none is scored as planned; 'none': scored as "
                        "planned (default)")
    p.add_argument("--hand-model", default=DEFAULT_HAND_MODEL, choices=HAND_MODELS,
                   help="what the collision check takes the gripper to be (the same for every method and for the "
                        "feasibility screen): 'hull' (default), the simulator's collision hulls of the hand and "
                        "link 7 as well as three spheres on the TCP's axis, so the hand's ends count; 'spheres', "
                        "the spheres only, the protocol before (result files that name no hand)")
    _execution_args(p)
    p.add_argument("--json", required=True, help="results file (resumed if it exists with the same configuration)")
    p.add_argument("--plots", default=None, help="folder for generalization.png and loss_vs_time.png")
    p.add_argument("--markdown", default=None, help="markdown table (default: the --json path with .md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--retry-failed", action="store_true",
                   help="run the cells that failed in an earlier run again (a resumed run keeps them as failed)")
    p.add_argument("--rerun", default=None, metavar="METHODS",
                   help="comma-separated methods (of --methods) whose cells in the --json file are computed again, "
                        "e.g. after their code or settings changed; the other methods' cells are kept")


MAX_STEPS = 500  # waypoints of a planned baseline trajectory (memory grows quickly with it)


def check_run_size(args: argparse.Namespace) -> None:
    """The counts and the backend shared by `opa eval adaptation` and `opa eval robustness`."""
    from opa.backends import make_backend

    check_int(args.steps, "--steps", 3, MAX_STEPS)
    check_int(args.seed, "--seed", 0, MAX_SEED)
    check_int(args.scenes, "--scenes", 0, 1000)
    check_int(args.trials, "--trials", 1, 1000)
    check_int(args.workers, "--workers", 1, 256)
    make_backend(args.backend, args.address, args.workers)  # the combination and the --address format


def check_args(args: argparse.Namespace) -> None:
    """Every argument and output path of `opa eval adaptation`, before the scenes are built."""
    check_run_size(args)
    check_output_file(args.json, "--json")
    md = args.markdown if args.markdown else str(Path(args.json).with_suffix(".md"))
    check_output_file(md, "--markdown")
    check_output_file(Path(args.json).with_name(Path(args.json).stem + ".perturbations.json"), "--json (its .perturbations.json)")
    if args.plots:
        check_output_dir(args.plots, "--plots")


def _config(args: argparse.Namespace, task: str):
    from opa.evaluation.config import (EvalConfig, parse_adapt_objects, parse_budgets, parse_methods,
                                       parse_preference_json)
    from opa.evaluation.scenes import check_scene_set
    from opa_tasks import task_class

    task_class(task)  # unknown task -> ValueError listing the known ones
    pref = parse_preference_json(args.preference, task)
    from opa.evaluation.plugins import check_poses

    return EvalConfig(task=task, methods=parse_methods(args.methods), budgets=parse_budgets(args.budgets),
                      scenes=args.scenes, trials=args.trials, seed=args.seed, poses=check_poses(args.poses),
                      preference=pref.to_dict() if pref is not None else None, clock=args.clock,
                      perturbations=args.perturbations, steps=args.steps, checkpoint=args.checkpoint,
                      workers=args.workers, scene_set=check_scene_set(task, args.scene_set),
                      adapt_objects=parse_adapt_objects(args.adapt_objects, task, pref),
                      fixture_clearance=args.fixture_clearance, hand_model=args.hand_model)


def task_results_path(json_path: Path, task: str) -> Path:
    """Per-task results file of `--task all`: <stem>_<task slug>.json next to --json."""
    slug = task.removeprefix("OPA-").removesuffix("-v1")
    slug = "".join("_" + c.lower() if c.isupper() else c for c in slug).lstrip("_")
    return json_path.with_name(f"{json_path.stem}_{slug}.json")


def _run(args: argparse.Namespace) -> int:
    import os

    check_args(args)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from opa.cli.framework import write_json
    from opa.evaluation.harness import run
    from opa.evaluation.report import markdown_table, write_outputs
    from opa_tasks.registration import TASKS

    json_path = Path(args.json)
    tasks = list(TASKS) if args.task == "all" else [args.task]
    configs = [_config(args, t) for t in tasks]  # every argument checked before any work
    from opa.evaluation.config import parse_rerun

    rerun = parse_rerun(args.rerun, configs[0].methods)
    paths = [json_path]  # checked with the other arguments
    if args.task == "all":
        paths = [task_results_path(json_path, t) for t in tasks]
        for path in paths:
            check_output_file(path, "--json (its per-task results file)")
    from opa.backends import make_backend

    docs, wall = {}, 0.0
    from opa.evaluation.config import cell_key
    from opa.evaluation.results import forget_failed_cells, forget_method_cells

    with make_backend(args.backend, args.address, args.workers) as backend:  # one connection for every task
        for cfg, path in zip(configs, paths):
            if args.retry_failed:
                n = forget_failed_cells(path)
                print(f"--retry-failed: {n} failed cell(s) of {path} will run again")
            if rerun:
                gone = forget_method_cells(path, rerun)
                mine = {cell_key(*c) for c in cfg.cells()}
                other = sorted(k for k in gone if k not in mine)
                print(f"--rerun: {len(gone)} cell(s) of {', '.join(rerun)} removed from {path}; this run computes "
                      f"{len(gone) - len(other)} of them again")
                if other:
                    print(f"--rerun: {len(other)} of them are not cells of this run (other budgets or trials: "
                          f"{', '.join(other[:6])}{' ...' if len(other) > 6 else ''}); run those options again to "
                          "compute them")
            res = run(cfg, path, progress=not args.no_progress, backend=backend)
            for key, err in res.failed().items():
                print(f"FAILED cell {key}: {err}")
            wall += res.wall_time_s
            docs[cfg.task] = json.loads(path.read_text())
            if args.task != "all":
                outs = write_outputs(docs[cfg.task], path, Path(args.plots) if args.plots else None,
                                     Path(args.markdown) if args.markdown else None,
                                     title=f"{cfg.task}, {args.poses} poses")
                print(Path(outs["markdown"]).read_text())
                print(f"results: {path}; " + "; ".join(f"{k}: {v}" for k, v in outs.items()))
            else:
                plots = Path(args.plots) / cfg.task if args.plots else None
                write_outputs(docs[cfg.task], path, plots, None, title=f"{cfg.task}, {args.poses} poses")
    if args.task == "all":
        md = Path(args.markdown) if args.markdown else json_path.with_suffix(".md")
        md.parent.mkdir(parents=True, exist_ok=True)
        md.write_text("\n".join(markdown_table(d, f"{t}, {args.poses} poses") for t, d in docs.items()))
        write_json(json_path, {"format": 2, "kind": "combined",
                               "tasks": {t: {"json": str(p), "results": docs[t]["results"], "scenes": docs[t].get("scenes")}
                                         for t, p in zip(tasks, paths)}})
        print(md.read_text())
        print(f"results: {json_path} (combined), per task: {', '.join(map(str, paths))}; markdown: {md}")
    print(f"wall time of the cells run so far: {wall:.0f} s")
    return 0


def _robustness_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="OPA-CanInspection-v1", help="task id (default OPA-CanInspection-v1)")
    p.add_argument("--methods", default="opa,online_star",
                   help="comma-separated methods, as for `opa eval adaptation --methods` (default opa,online_star)")
    p.add_argument("--noise-pos-mm", default="0,5,10,20,40",
                   help="position noise levels: per-axis std in mm of the error put on every seen object (default 0,5,10,20,40)")
    p.add_argument("--noise-rot-deg", default="0,2,5,10",
                   help="rotation noise levels: per-axis std in degrees of the rotation-vector error (default 0,2,5,10)")
    p.add_argument("--drop-rate", default="0", help="probabilities that an object is not perceived at all (default 0)")
    p.add_argument("--budgets", default="10", help="adaptation budgets in seconds, comma-separated (default 10)")
    p.add_argument("--scenes", type=int, default=5, help="number of new seeded scenes (besides the training scene)")
    p.add_argument("--trials", type=int, default=3, help="trials per (method, budget, noise level)")
    p.add_argument("--seed", type=int, default=0, help="run seed (scenes, corrections, method seeds, noise draws)")
    p.add_argument("--preference", default=None, help="hidden preference as JSON, as for `opa eval adaptation`")
    p.add_argument("--perturbations", default="auto", help="'auto', 'kinematic' or a dataset PATH.h5, as for `opa eval adaptation`")
    p.add_argument("--clock", default="work", choices=CLOCKS, help="budget clock (default work)")
    _execution_args(p)
    p.add_argument("--json", required=True,
                   help="summary file (rows + configuration); each noise level's cells go to <stem>.levels/<level>.json, "
                        "resumed if they exist")
    p.add_argument("--plots", default=None, help="folder for robustness.png")
    p.add_argument("--markdown", default=None, help="markdown table (default: the --json path with .md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _robustness_run(args: argparse.Namespace) -> int:
    import os

    from opa.cli.framework import write_json
    from opa.evaluation.config import EvalConfig, parse_budgets, parse_methods, parse_preference_json
    from opa.backends import make_backend
    from opa.evaluation.robustness import grid, level_path, markdown, parse_levels, plot, run_robustness
    from opa_tasks import task_class

    check_run_size(args)
    task_class(args.task)
    levels = grid(parse_levels(args.noise_pos_mm, "--noise-pos-mm", 1000.0, "mm"),
                  parse_levels(args.noise_rot_deg, "--noise-rot-deg", 180.0, "degrees"),
                  parse_levels(args.drop_rate, "--drop-rate", 1.0, "(a probability)"))
    pref = parse_preference_json(args.preference, args.task)
    base = EvalConfig(task=args.task, methods=parse_methods(args.methods), budgets=parse_budgets(args.budgets),
                      scenes=args.scenes, trials=args.trials, seed=args.seed, poses="gt",
                      preference=pref.to_dict() if pref is not None else None, clock=args.clock,
                      perturbations=args.perturbations, steps=args.steps, checkpoint=args.checkpoint,
                      workers=args.workers)
    json_path = Path(args.json)
    md = Path(args.markdown) if args.markdown else json_path.with_suffix(".md")
    check_output_file(json_path, "--json")
    check_output_file(md, "--markdown")
    for lv in levels:
        check_output_file(level_path(json_path, lv), "--json (its per-level results file)")
    if args.plots:
        check_output_dir(args.plots, "--plots")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    with make_backend(args.backend, args.address, args.workers) as backend:  # one connection for every level
        summary = run_robustness(base, levels, json_path, progress=not args.no_progress, backend=backend)
    write_json(json_path, summary)
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(markdown(summary))
    print(md.read_text())
    outs = f"results: {json_path}; markdown: {md}"
    if args.plots:
        plot(summary, Path(args.plots) / "robustness.png")
        outs += f"; plot: {Path(args.plots) / 'robustness.png'}"
    print(outs)
    return 0


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="+", help="results files of `opa eval adaptation` (a --task all file: its per-task files)")
    p.add_argument("--markdown", required=True, help="the merged tables (one per task)")
    p.add_argument("--plots", default=None, help="folder for <task>/generalization.png and <task>/loss_vs_time.png")


def _report_run(args: argparse.Namespace) -> int:
    from opa.evaluation.merge import load_results, merge, write_merged

    check_output_file(args.markdown, "--markdown")
    if args.plots:
        check_output_dir(args.plots, "--plots")
    skipped: list = []
    merged = merge(load_results(args.results, skipped=skipped))  # every file read and checked before anything is written
    outs = write_merged(merged, Path(args.markdown), Path(args.plots) if args.plots else None)
    print(Path(args.markdown).read_text())
    print("; ".join(f"{k}: {v}" for k, v in outs.items()) + _skipped_note(skipped))
    return 0


def _skipped_note(skipped) -> str:
    if not skipped:
        return ""
    return (f"; left out {len(skipped)} perturbation record(s), not results files: {', '.join(skipped[:3])}"
            + (", ..." if len(skipped) > 3 else ""))


def _seeds_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="+", help="results files of `opa eval adaptation` of one protocol and several run "
                   "seeds (a --task all file: its per-task files)")
    p.add_argument("--markdown", required=True, help="the tables (one per task: pooled, lowest seed, per seed)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--goal", type=float, default=0.8, help="success rate a seed is counted below (default 0.8)")


def _seeds_run(args: argparse.Namespace) -> int:
    from opa.cli.framework import write_json
    from opa.evaluation.merge import load_results
    from opa.evaluation.seed_spread import markdown, spread, to_json

    check_output_file(args.markdown, "--markdown")
    check_output_file(args.json, "--json")
    if not 0.0 <= args.goal <= 1.0:
        raise ValueError(f"--goal {args.goal}: expected a success rate in [0, 1]")
    skipped: list = []
    spreads = spread(load_results(args.results, who="opa eval seeds", skipped=skipped))  # all read and checked first
    md = Path(args.markdown)
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(markdown(spreads, args.goal))
    if args.json:
        write_json(args.json, to_json(spreads, args.goal))
    print(md.read_text())
    print(f"markdown: {md}" + (f"; json: {args.json}" if args.json else "") + _skipped_note(skipped))
    return 0


def _stats_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="all", help="task id or 'all' (default all)")
    p.add_argument("--n", type=int, default=50, help="seeded new scenes per task (default 50)")
    p.add_argument("--seed", type=int, default=0, help="run seed: the scene seeds of `opa eval adaptation --seed` (default 0)")
    p.add_argument("--no-feasibility", action="store_true", help="skip the planner feasibility check (layout statistics only)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")


def _stats_run(args: argparse.Namespace) -> int:
    from opa.cli.framework import write_json
    from opa.evaluation.scenes import build_scenes, new_scene_seeds
    from opa_tasks import task_class
    from opa_tasks.registration import TASKS
    from opa_tasks.scene_stats import scene_stats

    tasks = list(TASKS) if args.task == "all" else [args.task]
    for t in tasks:
        task_class(t)
    check_int(args.n, "--n", 1, 1000)
    check_int(args.seed, "--seed", 0, MAX_SEED)
    if args.json:
        check_output_file(args.json, "--json")
    out = {}
    for t in tasks:
        st = scene_stats(t, args.n, new_scene_seeds(args.seed, 1)[0])  # the candidate seeds of `eval adaptation`
        if not args.no_feasibility:
            _, rep = build_scenes(t, args.n, args.seed, "gt", None, 30, replace_infeasible=False)
            st["feasible_fraction"] = len(rep.kept) / args.n
            st["infeasible"] = rep.rejected
        out[t] = st
        line = (f"{t}: n={args.n}, {st['preference_target']} moved median {st['median_preference_displacement_m']:.3f} m, "
                f"yaw change median {st['median_preference_yaw_change_deg']:.1f} deg, start and goal moved in "
                f"{100 * st['fraction_start_goal_moved']:.0f} % of the scenes, sampler draws mean {st['mean_tries']:.1f}, "
                f"all reachable {st['all_reachable']}, overlap-free {st['all_overlap_free']}")
        if "feasible_fraction" in st:
            line += f", feasible {100 * st['feasible_fraction']:.0f} % (infeasible: {st['infeasible'][:5]})"
        print(line)
    if args.json:
        write_json(args.json, out)
    return 0


def _calibrate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="OPA-CanInspection-v1", help="task whose training scene is adapted in (default OPA-CanInspection-v1)")
    p.add_argument("--methods", default="online_star,online,ferl,unified,opa", help="comma-separated method names")
    p.add_argument("--budget", type=float, default=3.0, help="work budget per adaptation, seconds (default 3)")
    p.add_argument("--repeats", type=int, default=3, help="repeats per method; the smallest cost per unit is kept (default 3)")
    p.add_argument("--steps", type=int, default=30, help="plan waypoints (default 30)")
    add_checkpoint_argument(p, "opa_3d", "OPA checkpoint name or file (default opa_3d)")
    p.add_argument("--json", default=None, help="also write the measured costs to this JSON file")


def _calibrate_run(args: argparse.Namespace) -> int:
    from opa.cli.framework import write_json
    from opa.evaluation.config import parse_methods
    from opa_tasks import task_class
    from opa.evaluation.work_costs import measure_work_costs

    task_class(args.task)
    methods = parse_methods(args.methods)
    check_int(args.repeats, "--repeats", 1, 100)
    check_int(args.steps, "--steps", 2, MAX_STEPS)
    if not 0 < args.budget <= 600:
        raise ValueError(f"--budget {args.budget}: expected seconds in (0, 600]")
    check_output_file(args.json, "--json")
    out = measure_work_costs(args.task, methods, args.budget, args.repeats, args.steps, args.checkpoint)
    if args.json:
        write_json(args.json, out)
    return 0


COMMANDS = [
    Command("tasks", "stats", "how far the new scenes of each task move (preference object, start/goal) and whether "
            "each admits a plan meeting the preference", _stats_args, _stats_run),
    Command("eval", "adaptation", "compare adaptation methods (OPA, Online*, Online, Unified, FERL) across budgets and scenes",
            _args, _run),
    Command("eval", "robustness", "preference success and loss of adaptation methods against perception noise "
            "(position, rotation, missing objects) on ground-truth scene graphs", _robustness_args, _robustness_run),
    Command("eval", "report", "merge results files of one protocol (methods, runs, pipelines) into one table per task",
            _report_args, _report_run),
    Command("eval", "seeds", "one protocol's results over several run seeds: pooled success, the lowest seed, the "
            "seeds below a goal, per task, method and budget", _seeds_args, _seeds_run),
    Command("eval", "calibrate", "measure the work-clock unit costs (WORK_COST_S) of every method on this machine",
            _calibrate_args, _calibrate_run),
]
