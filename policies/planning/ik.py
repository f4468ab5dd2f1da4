"""Differential inverse kinematics for the Panda TCP with mink (QP solver: daqp).

`PandaIK.solve(target, q_init)` iterates mink's QP-based differential IK on the MuJoCo model of
ManiSkill's own URDF (see `policies.planning.panda_model`), so the joint solution drives ManiSkill's
``panda_hand_tcp`` to `target`. Each iteration respects joint position limits and joint speed
limits over one iteration period, and a light posture task keeps the redundant elbow near the
ManiSkill rest pose. Targets that cannot be reached come back as the best effort with
``reached=False`` and the remaining errors: never silently wrong.

Poses are world-frame; `base_pose` is where ManiSkill placed the robot's root link.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from opa_tasks.poses import Pose
from policies.planning.panda_model import ARM_JOINTS, REST_QPOS, TCP_BODY, VELOCITY_LIMITS, load_panda_model


SCORE_M_PER_RAD = 0.1  # how the solver ranks its iterates: 1 deg counts like 1.7 mm


@dataclass(frozen=True)
class IKResult:
    """q: joint angles (7,). reached: the target was met within the solver's reach tolerances."""

    q: np.ndarray
    reached: bool
    pos_err_m: float
    rot_err_rad: float
    iterations: int

    @property
    def score(self) -> float:
        """Position error plus SCORE_M_PER_RAD x rotation error: the solver keeps its best iterate by this."""
        return self.pos_err_m + SCORE_M_PER_RAD * self.rot_err_rad


class PandaIK:
    """mink IK for ManiSkill's Panda (7 arm joints, frame ``panda_hand_tcp``).

    reach_pos_tol_m / reach_rot_tol_rad: what counts as "reached" (1 mm / 0.5 deg by default).
    stop_pos_tol_m / stop_rot_tol_rad: iterations stop early below these (tighter, so a reached
        target is met with margin).
    dt: period of one iteration (s); it scales the joint speed limits, so one call from a nearby
        configuration moves each joint at most ``max_iters * dt * v_max``.
    """

    def __init__(
        self,
        base_pose: Optional[Pose] = None,
        *,
        max_iters: int = 200,
        dt: float = 0.05,
        posture_cost: float = 1e-3,
        reach_pos_tol_m: float = 1e-3,
        reach_rot_tol_rad: float = np.deg2rad(0.5),
        stop_pos_tol_m: float = 2e-4,
        stop_rot_tol_rad: float = np.deg2rad(0.1),
        rest_qpos: Sequence[float] = REST_QPOS,
    ) -> None:
        import mink

        self._mink = mink
        self.base_pose = base_pose if base_pose is not None else Pose.identity()
        self._base_inv = self.base_pose.inv()
        self._base_inv_se3 = mink.SE3(self._base_inv.to_mink())
        self.model = load_panda_model()
        self.configuration = mink.Configuration(self.model)
        self._tcp_id = self.model.body(TCP_BODY).id
        self.lower = self.model.jnt_range[:, 0].copy()
        self.upper = self.model.jnt_range[:, 1].copy()
        self.max_iters = int(max_iters)
        self.dt = float(dt)
        self.reach_pos_tol_m, self.reach_rot_tol_rad = float(reach_pos_tol_m), float(reach_rot_tol_rad)
        self.stop_pos_tol_m, self.stop_rot_tol_rad = float(stop_pos_tol_m), float(stop_rot_tol_rad)
        self.frame_task = mink.FrameTask(TCP_BODY, "body", position_cost=1.0, orientation_cost=1.0, lm_damping=1e-6)
        self._orientation_cost = 1.0  # what frame_task holds: set again only when a solve asks another
        self.posture_task = mink.PostureTask(self.model, cost=posture_cost)
        self.rest_qpos = np.asarray(rest_qpos, dtype=float)
        self.posture_task.set_target(self.rest_qpos)
        self.tasks = [self.frame_task, self.posture_task]
        self.limits = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(self.model, dict(zip(ARM_JOINTS, VELOCITY_LIMITS))),
        ]

    # --- kinematics ---------------------------------------------------------------------------
    def fk(self, q: Sequence[float]) -> Pose:
        """World pose of ``panda_hand_tcp`` at joint angles `q` (7,)."""
        self.configuration.update(self._check_q(q))
        return self.base_pose * self._tcp_in_base()

    def _tcp_in_base(self) -> Pose:
        return Pose.from_mink(self.configuration.get_transform_frame_to_world(TCP_BODY, "body").wxyz_xyz)

    def _check_q(self, q: Sequence[float]) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape[0] == 9:  # ManiSkill qpos includes the two finger joints: drop them
            q = q[:7]
        if q.shape != (7,) or not np.isfinite(q).all():
            raise ValueError(f"joint configuration must be 7 finite arm angles, got {q.tolist()}")
        return q

    # --- IK -----------------------------------------------------------------------------------
    def solve(self, target: Pose, q_init: Sequence[float], max_iters: Optional[int] = None,
              orientation_cost: float = 1.0) -> IKResult:
        """Joint angles that put the TCP at `target` (world frame), starting from `q_init`.
        orientation_cost: the frame task's orientation weight relative to position (1: equal; lower
        keeps the position and gives up orientation first, e.g. where a joint is at its limit)."""
        mink = self._mink
        if orientation_cost != self._orientation_cost:  # this runs every control step: reset the task only on a change
            self.frame_task.set_orientation_cost(orientation_cost)
            self._orientation_cost = orientation_cost
        # Start inside the limits: a configuration a hair outside them makes the QP infeasible.
        q0 = np.clip(self._check_q(q_init), self.lower + 1e-6, self.upper - 1e-6)
        self.configuration.update(q0)
        # mink's SE3 algebra is plain numpy: cheaper here than scipy rotations (this runs every control step)
        target_base = self._base_inv_se3 @ mink.SE3(target.to_mink())
        self.frame_task.set_target(target_base)
        self._target_R = target_base.rotation().as_matrix()
        self._target_p = target_base.translation()
        best_q, best_score, best_errs = q0.copy(), np.inf, (np.inf, np.inf)
        iters = self.max_iters if max_iters is None else int(max_iters)
        it = 0
        for it in range(1, iters + 1):
            pos_err, rot_err = self._errors(target_base)
            score = pos_err + SCORE_M_PER_RAD * rot_err
            if score < best_score:
                best_q, best_score, best_errs = self.configuration.q.copy(), score, (pos_err, rot_err)
            if pos_err < self.stop_pos_tol_m and rot_err < self.stop_rot_tol_rad:
                it -= 1
                break
            vel = mink.solve_ik(self.configuration, self.tasks, self.dt, solver="daqp", limits=self.limits)
            self.configuration.integrate_inplace(vel, self.dt)
        else:
            pos_err, rot_err = self._errors(target_base)
            if pos_err + SCORE_M_PER_RAD * rot_err < best_score:
                best_q, best_errs = self.configuration.q.copy(), (pos_err, rot_err)
        pos_err, rot_err = best_errs
        reached = pos_err <= self.reach_pos_tol_m and rot_err <= self.reach_rot_tol_rad
        return IKResult(q=best_q, reached=bool(reached), pos_err_m=float(pos_err), rot_err_rad=float(rot_err), iterations=it)

    def _errors(self, target_base=None) -> tuple:
        # Straight from MuJoCo's data (no quaternion round trips): this runs every iteration.
        data = self.configuration.data
        pos_err = float(np.linalg.norm(data.xpos[self._tcp_id] - self._target_p))
        r_cur = data.xmat[self._tcp_id].reshape(3, 3)
        cos = (np.trace(self._target_R.T @ r_cur) - 1.0) * 0.5
        return pos_err, float(np.arccos(min(1.0, max(-1.0, cos))))

    # --- ManiSkill actions --------------------------------------------------------------------
    @staticmethod
    def joint_action(q: Sequence[float], gripper: float = -1.0) -> np.ndarray:
        """A ``pd_joint_pos`` action for ManiSkill's Panda: 7 arm targets + normalised gripper
        (-1 closed, +1 open)."""
        return np.concatenate([np.asarray(q, dtype=np.float32).reshape(7), np.float32([gripper])])


