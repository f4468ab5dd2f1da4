"""`opa eval synthetic`: one-shot adaptation on held-out synthetic scenes (paper sec. V-B experiment).

Scene i of seed S (rng ``[S, i, 7]``, disjoint from the training streams): start, goal, and ONE new
object near the straight path (0.2-0.6 of its reach off the line, so the ignore rollout neither
misses it nor runs through its centre, and both "closer" and "farther" are possible), whose true behaviour is drawn at random: attract or repel for
position, and an arbitrary offset (uniform on SO(3) in 3-D, on the circle in 2-D; the training
offset is one fixed rotation) that the carried object must keep relative to the object near it.
The expert is the elastic band for that behaviour with the rotation expert's orientation. The policy
first rolls out with the object at "ignore"; the simulated human then drags the agent from the
ignore rollout's pose 1.5 reaches before the expert's closest approach to that closest approach,
with the desired orientation (one perturbation: start and end pose). After `adapt` the policy rolls
out again from the start.

Metrics (before = ignore initialisation, after = adapted):
  position_correct_rate: the rollout's minimum distance to the object moves the right way versus the
      ignore rollout by more than 5 % of the object's reach (attract: closer, repel: farther). Before
      adaptation the policy *is* the ignore rollout, so this is 0 by construction.
  rotation_error_deg_median / _p90: angle between the rollout's orientation at its closest approach
      to the object and the object's orientation times the true offset.
  adapt_time_s_median: wall time of `adapt` per scene (budget --budget seconds); on a machine whose
      cores are shared, adapt_cpu_time_s_median (this process's CPU time) is the load-free figure.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np
from scipy.spatial.transform import Rotation

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa import synthetic as syn
from policies.opa.adapt import AdaptConfig, adapt
from policies.opa.agent import OPAAgent
from policies.opa.model import OPAPolicy
from policies.units import to_metres, to_units

EVAL_STREAM = 7
MARGIN = 0.05  # fraction of the reach the min distance must move by to count as a behaviour change


@dataclass(frozen=True)
class SyntheticScene:
    """A held-out scene in normalised units plus its metres-facing graph/poses."""

    graph: SceneGraph
    start: Pose
    goal: Pose
    kind: str  # true position behaviour: attract | repel
    desired: Pose  # orientation the carried object should have near the object (position = object)
    expert: np.ndarray  # (T, d) expert path, units
    obj_p: np.ndarray
    reach: float  # object radius + agent radius (units)


def _pose(p_units: np.ndarray, rot, dim: int) -> Pose:
    p = np.zeros(3)
    p[:dim] = to_metres(np.asarray(p_units, dtype=float))
    if dim == 2:
        return Pose.from_rotation(Rotation.from_rotvec([0.0, 0.0, float(rot)]), p)
    return Pose.from_rotation(rot, p)


def make_scene(policy: OPAPolicy, seed: int, index: int, step: float = syn.DEFAULT_STEP) -> SyntheticScene:
    dim = policy.config.dim
    ra = policy.config.agent_radius
    rng = np.random.default_rng([seed, index, EVAL_STREAM])
    start, goal = syn.sample_start_goal(rng, dim)
    po, ro = syn.sample_object_near_path(rng, start, goal, ra, max_lateral=0.6, along=(0.35, 0.65), min_lateral=0.2)
    kind = "attract" if rng.random() < 0.5 else "repel"
    offset = rng.uniform(-np.pi, np.pi) if dim == 2 else Rotation.random(random_state=int(rng.integers(2**31 - 1)))
    rs = syn.random_orientation(rng, dim)
    rg = syn.perturb_orientation(rng, rs, dim)
    robj = syn.random_orientation(rng, dim)
    expert = syn.elastic_band(start, goal, [syn.BandObject(po, ro, kind)], step=step, agent_radius=ra)
    graph = SceneGraph(nodes=(ObjectNode(0, "object", _pose(po, robj, dim), float(to_metres(ro))),), source="synthetic")
    desired = _pose(po, syn.apply_offset(robj, offset, dim), dim)
    return SyntheticScene(graph, _pose(start, rs, dim), _pose(goal, rg, dim), kind, desired, expert, po, ro + ra)


def _closest(poses: List[Pose], scene: SyntheticScene, dim: int):
    d = np.array([np.linalg.norm(to_units(p.p[:dim]) - scene.obj_p) for p in poses])
    k = int(np.argmin(d))
    return k, float(d[k])


def _angle_deg(a: Pose, b: Pose, dim: int) -> float:
    if dim == 2:
        ya = np.arctan2(a.R[1, 0], a.R[0, 0])
        yb = np.arctan2(b.R[1, 0], b.R[0, 0])
        return float(np.rad2deg(abs((ya - yb + np.pi) % (2 * np.pi) - np.pi)))
    return float(np.rad2deg(a.angle_to(b)))


def eval_scene(policy: OPAPolicy, seed: int, index: int, budget_s: float, adapt_config: Optional[AdaptConfig] = None,
               step: float = syn.DEFAULT_STEP) -> Dict:
    dim = policy.config.dim
    sc = make_scene(policy, seed, index, step)
    agent = OPAAgent(policy, step_m=float(to_metres(step)))
    L = to_units(np.linalg.norm(sc.goal.p - sc.start.p))
    n_steps = int(np.ceil(1.6 * L / step)) + 10
    before = agent.rollout(sc.start, sc.goal, sc.graph, n_steps)
    kb, db = _closest(before, sc, dim)
    de = np.linalg.norm(sc.expert - sc.obj_p, axis=1)
    ke = int(np.argmin(de))
    end_p = np.zeros(3)
    end_p[:dim] = to_metres(sc.expert[ke])
    end = Pose(end_p, sc.desired.q)
    d_end = np.array([np.linalg.norm(to_units(p.p[:dim]) - sc.expert[ke]) for p in before])
    cand = [i for i in range(0, max(kb, 1)) if d_end[i] <= 1.5 * sc.reach]
    i0 = cand[0] if cand else max(0, kb - 5)
    pert = Perturbation(poses=(before[i0], end), start_step=i0, end_step=i0 + 1, scene_seed=seed, task="synthetic")
    agent.reset(sc.start, sc.goal)
    res = adapt(agent, sc.graph, pert, budget_s, config=adapt_config)
    after = agent.rollout(sc.start, sc.goal, sc.graph, n_steps)
    ka, da = _closest(after, sc, dim)
    margin = MARGIN * sc.reach

    def moves_right_way(d: float) -> bool:  # versus the ignore initialisation, i.e. the `before` rollout
        return bool(d < db - margin) if sc.kind == "attract" else bool(d > db + margin)

    correct = moves_right_way(da)
    reached = to_units(np.linalg.norm(after[-1].p - sc.goal.p)) <= step + 1e-6
    return {"index": index, "kind": sc.kind, "min_dist_before": db / sc.reach, "min_dist_after": da / sc.reach,
            "position_correct_before": moves_right_way(db), "position_correct": correct, "rot_err_before_deg": _angle_deg(before[kb], sc.desired, dim),
            "rot_err_after_deg": _angle_deg(after[ka], sc.desired, dim), "adapt_time_s": res.wall_time_s, "adapt_cpu_s": res.cpu_time_s,
            "adapt_iters": res.iterations, "converged": res.converged, "goal_reached_after": bool(reached)}


def summarize(rows: List[Dict]) -> Dict:
    def block(suffix: str) -> Dict:
        err = np.array([r[f"rot_err_{suffix}_deg"] for r in rows])
        key = "position_correct_before" if suffix == "before" else "position_correct"
        pc = float(np.mean([r[key] for r in rows]))
        return {"position_correct_rate": pc, "rotation_error_deg_median": float(np.median(err)),
                "rotation_error_deg_p90": float(np.percentile(err, 90)),
                "min_distance_over_reach_median": float(np.median([r[f"min_dist_{suffix}"] for r in rows]))}
    att = [r for r in rows if r["kind"] == "attract"]
    rep = [r for r in rows if r["kind"] == "repel"]
    return {"before": block("before"), "after": block("after"),
            "adapt_time_s_median": float(np.median([r["adapt_time_s"] for r in rows])),
            "adapt_time_s_p90": float(np.percentile([r["adapt_time_s"] for r in rows], 90)),
            "adapt_cpu_time_s_median": float(np.median([r["adapt_cpu_s"] for r in rows])),
            "converged_rate": float(np.mean([r["converged"] for r in rows])),
            "position_correct_rate_attract": float(np.mean([r["position_correct"] for r in att])) if att else None,
            "position_correct_rate_repel": float(np.mean([r["position_correct"] for r in rep])) if rep else None,
            "goal_reached_rate_after": float(np.mean([r["goal_reached_after"] for r in rows])),
            "n": len(rows)}


def evaluate(policy: OPAPolicy, n: int, seed: int, budget_s: float = 1.0, progress: bool = True,
             adapt_config: Optional[AdaptConfig] = None) -> Dict:
    from tqdm import tqdm

    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    rows = [eval_scene(policy, seed, i, budget_s, adapt_config) for i in tqdm(range(n), desc="eval synthetic", disable=not progress)]
    out = summarize(rows)
    out.update({"seed": seed, "budget_s": budget_s, "dim": policy.config.dim, "scenes": rows})
    return out
