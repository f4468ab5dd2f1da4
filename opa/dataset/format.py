"""The perturbation-replay dataset: ManiSkill trajectory files plus one `perturbation` group per episode.

Layout (ManiSkill's own trajectory format, written by `mani_skill.utils.wrappers.RecordEpisode`, so
ManiSkill's replay tool and `ManiSkillTrajectoryDataset` read it unchanged):

    F.h5   traj_<i>/{obs, actions, terminated, truncated, success, fail, env_states/..., rewards}
           traj_<i>/perturbation/   <- added by us
               poses        (T, 7) float64, TCP poses x y z qw qx qy qz (world frame), one per step
               attrs: start_step, end_step (control steps of the episode), task (env id),
                      preference (JSON of opa_tasks.preference.Preference), scene_seed,
                      noise (JSON of the simulated human's noise parameters and seed),
                      carried_offset (7,), robot_base_pose (7,), format_version
    F.json env_info (env_id, env_kwargs, max_episode_steps), episodes[i].reset_kwargs, ...

Reading validates everything and raises ValueError naming the file and the field: unreadable or
truncated files, a dataset of another task, a missing perturbation group, a perturbation outside
the arm's workspace.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference

PERTURBATION_GROUP = "perturbation"
# 1: episodes end when the human lets go, success False throughout, env states without the task state.
# 2: episodes carry on to the goal, per-step success (the task's condition) and fail labels, env
#    states with the task state ("opa_task": layout, goal, preference, preference met so far).
FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode of a dataset: its trajectory group name, reset kwargs and the perturbation."""

    traj: str
    reset_kwargs: dict
    elapsed_steps: int
    perturbation: Perturbation
    robot_base_pose: Pose


@dataclass(frozen=True)
class PerturbationDataset:
    """A validated dataset file pair (h5 + json)."""

    h5_path: Path
    json_path: Path
    env_id: str
    env_kwargs: dict
    episodes: Tuple[EpisodeRecord, ...]

    def perturbations(self) -> List[Perturbation]:
        return [e.perturbation for e in self.episodes]

    def summary(self) -> dict:
        """What `opa dataset info` prints (JSON-friendly)."""
        eps = []
        for e in self.episodes:
            p = e.perturbation
            eps.append({
                "traj": e.traj,
                "steps": e.elapsed_steps,
                "seed": e.reset_kwargs.get("seed"),
                "scene": (e.reset_kwargs.get("options") or {}).get("scene"),
                "perturbation_start_step": p.start_step,
                "perturbation_end_step": p.end_step,
                "perturbation_length_m": float(np.linalg.norm(np.diff(p.positions(), axis=0), axis=1).sum()),
                "perturbation_displacement_m": p.start.distance_to(p.end),
                "perturbation_rotation_rad": p.start.angle_to(p.end),
            })
        return {"file": str(self.h5_path), "env_id": self.env_id, "episodes": len(self.episodes),
                "preference": self.episodes[0].perturbation.preference.to_dict() if self.episodes else None,
                "noise": self.episodes[0].perturbation.noise if self.episodes else None,
                "per_episode": eps}


def json_path_for(h5_path: Path) -> Path:
    return Path(h5_path).with_suffix(".json")


# --- writing ----------------------------------------------------------------------------------
def write_fail_labels(group) -> None:
    """Per-step `fail` (ManiSkill's trajectory format): False throughout, the OPA tasks define no
    failure condition. Same length as the `success` RecordEpisode wrote."""
    if "fail" not in group:
        group.create_dataset("fail", data=np.zeros(len(group["success"]), dtype=bool))


def write_perturbation(group, pert: Perturbation, robot_base_pose: Pose) -> None:
    """Add the `perturbation` group to an open h5py trajectory group."""
    g = group.create_group(PERTURBATION_GROUP)
    g.create_dataset("poses", data=np.stack([p.to_list() for p in pert.poses]).astype(np.float64))
    g.attrs["start_step"] = int(pert.start_step)
    g.attrs["end_step"] = int(pert.end_step)
    g.attrs["task"] = pert.task or ""
    g.attrs["preference"] = json.dumps(pert.preference.to_dict() if pert.preference else None)
    g.attrs["scene_seed"] = -1 if pert.scene_seed is None else int(pert.scene_seed)
    g.attrs["noise"] = json.dumps(pert.noise)
    g.attrs["carried_offset"] = np.asarray(pert.carried_offset.to_list())
    g.attrs["robot_base_pose"] = np.asarray(robot_base_pose.to_list())
    g.attrs["format_version"] = FORMAT_VERSION


