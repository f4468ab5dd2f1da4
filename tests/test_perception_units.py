"""Perception building blocks without a simulator: symmetry-aware errors, ADD/ADD-S, tracker, detectors, CLI parsing."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from opa_tasks.markers import tag_corners_in_marker_frame
from opa_tasks.poses import Pose
from perception.eval_env import CameraOverride
from perception.marker_detection import detect_markers
from perception.marker_pose import solve_tag_pnp
from perception.metrics import add, add_s, box_symmetries, rotation_error_deg
from perception.tracker import Measurement, Tracker


def _rot(axis: str, deg: float, p=(0.0, 0.0, 0.0)) -> Pose:
    return Pose.from_rotation(Rotation.from_euler(axis, deg, degrees=True), p)


def test_cylinder_turn_about_its_axis_is_no_error_but_tilt_is():
    gt = Pose.identity()
    assert rotation_error_deg(_rot("z", 77), gt, "cylinder_z") == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(_rot("x", 10), gt, "cylinder_z") == pytest.approx(10.0)
    assert rotation_error_deg(_rot("z", 77), gt, "none") == pytest.approx(77.0)


def test_box_half_turns_are_equivalent_and_quarter_turns_only_for_square_sides():
    gt, size = Pose.identity(), (0.3, 0.2, 0.1)
    assert len(box_symmetries(size)) == 4
    assert rotation_error_deg(_rot("y", 180), gt, "box", size) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(_rot("z", 90), gt, "box", size) == pytest.approx(90.0)
    assert rotation_error_deg(_rot("z", 90), gt, "box", (0.2, 0.2, 0.1)) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="symmetry"):
        rotation_error_deg(gt, gt, "sphere")


def test_add_s_forgives_symmetric_turns_that_add_counts():
    rng = np.random.default_rng(0)
    th = rng.uniform(0, 2 * np.pi, 2000)
    pts = np.stack([0.05 * np.cos(th), 0.05 * np.sin(th), rng.uniform(-0.05, 0.05, 2000)], axis=1)
    turned = _rot("z", 90)
    assert add(turned, Pose.identity(), pts) > 0.05
    assert add_s(turned, Pose.identity(), pts) < 0.003


def test_tracker_decays_reports_stale_and_missing():
    tr = Tracker(decay=0.5, stale_below=0.3)
    tr.update({"a": Measurement(Pose.identity(), 1.0, ("cam",))})
    assert tr.is_fresh("a") and tr.missing(["a", "b"]) == ("b",)
    tr.update({})
    assert not tr.is_fresh("a") and tr.confidence("a") == pytest.approx(0.5) and not tr.is_stale("a")
    tr.update({})
    assert tr.is_stale("a") and tr.age("a") == 2
    with pytest.raises(ValueError, match="decay"):
        Tracker(decay=0.0)


def test_detectors_agree_on_id_and_corner_order():
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = np.full((300, 400, 3), 255, np.uint8)
    img[100:180, 150:230] = cv2.aruco.generateImageMarker(dictionary, 7, 80)[..., None]
    a = detect_markers(img, "aruco")
    assert [d.tag_id for d in a] == [7]
    # TL, TR, BR, BL of the printed tag (pixel centres at integers; the square spans 99.5 .. 179.5)
    np.testing.assert_allclose(a[0].corners, [[149.5, 99.5], [229.5, 99.5], [229.5, 179.5], [149.5, 179.5]], atol=0.8)
    pytest.importorskip("pupil_apriltags")
    b = detect_markers(img, "apriltag")
    assert [d.tag_id for d in b] == [7]
    np.testing.assert_allclose(b[0].corners, a[0].corners, atol=0.8)


def test_detection_rejects_bad_images_and_finds_nothing_in_blank_ones():
    assert detect_markers(np.zeros((48, 64, 3), np.uint8)) == []
    with pytest.raises(ValueError, match="uint8"):
        detect_markers(np.zeros((48, 64, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        detect_markers(np.zeros((48, 64, 5), np.uint8))
    with pytest.raises(ValueError, match="backend"):
        detect_markers(np.zeros((48, 64, 3), np.uint8), backend="qr")


def test_pnp_recovers_a_projected_tag_and_checks_intrinsics():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    T = _rot("x", 20, (0.02, -0.01, 0.5)).matrix()
    pc = tag_corners_in_marker_frame(0.05) @ T[:3, :3].T + T[:3, 3]
    uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
    r = solve_tag_pnp(uv, 0.05, K)
    cands = [r.T] + ([r.T_alt] if r.T_alt is not None else [])
    assert min(np.linalg.norm(c[:3, 3] - T[:3, 3]) for c in cands) < 1e-6
    with pytest.raises(ValueError, match="intrinsics"):
        solve_tag_pnp(uv, 0.05, K[:2])


def test_camera_override_parsing():
    c = CameraOverride.parse("cam_left=0.1,0.2,0.3,0,0,0")
    assert c.name == "cam_left" and c.eye == (0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="NAME=ex,ey,ez,tx,ty,tz"):
        CameraOverride.parse("cam_left=1,2,3")


def test_bad_task_and_camera_size_are_clear_errors():
    from perception.eval_env import make_env, sensor_overrides

    with pytest.raises(ValueError, match="--task: unknown task 'OPA-Nope-v1'.*OPA-CanInspection-v1"):
        make_env("OPA-Nope-v1")
    with pytest.raises(ValueError, match=r"--width.*\[1, 8192\].*got 0"):
        sensor_overrides(0, None, ())
    with pytest.raises(ValueError, match=r"--height.*got -10"):
        sensor_overrides(None, -10, ())
    assert sensor_overrides(320, 240, ()) == {"width": 320, "height": 240}


def test_scene_graph_without_drops_only_the_named_nodes_and_keeps_the_rest():
    from opa_tasks import task_class
    from perception.scene_graph import graph_from_poses

    cat = task_class("OPA-CupLowTable-v1").CATALOGUE
    poses = {n: Pose([0.1 * i, 0.0, 0.0], [1, 0, 0, 0]) for i, n in enumerate(("cup", "start_table", "middle_table"))}
    g = graph_from_poses(cat, poses, "ground_truth", step=3)
    assert g.missing == ("end_table",)
    h = g.without("cup")
    assert h.names() == ("start_table", "middle_table")
    assert (h.source, h.step, h.missing, h.stale, h.warnings) == (g.source, g.step, g.missing, g.stale, g.warnings)
    assert g.names() == ("cup", "start_table", "middle_table")  # a new graph: the original is untouched
    assert g.without("cup", "middle_table", "not_there").names() == ("start_table",)
