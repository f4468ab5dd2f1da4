"""`opa viz` (policy): PNGs of 2-D rollouts with per-node attention arrows, and the paper's Fig. 4 sweep.

policy_rollouts.png: 2-D scenes with one repel and one attract object (the learned table features);
    every few steps an arrow from the agent to each node (objects, goal) whose length is that node's
    position attention.
policy_feature_sweep.png: one object's c_P swept from repel to attract,
    c_P = (1 - lambda) c_repel + lambda c_attract, lambda in [0, 1]; all rollouts in one plot, plus the
    calibrated "ignore" value (dashed).
"""
from __future__ import annotations

from pathlib import Path
from typing import List

import numpy as np

from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa import synthetic as syn
from policies.opa.agent import OPAAgent
from policies.opa.model import ObjectFeatures, OPAPolicy
from policies.units import to_metres, to_units

_COLORS = {"repel": "tab:red", "attract": "tab:green", "goal": "tab:blue", "object": "tab:gray"}


def _pose2(p_units) -> Pose:
    return Pose(np.array([*to_metres(np.asarray(p_units, dtype=float)), 0.0]), [1.0, 0.0, 0.0, 0.0])


def _xy(poses: List[Pose]) -> np.ndarray:
    return np.array([to_units(p.p[:2]) for p in poses])


def rollouts_figure(policy: OPAPolicy, path: Path, seed: int = 0, n_scenes: int = 3) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng([seed, 21])
    fig, axes = plt.subplots(1, n_scenes, figsize=(5 * n_scenes, 5))
    for ax in np.atleast_1d(axes):
        s, g = syn.sample_start_goal(rng, 2)
        objs = syn.sample_two_objects(rng, s, g, policy.config.agent_radius)
        kinds = ["repel", "attract"] if rng.random() < 0.5 else ["attract", "repel"]
        nodes = tuple(ObjectNode(i, kinds[i], _pose2(p), float(to_metres(r))) for i, (p, r) in enumerate(objs))
        graph = SceneGraph(nodes=nodes, source="synthetic")
        agent = OPAAgent(policy, step_m=float(to_metres(syn.DEFAULT_STEP)))
        for k in kinds:
            agent.features[k] = policy.typed_features(k, "ignore")
        start, goal = _pose2(s), _pose2(g)
        n = int(1.6 * np.linalg.norm(g - s) / syn.DEFAULT_STEP) + 10
        poses = agent.rollout(start, goal, graph, n)
        xy = _xy(poses)
        for (p, r), k in zip(objs, kinds):
            ax.add_patch(plt.Circle(p, r, color=_COLORS[k], alpha=0.3))
            ax.add_patch(plt.Circle(p, r + policy.config.agent_radius, color=_COLORS[k], fill=False, ls=":"))
        ax.plot(*xy.T, "k.-", ms=3, lw=1, label="rollout")
        ax.plot(*s, "ko", ms=8, label="start")
        ax.plot(*g, "b*", ms=14, label="goal")
        for i in range(0, len(poses) - 1, 4):
            act = agent.act(poses[i], graph, goal)
            targets = {kinds[0]: objs[0][0], kinds[1]: objs[1][0], "goal": g}
            for name, a in act.pos_attention.items():
                d = targets[name] - xy[i]
                d = d / (np.linalg.norm(d) + 1e-9)
                ax.arrow(*xy[i], *(0.8 * a * d), color=_COLORS[name], width=0.015, head_width=0.08, length_includes_head=True)
        ax.set_aspect("equal")
        ax.set_title("arrows: position attention per node")
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def feature_sweep_figure(policy: OPAPolicy, path: Path, seed: int = 0, n_lambda: int = 11) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng([seed, 22])
    s = np.array([0.0, 0.0])
    g = np.array([7.0, 0.0])
    r = 1.0
    p = np.array([3.5, 0.35 * (r + policy.config.agent_radius)]) + rng.normal(scale=0.05, size=2)
    graph = SceneGraph(nodes=(ObjectNode(0, "object", _pose2(p), float(to_metres(r))),), source="synthetic")
    rep = policy.typed_features("repel", "ignore")
    att = policy.typed_features("attract", "ignore")
    ign = policy.ignore_features()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.add_patch(plt.Circle(p, r, color="tab:gray", alpha=0.35))
    ax.add_patch(plt.Circle(p, r + policy.config.agent_radius, color="tab:gray", fill=False, ls=":"))
    cmap = plt.get_cmap("coolwarm_r")
    n = int(1.6 * np.linalg.norm(g - s) / syn.DEFAULT_STEP) + 10
    for lam in np.linspace(0.0, 1.0, n_lambda):
        agent = OPAAgent(policy, step_m=float(to_metres(syn.DEFAULT_STEP)))
        agent.features["object"] = ObjectFeatures((1 - lam) * rep.c_p + lam * att.c_p, ign.c_r, ign.offset)
        xy = _xy(agent.rollout(_pose2(s), _pose2(g), graph, n))
        ax.plot(*xy.T, color=cmap(lam), lw=1.5)
    agent = OPAAgent(policy, step_m=float(to_metres(syn.DEFAULT_STEP)))
    xy = _xy(agent.rollout(_pose2(s), _pose2(g), graph, n))
    ax.plot(*xy.T, "k--", lw=1.2, label=f"ignore init (lambda={float(policy.lambda_p):.2f})")
    ax.plot(*s, "ko", ms=8)
    ax.plot(*g, "b*", ms=14)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, ax=ax, label="lambda: repel (0) -> attract (1)")
    ax.set_aspect("equal")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("c_P = (1 - lambda) c_repel + lambda c_attract (paper Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_all(policy: OPAPolicy, out: Path, seed: int = 0) -> List[Path]:
    if policy.config.dim != 2:
        raise ValueError(f"opa viz policy draws 2-D rollouts: --checkpoint must be a 2-D policy, got dim={policy.config.dim}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [rollouts_figure(policy, out / "policy_rollouts.png", seed),
            feature_sweep_figure(policy, out / "policy_feature_sweep.png", seed)]