# --- reading ----------------------------------------------------------------------------------
def _open_h5(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path}: not a readable HDF5 trajectory file (corrupted or truncated?): {exc}") from exc


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise ValueError(f"{path}: missing; a ManiSkill trajectory .h5 needs its .json next to it")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON (corrupted or truncated?): {exc}") from exc
    for key in ("env_info", "episodes"):
        if key not in data:
            raise ValueError(f"{path}: missing field '{key}' (not a ManiSkill trajectory json)")
    if "env_id" not in data["env_info"]:
        raise ValueError(f"{path}: missing field 'env_info.env_id'")
    return data


def _read_perturbation(h5_path: Path, traj: str, g, env_id: str) -> Tuple[Perturbation, Pose]:
    where = f"{h5_path}: {traj}/{PERTURBATION_GROUP}"
    try:
        poses = np.asarray(g["poses"][()], dtype=float)
        attrs = {k: g.attrs[k] for k in ("start_step", "end_step", "task", "preference", "scene_seed", "noise",
                                         "carried_offset", "robot_base_pose")}
    except KeyError as exc:
        raise ValueError(f"{where}: missing field {exc.args[0]!r}") from exc
    except OSError as exc:
        raise ValueError(f"{where}: unreadable (corrupted or truncated?): {exc}") from exc
    version = int(g.attrs.get("format_version", 1))
    if version not in READABLE_FORMAT_VERSIONS:
        raise ValueError(f"{where}.format_version is {version}; this opa reads format versions {list(READABLE_FORMAT_VERSIONS)}")
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"{where}/poses: expected shape (T, 7) [x y z qw qx qy qz], got {poses.shape}")
    task = str(attrs["task"])
    if task and task != env_id:
        raise ValueError(f"{where}.task: perturbation recorded for {task!r} but the dataset's env_id is {env_id!r}")
    pref_d = json.loads(attrs["preference"])
    try:
        pref = Preference.from_dict(pref_d) if pref_d is not None else None
        base = Pose.from_list(attrs["robot_base_pose"])
        pert = Perturbation.from_arrays(
            poses[:, :3], poses[:, 3:], start_step=int(attrs["start_step"]), end_step=int(attrs["end_step"]),
            preference=pref, scene_seed=None if int(attrs["scene_seed"]) < 0 else int(attrs["scene_seed"]),
            noise={k: float(v) for k, v in json.loads(attrs["noise"]).items()},
            carried_offset=Pose.from_list(attrs["carried_offset"]), task=task or env_id)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc
    from policies.planning.ik import in_workspace

    outside = [i for i, p in enumerate(pert.poses) if not in_workspace(p, base)]
    if outside:
        p = pert.poses[outside[0]].p.round(3).tolist()
        raise ValueError(f"{where}/poses: {len(outside)} pose(s) outside the Panda's workspace "
                         f"(first: index {outside[0]} at {p} m; base at {base.p.round(3).tolist()})")
    return pert, base


def load_dataset(path, task: Optional[str] = None) -> PerturbationDataset:
    """Open and validate a perturbation dataset (`path` is the .h5; its .json must sit next to it)."""
    h5_path = Path(path)
    if h5_path.suffix != ".h5":
        raise ValueError(f"{h5_path}: a dataset file must end in .h5 (with its .json next to it)")
    if not h5_path.is_file():
        raise FileNotFoundError(f"{h5_path}: no such dataset file")
    meta = _load_json(json_path_for(h5_path))
    env_id = str(meta["env_info"]["env_id"])
    if task is not None and env_id != task:
        raise ValueError(f"{h5_path}: env_info.env_id is {env_id!r}, expected {task!r} (a dataset from another task)")
    episodes: List[EpisodeRecord] = []
    with _open_h5(h5_path) as f:
        in_h5 = sorted(k for k in f.keys() if k.startswith("traj_"))
        listed = {f"traj_{ep.get('episode_id')}" for ep in meta["episodes"]}
        if len(in_h5) != len(meta["episodes"]) or set(in_h5) - listed:
            extra = sorted(set(in_h5) - listed)
            raise ValueError(f"{json_path_for(h5_path)} lists {len(meta['episodes'])} episode(s) but {h5_path} holds "
                             f"{len(in_h5)} trajectories" + (f" (not listed: {extra[:5]})" if extra else "")
                             + "; the pair does not belong together (a stale or truncated sidecar?)")
        for ep in meta["episodes"]:
            traj = f"traj_{ep['episode_id']}"
            if traj not in f:
                raise ValueError(f"{h5_path}: group {traj!r} listed in the json is missing (truncated file?)")
            g = f[traj]
            for field in ("actions", "env_states"):
                if field not in g:
                    raise ValueError(f"{h5_path}: {traj}/{field} missing (not a ManiSkill trajectory with env states)")
            if PERTURBATION_GROUP not in g:
                raise ValueError(f"{h5_path}: {traj}/{PERTURBATION_GROUP} missing (not a perturbation dataset)")
            pert, base = _read_perturbation(h5_path, traj, g[PERTURBATION_GROUP], env_id)
            episodes.append(EpisodeRecord(traj, dict(ep.get("reset_kwargs") or {}), int(ep["elapsed_steps"]), pert, base))
    if not episodes:
        raise ValueError(f"{h5_path}: no episodes")
    return PerturbationDataset(h5_path, json_path_for(h5_path), env_id, dict(meta["env_info"].get("env_kwargs") or {}),
                               tuple(episodes))


