"""Runs the comparison: scenes and perturbations once, then one cell per (method, budget, trial).

A cell builds a fresh method (seeded from run seed, trial and method name), adapts it in the
training scene within the budget, plans in the training scene and every new scene, and scores each
plan with `opa.evaluation.metrics` against ground truth. Cells run in `workers` spawned worker
processes (single-threaded BLAS and torch, so results are bit-identical for a seed), with a
progress bar; each finished cell is written to the results file at once, so an interrupted run
resumes where it stopped.
"""
from __future__ import annotations

import os
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from opa.evaluation.config import EvalConfig, budget_key
from opa.evaluation.results import ResultsFile


def method_seed(seed: int, trial: int, method: str) -> int:
    return int(np.random.SeedSequence([int(seed), int(trial), zlib.crc32(method.encode())]).generate_state(1)[0] % (2**31))


@dataclass(frozen=True)
class Workload:
    """Everything a worker needs (picklable): the scenes, the corrections, where the OPA policy is."""

    config: EvalConfig
    scenes: tuple  # EvalScene, training scene first
    perturbations: Dict[int, list]
    checkpoint_path: Optional[str]
    scene_report: Optional[dict] = None  # opa.evaluation.scenes.SceneSetReport.to_dict()


_WORK: Optional[Workload] = None
_OPA_POLICY = None


def _init_worker(work: Workload) -> None:
    global _WORK
    import torch

    torch.set_num_threads(1)
    _WORK = work


def _make_method(name: str, seed: int, work: Workload):
    from policies.baselines import make_method

    train = work.scenes[0]
    if name != "opa":
        return make_method(name, seed=seed, preference=train.preference)
    global _OPA_POLICY
    from opa.runner import STEP_M, Planner
    from policies.agent import OPAAgent
    from policies.checkpoint_io import load_policy
    from policies.ik import PandaIK

    if work.checkpoint_path is None:
        raise ValueError("method 'opa' needs a policy checkpoint (--checkpoint)")
    if _OPA_POLICY is None:
        _OPA_POLICY = load_policy(work.checkpoint_path)
    agent = OPAAgent(_OPA_POLICY, step_m=STEP_M)
    sc = train.planning
    planner = Planner(agent, PandaIK(train.robot_base), sc.carried, sc.carried_offset, plan_steps=200)
    extra = {} if work.config.adapt_objects is None else {"adapt_objects": tuple(work.config.adapt_objects)}
    return make_method("opa", seed=seed, agent=agent, planner=planner, **extra)


_SCORING = None


def _scoring(work: Workload):
    """What every plan is scored with, built once per process: the arm's IK (the executability
    projection), the task's catalogue (collisions) and its success tolerances."""
    global _SCORING
    if _SCORING is None or _SCORING[0] is not work.config:
        from opa.evaluation.metrics import Tolerances
        from opa.evaluation.scenes import task_class
        from opa_tasks.collision import CollisionProbe
        from policies.ik import PandaIK

        cls = task_class(work.config.task)
        _SCORING = (work.config, PandaIK(work.scenes[0].robot_base), cls.CATALOGUE, Tolerances.of_task(cls),
                    CollisionProbe.for_task(cls.CATALOGUE))
    return _SCORING[1:]


def score_plan(traj, sc, work: Workload) -> dict:
    """One plan made executable (same waypoint count and IK projection for every method), then scored."""
    from opa.evaluation.metrics import executable_plan, trajectory_metrics

    ik, catalogue, tol, probe = _scoring(work)
    plan, moved = executable_plan(traj, ik, work.config.steps, sc.start_qpos)
    met = trajectory_metrics(plan, sc.planning.carried_offset, sc.gt_poses, sc.preference, sc.goal_carried,
                             catalogue, tol, probe, unreachable=moved)
    return met.to_dict()


def run_cell(method: str, budget: float, trial: int, work: Optional[Workload] = None) -> dict:
    """Adapt + plan + score one cell; returns its JSON record."""
    from policies.baselines import Budget

    work = work or _WORK
    cfg = work.config
    seed = method_seed(cfg.seed, trial, method)
    m = _make_method(method, seed, work)
    train = work.scenes[0]
    perts = work.perturbations[trial][: m.n_perturbations]
    t0 = time.perf_counter()
    report = m.adapt(train.planning, perts, Budget(budget, cfg.clock))
    t_adapt = time.perf_counter() - t0
    scenes = []
    for sc in work.scenes:
        t1 = time.perf_counter()
        traj = m.plan(sc.planning)
        scenes.append({"kind": sc.kind, "scene": sc.label, "scene_seed": sc.scene_seed, **score_plan(traj, sc, work),
                       "plan_wall_s": time.perf_counter() - t1, "waypoints": len(traj)})
    return {"method": method, "budget": float(budget), "trial": int(trial), "seed": seed, "scenes": scenes,
            "adapt": report.to_dict(), "adapt_wall_s": t_adapt, "n_perturbations": len(perts)}


def _run_cell_star(args) -> dict:
    return run_cell(*args)


