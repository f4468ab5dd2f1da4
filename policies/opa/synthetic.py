"""Synthetic experts (paper sec. V-A), in normalised units: elastic-band paths and the rotation expert.

Position expert: an elastic band from start to goal. Bubbles are pulled toward their neighbours
(contraction); a *repel* object pushes a bubble out while it is inside the object's reach
(distance < s_i + s_r, i.e. size-relative distance < 1); an *attract* object pulls it toward the
object's centre while inside that reach; a *strong attract* and a *far attract* object pull from
LONG_REACH reaches away (to a near and a far shell), so paths that pass well outside an object's
reach are drawn in too: "go past that object at this distance" wherever the object stands. The relaxed band is smoothed and resampled at the policy
step; labels are the unit directions between consecutive points.

Rotation expert: the desired orientation at a point x is the chordal interpolation of start and
goal orientation by progress lambda = d(x, start) / (d(x, start) + d(x, goal)); a *care* object
blends in its orientation times the fixed training offset with weight 1 while its size-relative
distance is <= CARE_FULL and 0 beyond CARE_ZERO (smoothstep between), so the expert turns to the
object's frame when near it and returns afterwards; a *far care* object (and a blend of the two) the
same from farther out (FAR_CARE_FULL, FAR_CARE_ZERO). An *ignore* object has no influence.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from policies.units import DEFAULT_AGENT_RADIUS

RADIUS_RANGE = (0.5, 1.5)  # held-out eval and calibration scenes (5-15 cm)
START_GOAL_DISTANCE_RANGE = (4.0, 8.0)
# Pre-training covers the tasks' catalogue: radii of influence 3 cm .. 0.5 m (inspector 0.45 m,
# scanner / tables 0.3 m, printer 0.25 m), drawn log-uniformly so small objects are not crowded out;
# start-goal distances up to 1 m (the paper-scale new scenes move start and goal).
TRAIN_RADIUS_RANGE = (0.3, 5.0)
TRAIN_START_GOAL_DISTANCE_RANGE = (4.0, 10.0)
# Long-range kinds pull from this many reaches away (attract and repel act inside 1): a task's
# preference object can stand 1.5-2 reaches off the straight carry (CanInspection's inspector).
LONG_REACH = 3.0
LONG_RANGE_KINDS = ("strong_attract", "far_attract")
# Pre-training's attracting objects pull (and push) a bubble to a shell (fraction of the reach), not
# into their centre: the objects of the tasks are solid bodies one passes *at a distance*, and the
# shells of attract (0.5) and strong attract (0.25) with repel (>= 1) give a continuum of passing
# distances for adaptation to interpolate (with centre-seeking attraction an adapted c_P that
# matches a correction ending at the preferred distance goes on into the object). The long-range
# shells (0.25 and 0.9 of the reach) bracket the tasks' preferred distances (0.25-1.0 reach), so an
# adapted c_P between them is a long-range pull to an intermediate shell.
ATTRACT_SHELL = {"attract": 0.5, "strong_attract": 0.25, "far_attract": 0.9}
BAND_KINDS = ("attract", "repel") + LONG_RANGE_KINDS  # the kinds that shape a band ('none' does not)
DEFAULT_STEP = 0.2  # policy step (units) the expert paths are resampled at (2 cm)
CARE_FULL = 1.1
CARE_ZERO = 1.4
# A *far care* object turns the agent from farther away (full weight to 2.0 reaches, none beyond 2.5);
# pre-training blends care and far care (`care_mix` m: the reach interpolated), so a c_R between the
# two learned types means a turn that starts m of the way farther out and still ends once the object
# is passed. The tasks' corrections begin 1.0-1.6 reaches from their object (CanInspection, ScanItem):
# with care alone, fitting them asked for a c_R past care, where the network turns everywhere.
FAR_CARE_FULL = 2.0
FAR_CARE_ZERO = 2.5
MAX_START_GOAL_ANGLE_DEG = 120.0
# The one care offset of the training data (right-multiplied): 2-D -90 deg (paper Fig. 3),
# 3-D a fixed non-axis rotation of 120 deg.
TRUE_CARE_OFFSET_2D = -np.pi / 2
TRUE_CARE_OFFSET_3D_ROTVEC = (2.0 * np.pi / 3.0) * np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)


@dataclass(frozen=True)
class BandObject:
    """A sphere of influence in a synthetic scene: kind 'attract', 'strong_attract', 'far_attract',
    'repel' or 'none' (no pull/push). shell: an attracting object's shell (fraction of its reach) in
    place of its kind's ATTRACT_SHELL (pre-training's continuum of long-range shells)."""

    p: np.ndarray
    radius: float
    kind: str
    shell: Optional[float] = None

    def shell_fraction(self) -> float:
        return ATTRACT_SHELL[self.kind] if self.shell is None else float(self.shell)


def random_unit(rng: np.random.Generator, dim: int) -> np.ndarray:
    v = rng.normal(size=dim)
    return v / np.linalg.norm(v)


def sample_start_goal(rng: np.random.Generator, dim: int,
                      distance_range: Tuple[float, float] = START_GOAL_DISTANCE_RANGE) -> Tuple[np.ndarray, np.ndarray]:
    start = rng.uniform(-2.0, 2.0, size=dim)
    goal = start + rng.uniform(*distance_range) * random_unit(rng, dim)
    return start, goal


def sample_object_near_path(rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                            agent_radius: float = DEFAULT_AGENT_RADIUS, max_lateral: float = 0.8,
                            along: Tuple[float, float] = (0.3, 0.7), min_lateral: float = 0.05,
                            radius_range: Tuple[float, float] = RADIUS_RANGE, log_radius: bool = False,
                            ends_clear: bool = False, tries: int = 20) -> Tuple[np.ndarray, float]:
    """An object between start and goal, `min_lateral`..`max_lateral` reaches off the straight line.

    along: range of the object's position along start->goal, as a fraction; min_lateral/max_lateral:
    range of its distance from the straight line, as a fraction of its reach (> 1: the line passes
    outside the reach, near the edge of its influence). radius_range: uniform, or log-uniform with
    `log_radius`. ends_clear: start and goal lie outside the reach (a large object is redrawn, up
    to `tries` times, with a shrinking upper radius) - a band cannot leave a reach that holds its end."""
    axis = goal - start
    u = axis / np.linalg.norm(axis)
    lo, hi = radius_range
    for _ in range(tries):
        radius = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if log_radius else float(rng.uniform(lo, hi))
        lat = random_unit(rng, len(start))
        lat = lat - (lat @ u) * u
        lat /= np.linalg.norm(lat) + 1e-12
        reach = radius + agent_radius
        p = start + rng.uniform(*along) * axis + lat * rng.uniform(min_lateral, max_lateral) * reach
        if not ends_clear or min(np.linalg.norm(p - start), np.linalg.norm(p - goal)) > 1.05 * reach:
            break
        hi = max(lo, 0.8 * hi)
    return p, radius


def reaches_apart(a: Tuple[np.ndarray, float], b: Tuple[np.ndarray, float], agent_radius: float = DEFAULT_AGENT_RADIUS) -> bool:
    """Whether two objects' reaches, (position, radius) each, do not overlap."""
    return bool(np.linalg.norm(a[0] - b[0]) > a[1] + b[1] + 2 * agent_radius)


