"""The interface every adaptation method implements, and what it is given.

A method is built once per trial, adapts in the training scene from the human's perturbations
within a `Budget`, then plans a TCP trajectory for any scene (the training scene and new ones):

    method = make_method("online_star", seed=0, preference=pref)
    report = method.adapt(train_scene, perturbations, Budget(1.0))
    traj = method.plan(new_scene)            # policies.planning.trajopt.Trajectory of TCP poses

The budget bounds adaptation (learning); the final `plan` is not counted, for every method alike.
"""
from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, Optional, Sequence, Tuple

import numpy as np

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference
from perception.scene_graph import SceneGraph
from policies.budget import Budget  # noqa: F401  (re-exported: policies.baselines.Budget)
from policies.planning.trajopt import StepLimits, Trajectory


@dataclass(frozen=True)
class PlanningScene:
    """What a method may look at in one scene.

    graph: object poses as the robot knows them (ground truth or perception), world frame.
    start / goal: TCP poses the trajectory must start at and end at.
    carried: catalogue name of the object in the gripper; carried_offset: its pose in the TCP frame.
    steps: number of waypoints of a planned trajectory; limits: per-step limits (None: derived
        from the start-goal motion by `StepLimits.for_motion`).
    name: "original" or "new-<seed>", for messages.
    roles: catalogue role per object name ("preference", "distractor", "fixture", ...), if known.
    start_qpos: the arm's 7 joint angles at `start`, if known. A method that runs the arm's IK
        itself starts it there: the IK from the rest pose can settle on another branch.
    """

    graph: SceneGraph
    start: Pose
    goal: Pose
    carried: str
    carried_offset: Pose
    steps: int = 30
    limits: Optional[StepLimits] = None
    name: str = "original"
    roles: Dict[str, str] = field(default_factory=dict)
    start_qpos: Optional[Tuple[float, ...]] = None

    def step_limits(self) -> StepLimits:
        return self.limits or StepLimits.for_motion(self.start, self.goal, self.steps)

    def objects(self) -> Dict[str, Pose]:
        """Poses of every object seen, except the carried one, in the graph's (catalogue) order."""
        return {n.name: n.pose for n in self.graph if n.name != self.carried}

    def object_names(self) -> Tuple[str, ...]:
        """Every object the task has (seen or not), except the carried one: the fixed layout of
        features and raw states, so weights learned in one scene apply in another."""
        names = [n for n in self.roles if n != self.carried] if self.roles else list(self.objects())
        return tuple(names)


@dataclass(frozen=True)
class AdaptReport:
    """What adaptation did: its own objective before/after (lower is better), work and time."""

    objective_name: str
    objective_before: float
    objective_after: float
    iterations: int
    wall_s: float
    work_s: float
    units: Dict[str, int] = field(default_factory=dict)
    cpu_cost_s: Dict[str, float] = field(default_factory=dict)  # measured CPU seconds per unit
    details: Dict[str, Any] = field(default_factory=dict)  # method-specific, JSON-able (OPA: attributed objects)

    def to_dict(self) -> dict:
        return {"objective": self.objective_name, "before": self.objective_before, "after": self.objective_after,
                "iterations": self.iterations, "wall_s": self.wall_s, "work_s": self.work_s, "units": dict(self.units),
                "cpu_cost_s": dict(self.cpu_cost_s), "details": dict(self.details)}

    @staticmethod
    def of(objective: str, before: float, after: float, iterations: int, budget: "Budget") -> "AdaptReport":
        return AdaptReport(objective, float(before), float(after), int(iterations), budget.elapsed(), budget.work_s,
                           dict(budget.units), budget.measured_cost_s())


