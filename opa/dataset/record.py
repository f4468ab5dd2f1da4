"""Recording and replaying the perturbation dataset (the file format is `opa.dataset.format`).

Recording: each episode resets the task's training scene, runs the pretrained OPA policy in the
closed loop (ground-truth scene graph) and, at a random early step, the simulated human drags the
end effector to the hidden preference; when the human lets go the policy carries on to the goal.
ManiSkill's `RecordEpisode` writes actions, observations, env states (with the task state:
layout, goal, preference, "preference met so far") and the per-step `success` label, which is the
task's own success condition (goal reached and preference met at some step); `fail` is written
False at every step because the OPA tasks define no failure condition (docs/loop.md). The
`perturbation` group is added afterwards. Everything is written into a temporary folder next to the output and moved into place
only once the new file has been re-read and validated, so an existing dataset is never clobbered
by a half-written one (and never replaced at all without ``overwrite``).

Replay: for every step t the recorded state s_t is restored, the recorded action applied, and the
resulting state compared with the recorded s_{t+1}; the TCP poses of the restored states must match
the perturbation's pose path.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np

from opa.cli.framework import remove_stale_temp_dirs
from opa.dataset.format import (PerturbationDataset, atomic_move, load_actions, load_dataset, load_env_states, refuse_overwrite,
                         split_state, state_at, write_fail_labels, write_perturbation)
from opa_tasks import make
from opa_tasks.arrays import to_numpy
from opa_tasks.poses import Pose

SOURCE_DESC = ("OPA closed loop (pretrained policy, ground-truth scene graph, mink IK, pd_joint_pos) in the "
               "training scene; at a random early step the simulated human (opa_tasks.human) drags the end "
               "effector to the hidden preference; when the human lets go the policy carries on to the goal. "
               "success = the task's success condition (goal reached and preference met at some step); "
               "fail is always False (the tasks define no failure condition).")


def record_dataset(task: str, n: int, seed: int, out, *, agent, overwrite: bool = False,
                   perturb_window=(5, 25), progress: Optional[Callable[[int], None]] = None,
                   preference=None) -> PerturbationDataset:
    """Record `n` perturbation episodes of `task` into `out` (.h5, plus .json).

    preference: an `opa_tasks.preference.Preference` the human corrects towards instead of the
    task's default (passed as a reset option, so the recorded reset kwargs replay it)."""
    from mani_skill.utils.wrappers import RecordEpisode

    from opa.runner import RunnerConfig, gripper_action, run_episode
    from opa_tasks.human import SimulatedHuman
    from policies.planning.ik import PandaIK

    out = Path(out)
    if out.suffix != ".h5":
        raise ValueError(f"--out {out}: a dataset file must end in .h5")
    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    refuse_overwrite(out, overwrite)
    options = {"scene": "train"} if preference is None else {"scene": "train", "preference": preference.to_dict()}
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_dirs(out.parent, ".record-")
    tmp = Path(tempfile.mkdtemp(prefix=f".record-{os.getpid()}-", dir=out.parent))
    try:
        env = make(task)
        rec = RecordEpisode(env, output_dir=str(tmp), trajectory_name=out.stem, save_video=False,
                            source_type="human", source_desc=SOURCE_DESC)
        u = env.unwrapped
        base = Pose.from_sapien(u.agent.robot.pose)
        ik = PandaIK(base)
        grip = gripper_action(env)
        perts = []
        for i in range(n):
            rng = np.random.default_rng([seed, i])
            human = SimulatedHuman(seed=int(rng.integers(0, 2**31 - 1)), gripper=grip)
            res = run_episode(rec, agent, ik, RunnerConfig(perception=False),
                              reset_kwargs=dict(seed=int(seed) + i, options=dict(options)),
                              human=human, perturb_at=int(rng.integers(*perturb_window)))
            if res.perturbation is None:
                raise RuntimeError(f"episode {i} reached the goal before the human stepped in; lower the perturbation step")
            perts.append(res.perturbation)
            if progress is not None:
                progress(i)
        rec.close()
        import h5py

        tmp_h5 = tmp / out.name
        with h5py.File(tmp_h5, "a") as f:
            for i, p in enumerate(perts):
                write_perturbation(f[f"traj_{i}"], p, base)
                write_fail_labels(f[f"traj_{i}"])
        import json

        meta_path = tmp_h5.with_suffix(".json")
        meta = json.loads(meta_path.read_text())
        for ep in meta["episodes"]:
            ep.setdefault("fail", False)
        meta_path.write_text(json.dumps(meta, indent=2))
        compress_h5(tmp_h5)
        load_dataset(tmp_h5, task)  # re-read and validate before it replaces anything
        atomic_move(tmp_h5, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return load_dataset(out, task)


def compress_h5(path: Path) -> None:
    """Rewrite an h5 file with gzip-compressed datasets and compact headers (h5py, ManiSkill's tools
    and `ManiSkillTrajectoryDataset` read it unchanged; the per-step task state repeats and shrinks
    to almost nothing)."""
    import h5py

    path = Path(path)
    tmp = path.with_name(path.name + ".gz.tmp")

    def copy(src, dst):
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for name, item in src.items():
            if isinstance(item, h5py.Group):
                copy(item, dst.create_group(name))
            else:
                opts = dict(compression="gzip", compression_opts=6, shuffle=True) if item.shape != () else {}
                d = dst.create_dataset(name, data=item[()], **opts)
                for k, v in item.attrs.items():
                    d.attrs[k] = v

    # libver="latest": compact object headers, a third of the size for files of many small datasets
    with h5py.File(path, "r") as src, h5py.File(tmp, "w", libver="latest") as dst:
        copy(src, dst)
    tmp.replace(path)


@dataclass(frozen=True)
class ReplayReport:
    """Largest deviations found while replaying: configuration (m / rad / joint units), velocities
    (m/s, rad/s) and the restored TCP poses against the perturbation's pose path (m)."""

    file: str
    episodes: int
    steps: int
    max_config_error: float
    max_velocity_error: float
    max_pose_error_m: float
    per_episode_config_error: List[float]
    config_tolerance: float = 5e-4
    velocity_tolerance: float = 0.05

    @property
    def ok(self) -> bool:
        return (self.max_config_error <= self.config_tolerance and self.max_velocity_error <= self.velocity_tolerance
                and self.max_pose_error_m <= 1e-4)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["ok"] = self.ok
        return d


def replay_dataset(path, task: Optional[str] = None, progress: Optional[Callable[[int], None]] = None) -> ReplayReport:
    """Restore each recorded state, apply the recorded action, compare with the next recorded state."""
    ds = load_dataset(path, task)
    kwargs = {k: v for k, v in ds.env_kwargs.items() if k in ("obs_mode", "control_mode", "sim_backend", "reward_mode")}
    env = make(ds.env_id, **kwargs)
    u = env.unwrapped
    per_ep, vel_err, pose_err, steps = [], 0.0, 0.0, 0
    try:
        for i, ep in enumerate(ds.episodes):
            states = load_env_states(ds.h5_path, ep.traj)
            actions = load_actions(ds.h5_path, ep.traj)
            conf, vel = split_state(states)
            if len(conf) != len(actions) + 1:
                raise ValueError(f"{ds.h5_path}: {ep.traj} has {len(actions)} actions but {len(conf)} states (expected one more)")
            env.reset(**ep.reset_kwargs)
            err = 0.0
            for t in range(len(actions)):
                u.set_state_dict(state_at(states, t))
                env.step(actions[t])
                c, v = split_state({k: v for k, v in to_numpy(u.get_state_dict()).items() if k in states})
                err = max(err, float(np.abs(c[0] - conf[t + 1]).max()))
                vel_err = max(vel_err, float(np.abs(v[0] - vel[t + 1]).max()))
            pert = ep.perturbation
            for k, t in enumerate(range(pert.start_step, pert.end_step + 1)):
                u.set_state_dict(state_at(states, t))
                pose_err = max(pose_err, u.tcp_pose().distance_to(pert.poses[k]))
            per_ep.append(err)
            steps += len(actions)
            if progress is not None:
                progress(i)
    finally:
        env.close()
    return ReplayReport(str(ds.h5_path), len(ds.episodes), steps, max(per_ep), vel_err, pose_err, per_ep)
