"""The single source of truth for a task's objects: geometry, role, radius of influence, markers.

Perception (marker -> object pose, ICP model points), policies (radius of influence, object ids)
and metrics (symmetry-aware pose errors) all read the same `TaskCatalogue`. Object geometry lives
here in the object's own frame; where an object stands in a scene is the env's business
(`env.unwrapped.ground_truth_poses()`).

Frames and units: metres; an object frame has its origin at the centre of its main body, z up for
objects that stand upright. Sizes are full extents (x, y, z); a cylinder's axis is its z and its
diameter is size[0] (== size[1]). A `MarkerSpec.pose_in_object` is the marker frame (origin at the
tag centre, z = outward face normal, x/y = the tag image's right/up) in the object frame;
`size_m` is the side of the tag's black square (see `opa_tasks.markers`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np

from opa_tasks.poses import Pose

ROLES = ("carried", "preference", "distractor", "fixture")
SHAPES = ("box", "cylinder", "sphere")
SYMMETRIES = ("none", "cylinder_z", "box")


@dataclass(frozen=True)
class MarkerSpec:
    """One tag36h11 marker glued to an object."""

    tag_id: int
    size_m: float
    pose_in_object: Pose

    def __post_init__(self) -> None:
        if not (isinstance(self.tag_id, (int, np.integer)) and 0 <= int(self.tag_id) < 587):
            raise ValueError(f"MarkerSpec.tag_id must be an int in [0, 586] (tag36h11), got {self.tag_id!r}")
        if not (self.size_m > 0):
            raise ValueError(f"MarkerSpec.size_m must be > 0 (metres), got {self.size_m!r}")
        if not isinstance(self.pose_in_object, Pose):
            raise ValueError("MarkerSpec.pose_in_object must be an opa_tasks.poses.Pose")

    def corners_in_object(self) -> np.ndarray:
        """(4,3) black-square corners in the object frame, OpenCV order TL, TR, BR, BL."""
        from opa_tasks.markers import tag_corners_in_marker_frame

        return self.pose_in_object.transform_points(tag_corners_in_marker_frame(self.size_m))


@dataclass(frozen=True)
class ShapePart:
    """One primitive of an object: shape, full extents (x, y, z), pose in the object frame, RGBA."""

    shape: str
    size: Tuple[float, float, float]
    pose: Pose = field(default_factory=Pose.identity)
    color: Tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape {self.shape!r} is not one of {list(SHAPES)}")
        size = tuple(float(s) for s in self.size)
        if len(size) != 3 or min(size) <= 0:
            raise ValueError(f"shape size must be 3 positive extents (x, y, z) in metres, got {self.size!r}")
        object.__setattr__(self, "size", size)

    def area(self) -> float:
        x, y, z = self.size
        if self.shape == "box":
            return 2 * (x * y + y * z + x * z)
        if self.shape == "cylinder":
            r = x / 2
            return 2 * np.pi * r * z + 2 * np.pi * r * r
        return 4 * np.pi * (x / 2) ** 2

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` points uniformly on the part's surface, in the object frame."""
        x, y, z = self.size
        if self.shape == "box":
            faces = np.array([y * z, y * z, x * z, x * z, x * y, x * y])
            f = rng.choice(6, size=n, p=faces / faces.sum())
            pts = (rng.random((n, 3)) - 0.5) * np.array([x, y, z])
            axis = f // 2
            sign = np.where(f % 2 == 0, 0.5, -0.5)
            pts[np.arange(n), axis] = sign * np.array([x, y, z])[axis]
        elif self.shape == "cylinder":
            r = x / 2
            side, cap = 2 * np.pi * r * z, np.pi * r * r
            kind = rng.choice(3, size=n, p=np.array([side, cap, cap]) / (side + 2 * cap))
            th = rng.random(n) * 2 * np.pi
            rad = np.where(kind == 0, r, r * np.sqrt(rng.random(n)))
            h = np.where(kind == 0, (rng.random(n) - 0.5) * z, np.where(kind == 1, z / 2, -z / 2))
            pts = np.stack([rad * np.cos(th), rad * np.sin(th), h], axis=1)
        else:
            v = rng.normal(size=(n, 3))
            pts = v / np.linalg.norm(v, axis=1, keepdims=True) * (x / 2)
        return self.pose.transform_points(pts)


