"""The project's one trajectory optimiser over end-effector poses (scipy SLSQP).

Two entry points share one solver:

* `project_to_goal(nominal, start, goal, limits)` — the trajectory closest to a nominal rollout
  (e.g. OPA's open-loop policy rollout) with the start fixed, the goal enforced at the last step and
  per-step translation / rotation limits. This is the paper's "constrained trajectory optimisation
  to enforce goal-reaching with the minimum deviation from the nominal trajectory".
* `optimise_reward(reward, start, goal, steps, limits)` — the trajectory that maximises a learned
  (differentiable, torch) reward minus a smoothness cost under the same constraints; every
  baseline (Online*, Online, FERL, Unified) plans with it.

Decision variables are the interior waypoints t = 1..T-2 (start and goal are constants, so they are
met exactly). Each waypoint is a position and an unnormalised wxyz quaternion (|q| >= 1, pulled
towards 1 by a small penalty); the objective sees the normalised quaternion and the per-step
rotation limit is scale- and sign-free, (q_t . q_t+1)^2 >= cos^2(theta_max/2) |q_t|^2 |q_t+1|^2,
so every constraint Jacobian is analytic. Objective gradients come from torch autograd (float64).
Quaternions stay wxyz, the project convention of `opa_tasks.poses`; they never leave this module
(a `Trajectory` holds positions and rotation matrices, and converts to `Pose` via `Pose.from_rotation`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import torch
from scipy.optimize import minimize

from opa_tasks.poses import Pose

# reward(positions (T,3), rotations (T,3,3)) -> scalar tensor; both float64 TCP poses in the world frame.
RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class StepLimits:
    """Largest change between consecutive waypoints: translation (m) and geodesic rotation (rad)."""

    translation_m: float
    rotation_rad: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.translation_m) and self.translation_m > 0):
            raise ValueError(f"StepLimits.translation_m must be > 0 (metres), got {self.translation_m!r}")
        if not (np.isfinite(self.rotation_rad) and 0 < self.rotation_rad < np.pi):
            raise ValueError(f"StepLimits.rotation_rad must be in (0, pi) radians, got {self.rotation_rad!r}")

    @staticmethod
    def for_motion(start: Pose, goal: Pose, steps: int, slack: float = 2.5,
                   min_translation_m: float = 0.01, min_rotation_rad: float = 0.3) -> "StepLimits":
        """Limits `slack` times the straight-line step, so the optimiser has room to detour."""
        if steps < 2:
            raise ValueError(f"a trajectory needs at least 2 steps, got steps={steps}")
        n = steps - 1
        return StepLimits(max(slack * start.distance_to(goal) / n, min_translation_m),
                          min(max(slack * start.angle_to(goal) / n, min_rotation_rad), 3.0))


@dataclass(frozen=True)
class Trajectory:
    """T waypoints: positions (T,3) in metres and rotation matrices (T,3,3), world frame."""

    positions: np.ndarray
    rotations: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=float)
        R = np.asarray(self.rotations, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or R.shape != (len(p), 3, 3):
            raise ValueError(f"Trajectory needs positions (T,3) and rotations (T,3,3); got {p.shape} and {R.shape}")
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "rotations", R)

    def __len__(self) -> int:
        return len(self.positions)

    @staticmethod
    def from_poses(poses: Sequence[Pose]) -> "Trajectory":
        return Trajectory(np.stack([p.p for p in poses]), np.stack([p.R for p in poses]))

    def poses(self) -> Tuple[Pose, ...]:
        return tuple(Pose.from_rotation(R, p) for p, R in zip(self.positions, self.rotations))

    def transformed(self, offset: Pose) -> "Trajectory":
        """Each waypoint right-multiplied by `offset` (TCP trajectory -> carried-object trajectory)."""
        return Trajectory(self.positions + self.rotations @ offset.p, self.rotations @ offset.R)

    def step_sizes(self) -> Tuple[np.ndarray, np.ndarray]:
        """Per-step translation (m) and geodesic rotation (rad), each (T-1,)."""
        dp = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        rel = np.einsum("tji,tjk->tik", self.rotations[:-1], self.rotations[1:])
        cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        return dp, np.arccos(cos)


@dataclass(frozen=True)
class TrajOptResult:
    """trajectory: the optimised waypoints. feasible: step limits hold within tolerance.
    success: SLSQP reported convergence. objective: final cost (lower is better).
    evaluations: cost+gradient evaluations (what the solve's time is made of)."""

    trajectory: Trajectory
    success: bool
    feasible: bool
    message: str
    iterations: int
    objective: float
    max_translation_excess_m: float
    max_rotation_excess_rad: float
    evaluations: int = 0


def straight_line(start: Pose, goal: Pose, steps: int) -> Trajectory:
    """Linear positions and slerp orientations from start to goal, `steps` waypoints."""
    if steps < 2:
        raise ValueError(f"a trajectory needs at least 2 steps, got steps={steps}")
    s = np.linspace(0.0, 1.0, steps)
    pos = start.p[None] + s[:, None] * (goal.p - start.p)[None]
    rel = (start.rotation.inv() * goal.rotation).as_rotvec()
    from scipy.spatial.transform import Rotation

    rots = np.stack([(start.rotation * Rotation.from_rotvec(si * rel)).as_matrix() for si in s])
    return Trajectory(pos, rots)


def bend_to_ends(traj: Trajectory, start: Pose, goal: Pose) -> Trajectory:
    """`traj` bent so it starts at `start` and ends at `goal`: the end errors are spread linearly
    along it (positions) and as interpolated world-frame rotation corrections (orientations)."""
    from scipy.spatial.transform import Rotation

    s = np.linspace(0.0, 1.0, len(traj))
    pos = traj.positions + (1 - s)[:, None] * (start.p - traj.positions[0]) + s[:, None] * (goal.p - traj.positions[-1])
    e0 = (start.rotation * Rotation.from_matrix(traj.rotations[0]).inv()).as_rotvec()
    e1 = (goal.rotation * Rotation.from_matrix(traj.rotations[-1]).inv()).as_rotvec()
    fix = Rotation.from_rotvec((1 - s)[:, None] * e0 + s[:, None] * e1)
    return Trajectory(pos, (fix * Rotation.from_matrix(traj.rotations)).as_matrix())


def carried_poses_torch(positions: torch.Tensor, rotations: torch.Tensor, offset: Pose) -> Tuple[torch.Tensor, torch.Tensor]:
    """Carried-object positions/rotations from TCP ones (offset = carried pose in the TCP frame)."""
    op = torch.as_tensor(offset.p, dtype=positions.dtype)
    oR = torch.as_tensor(offset.R, dtype=positions.dtype)
    return positions + rotations @ op, rotations @ oR


# ------------------------------------------------------------------------------------------------
# quaternion helpers (wxyz, internal to the solver)


def _matrix_to_wxyz(R: np.ndarray) -> np.ndarray:
    return Pose.from_rotation(R).q


def _quat_to_matrix_torch(q: torch.Tensor) -> torch.Tensor:
    """(N,4) wxyz (any norm) -> (N,3,3); the same convention as `opa_tasks.poses.Pose.R`."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def _aligned_quats(rotations: np.ndarray) -> np.ndarray:
    """wxyz quaternions with consecutive ones in the same hemisphere (continuous path)."""
    qs = np.stack([_matrix_to_wxyz(R) for R in rotations])
    for t in range(1, len(qs)):
        if qs[t] @ qs[t - 1] < 0:
            qs[t] = -qs[t]
    return qs


# ------------------------------------------------------------------------------------------------
# the solver


class _Problem:
    """Packs interior waypoints into one vector and evaluates cost / constraints (cached per x)."""

    def __init__(self, start: Pose, goal: Pose, steps: int, limits: StepLimits,
                 cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], q_ref: np.ndarray,
                 rotation_limits: Optional[np.ndarray] = None):
        self.T = steps
        self.limits = limits
        # per step (T - 1,): the rotation limit of each step (default: limits.rotation_rad for all)
        if rotation_limits is None:
            self.rot_lim = np.full(steps - 1, limits.rotation_rad)
            self._k2 = np.full(steps - 1, np.cos(limits.rotation_rad / 2.0) ** 2)
        else:
            self.rot_lim = np.asarray(rotation_limits, dtype=float)
            self._k2 = np.cos(self.rot_lim / 2.0) ** 2
        self.cost = cost
        qs, qg = start.q.copy(), goal.q.copy()
        # put the fixed end quaternions in the hemisphere of their neighbours' reference
        if qs @ q_ref[min(1, steps - 1)] < 0:
            qs = -qs
        if qg @ q_ref[max(steps - 2, 0)] < 0:
            qg = -qg
        self.p0, self.pT = start.p.copy(), goal.p.copy()
        self.q0, self.qT = qs, qg
        self._cache_x: Optional[np.ndarray] = None
        self._cache: Tuple[float, np.ndarray] = (0.0, np.zeros(0))
        self.evaluations = 0

    def n_interior(self) -> int:
        return self.T - 2

    def pack(self, positions: np.ndarray, quats: np.ndarray) -> np.ndarray:
        return np.concatenate([positions[1:-1].ravel(), quats[1:-1].ravel()])

    def unpack(self, x: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        n = self.n_interior()
        p = np.vstack([self.p0, x[: 3 * n].reshape(n, 3), self.pT])
        q = np.vstack([self.q0, x[3 * n:].reshape(n, 4), self.qT])
        return p, q

    # cost + gradient through torch
    def _eval(self, x: np.ndarray) -> Tuple[float, np.ndarray]:
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache
        self.evaluations += 1
        n = self.n_interior()
        xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        p = torch.cat([torch.as_tensor(self.p0)[None], xt[: 3 * n].reshape(n, 3), torch.as_tensor(self.pT)[None]])
        qi = xt[3 * n:].reshape(n, 4)
        q = torch.cat([torch.as_tensor(self.q0)[None], qi, torch.as_tensor(self.qT)[None]])
        R = _quat_to_matrix_torch(q)
        # and a light pull back to unit norm from above
        c = self.cost(p, R) + 1e-2 * ((qi * qi).sum(-1) - 1.0).pow(2).sum()
        (g,) = torch.autograd.grad(c, xt)
        self._cache_x = x.copy()
        self._cache = (float(c.detach()), g.numpy().copy())
        return self._cache

    def fun(self, x: np.ndarray) -> float:
        return self._eval(x)[0]

    def jac(self, x: np.ndarray) -> np.ndarray:
        return self._eval(x)[1]

    # inequality constraints >= 0, analytic Jacobians
    def cons(self, x: np.ndarray) -> np.ndarray:
        p, q = self.unpack(x)
        d = np.diff(p, axis=0)
        c_pos = self.limits.translation_m ** 2 - (d * d).sum(1)
        dots = (q[:-1] * q[1:]).sum(1)
        n0, n1 = (q[:-1] ** 2).sum(1), (q[1:] ** 2).sum(1)
        c_rot = dots ** 2 - self._k2 * n0 * n1
        return np.concatenate([c_pos, c_rot])

    def unit(self, x: np.ndarray) -> np.ndarray:
        """|q_t|^2 - 1 >= 0 for the free quaternions: keeps them off zero, where the scale-free
        rotation constraint degenerates (an equality here makes SLSQP ~100x slower)."""
        n = self.n_interior()
        q = x[3 * n:].reshape(n, 4)
        return (q * q).sum(1) - 1.0

    def unit_jac(self, x: np.ndarray) -> np.ndarray:
        n = self.n_interior()
        q = x[3 * n:].reshape(n, 4)
        J = np.zeros((n, 7 * n))
        for i in range(n):
            J[i, 3 * n + 4 * i: 3 * n + 4 * (i + 1)] = 2 * q[i]
        return J

    def cons_jac(self, x: np.ndarray) -> np.ndarray:
        p, q = self.unpack(x)
        T, n = self.T, self.n_interior()
        J = np.zeros((2 * (T - 1), 7 * n))
        d = np.diff(p, axis=0)
        for t in range(T - 1):  # constraint between waypoint t and t+1
            for i, sign in ((t, 2.0), (t + 1, -2.0)):  # d c_pos / d p_i
                if 1 <= i <= T - 2:
                    J[t, 3 * (i - 1): 3 * i] = sign * d[t]
            a, b = q[t], q[t + 1]
            dot, na, nb = a @ b, a @ a, b @ b
            r = T - 1 + t
            if 1 <= t <= T - 2:
                J[r, 3 * n + 4 * (t - 1): 3 * n + 4 * t] = 2 * dot * b - 2 * self._k2[t] * nb * a
            if 1 <= t + 1 <= T - 2:
                J[r, 3 * n + 4 * t: 3 * n + 4 * (t + 1)] = 2 * dot * a - 2 * self._k2[t] * na * b
        return J


def _solve(problem: _Problem, p_init: np.ndarray, q_init: np.ndarray, max_iter: int, tol: float) -> TrajOptResult:
    if problem.T == 2:  # nothing to optimise: start and goal are fixed
        x = np.zeros(0)
        res_success, msg, nit = True, "no interior waypoints", 0
    else:
        x0 = problem.pack(p_init, q_init)
        res = minimize(problem.fun, x0, jac=problem.jac, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": problem.cons, "jac": problem.cons_jac},
                                    {"type": "ineq", "fun": problem.unit, "jac": problem.unit_jac}],
                       options={"maxiter": max_iter, "ftol": tol})
        x, res_success, msg, nit = res.x, bool(res.success), str(res.message), int(res.nit)
    p, q = problem.unpack(x)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    traj = Trajectory(p, _quat_to_matrix_torch(torch.as_tensor(q)).numpy())
    dp, dr = traj.step_sizes()
    ex_p = float(max(0.0, (dp - problem.limits.translation_m).max(initial=0.0)))
    over_r = dr - problem.rot_lim
    ex_r = float(max(0.0, over_r.max(initial=0.0)))
    # 2 % slack: SLSQP meets inequalities only up to its tolerance
    feasible = ex_p <= 0.02 * problem.limits.translation_m + 1e-6 and bool((over_r <= 0.02 * problem.rot_lim + 1e-6).all())
    obj = problem.fun(x) if problem.T > 2 else float("nan")
    return TrajOptResult(traj, res_success, feasible, msg, nit, obj, ex_p, ex_r, problem.evaluations)


def _check_reachable(start: Pose, goal: Pose, steps: int, limits: StepLimits,
                     rotation_limits: Optional[np.ndarray] = None) -> None:
    if steps < 2:
        raise ValueError(f"a trajectory needs at least 2 steps, got steps={steps}")
    n = steps - 1
    if start.distance_to(goal) > n * limits.translation_m + 1e-9:
        raise ValueError(f"goal is {start.distance_to(goal):.3f} m away but {n} steps of at most "
                         f"{limits.translation_m:.3f} m cannot reach it; raise steps or StepLimits.translation_m")
    turn = n * limits.rotation_rad if rotation_limits is None else float(np.sum(rotation_limits))
    if start.angle_to(goal) > turn + 1e-9:
        raise ValueError(f"goal is {start.angle_to(goal):.3f} rad away but {n} steps turning at most "
                         f"{turn:.3f} rad in all cannot reach it; raise steps or the rotation limits")


def smoothness_cost(positions: torch.Tensor, rotations: torch.Tensor, length_scale_m: float,
                    angle_scale_rad: float) -> torch.Tensor:
    """Mean squared step, translation in units of `length_scale_m`, rotation (chordal) in `angle_scale_rad`."""
    dp = positions[1:] - positions[:-1]
    # ||R_t+1 - R_t||_F^2 = 8 sin^2(theta/2) ~ 2 theta^2
    dR = ((rotations[1:] - rotations[:-1]) ** 2).sum((-1, -2)) / 2.0
    return ((dp * dp).sum(-1) / length_scale_m ** 2 + dR / angle_scale_rad ** 2).mean()


def project_to_goal(nominal: Trajectory | Sequence[Pose], start: Pose, goal: Pose, limits: StepLimits, *,
                    rotation_weight_m_per_rad: float = 0.1, max_iter: int = 200, tol: float = 1e-9,
                    rotation_limits: Optional[Sequence[float]] = None) -> TrajOptResult:
    """Closest trajectory to `nominal` (same length) that starts at `start`, ends at `goal` and obeys `limits`.

    Cost: mean over waypoints of ||p_t - p_nom_t||^2 + w^2 * (chordal rotation distance)^2, where w
    (`rotation_weight_m_per_rad`) says how many metres of deviation one radian is worth.
    rotation_limits: the largest rotation (rad) of each of the T - 1 steps, in place of
    `limits.rotation_rad` for all of them (a plan that turns faster in some steps than in others).
    """
    nom = nominal if isinstance(nominal, Trajectory) else Trajectory.from_poses(nominal)
    T = len(nom)
    rot_lim = None
    if rotation_limits is not None:
        rot_lim = np.asarray(rotation_limits, dtype=float)
        if rot_lim.shape != (T - 1,) or not np.all((rot_lim > 0) & (rot_lim < np.pi)):
            raise ValueError(f"project_to_goal rotation_limits must be {T - 1} values in (0, pi) radians "
                             f"(one per step of the {T}-waypoint nominal), got {np.round(rot_lim, 4).tolist()}")
    _check_reachable(start, goal, T, limits, rot_lim)
    p_nom = torch.as_tensor(nom.positions)
    R_nom = torch.as_tensor(nom.rotations)
    w2 = rotation_weight_m_per_rad ** 2
    scale = 1.0 / max(start.distance_to(goal), 0.05) ** 2  # O(1) cost values help SLSQP's tolerances

    def cost(p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        dR = ((R - R_nom) ** 2).sum((-1, -2)) / 2.0
        return scale * (((p - p_nom) ** 2).sum(-1) + w2 * dR).mean()

    # initial guess: the nominal with its end errors spread along the path
    init = bend_to_ends(nom, start, goal)
    q_init = _aligned_quats(init.rotations)
    problem = _Problem(start, goal, T, limits, cost, q_init, rot_lim)
    return _solve(problem, init.positions, q_init, max_iter, tol)


def optimise_reward(reward: RewardFn, start: Pose, goal: Pose, steps: int, limits: StepLimits, *,
                    init: Optional[Trajectory] = None, smoothness: float = 1.0, max_iter: int = 100,
                    tol: float = 1e-7) -> TrajOptResult:
    """Maximise `reward(p, R)` - `smoothness` * smoothness_cost over TCP trajectories of `steps` waypoints.

    Start and goal are fixed; per-step translation and rotation obey `limits`. `init` (default: the
    straight line) seeds SLSQP. The smoothness scales are the step limits, so the smoothness cost of
    any feasible trajectory lies in [0, 2].
    """
    _check_reachable(start, goal, steps, limits)
    if init is None:
        init = straight_line(start, goal, steps)
    if len(init) != steps:
        raise ValueError(f"init has {len(init)} waypoints but steps={steps}")
    ls, angs = limits.translation_m, limits.rotation_rad

    def cost(p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        return smoothness * smoothness_cost(p, R, ls, angs) - reward(p, R)

    q_init = _aligned_quats(init.rotations)
    problem = _Problem(start, goal, steps, limits, cost, q_init)
    return _solve(problem, init.positions, q_init, max_iter, tol)
