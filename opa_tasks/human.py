"""A simulated human who physically corrects the robot once, towards the hidden preference.

At a chosen control step the human "takes the end effector" and drags it to the pose they prefer:
the carried object at `preference.distance` from the preference object (the nearest such point to
where the object is now, i.e. the least effort) and, when the preference cares about orientation,
at `preference.relative_orientation_wxyz` in the preference object's frame. The robot physically
follows in the simulator: every waypoint is turned into a ``pd_joint_pos`` action by an IK solver
and stepped, and what is recorded are the TCP poses the simulator actually produced.

Human-like noise (all in `HumanNoise`, stored with every perturbation):

* timing: a minimum-jerk speed profile (people move point to point that way), duration from a
  speed drawn uniformly in ``speed_mps`` (+- ``speed_jitter``);
* path: a smooth sideways bow (half sine, amplitude ~ N(0, ``path_bow_m``) on each of the two
  axes across the motion) plus tremor (low-pass filtered Gaussian, std ``tremor_m``) that fades
  out at both ends; orientation gets a bow of std ``path_bow_rad`` the same way;
* final pose: the human stops near, not at, the preferred pose: position noise
  N(0, ``final_pos_noise_m``) per axis and a rotation of angle N(0, ``final_rot_noise_rad``) about a
  random axis.

The IK solver is passed in (duck-typed: ``solve(target, q_init) -> result with .q, .reached`` and
``joint_action(q, gripper)``), so this package stays free of `policies` imports.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, List, Optional, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference


class _IKLike(Protocol):
    def solve(self, target: Pose, q_init): ...

    def joint_action(self, q, gripper: float = ...): ...


@dataclass(frozen=True)
class HumanNoise:
    """How imperfect the human is (see the module docstring). Units: m, rad, m/s."""

    speed_mps: float = 0.15
    speed_jitter: float = 0.05
    path_bow_m: float = 0.02
    path_bow_rad: float = np.deg2rad(5.0)
    tremor_m: float = 0.001
    final_pos_noise_m: float = 0.005
    final_rot_noise_rad: float = np.deg2rad(2.0)

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"HumanNoise.{k} must be a finite number >= 0, got {v!r}")
        if self.speed_mps - self.speed_jitter <= 0:
            raise ValueError(f"HumanNoise.speed_mps ({self.speed_mps}) must exceed speed_jitter ({self.speed_jitter})")

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}

    @staticmethod
    def none() -> "HumanNoise":
        """A perfect human (for tests): straight minimum-jerk path to exactly the preferred pose."""
        return HumanNoise(speed_jitter=0.0, path_bow_m=0.0, path_bow_rad=0.0, tremor_m=0.0,
                          final_pos_noise_m=0.0, final_rot_noise_rad=0.0)


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling 10s^3 - 15s^4 + 6s^5 (0 -> 0, 1 -> 1, zero end velocity/acceleration)."""
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def preferred_carried_pose(preference: Preference, target: Pose, carried_now: Pose) -> Pose:
    """Where the human wants the carried object: `distance` from the target, nearest to where it is now."""
    away = carried_now.p - target.p
    n = np.linalg.norm(away)
    direction = away / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])
    p = target.p + preference.distance * direction
    q = preference.desired_orientation(target).q if preference.care_orientation else carried_now.q
    return Pose(p, q)