@dataclass(frozen=True)
class ObjectSpec:
    """One object of a task.

    role: "carried" (in the gripper), "preference" (candidate target of the hidden preference),
        "distractor" (irrelevant object the policy must learn to ignore), "fixture" (zones, stands).
    shape/size/color: the main body (see ShapePart); `parts` are further primitives (a head on a
        torso, a gantry over a scanner) in the object frame.
    radius: radius of influence (m) used by the graph policy.
    symmetry: "none", "cylinder_z" (any rotation about z is equivalent) or "box" (180 deg flips
        about x, y, z are equivalent), for symmetry-aware pose errors. It describes the shape only:
        markers break the symmetry for detection.
    static: built as a static body (fixtures and people); otherwise dynamic (distractors) or
        kinematic (the carried object).
    """

    name: str
    role: str
    shape: str
    size: Tuple[float, float, float]
    radius: float
    markers: Tuple[MarkerSpec, ...]
    symmetry: str = "none"
    color: Tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    parts: Tuple[ShapePart, ...] = ()
    static: bool = False
    mass: float = 0.3

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"object {self.name!r}: role {self.role!r} is not one of {list(ROLES)}")
        if self.symmetry not in SYMMETRIES:
            raise ValueError(f"object {self.name!r}: symmetry {self.symmetry!r} is not one of {list(SYMMETRIES)}")
        if not self.markers:
            raise ValueError(f"object {self.name!r}: needs at least one marker")
        if not (self.radius > 0):
            raise ValueError(f"object {self.name!r}: radius of influence must be > 0, got {self.radius!r}")
        object.__setattr__(self, "markers", tuple(self.markers))
        object.__setattr__(self, "parts", tuple(self.parts))
        ShapePart(self.shape, self.size)  # validates shape and size
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))

    @property
    def body(self) -> ShapePart:
        return ShapePart(self.shape, self.size, Pose.identity(), self.color)

    def all_parts(self) -> Tuple[ShapePart, ...]:
        return (self.body,) + self.parts

    @property
    def tag_ids(self) -> Tuple[int, ...]:
        return tuple(m.tag_id for m in self.markers)