def load_env_states(h5_path: Path, traj: str) -> Dict:
    """The recorded env states of one trajectory as a nested dict of (T+1, ...) arrays."""
    with _open_h5(h5_path) as f:
        def read(g):
            return {k: (read(v) if hasattr(v, "keys") else v[()]) for k, v in g.items()}

        try:
            return read(f[traj]["env_states"])
        except OSError as exc:
            raise ValueError(f"{h5_path}: {traj}/env_states unreadable (corrupted or truncated?): {exc}") from exc


def load_actions(h5_path: Path, traj: str) -> np.ndarray:
    with _open_h5(h5_path) as f:
        return np.asarray(f[traj]["actions"][()])


def state_at(states: Dict, t: int) -> Dict:
    """Index a nested dict of arrays at time `t`, keeping a batch dimension of 1 (ManiSkill's layout)."""
    return {k: (state_at(v, t) if isinstance(v, dict) else v[t:t + 1]) for k, v in states.items()}


def flatten_state(states: Dict) -> np.ndarray:
    """Concatenate a nested state dict in key order -> (T, D)."""
    parts = []
    for k in sorted(states):
        v = states[k]
        parts.append(flatten_state(v) if isinstance(v, dict) else np.asarray(v, dtype=np.float64).reshape(len(v), -1))
    return np.concatenate(parts, axis=1)


def split_state(states: Dict) -> Tuple[np.ndarray, np.ndarray]:
    """ManiSkill env states -> (configuration (T, P), velocities (T, V)).

    Actors are [pos 3, quat 4, lin vel 3, ang vel 3]; articulations are the same root state followed
    by qpos (dof) and qvel (dof). Configurations replay exactly; velocities of bodies resting in
    contact carry PhysX solver noise (its warm-start cache is not part of the state), so the two are
    checked with different tolerances.
    """
    conf, vel = [], []
    for kind in sorted(states):
        for name in sorted(states[kind]) if isinstance(states[kind], dict) else []:
            v = states[kind][name]
            if isinstance(v, dict):  # e.g. controller state: configuration-like
                conf.append(flatten_state(v))
                continue
            a = np.asarray(v, dtype=np.float64).reshape(len(v), -1)
            if kind in ("actors", "articulations") and a.shape[1] >= 13:
                dof = (a.shape[1] - 13) // 2
                conf += [a[:, :7], a[:, 13:13 + dof]]
                vel += [a[:, 7:13], a[:, 13 + dof:]]
            else:
                conf.append(a)
    T = len(next(iter(next(iter(states.values())).values())))
    cat = lambda xs: np.concatenate(xs, axis=1) if xs else np.zeros((T, 0))  # noqa: E731
    return cat(conf), cat(vel)


def refuse_overwrite(out: Path, overwrite: bool) -> None:
    for p in (out, json_path_for(out)):
        if p.exists() and not overwrite:
            raise ValueError(f"{p}: already exists; pass --overwrite to replace it")


def atomic_move(src_h5: Path, dst_h5: Path) -> None:
    """Move a finished h5/json pair into place (each a rename, so a crash never leaves half a file)."""
    dst_h5.parent.mkdir(parents=True, exist_ok=True)
    os.replace(json_path_for(src_h5), json_path_for(dst_h5))
    os.replace(src_h5, dst_h5)
