"""AprilTag (tag36h11) markers as textured quads for SAPIEN / ManiSkill actors.

Conventions (shared with perception):

* ``size_m`` of a marker is the side of the **black square** of the tag - what a detector's four
  corners span. The quad that is rendered is larger by a white quiet zone of one tag cell on every
  side (``quad_side``), because detectors need contrast around the black border.
* Marker frame: origin at the tag centre, **z = outward face normal**, x along the tag image's
  right, y along the tag image's up. Corner order of ``tag_corners_in_marker_frame`` is OpenCV's
  detection order: top-left, top-right, bottom-right, bottom-left (as seen in the image).

A textured primitive box maps a distorted fragment of its texture onto each face, so a marker is
its own two-triangle mesh with explicit UVs, attached to the actor builder as a procedural render
shape (``ActorBuilder._procedural_shapes``, ManiSkill's hook for generated meshes).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from opa_tasks.poses import Pose


TAG_FAMILY = "tag36h11"
TAG_CELLS = 8  # 6x6 data cells + a 1-cell black border on each side
BORDER_CELLS = 1  # white quiet zone around the black square, in cells
NUM_TAGS = 587  # ids available in tag36h11
SURFACE_OFFSET_M = 0.0005  # lift the quad off its face so it does not z-fight with the body


def quad_side(size_m: float) -> float:
    """Side (m) of the rendered quad, white border included, for a tag whose black square is `size_m`."""
    return size_m * (TAG_CELLS + 2 * BORDER_CELLS) / TAG_CELLS


def tag_corners_in_marker_frame(size_m: float) -> np.ndarray:
    """(4,3) corners of the black square in the marker frame, OpenCV order TL, TR, BR, BL."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@lru_cache(maxsize=None)
def tag_image(tag_id: int, px_per_cell: int = 12) -> np.ndarray:
    """Grey (N,N) uint8 image of tag `tag_id` with a white border of `BORDER_CELLS` cells."""
    import cv2

    if not (isinstance(tag_id, (int, np.integer)) and 0 <= int(tag_id) < NUM_TAGS):
        raise ValueError(f"marker tag_id must be an int in [0, {NUM_TAGS - 1}] ({TAG_FAMILY}), got {tag_id!r}")
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    inner = cv2.aruco.generateImageMarker(dictionary, int(tag_id), TAG_CELLS * px_per_cell)
    b = BORDER_CELLS * px_per_cell
    img = np.pad(inner, b, constant_values=255)
    img.setflags(write=False)
    return img


def quad_mesh(side: float):
    """Vertices (4,3), triangles (2,3), normals (4,3), uvs (4,2) of a square in the z=0 plane facing +z.

    UV (0,0) is the top-left texel of the image (Vulkan convention), so the image's up is +y and its
    right is +x when looking at the face from +z (not mirrored; checked by tests/test_tasks_catalogue.py
    and, in a real render, by tests/test_tasks_conformance.py).
    """
    h = side / 2.0
    vertices = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float32)
    uvs = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=np.float32)
    # counter-clockwise seen from +z -> front face points along +z
    triangles = np.array([[0, 3, 2], [0, 2, 1]], dtype=np.uint32)
    normals = np.tile(np.array([0.0, 0.0, 1.0], dtype=np.float32), (4, 1))
    return vertices, triangles, normals, uvs


def marker_material(tag_id: int):
    """A matte SAPIEN material whose base colour is the tag image."""
    import sapien

    grey = tag_image(int(tag_id))
    rgba = np.empty(grey.shape + (4,), dtype=np.uint8)
    rgba[..., :3] = grey[..., None]
    rgba[..., 3] = 255
    mat = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=0.9, metallic=0.0, specular=0.1)
    # nearest filtering keeps the cell edges crisp; no mipmaps (a tag is small on screen anyway)
    mat.base_color_texture = sapien.render.RenderTexture2D(rgba, "R8G8B8A8Unorm", 1, "nearest", "edge", True)
    return mat


def marker_render_shape(tag_id: int, size_m: float, pose_in_object: Pose):
    """A SAPIEN render shape of one marker, posed in its object's frame (lifted slightly off the surface).
    Takes the catalogue's MarkerSpec fields, not the spec: the catalogue imports this module."""
    import sapien

    v, t, n, uv = quad_mesh(quad_side(size_m))
    shape = sapien.render.RenderShapeTriangleMesh(v, t, n, uv, marker_material(tag_id))
    lifted = pose_in_object * Pose(np.array([0.0, 0.0, SURFACE_OFFSET_M]), np.array([1.0, 0.0, 0.0, 0.0]))
    shape.local_pose = lifted.to_sapien()
    shape.name = f"marker_{tag_id}"
    return shape


def add_markers(builder, markers) -> None:
    """Attach every MarkerSpec in `markers` to a ManiSkill ActorBuilder (before `build*`).

    Uses ManiSkill's procedural-shape hook; one shape per built entity, so this is for num_envs=1
    (the task suite's CPU simulation).
    """
    for spec in markers:
        builder._procedural_shapes.append(marker_render_shape(spec.tag_id, spec.size_m, spec.pose_in_object))
