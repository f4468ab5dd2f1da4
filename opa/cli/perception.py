"""CLI: `opa eval perception`, `opa bench perception`, `opa viz perception` (heavy imports inside run)."""
from __future__ import annotations

import argparse
import os

from opa.cli.framework import MAX_SEED, Command, check_int, check_output_file, write_json

DEFAULT_TASK = "OPA-CanInspection-v1"


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default=DEFAULT_TASK, help="task id (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="first scene seed")
    p.add_argument("--width", type=int, default=None, help="override every camera's width (px)")
    p.add_argument("--height", type=int, default=None, help="override every camera's height (px)")
    p.add_argument("--camera-pose", action="append", default=[], metavar="NAME=ex,ey,ez,tx,ty,tz",
                   help="move camera NAME to eye e looking at target t (world, m); repeatable")
    p.add_argument("--backend", default="aruco", choices=("aruco", "apriltag"), help="marker detector")
    p.add_argument("--no-icp", action="store_true", help="marker (+depth distance) poses only, no ICP")
    p.add_argument("--use-cameras", default=None, metavar="NAME[,NAME]",
                   help="perceive with these cameras only (default: all cameras of the task)")


def _check_scene_args(args) -> None:
    check_int(args.seed, "--seed", 0, MAX_SEED)
    check_int(args.width, "--width", 16, 4096)  # the same bounds as `opa render --camera-size`
    check_int(args.height, "--height", 16, 4096)


def _perception_config(args):
    from perception.pipeline import PerceptionConfig

    cams = tuple(c for c in args.use_cameras.split(",") if c) if args.use_cameras else None
    return PerceptionConfig(backend=args.backend, use_icp=not args.no_icp, cameras=cams)


def _cameras(args):
    from perception.eval_env import CameraOverride

    return tuple(CameraOverride.parse(t) for t in args.camera_pose)


def _single_thread() -> None:
    # the machine's cores are shared: keep open3d / OpenCV / torch on one thread
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)


# --- eval -------------------------------------------------------------------------------------
def _eval_args(p: argparse.ArgumentParser) -> None:
    _scene_args(p)
    p.add_argument("--n", type=int, default=5, help="number of scenes (seeds seed..seed+n-1)")
    p.add_argument("--no-occlusion", action="store_true", help="skip the arm-occlusion frames")
    p.add_argument("--json", default=None, help="write the results here")


def _eval_run(args) -> int:
    check_output_file(args.json, "--json")  # before minutes of rendering, not after
    _check_scene_args(args)
    check_int(args.n, "--n", 1, 10_000)
    _single_thread()
    from perception.evaluation import EvalConfig, evaluate
    from perception.report import eval_table

    cfg = EvalConfig(args.task, args.seed, args.n, args.width, args.height, _cameras(args),
                     not args.no_occlusion, _perception_config(args))
    out = evaluate(cfg)
    print(eval_table(out))
    if args.json:
        print(f"wrote {write_json(args.json, out)}")
    return 0


# --- bench ------------------------------------------------------------------------------------
def _bench_args(p: argparse.ArgumentParser) -> None:
    _scene_args(p)
    p.add_argument("--reps", type=int, default=20, help="timed repetitions per stage")
    p.add_argument("--scene", default="train", choices=("train", "new"),
                   help="the task's fixed training layout (default) or the randomised layout of --seed")
    p.add_argument("--json", default=None, help="write the timings here")


def _bench_run(args) -> int:
    check_output_file(args.json, "--json")
    _check_scene_args(args)
    check_int(args.reps, "--reps", 1, 10_000)
    _single_thread()
    from opa.bench.perception import bench

    out = bench(args.task, args.seed, args.reps, args.width, args.height, _cameras(args), _perception_config(args), args.scene)
    for k, v in out["stages_ms_median"].items():
        print(f"{k:>22s}: {v:8.2f} ms")
    if args.json:
        print(f"wrote {write_json(args.json, out)}")
    return 0


# --- viz --------------------------------------------------------------------------------------
def _viz_args(p: argparse.ArgumentParser) -> None:
    _scene_args(p)
    p.add_argument("--out", default="runs/perception/viz.png", help="PNG to write")
    p.add_argument("--occlude", action="store_true", help="show a frame with the arm reaching over the objects")


def _viz_run(args) -> int:
    check_output_file(args.out, "--out")
    _check_scene_args(args)
    _single_thread()
    from perception.viz import render_debug

    path = render_debug(args.task, args.seed, args.out, args.width, args.height, _cameras(args),
                        _perception_config(args), occlude=args.occlude)
    print(f"wrote {path}")
    return 0


COMMANDS = [
    Command("eval", "perception", "pose errors of markers+ICP perception against ground truth", _eval_args, _eval_run),
    Command("bench", "perception", "time detection, PnP, back-projection and ICP on a rendered scene", _bench_args, _bench_run),
    Command("viz", "perception", "overlay detected markers, estimated and true object frames on the camera images", _viz_args, _viz_run),
]
