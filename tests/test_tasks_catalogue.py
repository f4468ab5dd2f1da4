"""Catalogue, marker textures and marker geometry (no simulator needed)."""
from __future__ import annotations

import numpy as np
import pytest

from opa_tasks.catalogue import MarkerSpec, catalogue_for, face_marker
from opa_tasks.markers import quad_mesh, quad_side, tag_image
from opa_tasks.poses import Pose
from opa_tasks.registration import TASKS
from perception.marker_detection import detect_markers


@pytest.mark.parametrize("tag_id", [0, 13, 95, 586])
def test_tag_texture_decodes_to_its_id_with_corners_in_order(tag_id):
    img = tag_image(tag_id)
    rgb = np.repeat(np.pad(img, 20, constant_values=255)[..., None], 3, axis=2)
    dets = detect_markers(rgb)
    assert [d.tag_id for d in dets] == [tag_id]
    c = dets[0].corners
    # OpenCV order TL, TR, BR, BL of the upright image: x grows TL->TR, y grows TR->BR
    assert c[1, 0] > c[0, 0] and c[2, 1] > c[1, 1] and c[3, 0] < c[2, 0]
    cell = img.shape[0] / 10  # 8 tag cells + 1 white cell each side
    assert c[0] == pytest.approx([20 + cell - 0.5, 20 + cell - 0.5], abs=1.0)


def test_tag_id_out_of_range():
    with pytest.raises(ValueError, match="586"):
        tag_image(587)


def test_quad_uvs_are_not_mirrored():
    v, t, n, uv = quad_mesh(1.0)
    # image top-left (uv 0,0) sits at marker (-x, +y); image right (u grows) along +x
    assert v[np.argmin(uv[:, 0] + uv[:, 1])][:2].tolist() == [-0.5, 0.5]
    assert v[np.argmax(uv[:, 0] - uv[:, 1])][:2].tolist() == [0.5, 0.5]
    for tri in t:  # counter-clockwise seen from +z: front faces along the normal
        a, b, c = v[tri]
        assert np.cross(b - a, c - a)[2] > 0
    assert np.allclose(n, [0, 0, 1])
    assert quad_side(0.08) == pytest.approx(0.1)


def test_face_marker_frame():
    m = face_marker(3, 0.05, (0.1, 0, 0), normal=(1, 0, 0))
    R = m.pose_in_object.R
    assert np.allclose(R[:, 2], [1, 0, 0]) and np.allclose(R[:, 1], [0, 0, 1]) and np.linalg.det(R) == pytest.approx(1)
    tl = m.corners_in_object()[0]
    assert tl[2] > 0 and tl[1] < 0  # top-left: up (+z) and to the left when facing the marker from +x (-y)
    with pytest.raises(ValueError, match="parallel"):
        face_marker(3, 0.05, (0, 0, 0), normal=(0, 0, 1), up=(0, 0, 1))
    with pytest.raises(ValueError, match="tag_id"):
        MarkerSpec(-1, 0.05, Pose.identity())


@pytest.fixture(scope="module", params=sorted(TASKS))
def catalogue(request):
    return catalogue_for(request.param)


def test_catalogue_lookups(catalogue):
    names = catalogue.names()
    assert len(set(names)) == len(names)
    assert catalogue.carried.role == "carried"
    assert any(o.role == "preference" for o in catalogue.objects)
    for i, o in enumerate(catalogue.objects):
        assert catalogue.index(o.name) == i
        for m in o.markers:
            obj, spec = catalogue.by_tag(m.tag_id)
            assert obj.name == o.name and spec is m
    assert catalogue.by_tag(586) is None
    with pytest.raises(ValueError, match=names[0]):
        catalogue.get("no_such_object")


def test_model_points_lie_on_the_surface(catalogue):
    for o in catalogue.objects:
        pts = catalogue.model_points(o.name, 400, seed=1)
        assert pts.shape == (400, 3)
        assert np.array_equal(pts, catalogue.model_points(o.name, 400, seed=1))
        body = o.body
        half = np.array(body.size) / 2
        if body.shape == "box" and not o.parts:
            # every point is on a face: one coordinate at +-half, the others inside
            on_face = np.isclose(np.abs(pts), half, atol=1e-9).any(axis=1)
            assert on_face.all() and (np.abs(pts) <= half + 1e-9).all()
        d = catalogue.diameter(o.name)
        assert 0 < d <= np.linalg.norm(np.ptp(pts, axis=0)) * 1.5 + 1e-9
        assert d >= np.max(np.linalg.norm(pts - pts.mean(0), axis=1))


def test_markers_lie_on_their_object(catalogue):
    """Each marker's centre is within 2 cm of a sampled surface point of its object (sample spacing is ~5-9 mm)."""
    for o in catalogue.objects:
        pts = catalogue.model_points(o.name, 20000, seed=0)
        for m in o.markers:
            gap = np.min(np.linalg.norm(pts - m.pose_in_object.p, axis=1))
            assert gap < 0.02, (o.name, m.tag_id, gap)


def test_tag_ids_unique_across_the_suite():
    ids = [t for task in TASKS for t in catalogue_for(task).tag_ids()]
    assert len(ids) == len(set(ids))


def test_unknown_task():
    with pytest.raises(ValueError, match="OPA-CanInspection-v1"):
        catalogue_for("OPA-Nope-v0")
