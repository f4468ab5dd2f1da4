"""`opa render` (images of every task from every camera) and `opa bench tasks` (reset/step timings, marker detection rate)."""
from __future__ import annotations

import argparse
from pathlib import Path

from opa.cli.framework import Command, write_json


def _task_ids(names):
    from opa_tasks.registration import TASKS

    if not names or names == ["all"]:
        return list(TASKS)
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        raise ValueError(f"--task: unknown {unknown}; allowed: {sorted(TASKS)} or 'all'")
    return names


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--camera-size must look like 640x480, got {text!r}")
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"--camera-size: width and height must be in [16, 4096], got {text!r}")
    return w, h


def _render_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", action="append", help="task id (repeatable; default: all tasks)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default: runs/demo)")
    p.add_argument("--seed", type=int, default=0, help="reset seed (default 0)")
    p.add_argument("--scene", choices=("train", "new"), default="train", help="training scene or a seeded new scene")
    p.add_argument("--scene-seed", type=int, default=None, help="seed of the new scene (with --scene new)")
    p.add_argument("--camera-size", type=_size, default=None, help="sensor camera resolution WxH (default 640x480)")


def _render_run(args: argparse.Namespace) -> int:
    from opa_tasks.render import render_task

    options = {"scene": args.scene}
    if args.scene_seed is not None:
        options["scene_seed"] = args.scene_seed
    for task_id in _task_ids(args.task):
        paths = render_task(task_id, args.out, seed=args.seed, options=options, camera_size=args.camera_size)
        print(f"{task_id}: {len(paths)} images in {paths[0].parent}")
        for p in paths:
            print(f"  {p}")
    return 0


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", action="append", help="task id (repeatable; default: all tasks)")
    p.add_argument("--runs", type=int, default=5, help="timed resets / steps per measurement (median is reported)")
    p.add_argument("--seeds", type=int, default=20, help="new-scene seeds for the marker detection rate")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")


def _bench_run(args: argparse.Namespace) -> int:
    from opa.bench.tasks import bench_task

    if args.runs < 1 or args.seeds < 0:
        raise ValueError("--runs must be >= 1 and --seeds >= 0")
    results = {}
    for task_id in _task_ids(args.task):
        r = bench_task(task_id, runs=args.runs, seeds=args.seeds)
        results[task_id] = r
        t = r["timings_s"]
        print(f"{task_id}: reset state {t['state']['reset']:.3f} s, step state {t['state']['step']:.4f} s, "
              f"reset rgbd {t['rgbd']['reset']:.3f} s, step rgbd {t['rgbd']['step']:.4f} s; "
              f"markers detected {r['markers']['visible_detected_rate']:.3f} of the visible ones "
              f"({r['markers']['visible_total']} over {args.seeds} seeds), "
              f"{r['markers']['any_camera_rate']:.3f} of all markers")
        rates = r["markers"].get("object_detected_rate", {})
        if rates:
            print("  objects seen (fraction of seeds): " + ", ".join(f"{n} {v:.2f}" for n, v in rates.items()))
    if args.json:
        print(f"wrote {write_json(args.json, results)}")
    return 0


COMMANDS = [
    Command("render", None, "render every task from its cameras into PNG files (default runs/demo)", _render_args, _render_run),
    Command("bench", "tasks", "reset/step timings (state, rgbd) and marker detection rate at reset over new scenes",
            _bench_args, _bench_run),
]