def sample_two_objects(rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                       agent_radius: float = DEFAULT_AGENT_RADIUS, tries: int = 20, **object_kw) -> List[Tuple[np.ndarray, float]]:
    """Two objects in the first and second half of the path (random order) whose reaches do not
    overlap (`object_kw` go to `sample_object_near_path`; large radii shrink until they fit)."""
    kw = dict(object_kw)
    first = rng.random() < 0.5  # whether the first returned object comes first along the path
    for _ in range(tries):
        a = sample_object_near_path(rng, start, goal, agent_radius, along=(0.2, 0.45), **kw)
        b = sample_object_near_path(rng, start, goal, agent_radius, along=(0.55, 0.8), **kw)
        if reaches_apart(a, b, agent_radius):
            break
        lo, hi = kw.get("radius_range", RADIUS_RANGE)
        kw["radius_range"] = (lo, max(lo, 0.85 * hi))
    return [a, b] if first else [b, a]


def elastic_band(start: np.ndarray, goal: np.ndarray, objects: Sequence[BandObject], step: float = DEFAULT_STEP,
                 agent_radius: float = DEFAULT_AGENT_RADIUS, n_bubbles: int = 24, iters: int = 500,
                 attract_gain: float = 0.3, shells: bool = False) -> np.ndarray:
    """Relaxed, smoothed band resampled every `step` from start to goal (both included): (T, d).

    kinds 'strong_attract' / 'far_attract' pull like 'attract' but from LONG_REACH reaches away. shells: attracting
    objects spring bubbles to ATTRACT_SHELL of their reach (pre-training); else pull to their centre."""
    x = np.linspace(start, goal, n_bubbles)
    active = [o for o in objects if o.kind in BAND_KINDS]
    for _ in range(iters):
        inner = x[1:-1]
        force = 0.5 * (0.5 * (x[:-2] + x[2:]) - inner)
        for o in active:
            rel = inner - o.p
            d = np.linalg.norm(rel, axis=1, keepdims=True) + 1e-9
            reach = o.radius + agent_radius
            inside = d < reach * (LONG_REACH if o.kind in LONG_RANGE_KINDS else 1.0)
            if o.kind == "repel":
                force = force + inside * (reach - d) * rel / d
            else:
                shell = o.shell_fraction() * reach if shells else 0.0
                force = force - inside * attract_gain * (d - shell) * rel / d  # a spring to the shell
        x[1:-1] = inner + force
        for o in active:
            if o.kind == "repel":  # hard constraint: no bubble inside a repel object's reach
                rel = x[1:-1] - o.p
                d = np.linalg.norm(rel, axis=1, keepdims=True) + 1e-9
                reach = o.radius + agent_radius
                x[1:-1] = np.where(d < reach, o.p + rel / d * reach, x[1:-1])
    path = resample(smooth(x), step / 4)
    for o in active:  # smoothing may cut a corner back into a repel reach: push those points out again
        if o.kind == "repel":
            rel = path[1:-1] - o.p
            d = np.linalg.norm(rel, axis=1, keepdims=True) + 1e-9
            reach = o.radius + agent_radius
            path[1:-1] = np.where(d < reach, o.p + rel / d * reach, path[1:-1])
    return resample(path, step)


