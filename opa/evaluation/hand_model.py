"""What the protocol's collision check takes the gripper to be (`opa eval adaptation --hand-model`).

* ``"hull"`` (the default since issue 11's twenty-second round): three spheres on the TCP's axis
  and, besides them, the collision hulls the simulator gives the hand and link 7 (the convex hulls
  of their meshes in ManiSkill's ``panda_v2.urdf``; both are rigid with the TCP), as points on their
  surface in the TCP frame, each a sphere of radius 0. So whatever the spheres call a collision,
  the hull does too: the two models differ only by the hand's ends and link 7.
* ``"spheres"``: the three spheres only (`opa_tasks.collision.HAND_SPHERES`, radii 3.5-5 cm), the
  protocol's hand before, which every result file that names no hand was scored with. They cover
  the hand's middle, not its ends: the Panda hand is 21 cm long across the fingers' travel.

Why the hull: `opa demo`'s scene 101 has the hand's end pressing the inspector's arm in the
simulator, where the spheres see nothing; on run seed 0 the spheres scored OPA's CanInspection
success at 1 s 1.00 where the hull gives 0.87, and Online*'s ScanItem 0.90 where it gives 0.77
(docs/policy.md, twenty-first round).
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from functools import lru_cache
from typing import Dict, Tuple

import numpy as np

from opa.evaluation.config import DEFAULT_HAND_MODEL, HAND_MODELS
from opa_tasks.catalogue import TaskCatalogue
from opa_tasks.collision import CollisionProbe
from opa_tasks.poses import Pose

TCP_LINK = "panda_hand_tcp"
HULL_LINKS = ("panda_hand", "panda_link7")  # rigid with the TCP: link 7 -> link 8 -> hand are fixed joints
SURFACE_POINTS = 300  # per link, on top of the hull's vertices: 1-2 cm apart on the hand


def _origin(joint: ET.Element) -> Pose:
    """A URDF joint's origin: child frame in the parent's (rpy: fixed-axis roll, pitch, yaw)."""
    from scipy.spatial.transform import Rotation

    o = joint.find("origin")
    xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
    rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
    return Pose.from_rotation(Rotation.from_euler("xyz", rpy), xyz)


def _fixed_chain(root: ET.Element, link: str, to: str) -> Pose:
    """Pose of `link` in the frame of `to`, through fixed joints only (`to` below `link`)."""
    children: Dict[str, list] = {}
    for j in root.findall("joint"):
        if j.get("type") == "fixed":
            children.setdefault(j.find("parent").get("link"), []).append(j)
    stack = [(link, Pose.identity())]
    while stack:
        at, pose = stack.pop()
        if at == to:
            return pose.inv()
        stack += [(j.find("child").get("link"), pose * _origin(j)) for j in children.get(at, [])]
    raise ValueError(f"panda_v2.urdf: no chain of fixed joints from {link} to {to}")


@lru_cache(maxsize=1)
def hull_points_tcp() -> Dict[str, np.ndarray]:
    """{link: (P, 3) points on its collision hull, in the TCP frame}: the hull's vertices plus
    `SURFACE_POINTS` area-weighted surface samples (a fixed RNG: the check is deterministic)."""
    import trimesh  # a dependency of mani-skill (its own mesh loading)

    from policies.planning.panda_model import panda_urdf_path

    urdf = panda_urdf_path()
    root = ET.parse(urdf).getroot()
    links = {l.get("name"): l for l in root.findall("link")}
    rng = np.random.default_rng(0)
    out = {}
    for name in HULL_LINKS:
        mesh_el = links[name].find("collision/geometry/mesh")
        path = os.path.join(os.path.dirname(urdf), mesh_el.get("filename"))
        hull = trimesh.load(path, force="mesh").convex_hull  # what PhysX collides with
        surface, _ = trimesh.sample.sample_surface(hull, SURFACE_POINTS, seed=int(rng.integers(2**31)))
        pts = np.concatenate([np.asarray(hull.vertices), np.asarray(surface)])
        out[name] = _fixed_chain(root, name, TCP_LINK).transform_points(pts)
    return out


def collision_probe(catalogue: TaskCatalogue, hand_model: str = DEFAULT_HAND_MODEL) -> CollisionProbe:
    """The protocol's probe for `catalogue` with the gripper as `hand_model` (`HAND_MODELS`)."""
    if hand_model not in HAND_MODELS:
        raise ValueError(f"--hand-model must be one of {list(HAND_MODELS)}, got {hand_model!r}")
    probe = CollisionProbe.for_task(catalogue)
    if hand_model == "spheres":
        return probe
    pts = np.concatenate(list(hull_points_tcp().values()))
    return CollisionProbe(probe.carried_points, np.concatenate([probe.hand_centres, pts]),
                          np.concatenate([probe.hand_radii, np.zeros(len(pts))]))


def hull_extent() -> Tuple[np.ndarray, np.ndarray]:
    """(min, max) corner of the hand's hull in the TCP frame (m), for the docs and the tests."""
    p = hull_points_tcp()["panda_hand"]
    return p.min(0), p.max(0)