@dataclass(frozen=True)
class TaskCatalogue:
    """All objects of one task, in a fixed order (the order is the object id)."""

    task_id: str
    objects: Tuple[ObjectSpec, ...]
    _cache: Dict[tuple, object] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        names = [o.name for o in self.objects]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"catalogue {self.task_id}: duplicate object names {dup}")
        tags = [t for o in self.objects for t in o.tag_ids]
        dup_t = sorted({t for t in tags if tags.count(t) > 1})
        if dup_t:
            raise ValueError(f"catalogue {self.task_id}: tag ids used twice {dup_t}")
        carried = [o.name for o in self.objects if o.role == "carried"]
        if len(carried) != 1:
            raise ValueError(f"catalogue {self.task_id}: needs exactly one 'carried' object, got {carried}")

    def names(self) -> Tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    def get(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise ValueError(f"unknown object {name!r} in task {self.task_id}; known objects: {list(self.names())}")

    def index(self, name: str) -> int:
        """Object id of `name` (its position in the catalogue)."""
        return self.names().index(self.get(name).name)

    def by_tag(self, tag_id: int) -> Optional[Tuple[ObjectSpec, MarkerSpec]]:
        """The object and marker carrying `tag_id`, or None for a tag that is not in this task."""
        for o in self.objects:
            for m in o.markers:
                if m.tag_id == int(tag_id):
                    return o, m
        return None

    def by_role(self, role: str) -> Tuple[ObjectSpec, ...]:
        if role not in ROLES:
            raise ValueError(f"role {role!r} is not one of {list(ROLES)}")
        return tuple(o for o in self.objects if o.role == role)

    @property
    def carried(self) -> ObjectSpec:
        return self.by_role("carried")[0]

    def tag_ids(self) -> Tuple[int, ...]:
        return tuple(t for o in self.objects for t in o.tag_ids)

    def model_points(self, name: str, n: int = 1000, seed: int = 0) -> np.ndarray:
        """(n,3) points sampled uniformly (by area) on the object's surface, in the object frame."""
        key = ("points", name, int(n), int(seed))
        if key not in self._cache:
            self._cache[key] = _model_points(self.get(name), int(n), int(seed))
        return self._cache[key]

    def diameter(self, name: str) -> float:
        """Largest distance (m) between two surface points of the object (for ADD-style thresholds)."""
        key = ("diameter", name)
        if key not in self._cache:
            pts = self.model_points(name, 1500, 12345)
            d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
            self._cache[key] = float(np.sqrt(d2.max()))
        return self._cache[key]


def _model_points(obj: ObjectSpec, n: int, seed: int) -> np.ndarray:
    if n <= 0:
        raise ValueError(f"model_points: n must be > 0, got {n}")
    rng = np.random.default_rng(seed)
    parts = obj.all_parts()
    areas = np.array([p.area() for p in parts])
    counts = rng.multinomial(n, areas / areas.sum())
    pts = np.concatenate([p.sample_surface(int(c), rng) for p, c in zip(parts, counts) if c > 0])
    pts.setflags(write=False)
    return pts



_REGISTRY: Dict[str, TaskCatalogue] = {}


def register_catalogue(cat: TaskCatalogue) -> TaskCatalogue:
    """Called by each task module; lets code look a catalogue up by task id without building an env."""
    _REGISTRY[cat.task_id] = cat
    return cat


def catalogue_for(task_id: str) -> TaskCatalogue:
    """The catalogue of a registered task (imports `opa_tasks`, which registers every task)."""
    from opa_tasks.registration import load_task_module

    if task_id not in _REGISTRY:
        load_task_module(task_id)  # ValueError listing the known tasks
    return _REGISTRY[task_id]


def face_marker(tag_id: int, size_m: float, center, normal, up=(0.0, 0.0, 1.0)) -> MarkerSpec:
    """A marker centred at `center` (object frame) facing along `normal`, its image up as close to `up` as possible.

    Marker frame: z = normal, y = `up` made orthogonal to z, x = y cross z (the image's right).
    """
    z = np.asarray(normal, dtype=float)
    z = z / np.linalg.norm(z)
    u = np.asarray(up, dtype=float)
    y = u - z * (u @ z)
    if np.linalg.norm(y) < 1e-6:
        raise ValueError(f"face_marker: 'up' {tuple(up)} is parallel to 'normal' {tuple(normal)}")
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    return MarkerSpec(int(tag_id), float(size_m), Pose.from_rotation(np.stack([x, y, z], axis=1), center))


def max_tag_size(face_side_m: float) -> float:
    """Largest black-square size (m) whose quad (white border included) fits a face of side `face_side_m`."""
    from opa_tasks.markers import BORDER_CELLS, TAG_CELLS

    return face_side_m * TAG_CELLS / (TAG_CELLS + 2 * BORDER_CELLS)


def ring_markers(first_id: int, size_m: float, radius: float, z: float, n: int = 4) -> Tuple[MarkerSpec, ...]:
    """`n` upright markers around the object's z axis at distance `radius`; the first faces +x."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        normal = (float(np.cos(a)), float(np.sin(a)), 0.0)
        out.append(face_marker(first_id + i, size_m, (radius * normal[0], radius * normal[1], z), normal))
    return tuple(out)


def top_marker(tag_id: int, size_m: float, z: float, x: float = 0.0, y: float = 0.0) -> MarkerSpec:
    """A marker on an upward face at height `z`, image up along the object's +y."""
    return face_marker(tag_id, size_m, (x, y, z), (0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0))