# Iterations of the second try at a pose `reachable_poses` did not reach in `max_iters`: long moves
# under the QP's joint speed limits need them. The protocol's executability projection and OPA's
# planner use the same figure, so a plan is projected once the way it is scored.
RETRY_ITERS = 300


def reachable_poses(ik: PandaIK, poses: Sequence[Pose], q_start=None, *, project_ends: bool = False,
                    max_iters: int = 60, retry_iters: Optional[int] = None,
                    orientation_cost: Optional[float] = None) -> tuple:
    """`poses` (world TCP) with every pose the arm cannot reach replaced by the nearest one it can:
    IK best effort from the previous pose's joints, then forward kinematics. The start is solved
    from `q_start` (default: the rest pose). A pose not reached within `max_iters` is tried once
    more with `retry_iters` (the QP's joint speed limits make long moves take many iterations).
    With `project_ends=False` the first and last pose are
    kept as they are (a planner that must end exactly at its goal). orientation_cost: a pose still
    not reached is solved once more with this orientation weight (the solver's default is 1, one
    radian like one metre; lower keeps the position and gives up orientation first), and the better
    of the two by `IKResult.score` is kept. Returns (poses, number moved)."""
    poses = list(poses)
    first = ik.solve(poses[0], q_start if q_start is not None else ik.rest_qpos)
    q, moved = first.q, 0
    out = [poses[0] if (first.reached or not project_ends) else ik.fk(q)]
    moved += int(project_ends and not first.reached)
    for i, pose in enumerate(poses[1:], start=1):
        if i == len(poses) - 1 and not project_ends:
            out.append(pose)
            break
        res = ik.solve(pose, q, max_iters)
        if not res.reached and retry_iters:  # from the same joints, then from the rest pose (another branch)
            res = min((ik.solve(pose, q0, retry_iters) for q0 in (q, ik.rest_qpos)), key=lambda r: (not r.reached, r.pos_err_m))
        if not res.reached and orientation_cost is not None:
            res = min(res, ik.solve(pose, q, retry_iters or max_iters, orientation_cost=orientation_cost), key=lambda r: r.score)
        q = res.q
        out.append(pose if res.reached else ik.fk(q))
        moved += int(not res.reached)
    return out, moved


# Farthest the TCP gets from the shoulder (joint 2 axis, 0.333 m above the base), sampled over the
# joint limits: 0.947 m. Poses beyond it are outside the workspace. (No floor: the Panda reaches
# below its own base, e.g. to the low tables of OPA-CupLowTable.)
PANDA_SHOULDER_HEIGHT_M = 0.333
PANDA_TCP_REACH_M = 0.95


def in_workspace(pose: Pose, base_pose: Optional[Pose] = None) -> bool:
    """Whether `pose` (world) is within the arm's reach sphere around the shoulder."""
    base = base_pose if base_pose is not None else Pose.identity()
    shoulder = base.transform_points(np.array([[0.0, 0.0, PANDA_SHOULDER_HEIGHT_M]]))[0]
    return bool(np.linalg.norm(pose.p - shoulder) <= PANDA_TCP_REACH_M)
