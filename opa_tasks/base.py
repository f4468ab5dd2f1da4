"""Shared machinery of the OPA task suite: catalogue-driven scene, carried object, options, metrics.

A task file subclasses `OPATaskEnv` and provides its catalogue, default preference, the fixed
training layout, a seeded layout sampler, a preference sampler, scenery and camera poses. Everything
the perception, policy and closed-loop code reads (`catalogue`, `preference`, `ground_truth_poses()`,
`tcp_pose()`, `carried_offset`, `start_tcp_pose`, `goal_tcp_pose`, `scene_seed`) lives here, so all
tasks expose the same interface (docs/tasks.md).

The carried object is a kinematic body whose pose is set to ``tcp_pose * carried_offset`` after
every physics sub-step. A rigid attachment was chosen over a simulated grasp because the
OPA experiments are about *where* the object is carried, not about grasping: it never slips or
drops, its offset in the TCP frame is exact and constant (perturbations and policies rely on it),
and it costs nothing per step. It still collides with the fingers and with the scene.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, ClassVar, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.structs.types import SimConfig

from opa_tasks.arrays import to_numpy
from opa_tasks.building import build_object
from opa_tasks.catalogue import TaskCatalogue
from opa_tasks.poses import Pose, quat_about
from opa_tasks.preference import ANGLE_TOLERANCE_RAD, DISTANCE_TOLERANCE_M, GOAL_RADIUS_M, MAX_DISTANCE_M, Preference

ROBOT_BASE = Pose(np.array([-0.615, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))
# TCP pointing straight down, fingers closing along world y (the Panda's usual top grasp)
TCP_DOWN_Q = np.array([0.0, 1.0, 0.0, 0.0])
SCENES = ("train", "new")
# A contact that pushes (N s per physics step; the hand pressed against CanInspection's inspector
# reaches 2). Bodies within PhysX's contact offset that do not touch report contacts with zero impulse.
CONTACT_IMPULSE_NS = 1e-4
_SCENE_PREFIX = re.compile(r"^scene-\d+_")  # ManiSkill names a sub-scene's actors "scene-<i>_<name>"
_MANISKILL_KEYS = ("reconfigure", "env_idx", "reset_to_env_states")
_OPA_KEYS = ("scene", "scene_seed", "layout", "preference", "randomize_preference")
SEED_MAX = 2**31 - 1
TASK_STATE_KEY = "opa_task"  # the task's part of get_state_dict (see OPATaskEnv.get_state_dict)
TASK_STATE_VERSION = 1
CAMERA_NAMES = ("cam_left", "cam_right", "cam_overhead")


@dataclass(frozen=True)
class SceneLayout:
    """Where everything is at reset: world poses of every non-carried catalogue object, the carry's start and goal."""

    object_poses: Dict[str, Pose]
    start_tcp: Pose
    goal_tcp: Pose


def yaw_pose(x: float, y: float, z: float, yaw: float = 0.0) -> Pose:
    """Pose at (x, y, z) rotated by `yaw` (rad) about world z."""
    return Pose(np.array([x, y, z]), quat_about("z", yaw))


def at(x: float, y: float, z: float) -> Pose:
    """A pure translation."""
    return Pose(np.array([x, y, z], dtype=float), np.array([1.0, 0.0, 0.0, 0.0]))


def tcp_down(x: float, y: float, z: float, yaw: float = 0.0) -> Pose:
    """TCP pose at (x, y, z) pointing straight down, turned by `yaw` about world z."""
    return yaw_pose(x, y, z, yaw) * Pose(np.zeros(3), TCP_DOWN_Q)


def footprint(spec) -> float:
    """Radius (m) of the circle around an object's main body seen from above (any yaw)."""
    return 0.5 * float(np.hypot(spec.size[0], spec.size[1]))


def is_clear(xy: np.ndarray, radius: float, taken, margin: float = 0.02) -> bool:
    """True if a footprint at `xy` overlaps none of `taken` ([(xy, radius), ...])."""
    return all(np.linalg.norm(np.asarray(xy) - np.asarray(o)) > radius + r + margin for o, r in taken)


def clearance(spec, pose: Pose, points) -> np.ndarray:
    """Distance (m) from each world point (N, 3) to the nearest primitive of `spec` posed at `pose` (0 inside).

    The signed distance of `opa_tasks.collision` clipped at 0 (one geometry for the scene samplers
    and the metrics' collision check)."""
    from opa_tasks.collision import signed_distance

    return np.maximum(signed_distance(np.atleast_2d(np.asarray(points, dtype=float)), spec, pose), 0.0)


def gripper_clearance(spec, pose: Pose, tcp: Pose) -> float:
    """Smallest gap (m, negative when inside) between `spec` posed at `pose` and the gripper at TCP pose
    `tcp`: the collision check's hand spheres (`opa_tasks.collision.HAND_SPHERES`). The samplers keep
    the spheres though the protocol's check now adds the hand's hulls, so that every seed keeps its
    layout; the protocol's feasibility screen, with the hulls, drops a scene the spheres let through."""
    from opa_tasks.collision import HAND_SPHERES, signed_distance

    z, r = np.array(HAND_SPHERES).T
    centres = tcp.p + z[:, None] * tcp.R[:, 2]
    return float((signed_distance(centres, spec, pose) - r).min())


