"""Calibrate where "ignore" sits between the learned repel and attract position features.

For lambda on a grid in [0, 1], c_P = (1 - lambda) c_repel + lambda c_attract is given to one object
near the straight start-goal path in `n_scenes` synthetic scenes (own RNG stream); the policy is
rolled out (batched, normalised units) with and without the object. The chosen lambda minimises the
mean |min distance to the object with it - without it| / reach: the object then neither pulls nor
pushes. The value is stored in the policy (`lambda_p` buffer) and so in the checkpoint.
"""
from __future__ import annotations

from typing import Dict

import numpy as np
import torch

from policies.opa import synthetic as syn
from policies.opa.model import ATTRACT, POS_GOAL, REPEL, OPAPolicy

CALIBRATION_STREAM = 11


@torch.no_grad()
def _rollout_min_dist(policy: OPAPolicy, start, goal, obj_p, obj_r, c_obj, use_object: bool, n_steps: int, step: float):
    B = len(start)
    x = start.clone()
    goal_c = policy.pos_table[POS_GOAL].expand(B, 1, -1)
    if use_object:
        nodes_p = torch.stack([obj_p, goal], 1)
        nodes_r = torch.stack([obj_r, torch.full_like(obj_r, policy.config.goal_radius)], 1)
        c = torch.cat([c_obj.expand(B, 1, -1), goal_c], 1)
    else:
        nodes_p, nodes_r, c = goal[:, None], torch.full((B, 1), policy.config.goal_radius), goal_c
    dmin = (x - obj_p).norm(dim=-1)
    least = None
    for _ in range(n_steps):
        v, _, least = policy.position_step(x, nodes_p, nodes_r, c, goal, least)
        far = (goal - x).norm(dim=-1, keepdim=True) > step
        x = torch.where(far, x + step * v, goal)
        dmin = torch.minimum(dmin, (x - obj_p).norm(dim=-1))
    return dmin


def calibrate_ignore(policy: OPAPolicy, n_scenes: int = 48, seed: int = 0, grid: int = 41,
                     step: float = syn.DEFAULT_STEP) -> Dict:
    """Set `policy.lambda_p` to the calibrated value; returns {"lambda_p", "deviation", "grid"}."""
    dim, ra = policy.config.dim, policy.config.agent_radius
    rng = np.random.default_rng([seed, CALIBRATION_STREAM])
    rows = []
    for _ in range(n_scenes):
        s, g = syn.sample_start_goal(rng, dim)
        p, r = syn.sample_object_near_path(rng, s, g, ra)
        rows.append((s, g, p, r))
    f = lambda i: torch.tensor(np.array([row[i] for row in rows]), dtype=torch.float32)
    start, goal, obj_p, obj_r = f(0), f(1), f(2), f(3)
    reach = obj_r + ra
    n_steps = int(np.ceil(1.6 * float((goal - start).norm(dim=-1).max()) / step)) + 10
    free = _rollout_min_dist(policy, start, goal, obj_p, obj_r, None, False, n_steps, step)
    t = policy.pos_table.detach()
    lams = np.linspace(0.0, 1.0, grid)
    dev = []
    for lam in lams:
        c = ((1 - lam) * t[REPEL] + lam * t[ATTRACT])[None, None]
        d = _rollout_min_dist(policy, start, goal, obj_p, obj_r, c, True, n_steps, step)
        dev.append(float(((d - free).abs() / reach).mean()))
    k = int(np.argmin(dev))
    policy.lambda_p.fill_(float(lams[k]))
    return {"lambda_p": float(lams[k]), "deviation": dev[k], "deviation_at_midpoint": dev[grid // 2],
            "n_scenes": n_scenes, "seed": seed}
