"""`OPAAgent`: the metres-facing OPA policy with per-object adaptable features.

The agent pose is whatever the caller passes (the closed-loop runner passes the carried object's
pose). Features are keyed by object name; an object seen for the first time gets the "ignore"
initialisation (`OPAPolicy.ignore_features`). The start pose (an imaginary rotation node) is the
one given to `reset`/`rollout`, or else the first pose passed to `step`. A policy with the pass
memory (`PolicyConfig.pos_memory`) remembers, from `reset` on, how near `step` has come to each node.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional

import numpy as np
import torch

from opa_tasks.poses import Pose
from perception.scene_graph import SceneGraph
from policies.opa.node_tensors import node_features, node_tensors
from policies.opa.model import ObjectFeatures, OPAPolicy
from policies.opa.encoding import SceneTensors, encoding_to_pose, pose_position, pose_rotation
from policies.units import to_units


@dataclass(frozen=True)
class Action:
    """One policy evaluation in normalised units: unit translation direction `v` (d,), desired
    orientation encoding `w` (2 or 6,), and attention per node name (position: objects + 'goal';
    rotation: objects + 'start' + 'goal')."""

    v: np.ndarray
    w: np.ndarray
    pos_attention: Dict[str, float]
    rot_attention: Dict[str, float]
    least_srd: Optional[Dict[str, float]] = None  # pass memory after this pose (position nodes by name)


class OPAAgent:
    """OPA policy acting on `SceneGraph`s in metres.

    policy: a trained `OPAPolicy`. step_m: translation per step (m); the last step snaps onto the
    goal position when it is closer than one step."""

    def __init__(self, policy: OPAPolicy, step_m: float = 0.02) -> None:
        if not (np.isfinite(step_m) and step_m > 0):
            raise ValueError(f"OPAAgent step_m must be a finite number > 0 (metres), got {step_m!r}")
        self.policy = policy.eval()
        self.step_m = float(step_m)
        self.features: Dict[str, ObjectFeatures] = {}
        self.start: Optional[Pose] = None
        self.goal: Optional[Pose] = None
        self.least_srd: Dict[str, float] = {}  # the pass memory of `step` since `reset`

    @property
    def dim(self) -> int:
        return self.policy.config.dim

    # --- features -------------------------------------------------------------------------------
    def features_for(self, names: Iterable[str]) -> List[ObjectFeatures]:
        """Features of `names` in order, creating "ignore" features for new objects."""
        out = []
        for n in names:
            if n not in self.features:
                self.features[n] = self.policy.ignore_features()
            out.append(self.features[n])
        return out

    def reset(self, start: Pose, goal: Optional[Pose] = None, forget_features: bool = False) -> None:
        """Begin a new motion from `start` (and to `goal`); keep learned features unless told otherwise."""
        self.start = start
        self.least_srd = {}
        if goal is not None:
            self.goal = goal
        if forget_features:
            self.features.clear()

    # --- acting ---------------------------------------------------------------------------------
    def feature_tensors(self, names):
        feats = self.features_for(names)
        d = self.policy.config
        c_p = torch.tensor(np.array([f.c_p for f in feats], dtype=np.float32).reshape(1, len(feats), d.pos_feat_dim))
        c_r = torch.tensor(np.array([f.c_r for f in feats], dtype=np.float32).reshape(1, len(feats), d.rot_feat_dim))
        off = torch.tensor(np.array([f.offset for f in feats], dtype=np.float32).reshape(1, len(feats), d.offset_dim))
        return c_p, c_r, off

    def act(self, agent_pose: Pose, graph: SceneGraph, goal: Pose,
            least_srd: Optional[Dict[str, float]] = None) -> Action:
        """Evaluate both networks at `agent_pose` (records `goal`; the start defaults to this pose).
        least_srd: the pass memory before this pose (by node name; missing: not approached yet)."""
        if self.start is None:
            self.start = agent_pose
        self.goal = goal
        dim = self.dim
        scene = SceneTensors.from_graph(graph, dim)
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))
        nt = node_tensors(self.policy, scene, f32(pose_position(self.start, dim)), f32(pose_rotation(self.start, dim)),
                          f32(pose_position(goal, dim)), f32(pose_rotation(goal, dim)), batch=1)
        agent = f32(pose_position(agent_pose, dim))[None]
        names = list(scene.names)
        before = torch.tensor([[(least_srd or {}).get(n, float("inf")) for n in names + ["goal"]]])
        with torch.inference_mode():
            c_p, c_r, off = node_features(self.policy, *self.feature_tensors(scene.names))
            v, a_p, least = self.policy.position_step(agent, nt.pos_p, nt.pos_r, c_p, nt.goal, before)
            w, a_r = self.policy.rotation_action(agent, nt.rot_p, nt.rot_r, nt.rot_R, off, c_r)
        return Action(v[0].numpy().astype(float), w[0].numpy().astype(float),
                      dict(zip(names + ["goal"], a_p[0].tolist())), dict(zip(names + ["start", "goal"], a_r[0].tolist())),
                      dict(zip(names + ["goal"], least[0].tolist())))

    def step(self, agent_pose: Pose, graph: SceneGraph, goal: Pose) -> Pose:
        """Next desired pose: one `step_m` along the policy's direction, oriented as the policy says."""
        a = self.act(agent_pose, graph, goal, self.least_srd)
        self.least_srd = a.least_srd or {}
        x = pose_position(agent_pose, self.dim)
        g = pose_position(goal, self.dim)
        step = to_units(self.step_m)
        nxt = g if np.linalg.norm(g - x) <= step else x + step * a.v
        return encoding_to_pose(nxt, a.w, self.dim, z_m=float(agent_pose.p[2]))

    def rollout(self, start: Pose, goal: Pose, graph: SceneGraph, n_steps: int) -> List[Pose]:
        """`n_steps` policy steps from `start` in a static scene: n_steps + 1 poses, start first.
        The orientation of every pose after the start is the policy's desired orientation."""
        if n_steps < 0:
            raise ValueError(f"rollout n_steps must be >= 0, got {n_steps}")
        self.reset(start, goal)
        poses = [start]
        for _ in range(n_steps):
            poses.append(self.step(poses[-1], graph, goal))
        return poses
