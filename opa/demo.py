"""`opa demo`: the paper's claim on the simulated Panda, end to end.

1. the pretrained policy (`checkpoints.load`) runs in the training scene and in 5 new scenes
   (perception in the loop by default): it carries the can to the goal and ignores the inspector.
   The new scenes follow the protocol's rule (`opa eval adaptation`): of the candidate seeds 101,
   102, ... the first 5 where a plan meeting the preference exists (`opa.evaluation.scenes.feasible`);
2. one shipped perturbation (the simulated human's correction, `opa_tasks/data/<task>.h5`) is
   replayed; with ``--preference`` (a preference other than the shipped one) the simulated human
   makes a fresh correction in the training scene instead;
3. the policy adapts (only the object features change) within the budget (1 s; ``clock`` "work" by
   default, as `opa eval adaptation`: the iterations 1 s pays for on the reference machine, so the
   demo gives the same numbers on a slow or loaded machine; "wall": stop after 1 s of wall time);
4. it runs again in the training scene and the same 5 new scenes.

Writes ``OUT/demo.mp4`` (before / human correction / after, training scene), ``OUT/paths.png``
(carried-object paths) and ``OUT/demo.json`` (or ``--json``): the table below as JSON,
``{"before"|"after": {"train_scene"|"new_scenes": {position_loss_m, rotation_loss_rad,
goal_reached_rate, min_distance_m, contact_rate}}}`` (``contact_rate``: the episodes in which the
arm pushed against an object or the scenery, the simulator's contacts; ``per_scene`` names them
in ``contact_objects`` with ``contact_steps``), plus ``adapt_attributed`` (the object(s) adaptation
attributed the correction to; ``[]`` with ``adapt_stop_reason`` "no_object" / "no_improvement"
when none), ``adapt_mode`` ("auto", or "oracle" with ``--adapt-objects``), ``adapt_candidates``
and ``adapt_loss_decrease`` (per candidate), ``adapt_budget_s`` / ``adapt_clock`` (the budget and
what it counted), ``new_scene_seeds`` (the scenes used) and
``new_scenes_rejected`` (candidates skipped as infeasible).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from opa.cli.framework import write_json
from opa.runner import EpisodeResult, RunnerConfig
from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference

DEFAULT_TASK = "OPA-CanInspection-v1"
FIRST_NEW_SCENE_SEED = 101  # candidates 101, 102, ...: the first `new_scenes` feasible ones are used


@dataclass
class DemoConfig:
    task: str = DEFAULT_TASK
    checkpoint: str = "opa_3d"
    out: Path = Path("runs/demo")
    json_path: Optional[Path] = None
    preference: Optional[Preference] = None
    perception: bool = True
    perception_every: int = 15
    new_scenes: int = 5
    first_new_scene_seed: int = FIRST_NEW_SCENE_SEED
    dataset: Optional[Path] = None
    perturbation_index: int = 0
    budget_s: float = 1.0
    clock: str = "work"  # `policies.budget.CLOCKS`: "work" (deterministic, the harness's default) or "wall"
    video: bool = True
    progress: bool = True
    adapt_objects: Optional[Sequence[str]] = None  # oracle attribution (None: adaptation attributes the correction)

    def __post_init__(self) -> None:
        from policies.budget import CLOCKS

        if self.clock not in CLOCKS:  # refused before any episode runs, not at adaptation half-way through
            raise ValueError(f"demo clock must be one of {list(CLOCKS)}, got {self.clock!r}")


@dataclass
class DemoResult:
    table: dict
    before_train: EpisodeResult
    after_train: EpisodeResult
    before_new: List[EpisodeResult]
    after_new: List[EpisodeResult]
    perturbation: Perturbation
    adapt_time_s: float
    wall_time_s: float
    files: Dict[str, str] = field(default_factory=dict)


def summarise(results: Sequence[EpisodeResult]) -> dict:
    return {
        "position_loss_m": float(np.mean([r.position_loss_m for r in results])),
        "rotation_loss_rad": float(np.mean([r.rotation_loss_rad for r in results])),
        "goal_reached_rate": float(np.mean([r.goal_reached for r in results])),
        "min_distance_m": float(np.mean([r.min_distance_m for r in results])),
        "contact_rate": float(np.mean([r.contact_steps > 0 for r in results])),
        "episodes": len(results),
    }


def format_table(table: dict, target: str) -> str:
    head = (f"{'':7} {'scene':17} {'min dist to ' + target:>24} {'position loss':>14} {'orientation error':>18} "
            f"{'goal reached':>13} {'arm contact':>12}")
    lines = [head, "-" * len(head)]
    for when in ("before", "after"):
        for key, label in (("train_scene", "training scene"), ("new_scenes", "new scenes")):
            row = table[when][key]
            n = row["episodes"]
            label = label if n == 1 else f"{label} (x{n})"
            lines.append(f"{when:7} {label:17} {row['min_distance_m']:>22.3f} m {row['position_loss_m']:>12.3f} m "
                         f"{np.rad2deg(row['rotation_loss_rad']):>14.1f} deg {row['goal_reached_rate'] * n:>9.0f}/{n} "
                         f"{row['contact_rate'] * n:>10.0f}/{n}")
    hits = [f"{when} {'training scene' if r['scene_seed'] is None else 'new scene %d' % r['scene_seed']}: "
            f"{', '.join(r['contact_objects'])} ({r['contact_steps']} steps)"
            for when in ("before", "after") for r in table.get("per_scene", {}).get(when, []) if r.get("contact_steps")]
    if hits:  # the arm is stopped where it pushes: that scene's position loss is the blocked arm's, not the plan's
        lines.append("arm pushed against (the simulator's contacts): " + "; ".join(hits))
    return "\n".join(lines)


class _Frames:
    """Collects render-camera frames (every `every`-th call) with a caption burnt in."""

    def __init__(self, env, enabled: bool, every: int = 2) -> None:
        self.env, self.enabled, self.frames, self.caption = env, enabled, [], ""
        self.every, self.calls = every, 0

    def grab(self, *_args) -> None:
        self.calls += 1
        if not self.enabled or (self.calls - 1) % self.every:
            return
        import cv2

        img = self.env.render()
        img = np.ascontiguousarray((img.cpu().numpy() if hasattr(img, "cpu") else np.asarray(img)).reshape(-1, *img.shape[-3:])[0])
        cv2.rectangle(img, (0, 0), (img.shape[1], 34), (0, 0, 0), -1)
        cv2.putText(img, self.caption, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        self.frames.append(img)


def replay_perturbation_frames(env, dataset_path: Path, index: int, frames: _Frames):
    """Restore the shipped episode's recorded states over the correction and render them."""
    from opa.dataset.format import load_dataset, load_env_states, state_at

    ds = load_dataset(dataset_path, env.unwrapped.spec.id)
    if not 0 <= index < len(ds.episodes):
        raise ValueError(f"--perturbation-index {index} out of range: {dataset_path} holds {len(ds.episodes)} perturbations")
    ep = ds.episodes[index]
    if frames.enabled:
        env.reset(**ep.reset_kwargs)
        states = load_env_states(ds.h5_path, ep.traj)
        for t in range(ep.perturbation.start_step, ep.perturbation.end_step + 1):
            env.unwrapped.set_state_dict(state_at(states, t))
            frames.grab()
    return ep.perturbation