CORRECTIVE_SIGMA = 0.3  # units: spread of the displaced states
CORRECTIVE_LOOKAHEAD = 3  # steps: the path point a displaced state is steered to


def corrective_samples(rng: np.random.Generator, path: np.ndarray, objects: Sequence[BandObject],
                       agent_radius: float = DEFAULT_AGENT_RADIUS) -> Tuple[np.ndarray, np.ndarray]:
    """One displaced copy of every path state (Gaussian, CORRECTIVE_SIGMA) with a label that steers
    back to the path CORRECTIVE_LOOKAHEAD steps ahead; inside a repel object's reach the label also
    points out of it (the band never goes there, so the expert's answer is "leave")."""
    T = len(path) - 1
    x = path[:-1] + rng.normal(scale=CORRECTIVE_SIGMA, size=path[:-1].shape)
    ahead = path[np.minimum(np.arange(T) + CORRECTIVE_LOOKAHEAD, T)]
    lab = ahead - x
    lab /= np.linalg.norm(lab, axis=1, keepdims=True) + 1e-9
    for o in objects:
        if o.kind != "repel":
            continue
        rel = x - o.p
        d = np.linalg.norm(rel, axis=1, keepdims=True) + 1e-9
        inside = d < o.radius + agent_radius
        lab = np.where(inside, lab + rel / d, lab)
    lab /= np.linalg.norm(lab, axis=1, keepdims=True) + 1e-9
    return x, lab


def smooth(path: np.ndarray, passes: int = 3) -> np.ndarray:
    """Endpoint-preserving [1, 2, 1] / 4 smoothing."""
    p = path.copy()
    for _ in range(passes):
        p[1:-1] = 0.25 * p[:-2] + 0.5 * p[1:-1] + 0.25 * p[2:]
    return p


