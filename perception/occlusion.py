"""Arm postures that hide markers, and rendering the cameras with the arm in one of them
(`opa eval perception`'s occluded frames, `opa viz perception --occlude`)."""
from __future__ import annotations

from typing import List, Optional

import numpy as np

from opa_tasks.poses import Pose


def reach_qpos(yaw: float, n_joints: int) -> np.ndarray:
    """A Panda posture leaning over the table with the hand ~10 cm above it, turned by ``yaw``."""
    q = np.zeros(n_joints)
    q[:7] = [yaw, 0.75, 0.0, -1.55, 0.0, 2.3, np.pi / 4]
    q[7:] = 0.04
    return q


def occluding_postures(env, max_objects: int = 3) -> List[np.ndarray]:
    """Yaw the reaching arm towards the first few non-carried objects (deterministic)."""
    u = env.unwrapped
    base = Pose.from_sapien(u.agent.robot.pose).p
    gt = u.ground_truth_poses()
    n = int(u.agent.robot.get_qpos().shape[-1])
    names = [o.name for o in u.catalogue.objects if o.role != "carried" and o.name in gt][:max_objects]
    return [reach_qpos(float(np.arctan2(*(gt[nm].p[:2] - base[:2])[::-1])), n) for nm in names]


def render_with_qpos(env, qpos: Optional[np.ndarray]):
    """The observation with the arm set to `qpos` (no physics step: the objects do not move)."""
    import torch

    u = env.unwrapped
    if qpos is not None:
        u.agent.robot.set_qpos(torch.as_tensor(qpos, dtype=torch.float32)[None])
    return u.get_obs()