class _DemoRun:
    """The demo's shared state (env, agent, IK, runner config, progress bar, video frames) and its
    steps, in the order `run_demo` calls them."""

    def __init__(self, cfg: DemoConfig, agent=None) -> None:
        from tqdm import tqdm

        from opa_tasks import make as make_env
        from opa_tasks import shipped_dataset
        from opa.runner import load_agent
        from policies.planning.ik import PandaIK

        self.cfg = cfg
        self.env = make_env(cfg.task, render_mode="rgb_array" if cfg.video else None)
        self.u = u = self.env.unwrapped
        self.agent = agent if agent is not None else load_agent(cfg.checkpoint)
        self.ik = PandaIK(Pose.from_sapien(u.agent.robot.pose))
        self.rcfg = RunnerConfig(perception=cfg.perception, perception_every=cfg.perception_every)
        if cfg.preference is not None:
            u.check_preference(cfg.preference)
        self.pref_opts = {} if cfg.preference is None else {"preference": cfg.preference.to_dict()}
        self.dataset = Path(cfg.dataset) if cfg.dataset else shipped_dataset(cfg.task)
        if cfg.dataset:  # a user-given dataset is validated (task, perturbation group, workspace) before any episode runs
            from opa.dataset.format import load_dataset

            load_dataset(self.dataset, cfg.task)
        n_new = cfg.new_scenes
        self.new_scene_seeds, self.rejected_scenes = self.screen_new_scenes()
        self.bar = tqdm(total=2 * (n_new + 1) + 2, desc="opa demo", disable=not cfg.progress, unit="step")
        self.frames = _Frames(self.env, cfg.video)

    def episode(self, scene_seed: Optional[int], caption: str, record: bool) -> EpisodeResult:
        """One closed-loop episode in the training scene (None) or a new scene."""
        from opa.runner import run_episode

        opts = {"scene": "train"} if scene_seed is None else {"scene": "new", "scene_seed": int(scene_seed)}
        self.frames.caption = caption
        grab = self.frames.grab if record else None
        res = run_episode(self.env, self.agent, self.ik, self.rcfg, reset_kwargs=dict(seed=0, options={**opts, **self.pref_opts}),
                          on_step=grab)
        self.bar.update(1)
        return res

    def episodes(self, when: str) -> Tuple[EpisodeResult, List[EpisodeResult]]:
        """The training scene (recorded) and the new scenes, `when` = "before" / "after" adaptation."""
        self.bar.set_postfix_str(f"{when} adaptation")
        train = self.episode(None, f"{when.upper()} adaptation - training scene", True)
        if when == "before":
            self.train_graph = self.training_graph(train)
        return train, [self.episode(s, "", False) for s in self.new_scene_seeds]

    def screen_new_scenes(self) -> Tuple[List[int], List[int]]:
        """The new scenes, by the protocol's rule (`opa.evaluation.scenes.screen_new_scenes`): the
        first `new_scenes` candidate seeds from `first_new_scene_seed` on where a plan meeting the
        preference exists; an infeasible one (the arm cannot hold the preferred pose there) says
        nothing about adaptation and is skipped. Returns (kept seeds, rejected seeds)."""
        from opa.evaluation.scenes import MAX_TRIES_PER_SCENE, screen_new_scenes

        n, first = self.cfg.new_scenes, self.cfg.first_new_scene_seed
        candidates = range(first, first + MAX_TRIES_PER_SCENE * n)
        _, rep = screen_new_scenes(self.env, candidates, n, self.ik, options=self.pref_opts)
        seed_of = lambda label: int(label.split("-")[-1])
        if len(rep.kept) < n:
            self.env.close()  # nothing has run yet: the demo stops here, before any episode
            raise ValueError(f"opa demo: the preference {self.u.preference.to_dict()} is infeasible in {self.cfg.task}: only "
                             f"{len(rep.kept)} of scenes {first}-{first + len(candidates) - 1} admit a plan meeting it "
                             f"(needed {n})")
        return [seed_of(k) for k in rep.kept], [seed_of(r) for r in rep.rejected]

    def training_graph(self, before_train: EpisodeResult):
        """The graph adaptation sees (the first episode's, carried object out); --adapt-objects is
        checked against it here, before the remaining episodes run, not after."""
        from perception.pipeline import ground_truth_scene_graph

        u, cfg = self.u, self.cfg
        graph = (before_train.initial_graph if before_train.initial_graph is not None
                 else ground_truth_scene_graph(self.env)).without(u.carried_name)
        self.train_scene = {"target": u.ground_truth_poses()[u.preference.target], "goal": u.goal_carried_pose,
                            "start": u.start_tcp_pose * u.carried_offset, "preference": u.preference}
        if cfg.adapt_objects is not None:
            known = [n.name for n in graph.nodes]
            missing = [n for n in cfg.adapt_objects if n not in known]
            if missing or not cfg.adapt_objects:
                raise ValueError(f"--adapt-objects {list(cfg.adapt_objects)}: {missing or 'empty'} not objects of {cfg.task} "
                                 f"(objects: {known})")
        return graph

    def correction(self) -> Tuple[Perturbation, str]:
        """The human's correction: a shipped one, or a fresh one when the preference is not the shipped one."""
        from opa.runner import gripper_action, run_episode
        from opa_tasks.human import SimulatedHuman

        cfg, env, u, dataset = self.cfg, self.env, self.u, self.dataset
        self.bar.set_postfix_str("human correction")
        self.frames.caption = "HUMAN CORRECTION - simulated human drags the gripper"
        env.reset(seed=0, options={"scene": "train", **self.pref_opts})
        self.start_c, self.goal_c = u.carried_pose(), u.goal_carried_pose
        shipped_pref = None
        if dataset.is_file():
            from opa.dataset.format import load_dataset

            shipped_pref = load_dataset(dataset, cfg.task).episodes[0].perturbation.preference
        if cfg.preference is None or (shipped_pref is not None and shipped_pref == cfg.preference):
            if not dataset.is_file():
                raise FileNotFoundError(f"{dataset}: shipped perturbation dataset missing (record one with `opa dataset record`)")
            pert = replay_perturbation_frames(env, dataset, cfg.perturbation_index, self.frames)
            source = f"replayed {dataset.name} #{cfg.perturbation_index}"
        else:
            human = SimulatedHuman(seed=cfg.perturbation_index, gripper=gripper_action(env))
            res = run_episode(env, self.agent, self.ik, RunnerConfig(perception=False),
                              reset_kwargs=dict(seed=0, options={"scene": "train", **self.pref_opts}), human=human,
                              perturb_at=10, stop_after_perturbation=True, on_step=self.frames.grab if cfg.video else None)
            pert = res.perturbation
            source = "fresh simulated-human correction (custom --preference)"
        self.bar.update(1)
        return pert, source

    def adapt(self, pert: Perturbation):
        """One-shot adaptation from `pert` in the training scene; returns (AdaptResult, wall seconds)."""
        from policies.budget import Budget
        from policies.opa.adapt import adapt

        self.bar.set_postfix_str("adapting")
        ta = time.perf_counter()
        names = None if self.cfg.adapt_objects is None else list(self.cfg.adapt_objects)
        budget = Budget(self.cfg.budget_s, self.cfg.clock)
        res = adapt(self.agent, self.train_graph, pert.in_carried_frame(), budget, start=self.start_c,
                    goal=self.goal_c, names=names)
        elapsed = time.perf_counter() - ta
        self.bar.update(1)
        return res, elapsed

    def write_outputs(self, table: dict, before_train: EpisodeResult, after_train: EpisodeResult, pert: Perturbation,
                      t0: float) -> Dict[str, str]:
        """demo.mp4, paths.png, demo.json (and the --json copy); sets the table's wall_time_s."""
        cfg, out, frames = self.cfg, Path(self.cfg.out), self.frames
        files = {}
        if cfg.video and frames.frames:
            import imageio.v2 as imageio

            files["video"] = str(out / "demo.mp4")
            imageio.mimwrite(files["video"], frames.frames, fps=int(self.u.control_freq) // frames.every, macro_block_size=1)
        files["paths"] = str(out / "paths.png")
        plot_paths(files["paths"], self.train_scene, before_train, after_train, pert)
        table["wall_time_s"] = time.perf_counter() - t0
        files["json"] = str(out / "demo.json")
        for t in [Path(files["json"])] + ([Path(cfg.json_path)] if cfg.json_path else []):
            write_json(t, table)
        if cfg.json_path:
            files["json_copy"] = str(cfg.json_path)
        return files


def _table(cfg: DemoConfig, u, before: Tuple[EpisodeResult, List[EpisodeResult]],
           after: Tuple[EpisodeResult, List[EpisodeResult]], source: str, adapt_res, adapt_time: float,
           new_seeds: Sequence[int], rejected: Sequence[int]) -> dict:
    """The before/after table (the module docstring's JSON)."""
    return {
        "before": {"train_scene": summarise([before[0]]), "new_scenes": summarise(before[1])},
        "after": {"train_scene": summarise([after[0]]), "new_scenes": summarise(after[1])},
        "task": cfg.task, "checkpoint": cfg.checkpoint, "preference": u.preference.to_dict(),
        "perception": cfg.perception, "perception_every": cfg.perception_every,
        "new_scene_seeds": [int(s) for s in new_seeds], "new_scenes_rejected": [int(s) for s in rejected],
        "perturbation": source,
        "adapt_time_s": adapt_time, "adapt_budget_s": cfg.budget_s, "adapt_clock": cfg.clock,
        "adapt_stop_reason": adapt_res.stop_reason,
        "adapt_mode": adapt_res.mode, "adapt_attributed": list(adapt_res.attributed),
        "adapt_candidates": list(adapt_res.candidates),
        "adapt_loss_decrease": {k: float(v) for k, v in adapt_res.loss_decrease.items()},
        "per_scene": {
            when: [dict(r.metrics(), scene_seed=r.scene_seed) for r in [train, *new]]
            for when, (train, new) in (("before", before), ("after", after))
        },
    }


def run_demo(cfg: DemoConfig, agent=None) -> DemoResult:
    """Run the demo (see the module docstring). `agent` defaults to `load_agent(cfg.checkpoint)`."""
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    run = _DemoRun(cfg, agent)
    before = run.episodes("before")
    pert, source = run.correction()
    adapt_res, adapt_time = run.adapt(pert)
    after = run.episodes("after")
    run.bar.close()
    table = _table(cfg, run.u, before, after, source, adapt_res, adapt_time, run.new_scene_seeds, run.rejected_scenes)
    files = run.write_outputs(table, before[0], after[0], pert, t0)
    run.env.close()
    return DemoResult(table, before[0], after[0], before[1], after[1], pert, adapt_time, table["wall_time_s"], files)


def plot_paths(path: str, scene: dict, before: EpisodeResult, after: EpisodeResult, pert: Perturbation) -> None:
    """Top and side view of the carried object's path in the training scene: before/after adaptation
    and the human's correction, with the preference object and its preferred distance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pref, target = scene["preference"], scene["target"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    corr = np.stack([(p * pert.carried_offset).p for p in pert.poses])
    for ax, (i, j, names) in zip(axes, ((0, 1, ("x (m)", "y (m)")), (1, 2, ("y (m)", "z (m)")))):
        for res, colour, label in ((before, "tab:red", "before adaptation"), (after, "tab:green", "after adaptation")):
            xy = np.stack([p.p for p in res.carried_poses])
            ax.plot(xy[:, i], xy[:, j], color=colour, lw=2, label=label)
        ax.plot(corr[:, i], corr[:, j], "--", color="tab:blue", lw=2, label="human correction")
        for name, p, mk in (("start", scene["start"].p, "ko"), ("goal", scene["goal"].p, "k*")):
            ax.plot(p[i], p[j], mk, ms=10)
            ax.annotate(name, (p[i], p[j]), textcoords="offset points", xytext=(5, 5))
        ax.plot(target.p[i], target.p[j], "s", color="tab:orange", ms=12, label=pref.target)
        if (i, j) == (0, 1):
            ax.add_patch(plt.Circle((target.p[0], target.p[1]), pref.distance, color="tab:orange", fill=False, ls=":",
                                    label=f"preferred distance {pref.distance:.2f} m (a sphere in 3-D)"))
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].set_title("training scene, top view (carried object)")
    axes[1].set_title("training scene, side view (carried object)")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