def prepare(config: EvalConfig, perturbations_path: Optional[Path] = None, log=print) -> Workload:
    """Build the scenes (simulator, renderer for perception) and the perturbations of every trial."""
    from opa.evaluation.config import task_default_preference
    from opa.evaluation.perturbations import dataset_trials, kinematic_trials, resolve_source, save_perturbations
    from opa.evaluation.scenes import build_scenes
    from opa_tasks.preference import Preference

    pref = Preference.from_dict(config.preference) if config.preference is not None else task_default_preference(config.task)
    t0 = time.perf_counter()
    scenes, report = build_scenes(config.task, config.scenes, config.seed, config.poses, pref, config.steps,
                                  config.scene_set)
    log(f"built {len(scenes)} feasible scenes ({config.poses} poses, scene set {config.scene_set}) in "
        f"{time.perf_counter() - t0:.1f} s; {len(report.rejected)} infeasible scene(s) replaced")
    for sc in scenes:
        if sc.planning.graph.missing:
            log(f"  scene {sc.planning.name}: not perceived: {list(sc.planning.graph.missing)}")
    source = config.perturbations if config.perturbations == "kinematic" or config.perturbations.endswith(".h5") \
        else resolve_source(config.perturbations, config.task, pref)
    if source == "kinematic":
        perts = kinematic_trials(scenes[0], config.trials, config.seed, config.task)
    else:
        perts = dataset_trials(source, config.task, config.trials, pref)
    log(f"perturbations: {source} ({config.trials} trial(s) x {len(perts[0])})")
    if perturbations_path is not None:
        save_perturbations(Path(perturbations_path), perts, source)
    ckpt = None
    if "opa" in config.methods:
        ckpt = _snapshot_checkpoint(config.checkpoint, log)
    return Workload(config, tuple(scenes), perts, ckpt, report.to_dict())


def _snapshot_checkpoint(name: str, log) -> str:
    """A private copy of the checkpoint file, so every cell of the run uses the same weights even
    if the file is replaced meanwhile; its sha256 goes to the log."""
    import shutil
    import tempfile

    import checkpoints
    from checkpoints.download import sha256_file

    src = checkpoints.resolve(name)
    dst = Path(tempfile.mkdtemp(prefix="opa-eval-")) / src.name
    shutil.copyfile(src, dst)
    log(f"checkpoint {name}: {src} sha256 {sha256_file(dst)}")
    return str(dst)


def resolve_config(config: EvalConfig) -> EvalConfig:
    """`config` with --perturbations resolved ('auto' -> 'kinematic' or the dataset path), so the
    results file records the source actually used."""
    from dataclasses import replace

    from opa.evaluation.config import task_default_preference
    from opa.evaluation.perturbations import resolve_source
    from opa_tasks.preference import Preference

    pref = Preference.from_dict(config.preference) if config.preference is not None else task_default_preference(config.task)
    return replace(config, perturbations=resolve_source(config.perturbations, config.task, pref))


def run(config: EvalConfig, json_path: Path, *, progress: bool = True, log=print,
        work: Optional[Workload] = None) -> ResultsFile:
    """Run every cell of `config` not yet in `json_path` (resuming), saving after each."""
    in_process = work is not None  # a prepared workload (tests): run here; the CLI: worker processes
    if work is None:
        config = resolve_config(config)
    else:  # a prepared workload (tests, calibration) fixes the perturbation source
        from dataclasses import replace

        config = replace(config, perturbations=work.config.perturbations)
    results = ResultsFile(json_path, config)  # refuses a file of another configuration before any work
    todo = [c for c in config.cells() if not results.done(*c)]
    log(f"{len(config.cells()) - len(todo)} of {len(config.cells())} cells already in {json_path}; running {len(todo)}")
    if not todo:
        results.save()
        return results
    json_path = Path(json_path)
    work = work or prepare(config, json_path.with_name(json_path.stem + ".perturbations.json"), log)
    results.scenes = work.scene_report
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="cells", unit="cell", disable=not progress, file=sys.stderr)
    t0 = time.perf_counter()
    try:
        if in_process:
            _init_worker(work)
            for c in todo:
                results.add(run_cell(*c, work=work))
                results.save()
                bar.set_postfix_str(f"{c[0]} {budget_key(c[1])}s t{c[2]}")
                bar.update()
        else:
            import multiprocessing as mp

            # single-threaded BLAS in the workers (set before they start): the same summation order
            # on every run, so a seed gives bit-identical numbers
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[var] = "1"
            with ProcessPoolExecutor(max_workers=config.workers, mp_context=mp.get_context("spawn"),
                                     initializer=_init_worker, initargs=(work,)) as pool:
                futures = {pool.submit(_run_cell_star, c): c for c in todo}
                for fut in as_completed(futures):
                    c = futures[fut]
                    results.add(fut.result())
                    results.save()
                    bar.set_postfix_str(f"{c[0]} {budget_key(c[1])}s t{c[2]}")
                    bar.update()
    finally:
        bar.close()
        results.wall_time_s += time.perf_counter() - t0
        results.save()
    return results
