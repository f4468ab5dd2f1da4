"""The loop's planner: OPA open-loop rollout -> reachable knots -> goal-enforcing trajopt -> control-step waypoints."""
from __future__ import annotations

from typing import List

import numpy as np

from opa_tasks.poses import Pose
from perception.scene_graph import SceneGraph
from policies.planning.ik import SCORE_M_PER_RAD

CONTROL_STEP_M = 0.01  # distance per control step: 0.2 m/s at ManiSkill's 20 Hz control


class Planner:
    """OPA open-loop rollout + goal-enforcing trajectory optimisation, kept within the arm's reach.

    The OPA agent acts on the carried object's pose (what the preference is about); the plan is
    optimised in that frame and converted to TCP poses with the task's constant carried offset.
    """

    MAX_KNOTS = 20
    ROT_STEP_RAD = 0.08  # largest orientation change per control step (1.6 rad/s at 20 Hz)
    # A knot the arm cannot reach is replaced by the nearest pose it can, "nearest" as the IK ranks
    # its iterates: solved with orientation weighed the same as position, the carried object keeps
    # its orientation and gives up position. With the can turned as preferred, the wrist at its
    # limit moved CanInspection knots up to 0.18 m off the policy's pass.
    FALLBACK_ORIENTATION_COST = SCORE_M_PER_RAD
    # A turn the policy does not make (to the goal's orientation, which the optimisation enforces)
    # may slow the arm to half speed (`_retimed` adds the control steps). At full speed a carry that
    # holds the preferred orientation up to a goal 3.1 rad away had to start turning 0.38 m before
    # it, ahead of its closest approach (ScanItem new-21000: 1.2 rad off the preference there).
    TASK_TURN_SLOWDOWN = 2.0

    def __init__(self, agent, ik, carried_name: str, carried_offset: Pose, plan_steps: int,
                 control_step_m: float = CONTROL_STEP_M) -> None:
        self.agent = agent
        # control steps per policy step: the policy plans coarser than the arm moves (half the rollout cost)
        self.sub = max(1, int(round(float(agent.step_m) / control_step_m)))
        self.ik = ik
        self.carried_name = carried_name
        self.offset = carried_offset
        self.offset_inv = carried_offset.inv()
        self.plan_steps = int(plan_steps)

    def policy_graph(self, graph: SceneGraph) -> SceneGraph:
        """The graph the policy sees: every object but the carried one (that is the agent itself)."""
        return graph.without(self.carried_name)

    def nominal(self, graph: SceneGraph, start: Pose, goal: Pose) -> List[Pose]:
        """The policy's open-loop rollout of carried-object poses from `start`, until it reaches `goal`."""
        g = self.policy_graph(graph)
        self.agent.reset(start, goal)
        poses = [start]
        for _ in range(max(1, self.plan_steps // self.sub)):
            poses.append(self.agent.step(poses[-1], g, goal))
            if np.linalg.norm(poses[-1].p - goal.p) < 1e-6:
                break
        return poses

    def plan(self, graph: SceneGraph, start_tcp: Pose, goal_tcp: Pose, q_start=None) -> List[Pose]:
        """TCP waypoints, one per control step, from `start_tcp` exactly to `goal_tcp`.

        q_start: the arm's joints now (7 or 9 values); the rollout is projected onto what the arm
        can reach from there (default: the IK solution of `start_tcp` from the rest pose)."""
        from policies.planning.trajopt import StepLimits, Trajectory, project_to_goal

        start, goal = start_tcp * self.offset, goal_tcp * self.offset
        nominal = self.nominal(graph, start, goal)
        step_m = float(self.agent.step_m)
        # Enough steps that the goal can be met at the policy's own speed, whatever the rollout did.
        need = max(int(np.ceil(start.distance_to(goal) / step_m)), int(np.ceil(start.angle_to(goal) / (self.sub * self.ROT_STEP_RAD)))) + 1
        if len(nominal) < need:
            nominal = nominal + [nominal[-1]] * (need - len(nominal))
        # Optimise on at most MAX_KNOTS knots (SLSQP is cubic in their number), then resample to
        # one waypoint per control step.
        stride = max(1, int(np.ceil((len(nominal) - 1) / (self.MAX_KNOTS - 1))))
        idx = sorted(set(range(0, len(nominal), stride)) | {len(nominal) - 1} | self._closest_approaches(graph, nominal))
        knots = self._reachable([nominal[i] for i in idx], q_start)
        n = len(knots) - 1
        if n <= 1:
            opt = [start, goal]
        else:
            dp = np.linalg.norm(np.diff([p.p for p in knots], axis=0), axis=1)
            limits = StepLimits(max(1.25 * stride * step_m, 1.1 * float(dp.max()), 1.5 * start.distance_to(goal) / n),
                                float(min(max(self.TASK_TURN_SLOWDOWN * stride * self.sub * self.ROT_STEP_RAD, 1.5 * start.angle_to(goal) / n), 3.0)))
            # Where the policy itself turns faster than that, the plan may too (and slows down to):
            # a carry that starts 2.6 rad from the preferred orientation next to the object turns
            # before it passes it, not 0.33 m later (CanInspection).
            turns = np.array([a.angle_to(b) for a, b in zip(knots[:-1], knots[1:])])
            rot = np.minimum(np.maximum(limits.rotation_rad, 1.1 * turns), 3.0)
            opt = list(project_to_goal(Trajectory.from_poses(knots), start, goal, limits, rotation_limits=rot).trajectory.poses())
        carried = interpolate_knots(opt, self._retimed([(b - a) * self.sub for a, b in zip(idx[:-1], idx[1:])], opt))
        return [c * self.offset_inv for c in carried]

    def _retimed(self, counts: List[int], knots: List[Pose]) -> List[int]:
        """Control steps per knot gap: at least enough that none turns more than ROT_STEP_RAD (the arm
        slows down where the plan turns fast), the extra steps cut in proportion where they would
        take the plan past `plan_steps` (the episode must still reach the goal; the arm turns faster)."""
        want = [max(c, int(np.ceil(a.angle_to(b) / self.ROT_STEP_RAD))) for c, a, b in zip(counts, knots[:-1], knots[1:])]
        extra = [w - c for w, c in zip(want, counts)]
        room, total = max(0, self.plan_steps - sum(counts)), sum(extra)
        if total > room:
            extra = [int(e * room / total) for e in extra]
        return [c + e for c, e in zip(counts, extra)]

    def _closest_approaches(self, graph: SceneGraph, nominal: List[Pose]) -> set:
        """Indices of the rollout's closest approach to every object: knots there keep what the
        policy did near an object (a uniform stride cuts the tip of a swing toward one; CanInspection:
        0.391 m from the inspector became 0.409 m)."""
        objects = self.policy_graph(graph).nodes
        if not objects or len(nominal) < 3:
            return set()
        p = np.array([q.p for q in nominal])
        d = np.linalg.norm(p[:, None] - np.array([n.pose.p for n in objects])[None], axis=-1)
        return {int(i) for i in d.argmin(axis=0) if 0 < i < len(nominal) - 1}

    def _reachable(self, knots: List[Pose], q_start) -> List[Pose]:
        """Every knot the arm cannot reach replaced by the nearest pose it can (the policy's rollout
        may leave the workspace, the plan must not); start and goal stay as they are. A knot not
        reached is tried again as the protocol scores plans (`RETRY_ITERS`, from the rest pose too):
        with one short try, knots the arm reaches were moved, up to 0.17 m. One still missed is
        solved once more keeping its position first (FALLBACK_ORIENTATION_COST)."""
        from policies.planning.ik import RETRY_ITERS, reachable_poses

        tcp, _ = reachable_poses(self.ik, [k * self.offset_inv for k in knots], q_start, retry_iters=RETRY_ITERS,
                                 orientation_cost=self.FALLBACK_ORIENTATION_COST)
        return [knots[0]] + [t * self.offset for t in tcp[1:-1]] + [knots[-1]]


def interpolate_knots(knots: List[Pose], counts: List[int]) -> List[Pose]:
    """Insert `counts[i] - 1` evenly spaced poses (linear position, slerp) between knots i and i+1."""
    from scipy.spatial.transform import Rotation, Slerp

    out = [knots[0]]
    for a, b, c in zip(knots[:-1], knots[1:], counts):
        if c <= 1:
            out.append(b)
            continue
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([a.rotation, b.rotation]))
        for s in np.arange(1, c + 1) / c:
            out.append(Pose.from_rotation(slerp(s), a.p + s * (b.p - a.p)))
    return out
