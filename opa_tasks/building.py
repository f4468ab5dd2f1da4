"""Build ManiSkill actors from catalogue entries and plain primitives (no asset files)."""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import sapien

from opa_tasks.catalogue import ObjectSpec, ShapePart
from opa_tasks.markers import add_markers
from opa_tasks.poses import Pose

# a cylinder primitive in SAPIEN has its axis along x; catalogue cylinders stand along z
_X_TO_Z = Pose(np.zeros(3), np.array([np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0]))


def _material(color: Sequence[float]):
    return sapien.render.RenderMaterial(base_color=[*color[:3], color[3] if len(color) > 3 else 1.0], roughness=0.7, metallic=0.0)


def add_part(builder, part: ShapePart, collision: bool = True) -> None:
    """Visual (and optionally collision) shape of one primitive part, posed in the actor frame."""
    x, y, z = part.size
    mat = _material(part.color)
    if part.shape == "box":
        pose = part.pose.to_sapien()
        builder.add_box_visual(pose=pose, half_size=[x / 2, y / 2, z / 2], material=mat)
        if collision:
            builder.add_box_collision(pose=pose, half_size=[x / 2, y / 2, z / 2])
    elif part.shape == "cylinder":
        pose = (part.pose * _X_TO_Z).to_sapien()
        builder.add_cylinder_visual(pose=pose, radius=x / 2, half_length=z / 2, material=mat)
        if collision:
            builder.add_cylinder_collision(pose=pose, radius=x / 2, half_length=z / 2)
    else:
        pose = part.pose.to_sapien()
        builder.add_sphere_visual(pose=pose, radius=x / 2, material=mat)
        if collision:
            builder.add_sphere_collision(pose=pose, radius=x / 2)


def build_object(scene, spec: ObjectSpec, initial_pose: Pose, body_type: str):
    """A ManiSkill Actor for catalogue entry `spec`: every part plus its tag36h11 marker quads."""
    builder = scene.create_actor_builder()
    for part in spec.all_parts():
        add_part(builder, part)
    add_markers(builder, spec.markers)
    builder.set_initial_pose(initial_pose.to_sapien())
    if body_type == "dynamic":
        return builder.build_dynamic(name=spec.name)
    if body_type == "kinematic":
        return builder.build_kinematic(name=spec.name)
    return builder.build_static(name=spec.name)


def build_scenery(scene, name: str, parts: Sequence[ShapePart], pose: Pose = None, collision: bool = True):
    """Static decoration that is not a catalogue object (tables, floor, walls)."""
    builder = scene.create_actor_builder()
    for part in parts:
        add_part(builder, part, collision=collision)
    builder.set_initial_pose((pose or Pose.identity()).to_sapien())
    return builder.build_static(name=name)


def table_parts(top_size: Tuple[float, float], height: float, color=(0.55, 0.42, 0.3, 1.0), leg=0.05) -> Tuple[ShapePart, ...]:
    """A table whose top surface is at z=0 of its frame and whose feet stand at z=-height."""
    lx, ly = top_size
    top_t = 0.04
    parts = [ShapePart("box", (lx, ly, top_t), Pose([0, 0, -top_t / 2], [1, 0, 0, 0]), color)]
    leg_h = height - top_t
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = [sx * (lx / 2 - leg), sy * (ly / 2 - leg), -top_t - leg_h / 2]
            parts.append(ShapePart("box", (leg, leg, leg_h), Pose(p, [1, 0, 0, 0]), (0.3, 0.3, 0.32, 1.0)))
    return tuple(parts)


def floor_parts(z: float, size: float = 6.0, color=(0.42, 0.43, 0.45, 1.0)) -> Tuple[ShapePart, ...]:
    """A thick floor slab whose upper surface is at height `z`, with painted safety lines."""
    slab = ShapePart("box", (size, size, 0.1), Pose([0, 0, z - 0.05], [1, 0, 0, 0]), color)
    # yellow-black safety markings around the robot cell
    stripe = (0.95, 0.8, 0.1, 1.0)
    lines = (
        ShapePart("box", (0.06, 2.6, 0.004), Pose([1.1, 0, z + 0.002], [1, 0, 0, 0]), stripe),
        ShapePart("box", (0.06, 2.6, 0.004), Pose([-1.3, 0, z + 0.002], [1, 0, 0, 0]), stripe),
        ShapePart("box", (2.4, 0.06, 0.004), Pose([-0.1, 1.3, z + 0.002], [1, 0, 0, 0]), stripe),
        ShapePart("box", (2.4, 0.06, 0.004), Pose([-0.1, -1.3, z + 0.002], [1, 0, 0, 0]), stripe),
    )
    return (slab,) + lines


def wall_parts(floor_z: float, height: float = 3.0) -> Tuple[ShapePart, ...]:
    """Factory hall walls (no collision needed) so cameras see a background instead of black."""
    wall, band = (0.78, 0.79, 0.8, 1.0), (0.25, 0.45, 0.65, 1.0)
    zc = floor_z + height / 2
    return (
        ShapePart("box", (0.1, 6.0, height), Pose([2.5, 0, zc], [1, 0, 0, 0]), wall),
        ShapePart("box", (0.1, 6.0, height), Pose([-2.5, 0, zc], [1, 0, 0, 0]), wall),
        ShapePart("box", (6.0, 0.1, height), Pose([0, 2.5, zc], [1, 0, 0, 0]), wall),
        ShapePart("box", (6.0, 0.1, height), Pose([0, -2.5, zc], [1, 0, 0, 0]), wall),
        ShapePart("box", (0.02, 6.0, 0.3), Pose([2.44, 0, floor_z + 1.0], [1, 0, 0, 0]), band),
        ShapePart("box", (6.0, 0.02, 0.3), Pose([0, 2.44, floor_z + 1.0], [1, 0, 0, 0]), band),
        ShapePart("box", (6.0, 0.02, 0.3), Pose([0, -2.44, floor_z + 1.0], [1, 0, 0, 0]), band),
    )