def segment_points(a, b, step: float = 0.02) -> np.ndarray:
    """Points (N, 3) every `step` m along the straight segment a -> b, both ends included."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
    return a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)


def rects_overlap(c1, yaw1: float, half1, c2, yaw2: float, half2, margin: float = 0.0) -> bool:
    """True if two yawed rectangles (centre xy, yaw, half extents) are closer than `margin` (m) (SAT test on
    the rectangles grown by margin / 2 each)."""
    c1, c2 = np.asarray(c1, dtype=float)[:2], np.asarray(c2, dtype=float)[:2]
    h1, h2 = np.asarray(half1, dtype=float) + margin / 2, np.asarray(half2, dtype=float) + margin / 2
    ax1 = np.array([[np.cos(yaw1), np.sin(yaw1)], [-np.sin(yaw1), np.cos(yaw1)]])
    ax2 = np.array([[np.cos(yaw2), np.sin(yaw2)], [-np.sin(yaw2), np.cos(yaw2)]])
    d = c2 - c1
    for axis in np.vstack([ax1, ax2]):
        r1 = np.abs(ax1 @ axis) @ h1
        r2 = np.abs(ax2 @ axis) @ h2
        if abs(d @ axis) > r1 + r2:
            return False
    return True


def displaced_xy(rng: np.random.Generator, centre, r_min: float, r_max: float) -> np.ndarray:
    """`centre` (xy) moved by a distance uniform in [r_min, r_max] in a direction uniform in [-pi, pi)."""
    r, a = rng.uniform(r_min, r_max), rng.uniform(-np.pi, np.pi)
    return np.asarray(centre, dtype=float)[:2] + r * np.array([np.cos(a), np.sin(a)])


def yaw_of(pose: Pose) -> float:
    """Heading (rad) of the pose's x axis projected on the world xy plane."""
    x = pose.R[:, 0]
    return float(np.arctan2(x[1], x[0]))


MAX_LAYOUT_TRIES = 200
# a moved goal's carried-object yaw is drawn within this of the start's (each is still uniform in
# [-pi, pi)), so no carry has to turn the wrist by more than 90 deg on the way
MAX_CARRY_TURN = np.pi / 2


def draw_until(rng: np.random.Generator, draw, tries: int = 100):
    """First non-None `draw(rng)` in `tries` draws, else None: cheap sub-draws of a layout rejected on their own."""
    for _ in range(tries):
        out = draw(rng)
        if out is not None:
            return out
    return None


