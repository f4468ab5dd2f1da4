"""CLI of the closed loop: `opa demo`, `opa dataset record|info|replay`, `opa bench episode`.

Heavy imports (ManiSkill, torch) happen inside `run`, so `opa --help` stays fast.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from opa.cli.framework import (CLOCKS, MAX_SEED, Command, add_checkpoint_argument, Interrupted, check_int,
                               check_output_dir, check_output_file, interruptible, write_json)

DEFAULT_TASK = "OPA-CanInspection-v1"
DEFAULT_CHECKPOINT = "opa_3d"


def _single_thread() -> None:
    # 2 shared cores: one thread each for torch / BLAS / OpenMP
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(k, "1")


def _task(value: str) -> str:
    from opa_tasks.registration import check_task

    try:
        return check_task(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# --- opa demo -------------------------------------------------------------------------------------
def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", type=_task, default=DEFAULT_TASK, help=f"task id (default {DEFAULT_TASK})")
    add_checkpoint_argument(p, DEFAULT_CHECKPOINT, "checkpoint name for checkpoints.load (default %(default)s)")
    p.add_argument("--out", default="runs/demo", help="output folder for demo.mp4, paths.png, demo.json (default %(default)s)")
    p.add_argument("--json", default=None, help="also write the before/after table as JSON to this file")
    p.add_argument("--preference", default=None,
                   help='hidden preference as JSON (keys target, distance, relative_orientation_wxyz, care_orientation; '
                        'missing keys from the task default), e.g. \'{"distance": 0.3}\'')
    p.add_argument("--no-perception", action="store_true", help="ground-truth scene graph instead of camera perception")
    p.add_argument("--perception-every", type=int, default=15, help="control steps between perception updates (default %(default)s)")
    p.add_argument("--new-scenes", type=int, default=5, help="number of new test scenes: the first N feasible of seeds 101, 102, ... (default %(default)s)")
    p.add_argument("--dataset", default=None, help="perturbation dataset (.h5) to replay from (default: the shipped one)")
    p.add_argument("--perturbation-index", type=int, default=0, help="which perturbation of the dataset (default 0)")
    p.add_argument("--budget-s", type=float, default=1.0, help="adaptation time budget in seconds (default %(default)s)")
    p.add_argument("--clock", choices=CLOCKS, default="work",
                   help="what the budget counts: 'work' (the iterations it pays for on the reference machine, as "
                        "`opa eval adaptation`: the same numbers on any machine) or 'wall' (wall-clock time) "
                        "(default %(default)s)")
    p.add_argument("--no-video", action="store_true", help="skip the mp4")
    p.add_argument("--adapt-objects", default=None, metavar="NAMES",
                   help="comma-separated objects the correction is about (the paper's oracle attribution, adapted "
                        "jointly), or 'target': the preference's target object; default: adaptation attributes "
                        "the correction itself")


def _demo_run(args) -> int:
    check_output_file(args.json, "--json")  # output paths before any episode runs
    check_output_dir(args.out, "--out")
    check_int(args.new_scenes, "--new-scenes", 1, 100)
    _single_thread()
    from opa.demo import DemoConfig, format_table, run_demo
    from opa.evaluation.config import parse_adapt_objects
    from opa_tasks import parse_preference

    if args.new_scenes < 1:
        raise ValueError(f"--new-scenes must be >= 1, got {args.new_scenes}")
    if args.perception_every < 1:
        raise ValueError(f"--perception-every must be >= 1, got {args.perception_every}")
    if not args.budget_s > 0:  # checked before any episode runs (adapt would refuse it only after the 'before' runs)
        raise ValueError(f"--budget-s must be a number of seconds > 0, got {args.budget_s}")
    if args.perturbation_index < 0:
        raise ValueError(f"--perturbation-index must be >= 0, got {args.perturbation_index}")
    pref = None if args.preference is None else parse_preference(args.task, args.preference)
    adapt_objects = parse_adapt_objects(args.adapt_objects, args.task, pref)
    cfg = DemoConfig(task=args.task, checkpoint=args.checkpoint, out=Path(args.out), json_path=Path(args.json) if args.json else None,
                     preference=pref, perception=not args.no_perception, perception_every=args.perception_every,
                     new_scenes=args.new_scenes, dataset=Path(args.dataset) if args.dataset else None,
                     perturbation_index=args.perturbation_index, budget_s=args.budget_s, clock=args.clock,
                     video=not args.no_video,
                     progress=sys.stderr.isatty(), adapt_objects=adapt_objects)
    try:
        with interruptible():  # the closed loop's QP solver can turn a signal into another error
            res = run_demo(cfg)
    except Interrupted as exc:
        raise exc.with_kept(f"the demo's files are written only at its end, nothing new in {cfg.out}; "
                            "run `opa demo` again (it starts over)") from None
    t = res.table
    print(f"task {t['task']}, checkpoint {t['checkpoint']}, preference {json.dumps(t['preference'])}")
    print(f"scene graph: {'perception every %d steps' % cfg.perception_every if cfg.perception else 'ground truth'}; "
          f"perturbation: {t['perturbation']}; adaptation {res.adapt_time_s:.2f} s")
    attributed = ", ".join(t["adapt_attributed"]) or f"none ({t['adapt_stop_reason']})"
    how = "given by --adapt-objects" if t["adapt_mode"] == "oracle" else "attributed by adaptation"
    print(f"correction about: {attributed} ({how}; candidates: {', '.join(t['adapt_candidates']) or 'none'})")
    skipped = f"; skipped as infeasible (no plan meets the preference): {t['new_scenes_rejected']}" if t["new_scenes_rejected"] else ""
    print(f"new scenes: seeds {t['new_scene_seeds']}{skipped}")
    print(format_table(t, t["preference"]["target"]))
    for k, v in res.files.items():
        print(f"wrote {v}")
    print(f"wall time {res.wall_time_s:.1f} s")
    return 0


# --- opa dataset ----------------------------------------------------------------------------------
def _record_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", type=_task, required=True, help="task id")
    p.add_argument("--n", type=int, required=True, help="number of perturbation episodes")
    p.add_argument("--seed", type=int, default=0, help="base seed (episode i uses seed + i; default 0)")
    p.add_argument("--out", required=True, help="output .h5 (a .json is written next to it)")
    add_checkpoint_argument(p, DEFAULT_CHECKPOINT, "policy that runs before the human steps in (default %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.add_argument("--preference", default=None,
                   help="hidden preference as JSON, the same as `opa demo --preference` (missing keys from the task default)")


def _record_run(args) -> int:
    check_output_file(args.out, "--out")
    check_int(args.n, "--n", 1, 10_000)
    check_int(args.seed, "--seed", 0, MAX_SEED - 10_000)
    _single_thread()
    from tqdm import tqdm

    from opa.dataset.record import record_dataset
    from opa.runner import load_agent
    from opa_tasks import parse_preference

    pref = None if args.preference is None else parse_preference(args.task, args.preference)
    t0 = time.perf_counter()
    bar = tqdm(total=args.n, desc="recording", disable=not sys.stderr.isatty())
    try:
        with interruptible():  # the closed loop's QP solver can turn a signal into another error
            ds = record_dataset(args.task, args.n, args.seed, args.out, agent=load_agent(args.checkpoint),
                                overwrite=args.overwrite, progress=lambda i: bar.update(1), preference=pref)
    except Interrupted as exc:
        raise exc.with_kept(f"nothing written to {args.out} (episodes are moved into place only once all {args.n} "
                            "are recorded; the temporary folder was removed); run the same command again") from None
    finally:
        bar.close()
    print(f"wrote {ds.h5_path} and {ds.json_path}: {len(ds.episodes)} episodes of {ds.env_id} in {time.perf_counter() - t0:.1f} s")
    return 0


def _info_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="dataset .h5")
    p.add_argument("--task", type=_task, default=None, help="refuse a dataset of another task")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _info_run(args) -> int:
    from opa.dataset.format import load_dataset

    s = load_dataset(args.file, args.task).summary()
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"{s['file']}: {s['episodes']} episodes of {s['env_id']}")
    print(f"preference: {json.dumps(s['preference'])}")
    print(f"human noise (traj_0; each episode has its own seed): {json.dumps(s['noise'])}")
    print(f"{'traj':8} {'seed':>5} {'scene':6} {'steps':>5} {'correction steps':>17} {'length m':>9} {'moved m':>8} {'turned deg':>10}")
    for e in s["per_episode"]:
        print(f"{e['traj']:8} {e['seed']!s:>5} {e['scene']!s:6} {e['steps']:>5} {e['perturbation_start_step']:>8}-{e['perturbation_end_step']:<8} "
              f"{e['perturbation_length_m']:>9.3f} {e['perturbation_displacement_m']:>8.3f} {e['perturbation_rotation_rad'] * 57.29578:>10.1f}")
    return 0


def _replay_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="dataset .h5")
    p.add_argument("--task", type=_task, default=None, help="refuse a dataset of another task")
    p.add_argument("--json", default=None, help="write the replay report as JSON to this file")


def _replay_run(args) -> int:
    check_output_file(args.json, "--json")
    _single_thread()
    from opa.dataset.record import replay_dataset

    r = replay_dataset(args.file, args.task)
    print(f"{r.file}: replayed {r.episodes} episodes, {r.steps} steps")
    print(f"  max configuration error {r.max_config_error:.2e} (tolerance {r.config_tolerance:.0e}), "
          f"max velocity error {r.max_velocity_error:.2e} (tolerance {r.velocity_tolerance:.0e}), "
          f"perturbation pose path vs restored TCP {r.max_pose_error_m:.2e} m")
    print("  states reproduced" if r.ok else "  STATES NOT REPRODUCED")
    if args.json:
        write_json(args.json, r.to_dict())
    return 0 if r.ok else 1


# --- opa bench episode ----------------------------------------------------------------------------
def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", type=_task, default=DEFAULT_TASK, help=f"task id (default {DEFAULT_TASK})")
    add_checkpoint_argument(p, DEFAULT_CHECKPOINT, "checkpoint name (default %(default)s)")
    p.add_argument("--json", default=None, help="write the figures as JSON to this file")
    p.add_argument("--perception-episodes", type=int, default=1, help="episodes with perception every step (default 1)")


def _bench_run(args) -> int:
    check_output_file(args.json, "--json")
    _single_thread()
    from opa.bench.episode import run_bench
    from opa.runner import load_agent

    res = run_bench(args.task, load_agent(args.checkpoint), perception_episodes=args.perception_episodes)
    for k in ("ik_ms_median", "control_step_ms_median", "realtime_factor_gt", "realtime_factor_perception",
              "env_step_ms_median", "plan_ms_median", "perception_ms_median"):
        print(f"{k:28} {res[k]:.3f}")
    if args.json:
        write_json(args.json, res)
        print(f"wrote {args.json}")
    return 0


COMMANDS = [
    Command("demo", None, "before/after one-shot adaptation from a human correction (runs/demo: mp4, paths png, table)",
            _demo_args, _demo_run),
    Command("dataset", "record", "record perturbation episodes (ManiSkill trajectory .h5/.json + perturbation group)",
            _record_args, _record_run),
    Command("dataset", "info", "summarise a perturbation dataset", _info_args, _info_run),
    Command("dataset", "replay", "replay the recorded env states and check they are reproduced", _replay_args, _replay_run),
    Command("bench", "episode", "IK / control-step time and real-time factors of whole episodes (GT and perception)",
            _bench_args, _bench_run),
]