class SimulatedHuman:
    """Drags the robot's end effector to the hidden preference of `env.unwrapped`.

    noise: the human's imperfection. seed: seeds all noise (one perturbation = one draw).
    hold_steps: steps the human keeps holding at the end so the robot settles there.
    """

    def __init__(self, noise: Optional[HumanNoise] = None, seed: int = 0, hold_steps: int = 5,
                 gripper: float = -1.0) -> None:
        self.noise = noise if noise is not None else HumanNoise()
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.hold_steps = int(hold_steps)
        self.gripper = float(gripper)

    # --- planning -----------------------------------------------------------------------------
    def preferred_tcp_pose(self, env, ik: Optional[_IKLike] = None, q_now=None) -> Pose:
        """The TCP pose that puts the carried object at the preference (noise-free).

        With an `ik`, a preferred point the arm cannot reach is swapped for a reachable point on
        the same sphere around the target, swinging towards the robot's shoulder (a human would not
        push the arm past its reach).
        """
        u = env.unwrapped
        pref: Preference = u.preference
        target = u.ground_truth_poses()[pref.target]
        offset: Pose = u.carried_offset
        carried = preferred_carried_pose(pref, target, u.carried_pose())
        tcp = carried * offset.inv()
        if ik is None or q_now is None or ik.solve(tcp, q_now).reached:
            return tcp
        # Swing the approach direction towards the robot's shoulder until the arm can get there.
        shoulder = (Pose.from_sapien(u.agent.robot.pose) * Pose(np.array([0.0, 0.0, 0.333]), np.array([1.0, 0, 0, 0]))).p
        start_dir = carried.p - target.p
        start_dir /= max(np.linalg.norm(start_dir), 1e-9)
        toward = shoulder - target.p
        toward /= max(np.linalg.norm(toward), 1e-9)
        best, best_err = tcp, np.inf
        for a in np.linspace(0.1, 1.0, 10):
            d = (1 - a) * start_dir + a * toward
            d /= max(np.linalg.norm(d), 1e-9)
            cand = Pose(target.p + pref.distance * d, carried.q) * offset.inv()
            res = ik.solve(cand, q_now)
            if res.reached:
                return cand
            if res.pos_err_m < best_err:
                best, best_err = cand, res.pos_err_m
        return best

    def plan_path(self, start: Pose, goal: Pose, control_freq: float) -> List[Pose]:
        """Noisy human-like TCP waypoints from `start` to (near) `goal`, one per control step."""
        nz, rng = self.noise, self.rng
        end = Pose(goal.p + rng.normal(0.0, nz.final_pos_noise_m, 3) if nz.final_pos_noise_m else goal.p,
                   goal.q)
        if nz.final_rot_noise_rad:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            end = Pose(end.p, (Pose.from_rotation(Rotation.from_rotvec(axis * rng.normal(0.0, nz.final_rot_noise_rad))) * end).q)
        dist = start.distance_to(end)
        speed = nz.speed_mps + (rng.uniform(-nz.speed_jitter, nz.speed_jitter) if nz.speed_jitter else 0.0)
        # Rotations take time too: ~90 deg/s for a hand turning an object.
        duration = max(dist / speed, start.angle_to(end) / (np.pi / 2), 0.5)
        n = max(int(np.ceil(duration * control_freq)), 2)
        s = min_jerk(np.linspace(0.0, 1.0, n + 1))
        bell = np.sin(np.pi * s)  # 0 at both ends: the bow and tremor never move the endpoints
        # Sideways bow in the plane across the motion.
        line = end.p - start.p
        axis = line / dist if dist > 1e-9 else np.array([1.0, 0.0, 0.0])
        side1 = np.cross(axis, [0.0, 0.0, 1.0])
        if np.linalg.norm(side1) < 1e-6:
            side1 = np.cross(axis, [1.0, 0.0, 0.0])
        side1 /= np.linalg.norm(side1)
        side2 = np.cross(axis, side1)
        bow = (rng.normal(0.0, nz.path_bow_m) * side1 + rng.normal(0.0, nz.path_bow_m) * side2) if nz.path_bow_m else np.zeros(3)
        tremor = self._smooth_noise(n + 1, nz.tremor_m)
        pos = start.p + s[:, None] * line + bell[:, None] * (bow + tremor)
        # Orientation: slerp on the same timing, with a bow about a random axis.
        rel = (start.rotation.inv() * end.rotation).as_rotvec()
        rot_bow = rng.normal(0.0, nz.path_bow_rad, 3) if nz.path_bow_rad else np.zeros(3)
        poses = []
        for si, bi, pi in zip(s, bell, pos):
            r = Rotation.from_rotvec(bi * rot_bow) * start.rotation * Rotation.from_rotvec(si * rel)
            poses.append(Pose.from_rotation(r, pi))
        poses[-1] = end
        return poses[1:]

    def _smooth_noise(self, n: int, std: float) -> np.ndarray:
        if std <= 0:
            return np.zeros((n, 3))
        raw = self.rng.normal(0.0, 1.0, (n + 8, 3))
        kernel = np.hanning(9)
        sm = np.stack([np.convolve(raw[:, k], kernel / kernel.sum(), mode="valid") for k in range(3)], axis=1)[:n]
        return sm / max(sm.std(), 1e-9) * std

    # --- acting -------------------------------------------------------------------------------
    def perturb(self, env, ik: _IKLike, start_step: int, on_step: Optional[Callable] = None) -> Perturbation:
        """Drag the robot now; returns the correction as the TCP poses the simulator produced.

        `start_step` is the episode's current control step (recorded in the perturbation).
        `on_step(obs, action, info)` is called after every env.step (for recorders and renderers).
        """
        u = env.unwrapped
        q_now = u.agent.robot.get_qpos()[0].cpu().numpy()
        start = u.tcp_pose()
        goal = self.preferred_tcp_pose(env, ik, q_now)
        path = self.plan_path(start, goal, float(u.control_freq))
        path += [path[-1]] * self.hold_steps
        recorded = [start]
        for wp in path:
            res = ik.solve(wp, u.agent.robot.get_qpos()[0].cpu().numpy())
            action = ik.joint_action(res.q, self.gripper)
            obs, _, _, _, info = env.step(action)
            if on_step is not None:
                on_step(obs, action, info)
            recorded.append(u.tcp_pose())
        return Perturbation(
            poses=tuple(recorded),
            start_step=int(start_step),
            end_step=int(start_step) + len(path),
            preference=u.preference,
            scene_seed=getattr(u, "scene_seed", None),
            noise={**self.noise.to_dict(), "seed": float(self.seed), "hold_steps": float(self.hold_steps)},
            carried_offset=u.carried_offset,
            task=getattr(getattr(u, "spec", None), "id", None),
        )