def wrap_angle(a: float) -> float:
    """`a` (rad) wrapped into [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def moves_start_goal(scene_seed: Optional[int], rng: np.random.Generator) -> bool:
    """Whether a new scene moves the start and goal too: yes for every even `scene_seed`, so exactly half
    of any run of consecutive seeds (a p = 0.5 draw from `rng` when there is no seed)."""
    if isinstance(scene_seed, (int, np.integer)):
        return int(scene_seed) % 2 == 0
    return bool(rng.random() < 0.5)


def moved_or_kept(scene_seed: Optional[int], rng: np.random.Generator, draw, keep):
    """What a new scene uses for its start and goal (and what moves with them): in the scenes that move
    them (`moves_start_goal`) the first passing `draw(rng)` (None if none passes), else `keep`."""
    return draw_until(rng, draw) if moves_start_goal(scene_seed, rng) else keep


def _exact_pose(v: np.ndarray) -> Pose:
    """Pose from a stored [x y z qw qx qy qz] without re-normalising (a restored goal stays bit-exact)."""
    pose = object.__new__(Pose)
    object.__setattr__(pose, "p", np.array(v[:3], dtype=float))
    object.__setattr__(pose, "q", np.array(v[3:7], dtype=float))
    return pose


def _layout_vec(mapping: Mapping[str, Any], key: str) -> np.ndarray:
    v = mapping[key]
    v = to_numpy(v).astype(np.float64).reshape(-1)
    if v.size != 7:
        raise ValueError(f"env state '{TASK_STATE_KEY}/layout/{key}' must hold 7 values (x y z qw qx qy qz), got shape {np.shape(mapping[key])}")
    return v


def look_at(eye: Sequence[float], target: Sequence[float]):
    return sapien_utils.look_at(eye=list(eye), target=list(target))


class OPATaskEnv(BaseEnv):
    """Base class; see a task file (e.g. can_inspection.py) for a concrete task."""

    SUPPORTED_ROBOTS = ["panda"]
    # only sparse success exists; no dense reward is defined for the OPA tasks
    SUPPORTED_REWARD_MODES = ("sparse", "none")
    agent: Panda

    CATALOGUE: ClassVar[TaskCatalogue]
    DEFAULT_PREFERENCE: ClassVar[Preference]
    GRIP_WIDTH: ClassVar[float]  # finger opening (m, both fingers) that holds the carried object
    GOAL_RADIUS: ClassVar[float] = GOAL_RADIUS_M  # carried object within this of its goal position -> goal reached
    DISTANCE_TOLERANCE: ClassVar[float] = DISTANCE_TOLERANCE_M  # |distance - preference.distance| for "preference met"
    ANGLE_TOLERANCE: ClassVar[float] = ANGLE_TOLERANCE_RAD  # rad (20 deg)
    CAMERA_RESOLUTION: ClassVar[Tuple[int, int]] = (640, 480)
    CAMERA_FOV: ClassVar[float] = 0.8  # vertical field of view (rad)

    # --- what a task file provides ---------------------------------------------------------------
    def _train_layout(self) -> SceneLayout:
        raise NotImplementedError

    def _draw_layout(self, rng: np.random.Generator) -> Optional[SceneLayout]:
        """One draw of a new scene; None when it breaks a rule (drawn again, `_rejection_sample`)."""
        raise NotImplementedError

    def _sample_layout(self, rng: np.random.Generator) -> SceneLayout:
        return self._rejection_sample(rng, self._draw_layout)

    def _sample_preference(self, rng: np.random.Generator) -> Preference:
        raise NotImplementedError

    # named fixed sets of new scenes (e.g. "paper": the authors' test scenes), see `scene_set`
    SCENE_SETS: ClassVar[Tuple[str, ...]] = ()
    layout_tries: int = 0  # draws the last sampled new scene took (rejection sampling; 0 before any)

    def _scene_set_layouts(self, name: str) -> Sequence[SceneLayout]:
        raise NotImplementedError

    def scene_set(self, name: str) -> Tuple[SceneLayout, ...]:
        """The layouts of a named, fixed scene set; reset into one with options={"scene": "new", "layout": layout}."""
        if name not in self.SCENE_SETS:
            raise ValueError(f"{self.CATALOGUE.task_id}: unknown scene set {name!r}; allowed: {list(self.SCENE_SETS)}")
        layouts = tuple(self._scene_set_layouts(name))
        for layout in layouts:
            self._check_layout(layout)
        return layouts

    def _reachable(self, tcp_world: Pose) -> bool:
        """True if the Panda's IK reaches `tcp_world` (the same solver that places the arm at reset)."""
        # cheap pre-test before the IK: the Panda reaches 0.855 m; 1.07 m from its shoulder is past that
        # even with the flange and the hand (0.21 m) stretched out
        if np.linalg.norm(tcp_world.p - (ROBOT_BASE.p + [0.0, 0.0, 0.333])) > 1.07:
            return False
        try:
            self._ik(tcp_world)
        except ValueError:
            return False
        return True

    def preferred_poses(self, layout: SceneLayout, preference: Optional[Preference] = None) -> Tuple[Pose, Pose]:
        """(carried pose, TCP pose) of the preferred pose in `layout`: the carried object at the preferred
        distance from the target, on the side nearest the straight start -> goal carry, in the preferred
        relative orientation (`opa_tasks.human.preferred_carried_pose`)."""
        from opa_tasks.human import preferred_carried_pose

        pref = preference or self.DEFAULT_PREFERENCE
        target = layout.object_poses[pref.target]
        a, b = (layout.start_tcp * self.CARRIED_OFFSET), (layout.goal_tcp * self.CARRIED_OFFSET)
        ab = b.p - a.p
        t = np.clip(np.dot(target.p - a.p, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
        carried = preferred_carried_pose(pref, target, Pose(a.p + t * ab, a.q))
        return carried, carried * self.CARRIED_OFFSET.inv()

    def _rejection_sample(self, rng: np.random.Generator, draw, max_tries: int = MAX_LAYOUT_TRIES) -> SceneLayout:
        """First `draw(rng)` that returns a layout (None = rejected); records the count in `self.layout_tries`."""
        for tries in range(1, max_tries + 1):
            layout = draw(rng)
            if layout is not None and self._preference_objects_in_view(layout):
                self.layout_tries = tries
                return layout
        raise ValueError(f"{self.CATALOGUE.task_id}: no admissible new scene in {max_tries} tries (scene_seed {self.scene_seed})")

    def camera_matrices(self) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
        """{camera name: (K, T_cam_world)} of the task's cameras (`_camera_poses`, CAMERA_FOV,
        CAMERA_RESOLUTION), computed without rendering (what the sampler checks placements with)."""
        from opa_tasks.visibility import look_at_camera

        return {name: look_at_camera(eye, target, fov, self.CAMERA_RESOLUTION) for name, eye, target, fov in self._camera_views()}

    def _camera_views(self) -> List[Tuple[str, Sequence[float], Sequence[float], float]]:
        """(name, eye, target, vertical fov) of each camera of `_camera_poses` (fov default CAMERA_FOV)."""
        return [(name, view[0], view[1], view[2] if len(view) > 2 else self.CAMERA_FOV)
                for name, view in self._camera_poses().items()]

    def _preference_objects_in_view(self, layout: SceneLayout) -> bool:
        """Every preference object of `layout` shows a whole marker to some camera, with nothing in the
        way: in view (`opa_tasks.visibility.in_view_markers`), and no probe of it hidden by the arm
        at its start pose or by an object (`_start_blockers`). A scene whose preference object no
        camera shows tests no perception: ScanItem drew its scanner past the bench's end, 0.5 m
        from where the cameras look, and, with the placement alone checked, put its one tag in view
        behind the arm's upper link (scene 72003: perception reported the scanner missing)."""
        from opa_tasks.visibility import in_view_markers, unblocked

        names = [o.name for o in self.catalogue.by_role("preference")]
        poses = {n: layout.object_poses[n] for n in names if n in layout.object_poses}
        cameras = self.camera_matrices()
        markers = in_view_markers(self.catalogue, poses, cameras, self.CAMERA_RESOLUTION)
        if not all(n in {m.object_name for m in markers} for n in poses):
            return False  # the placement alone rules it out: no need to pose the arm
        blockers = self._start_blockers(layout)
        largest_first = sorted(markers, key=lambda m: -m.min_side_px)  # one unblocked tag per object is enough
        return all(any(unblocked(m, cameras, blockers) for m in largest_first if m.object_name == n) for n in poses)

    def link_collision_hulls(self) -> List[Tuple[int, str, np.ndarray, np.ndarray]]:
        """The robot's convex collision meshes as the simulator has them: (link index, link name,
        vertices (V, 3) in the link frame, triangles (F, 3)) per shape; the fingers' small boxes are
        not meshes and are left out."""
        out = []
        for i, link in enumerate(self.agent.robot.get_links()):
            for shape in link._objs[0].get_collision_shapes():
                if hasattr(shape, "get_vertices"):
                    local = Pose.from_sapien(shape.get_local_pose())
                    out.append((i, link.name, local.transform_points(shape.get_vertices() * shape.get_scale()),
                                np.asarray(shape.get_triangles())))
        return out

    def _start_blockers(self, layout: SceneLayout) -> list:
        """What can hide a marker in `layout` at reset, as `opa_tasks.visibility` blockers: the arm's
        links (their collision hulls) at the start pose's joints (`_ik`, forward kinematics; the
        scene is not touched) and every object, the carried one in the hand."""
        from opa_tasks.visibility import convex_blocker, convex_halfspaces, sdf_blocker

        if not hasattr(self, "_link_hulls"):  # (link index, normals, offsets) in the link frame, once
            self._link_hulls = [(i, *convex_halfspaces(v, tri)) for i, _, v, tri in self.link_collision_hulls()]
        q = self._ik(layout.start_tcp)
        self._pinocchio.compute_forward_kinematics(q)
        bodies = []
        for i, n, c in self._link_hulls:
            T = ROBOT_BASE * Pose.from_sapien(self._pinocchio.get_link_pose(i))
            nw = n @ T.R.T
            bodies.append((nw, c + nw @ T.p))
        objects = dict(layout.object_poses)
        objects[self.carried_name] = layout.start_tcp * self.CARRIED_OFFSET
        return [convex_blocker(bodies), sdf_blocker(self.catalogue, objects)]

    def _build_scenery(self) -> None:
        """Static decoration that is not a catalogue object (floor, tables, walls)."""

    def _camera_poses(self) -> Dict[str, Tuple[Sequence[float], Sequence[float]]]:
        """{camera name: (eye, target) or (eye, target, vertical fov in rad)} in the world frame."""
        raise NotImplementedError

    def _render_camera_pose(self) -> Tuple[Sequence[float], Sequence[float]]:
        raise NotImplementedError

    # --- construction ---------------------------------------------------------------------------
    def __init__(self, *args, robot_uids="panda", **kwargs):
        self.catalogue = self.CATALOGUE
        self.carried_name = self.catalogue.carried.name
        self.preference = self.DEFAULT_PREFERENCE
        self.scene_seed: Optional[int] = None
        self._layout = self._train_layout()
        self._check_layout(self._layout)
        self._opts: Dict[str, Any] = {}
        kwargs.setdefault("control_mode", "pd_joint_pos")
        super().__init__(*args, robot_uids=robot_uids, **kwargs)
        if self.num_envs != 1 or self.gpu_sim_enabled:
            raise ValueError(f"{self.CATALOGUE.task_id}: num_envs must be 1 on the CPU simulation, got num_envs={self.num_envs}")

    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=20)

    @property
    def _default_sensor_configs(self):
        w, h = self.CAMERA_RESOLUTION
        return [CameraConfig(name, pose=look_at(eye, target), width=w, height=h, fov=fov, near=0.01, far=10.0)
                for name, eye, target, fov in self._camera_views()]

    @property
    def _default_human_render_camera_configs(self):
        eye, target = self._render_camera_pose()
        return CameraConfig("render_camera", pose=look_at(eye, target), width=640, height=480, fov=1.0, near=0.01, far=20.0)

    def _load_agent(self, options: dict):
        super()._load_agent(options, ROBOT_BASE.to_sapien())

    def _load_lighting(self, options: dict):
        self.scene.set_ambient_light([0.45, 0.45, 0.45])
        self.scene.add_directional_light([0.3, 0.5, -1.0], [0.9, 0.9, 0.9])
        self.scene.add_directional_light([-0.4, -0.3, -1.0], [0.4, 0.4, 0.4])

    def _load_scene(self, options: dict):
        self._build_scenery()
        self.objects = {}
        for spec in self.catalogue.objects:
            if spec.role == "carried":
                body, pose = "kinematic", Pose(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]))
            else:
                body, pose = ("static" if spec.static else "dynamic"), self._layout.object_poses[spec.name]
            self.objects[spec.name] = build_object(self.scene, spec, pose, body)
        self._tcp_index = [l.name for l in self.agent.robot.get_links()].index(self.agent.ee_link_name)

    # --- reset options --------------------------------------------------------------------------
    def reset(self, seed=None, options=None):
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
        options = {} if options is None else dict(options)
        unknown = sorted(set(options) - set(_MANISKILL_KEYS) - set(_OPA_KEYS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; allowed keys: {sorted(_MANISKILL_KEYS + _OPA_KEYS)}")
        self._opts = self._parse_options(options)
        return super().reset(seed=seed, options=options)

    def _parse_options(self, options: Mapping[str, Any]) -> Dict[str, Any]:
        scene = options.get("scene", "train")
        if scene not in SCENES:
            raise ValueError(f"reset option 'scene' must be one of {list(SCENES)}, got {scene!r}")
        scene_seed = options.get("scene_seed")
        if scene_seed is not None:
            if scene != "new":
                raise ValueError("reset option 'scene_seed' is only allowed with 'scene': 'new' (the training scene is fixed)")
            if isinstance(scene_seed, bool) or not isinstance(scene_seed, (int, np.integer)) or not 0 <= int(scene_seed) <= SEED_MAX:
                raise ValueError(f"reset option 'scene_seed' must be an int in [0, {SEED_MAX}], got {scene_seed!r}")
            scene_seed = int(scene_seed)
        layout = options.get("layout")
        if layout is not None:
            if scene != "new" or scene_seed is not None:
                raise ValueError("reset option 'layout' is only allowed with 'scene': 'new' and no 'scene_seed' (it is the scene)")
            if not isinstance(layout, SceneLayout):
                raise ValueError(f"reset option 'layout' must be an opa_tasks.base.SceneLayout (e.g. from env.scene_set(name)), got {type(layout).__name__}")
            self._check_layout(layout)
        randomize = options.get("randomize_preference", False)
        if not isinstance(randomize, (bool, np.bool_)):
            raise ValueError(f"reset option 'randomize_preference' must be true or false, got {randomize!r}")
        pref = options.get("preference")
        if pref is not None and randomize:
            raise ValueError("reset options 'preference' and 'randomize_preference' exclude each other; give one")
        if pref is not None:
            if isinstance(pref, Mapping):
                pref = Preference.from_dict(pref, base=self.DEFAULT_PREFERENCE)
            elif not isinstance(pref, Preference):
                raise ValueError(f"reset option 'preference' must be a dict or an opa_tasks.preference.Preference, got {type(pref).__name__}")
            self.check_preference(pref)
        return {"scene": scene, "scene_seed": scene_seed, "layout": layout, "preference": pref, "randomize_preference": bool(randomize)}

    @classmethod
    def check_preference(cls, pref: Preference, label: str = "preference") -> None:
        """The one rule for a preference of this task (reset options, `opa_tasks.parse_preference`):
        its target is a non-carried object, its distance at most MAX_DISTANCE_M. `label` names it
        in the error ("--preference" for the command line)."""
        names = [n for n in cls.CATALOGUE.names() if n != cls.CATALOGUE.carried.name]
        if pref.target not in names:
            raise ValueError(f"{label} 'target' {pref.target!r} is not an object of {cls.CATALOGUE.task_id}; allowed: {names}")
        if pref.distance > MAX_DISTANCE_M:
            raise ValueError(f"{label} 'distance' must be in [0, {MAX_DISTANCE_M}] m, got {pref.distance}")

    def _check_layout(self, layout: SceneLayout) -> None:
        expected = {o.name for o in self.catalogue.objects if o.role != "carried"}
        if set(layout.object_poses) != expected:
            raise ValueError(f"{self.catalogue.task_id}: layout must place exactly {sorted(expected)}, got {sorted(layout.object_poses)}")

    # --- episode initialisation ---------------------------------------------------------------
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        opts = self._opts or self._parse_options({})
        # ManiSkill's episode RNG stream: re-seeded by a seeded reset (and by every reset under
        # enhanced determinism), left running by an unseeded one, so unseeded resets draw fresh
        # scenes / preferences that are still deterministic after the last seeded reset.
        stream = self._batched_episode_rng[0]
        drawn_scene_seed, pref_seed = (int(v) for v in stream.randint(0, SEED_MAX, size=2))
        rng = np.random.default_rng(pref_seed)
        if opts["layout"] is not None:
            self.scene_seed = None
            layout = opts["layout"]
        elif opts["scene"] == "new":
            self.scene_seed = opts["scene_seed"] if opts["scene_seed"] is not None else drawn_scene_seed
            layout = self._sample_layout(np.random.default_rng(self.scene_seed))
        else:
            self.scene_seed = None
            layout = self._train_layout()
        self._check_layout(layout)
        if opts["preference"] is not None:
            self.preference = opts["preference"]
        elif opts["randomize_preference"]:
            self.preference = self._sample_preference(rng)
            self.check_preference(self.preference)
        else:
            self.preference = self.DEFAULT_PREFERENCE
        self._layout = layout
        for name, pose in layout.object_poses.items():
            self.objects[name].set_pose(pose.to_sapien())
            if not self.catalogue.get(name).static:
                self.objects[name].set_linear_velocity(torch.zeros(1, 3))
                self.objects[name].set_angular_velocity(torch.zeros(1, 3))
        qpos = self._ik(layout.start_tcp)
        self.agent.reset(torch.as_tensor(qpos[None], dtype=torch.float32))
        self.agent.robot.set_pose(ROBOT_BASE.to_sapien())
        self._attach_carried()
        self._pref_met_ever = torch.zeros(1, dtype=torch.bool)

    def _ik(self, tcp_world: Pose) -> np.ndarray:
        """Joint positions (9,) that put the TCP at `tcp_world`, fingers at GRIP_WIDTH."""
        robot = self.agent.robot._objs[0]
        if not hasattr(self, "_pinocchio"):
            self._pinocchio = robot.create_pinocchio_model()
        rest = np.array(self.agent.keyframes["rest"].qpos, dtype=float)
        rest[7:] = self.GRIP_WIDTH / 2
        local = ROBOT_BASE.inv() * tcp_world
        target = local.to_sapien()
        mask = np.array([1] * 7 + [0, 0], dtype=np.int32)
        # start from the rest pose turned towards the target; a few fixed perturbations if that
        # runs into a joint limit (deterministic: the same pose always gives the same qpos)
        guess = rest.copy()
        guess[0] = np.arctan2(local.p[1], local.p[0])
        limits = self.agent.robot.get_qlimits()[0, :7].numpy()
        rng = np.random.default_rng(0)
        err = None
        for attempt in range(8):
            init = guess if attempt == 0 else np.concatenate([np.clip(guess[:7] + rng.normal(0, 0.4, 7), limits[:, 0], limits[:, 1]), guess[7:]])
            q, ok, err = self._pinocchio.compute_inverse_kinematics(self._tcp_index, target, initial_qpos=init, active_qmask=mask, max_iterations=1000)
            if ok:
                q = np.asarray(q, dtype=float)
                q[7:] = self.GRIP_WIDTH / 2
                return q
        raise ValueError(f"{self.catalogue.task_id}: TCP pose {tcp_world.to_list()} is out of the Panda's reach (IK error {np.linalg.norm(err):.4f})")

    def _attach_carried(self) -> None:
        self.objects[self.carried_name].set_pose((self.tcp_pose() * self.carried_offset).to_sapien())

    def _after_simulation_step(self):
        self._attach_carried()

    # --- the interface other packages use -------------------------------------------------------
    @property
    def carried_offset(self) -> Pose:
        """Pose of the carried object in the TCP frame (constant)."""
        return self.CARRIED_OFFSET

    @property
    def preference_target(self) -> str:
        return self.preference.target

    @property
    def start_tcp_pose(self) -> Pose:
        return self._layout.start_tcp

    @property
    def goal_tcp_pose(self) -> Pose:
        return self._layout.goal_tcp

    @property
    def goal_carried_pose(self) -> Pose:
        return self._layout.goal_tcp * self.carried_offset

    def tcp_pose(self) -> Pose:
        return Pose.from_sapien(self.agent.tcp.pose)

    def carried_pose(self) -> Pose:
        return Pose.from_sapien(self.objects[self.carried_name].pose)

    def robot_contacts(self) -> Tuple[str, ...]:
        """The scene's bodies (catalogue objects and scenery, by name) a robot link pushes against after
        the last physics step: the simulator's contacts whose impulse exceeds CONTACT_IMPULSE_NS,
        sorted. The carried object is not among them: it is attached to the gripper, and being
        kinematic it makes no contacts with static bodies (its own collisions are the protocol's
        geometric check, `opa_tasks.collision`)."""
        robot = {body for link in self.agent.robot.links for body in link._bodies}  # as ManiSkill's own contact queries
        hit = set()
        for contact in self.scene.px.get_contacts():  # the CPU query ManiSkill's get_pairwise_contact_impulses uses
            a, b = contact.bodies
            if (a in robot) == (b in robot):
                continue
            name = _SCENE_PREFIX.sub("", (b if a in robot else a).entity.name)
            if name != self.carried_name and sum(float(np.linalg.norm(p.impulse)) for p in contact.points) > CONTACT_IMPULSE_NS:
                hit.add(name)
        return tuple(sorted(hit))

    def ground_truth_poses(self) -> Dict[str, Pose]:
        """World pose of every catalogue object, in catalogue order."""
        return {name: Pose.from_sapien(self.objects[name].pose) for name in self.catalogue.names()}

    def camera_names(self) -> Tuple[str, ...]:
        return tuple(self._sensors.keys())

    # --- env state (ManiSkill's get_state_dict / set_state_dict, reset_to_env_states) ---------
    def get_state_dict(self):
        """ManiSkill's sim state plus the episode's task state under ``"opa_task"``.

        ManiSkill's own state leaves out static actors (it assumes a scene rebuilds itself the same
        way every time) and knows nothing of the task; an OPA scene moves its static fixtures per
        episode and carries a goal, a preference and a metric with memory. So the task state holds
        (all (1, D) tensors, see `TASK_STATE_VERSION`):
        ``version`` (1,1); ``scene_seed`` (1,2) = [seed // 65536, seed % 65536], [-1, -1] for the
        training scene; ``start_tcp`` / ``goal_tcp`` (1,7) x y z qw qx qy qz; ``preference`` (1,7)
        = [target index in the catalogue, distance, relative orientation wxyz, care_orientation];
        ``preference_met_ever`` (1,1); ``layout/<object>`` (1,7) reset pose of every non-carried
        catalogue object (static ones included). Poses are float64 so a restored goal is bit-exact.
        """
        state = super().get_state_dict()
        state[TASK_STATE_KEY] = self._task_state()
        return state

    def _task_state(self) -> Dict[str, Any]:
        f64 = lambda v: torch.as_tensor(np.asarray(v, dtype=np.float64).reshape(1, -1))  # noqa: E731
        seed = -1 if self.scene_seed is None else int(self.scene_seed)
        pref = self.preference
        met = getattr(self, "_pref_met_ever", torch.zeros(1, dtype=torch.bool))
        return {
            "version": f64([TASK_STATE_VERSION]),
            "scene_seed": f64([-1, -1] if seed < 0 else [seed // 65536, seed % 65536]),
            "start_tcp": f64(self._layout.start_tcp.to_list()),
            "goal_tcp": f64(self._layout.goal_tcp.to_list()),
            "preference": f64([self.catalogue.names().index(pref.target), pref.distance,
                               *pref.relative_orientation_wxyz, float(pref.care_orientation)]),
            "preference_met_ever": f64([float(bool(met[0]))]),
            # catalogue order, whatever order a task file builds its layout in: the flat vector of
            # `get_state` depends on it
            "layout": {name: f64(self._layout.object_poses[name].to_list()) for name in self._placed_names()},
        }

    def _placed_names(self):
        return [n for n in self.catalogue.names() if n != self.carried_name]

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        """Restore a state of `get_state_dict` (also from another scene: static fixtures, goal,
        preference and metric state come with it). A state without ``"opa_task"`` (datasets
        recorded before task-state version 1) restores the simulation only and keeps the current
        scene, which is right when the env was reset with the episode's own reset kwargs first."""
        if not isinstance(state, Mapping):
            raise ValueError(f"set_state_dict expects a dict (from get_state_dict), got {type(state).__name__}")
        task = state.get(TASK_STATE_KEY)
        if task is not None:
            self._restore_task_state(task)
        super().set_state_dict({k: v for k, v in state.items() if k != TASK_STATE_KEY}, env_idx)

    def _restore_task_state(self, task: Mapping[str, Any]) -> None:
        def vec(key, n):
            if key not in task:
                raise ValueError(f"env state '{TASK_STATE_KEY}/{key}' missing (task-state version {TASK_STATE_VERSION} has "
                                 f"{sorted(self._task_state())})")
            v = task[key]
            v = to_numpy(v).astype(np.float64).reshape(-1)
            if v.size != n:
                raise ValueError(f"env state '{TASK_STATE_KEY}/{key}' must hold {n} values for one env, got shape {np.shape(task[key])}")
            return v

        version = int(round(vec("version", 1)[0]))
        if version != TASK_STATE_VERSION:
            raise ValueError(f"env state '{TASK_STATE_KEY}/version' is {version}; this opa_tasks reads task-state "
                             f"version {TASK_STATE_VERSION} (states without '{TASK_STATE_KEY}' restore the simulation only)")
        layout_in = task.get("layout")
        expected = self._placed_names()
        if not isinstance(layout_in, Mapping) or sorted(layout_in) != sorted(expected):
            got = sorted(layout_in) if isinstance(layout_in, Mapping) else layout_in
            raise ValueError(f"env state '{TASK_STATE_KEY}/layout' must place exactly {sorted(expected)} ({self.catalogue.task_id}), got {got}")
        poses = {name: _exact_pose(_layout_vec(layout_in, name)) for name in expected}
        names = self.catalogue.names()
        p = vec("preference", 7)
        ti = int(round(p[0]))
        if not 0 <= ti < len(names) or names[ti] == self.carried_name:
            raise ValueError(f"env state '{TASK_STATE_KEY}/preference' target index {ti} is not a non-carried object of {self.catalogue.task_id}")
        pref = Preference(names[ti], float(p[1]), tuple(p[2:6]), care_orientation=bool(p[6] > 0.5))
        hi, lo = vec("scene_seed", 2)
        layout = SceneLayout(poses, _exact_pose(vec("start_tcp", 7)), _exact_pose(vec("goal_tcp", 7)))
        met = torch.tensor([bool(vec("preference_met_ever", 1)[0] > 0.5)])
        # everything validated: now change the env
        self.scene_seed = None if hi < 0 else int(hi) * 65536 + int(lo)
        self._layout, self.preference, self._pref_met_ever = layout, pref, met
        for name, pose in poses.items():  # static fixtures are not in ManiSkill's sim state: move them here
            if self.catalogue.get(name).static:
                self.objects[name].set_pose(pose.to_sapien())

    def set_state(self, state, env_idx: torch.Tensor = None):
        """Flat-vector form of `set_state_dict`: ManiSkill's layout (actors, articulations) followed,
        when present, by the flattened task state (as `get_state` writes it). ManiSkill's flattening
        casts to float32, so poses and the preference distance come back to float32 precision here;
        the dict form is bit-exact (scene seeds are split in two 16-bit halves and stay exact)."""
        state = torch.as_tensor(state) if not isinstance(state, torch.Tensor) else state
        if state.ndim == 1:
            state = state[None]
        sim = sum(int(v.shape[-1]) for v in self._init_raw_state["actors"].values())
        sim += sum(int(v.shape[-1]) for v in self._init_raw_state["articulations"].values())
        template = self._task_state()
        n_task = int(common.flatten_state_dict(template, use_torch=True).shape[-1])
        if state.shape[-1] not in (sim, sim + n_task):
            raise ValueError(f"flat env state has {state.shape[-1]} values; expected {sim} (simulation) or {sim + n_task} (with the task state)")
        super().set_state(state[:, :sim], env_idx)
        if state.shape[-1] == sim + n_task:
            flat, task, i = state[0, sim:].double().cpu().numpy(), {}, 0

            def fill(tmpl, out):
                nonlocal i
                for k, v in tmpl.items():
                    if isinstance(v, dict):
                        out[k] = fill(v, {})
                    else:
                        n = int(v.shape[-1])
                        out[k] = flat[i:i + n][None]
                        i += n
                return out

            self._restore_task_state(fill(template, task))

    # --- metrics ------------------------------------------------------------------------------
    def evaluate(self) -> dict:
        carried = self.carried_pose()
        target = Pose.from_sapien(self.objects[self.preference.target].pose)
        distance, dist_err, angle = (float(v[0]) for v in self.preference.errors(carried.p, carried.R, target))
        met = bool(self.preference.met(dist_err, angle, self.DISTANCE_TOLERANCE, self.ANGLE_TOLERANCE))
        goal_dist = carried.distance_to(self.goal_carried_pose)
        if not hasattr(self, "_pref_met_ever"):
            self._pref_met_ever = torch.zeros(1, dtype=torch.bool)
        self._pref_met_ever = self._pref_met_ever | bool(met)
        goal = goal_dist < self.GOAL_RADIUS
        f = lambda v: torch.tensor([float(v)], dtype=torch.float32)  # noqa: E731
        b = lambda v: torch.tensor([bool(v)])  # noqa: E731
        return {
            "distance_to_preference": f(distance),
            "distance_error": f(dist_err),
            "angle_error": f(angle),
            "preference_met": b(met),
            "preference_met_ever": self._pref_met_ever.clone(),
            "distance_to_goal": f(goal_dist),
            "goal_reached": b(goal),
            "success": b(goal) & self._pref_met_ever,
        }

    def _get_obs_extra(self, info: dict):
        obs = dict(
            tcp_pose=self.agent.tcp.pose.raw_pose,
            carried_pose=self.objects[self.carried_name].pose.raw_pose,
            goal_pos=torch.tensor(self.goal_carried_pose.p[None], dtype=torch.float32),
        )
        if self.obs_mode_struct.use_state:
            for name in self.catalogue.names():
                if name != self.carried_name:
                    obs[f"{name}_pose"] = self.objects[name].pose.raw_pose
        return obs

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return info["success"].float()