def resample(path: np.ndarray, step: float) -> np.ndarray:
    """Points every `step` of arc length along `path`, ending exactly at its last point."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, int(np.floor(s[-1] / step)))
    q = np.concatenate([np.arange(n + 1) * step, [s[-1]]]) if s[-1] - n * step > 1e-6 else np.arange(n + 1) * step
    return np.stack([np.interp(q, s, path[:, k]) for k in range(path.shape[1])], axis=1)


# --- rotation expert ---------------------------------------------------------------------------
def care_weight(srd: np.ndarray, care_mix: float = 0.0) -> np.ndarray:
    """Care weight at size-relative distances `srd`: 1 up to the full reach, 0 beyond the zero reach
    (smoothstep between); care_mix m interpolates both reaches from care's (0) to far care's (1)."""
    full = CARE_FULL + care_mix * (FAR_CARE_FULL - CARE_FULL)
    zero = CARE_ZERO + care_mix * (FAR_CARE_ZERO - CARE_ZERO)
    t = np.clip((zero - srd) / (zero - full), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def encode_orientation(rot, dim: int) -> np.ndarray:
    """2-D: angle -> [cos, sin]; 3-D: scipy Rotation -> first two matrix columns (6,)."""
    if dim == 2:
        return np.array([np.cos(rot), np.sin(rot)])
    R = rot.as_matrix()
    return np.concatenate([R[:, 0], R[:, 1]])


def normalise_encoding(w: np.ndarray) -> np.ndarray:
    """Aggregator normalisation on numpy encodings (same as the network's)."""
    if w.shape[-1] == 2:
        return w / (np.linalg.norm(w, axis=-1, keepdims=True) + 1e-12)
    x = w[..., :3] / (np.linalg.norm(w[..., :3], axis=-1, keepdims=True) + 1e-12)
    y = w[..., 3:] - (x * w[..., 3:]).sum(-1, keepdims=True) * x
    y = y / (np.linalg.norm(y, axis=-1, keepdims=True) + 1e-12)
    return np.concatenate([x, y], axis=-1)


def rotation_expert(points: np.ndarray, start: np.ndarray, goal: np.ndarray, enc_start: np.ndarray,
                    enc_goal: np.ndarray, obj_p: Optional[np.ndarray], obj_radius: float, enc_obj_target: Optional[np.ndarray],
                    agent_radius: float = DEFAULT_AGENT_RADIUS, care_mix: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Desired orientation encodings (T, rot_dim) at `points` and the care weight (T,) of the object.

    enc_obj_target: encoding of the object's orientation times the offset (None: ignore object);
    care_mix: 0 care, 1 far care, between a blend (`care_weight`)."""
    ds = np.linalg.norm(points - start, axis=1)
    dg = np.linalg.norm(points - goal, axis=1)
    lam = (ds / (ds + dg + 1e-12))[:, None]
    base = (1 - lam) * enc_start + lam * enc_goal
    if enc_obj_target is None:
        return normalise_encoding(base), np.zeros(len(points))
    srd = np.linalg.norm(points - obj_p, axis=1) / (obj_radius + agent_radius)
    w = care_weight(srd, care_mix)
    label = normalise_encoding((1 - w)[:, None] * normalise_encoding(base) + w[:, None] * enc_obj_target)
    return label, w


def true_care_offset(dim: int):
    """The training data's care offset: an angle (2-D) or a scipy Rotation (3-D)."""
    return TRUE_CARE_OFFSET_2D if dim == 2 else Rotation.from_rotvec(TRUE_CARE_OFFSET_3D_ROTVEC)


def random_orientation(rng: np.random.Generator, dim: int):
    if dim == 2:
        return rng.uniform(-np.pi, np.pi)
    return Rotation.random(random_state=int(rng.integers(2**31 - 1)))


def perturb_orientation(rng: np.random.Generator, base, dim: int, max_deg: float = MAX_START_GOAL_ANGLE_DEG):
    """`base` rotated by a random angle <= max_deg (goal orientations stay within reach of the start)."""
    ang = np.deg2rad(rng.uniform(0.0, max_deg))
    if dim == 2:
        return base + ang * rng.choice([-1.0, 1.0])
    return base * Rotation.from_rotvec(ang * random_unit(rng, 3))


def apply_offset(rot, offset, dim: int):
    """Object orientation times offset (right-multiplied)."""
    return rot + offset if dim == 2 else rot * offset