class AdaptationMethod(ABC):
    """One adaptation method. Subclasses set `name`, `n_perturbations` and `WORK_COST_S`.

    seed: all randomness of the method (initialisation, sampling) comes from it.
    preference: the true preference; only methods that are *given* the right features use it
        (Online* uses all of it, Online only its target name); the others must ignore it.
    """

    name: ClassVar[str] = ""
    n_perturbations: ClassVar[int] = 1
    WORK_COST_S: ClassVar[Dict[str, float]] = {}

    def __init__(self, seed: int = 0, preference: Optional[Preference] = None) -> None:
        self.seed = int(seed)
        self.preference = preference

    @classmethod
    def settings(cls) -> Dict[str, Any]:
        """What decides the method's numbers besides the protocol and its seed, as the harness builds
        it (with its defaults): the work costs it books and its keyword-only hyperparameters that have
        a number, text or boolean default. A results file is resumed only when the methods of the run
        have the settings recorded there (`opa.evaluation.results`); a subclass adds what else it
        reads (`OPAMethod`: its adaptation config)."""
        params = inspect.signature(cls.__init__).parameters.values()
        hyper = {p.name: p.default for p in params if p.kind is p.KEYWORD_ONLY
                 and isinstance(p.default, (bool, int, float, str)) and not isinstance(p.default, np.generic)}
        return {"work_cost_s": dict(cls.WORK_COST_S), **hyper}

    @abstractmethod
    def adapt(self, scene: PlanningScene, perturbations: Sequence[Perturbation], budget: Budget) -> AdaptReport:
        """Learn from `perturbations` (recorded in `scene`) within `budget`."""

    @abstractmethod
    def plan(self, scene: PlanningScene) -> Trajectory:
        """TCP trajectory for `scene` (start -> goal) under what was learned."""

    def _check_perturbations(self, perturbations: Sequence[Perturbation]) -> Tuple[Perturbation, ...]:
        ps = tuple(perturbations)
        if not ps:
            raise ValueError(f"method {self.name!r} needs at least one perturbation, got none")
        return ps[: self.n_perturbations]


def contract_problems(cls) -> Tuple[str, ...]:
    """What keeps `cls` from being an adaptation method the harness can run (empty: nothing):
    the checks `opa eval adaptation` makes on an outside method before any cell runs. A subclass
    of `AdaptationMethod` is not required; the same interface is (docs/benchmark.md)."""
    import inspect

    if not isinstance(cls, type):
        return (f"is a {type(cls).__name__}, not a class (the harness builds one instance per trial)",)
    problems = [f"has no method {name}()" for name in ("adapt", "plan") if not callable(getattr(cls, name, None))]
    if inspect.isabstract(cls):
        problems.append(f"is abstract (unimplemented: {sorted(getattr(cls, '__abstractmethods__', ()))})")
    n = getattr(cls, "n_perturbations", None)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        problems.append(f"n_perturbations must be an int >= 1 (corrections it adapts from), got {n!r}")
    try:
        inspect.signature(cls).bind(seed=0, preference=None)
    except TypeError as exc:
        problems.append(f"cannot be built as {cls.__name__}(seed=..., preference=...): {exc}")
    except ValueError:  # no signature to inspect (a builtin): let the call decide
        pass
    return tuple(problems)


# ------------------------------------------------------------------------------------------------
# trajectories built from perturbations


def _interp_poses(a: Pose, b: Pose, s: float) -> Pose:
    from scipy.spatial.transform import Rotation

    rel = (a.rotation.inv() * b.rotation).as_rotvec()
    return Pose.from_rotation(a.rotation * Rotation.from_rotvec(s * rel), (1 - s) * a.p + s * b.p)


def resample(poses: Sequence[Pose], steps: int, angle_length_m: float = 0.1) -> Trajectory:
    """`steps` waypoints evenly spaced along the path (arc length: metres + angle * angle_length_m)."""
    poses = list(poses)
    if len(poses) < 2:
        raise ValueError(f"resample needs at least 2 poses, got {len(poses)}")
    seg = np.array([a.distance_to(b) + angle_length_m * a.angle_to(b) for a, b in zip(poses[:-1], poses[1:])])
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 1e-12:
        return Trajectory.from_poses([poses[0]] * steps)
    out = []
    for s in np.linspace(0.0, cum[-1], steps):
        i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
        f = 0.0 if seg[i] <= 1e-12 else (s - cum[i]) / seg[i]
        out.append(_interp_poses(poses[i], poses[i + 1], float(np.clip(f, 0.0, 1.0))))
    return Trajectory.from_poses(out)


def corrected_trajectory(scene: PlanningScene, perturbation: Perturbation, steps: Optional[int] = None) -> Trajectory:
    """The human's corrected TCP trajectory: start -> the correction's path -> goal, resampled.

    The robot moves straight to where the human took over, follows the human's path, and goes
    straight on to the goal from where the human let go (as in Bajcsy et al.: the robot's
    trajectory deformed by the correction).
    """
    path = [scene.start] + list(perturbation.poses) + [scene.goal]
    return resample(path, steps or scene.steps)


def retarget(traj: Trajectory, start: Pose, goal: Pose) -> Trajectory:
    """`traj` bent onto a scene's start and goal (`policies.planning.trajopt.bend_to_ends`)."""
    from policies.planning.trajopt import bend_to_ends

    return bend_to_ends(traj, start, goal)
