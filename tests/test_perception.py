"""Perception on real SAPIEN renders of the task scenes (each scene rendered once per module)."""
from __future__ import annotations

import copy
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from opa.bench.perception import _to_numpy
from perception.camera import camera_views
from perception.eval_env import make_env
from perception.marker_detection import detect_markers
from perception.metrics import rotation_error_deg, translation_error_mm
from perception.occlusion import occluding_postures, render_with_qpos
from perception.pipeline import (Perceiver, PerceptionConfig, PerceptionWarning, ground_truth_scene_graph,
                                 scene_graph_from_observation)
from perception.scoring import visible_tags
from perception.tracker import Tracker

TASK = "OPA-CanInspection-v1"
T_TOL_MM, R_TOL_DEG = 5.0, 3.0  # per object; the medians are checked tighter


def _visible(obs, cat, gt):
    names = set()
    for v in camera_views(obs):
        names |= set(visible_tags(v, cat, gt))
    return names


@pytest.fixture(scope="module")
def scene():
    env = make_env(TASK)
    try:
        raw, _ = env.reset(seed=0)  # the task's fixed training layout
        u = env.unwrapped
        cat, gt = u.catalogue, u.ground_truth_poses()
        obs = _to_numpy(raw)
        gt_graph = ground_truth_scene_graph(env)
        rest_q = u.agent.robot.get_qpos()[0].cpu().numpy().copy()
        # find an arm posture that hides, in one camera, an object that camera shows at rest
        rest_vis = {v.name: set(visible_tags(v, cat, gt)) for v in camera_views(obs)}
        occ = None
        for q in occluding_postures(env, max_objects=len(cat.objects)):
            o = _to_numpy(render_with_qpos(env, q))
            for v in camera_views(o):
                found = {cat.by_tag(d.tag_id)[0].name for d in detect_markers(v.rgb) if cat.by_tag(d.tag_id)}
                hidden = sorted(rest_vis[v.name] - set(visible_tags(v, cat, gt)) - found)
                if hidden:
                    occ = SimpleNamespace(obs=o, camera=v.name, hidden=hidden[0])
                    break
            if occ:
                break
        render_with_qpos(env, rest_q)
        again = _to_numpy(env.reset(seed=0)[0])
        yield SimpleNamespace(env=env, cat=cat, gt=gt, obs=obs, again=again, occ=occ, gt_graph=gt_graph)
    finally:
        env.close()


def test_poses_within_tolerance_of_ground_truth(scene):
    graph = scene_graph_from_observation(scene.obs, scene.cat)
    visible = _visible(scene.obs, scene.cat, scene.gt)
    assert len(visible) >= len(scene.cat.objects) - 1  # the default cameras show (nearly) everything
    assert visible <= set(graph.names())
    t_err, r_err = [], []
    for node in graph:
        spec = scene.cat.get(node.name)
        assert node.object_id == scene.cat.index(node.name)
        assert node.radius == spec.radius and node.fresh and node.cameras and node.confidence == 1.0
        t_err.append(translation_error_mm(node.pose, scene.gt[node.name]))
        r_err.append(rotation_error_deg(node.pose, scene.gt[node.name], spec.symmetry, spec.size))
        assert t_err[-1] < T_TOL_MM and r_err[-1] < R_TOL_DEG, (node.name, t_err[-1], r_err[-1])
    assert np.median(t_err) < 2.0 and np.median(r_err) < 1.0
    assert graph.source == "perception" and not graph.missing and not graph.warnings


def test_ground_truth_graph_has_the_same_structure(scene):
    g = scene.gt_graph
    assert g.source == "ground_truth" and g.names() == scene.cat.names()
    assert [n.object_id for n in g] == list(range(len(scene.cat.objects)))
    p = scene_graph_from_observation(scene.obs, scene.cat)
    for node in p:
        assert g.get(node.name).radius == node.radius


def test_occluded_object_is_tracked_then_reported_stale(scene):
    occ = scene.occ
    assert occ is not None, "no arm posture hides any object in any camera"
    perceiver = Perceiver(scene.cat, PerceptionConfig(cameras=(occ.camera,)))
    tracker = Tracker(decay=0.8, stale_below=0.3)
    seen = perceiver.perceive(scene.obs, tracker).graph.get(occ.hidden)
    assert seen is not None and seen.fresh
    g = perceiver.perceive(occ.obs, tracker).graph
    node = g.get(occ.hidden)
    assert node is not None and not node.fresh and node.cameras == () and node.age == 1
    assert node.confidence == pytest.approx(0.8)
    np.testing.assert_allclose(node.pose.p, seen.pose.p)
    assert occ.hidden not in g.stale and occ.hidden not in g.missing
    for _ in range(5):
        g = perceiver.perceive(occ.obs, tracker).graph
    assert occ.hidden in g.stale and g.get(occ.hidden).confidence < 0.3
    g = perceiver.perceive(scene.obs, tracker).graph  # seen again: fresh, not stale
    assert g.get(occ.hidden).fresh and occ.hidden not in g.stale


def test_object_without_visible_marker_is_missing_not_invented(scene):
    occ = scene.occ
    perceiver = Perceiver(scene.cat, PerceptionConfig(cameras=(occ.camera,)))
    g = perceiver.perceive(occ.obs, Tracker()).graph
    assert occ.hidden in g.missing and g.get(occ.hidden) is None
    assert set(g.names()) | set(g.missing) == set(scene.cat.names())


def test_results_are_deterministic_for_a_fixed_seed(scene):
    a = scene_graph_from_observation(scene.obs, scene.cat)
    b = scene_graph_from_observation(scene.again, scene.cat)  # a second reset with the same seed
    assert a.names() == b.names()
    for na, nb in zip(a, b):
        np.testing.assert_array_equal(na.pose.p, nb.pose.p)
        np.testing.assert_array_equal(na.pose.q, nb.pose.q)


# --- bad input: a clear warning or error, never a crash, and only what is known --------------
def _modified(obs, cam=None, **changes):
    o = copy.deepcopy(obs)
    for (group, key), value in changes.items():
        for c in ([cam] if cam else list(o[group])):
            o[group][c][key] = value(o[group][c][key])
    return o


def test_depth_all_zero_warns_and_falls_back_to_markers(scene):
    obs = copy.deepcopy(scene.obs)
    for c in obs["sensor_data"]:
        obs["sensor_data"][c]["depth"] = np.zeros_like(obs["sensor_data"][c]["depth"])
    with pytest.warns(PerceptionWarning, match="holes"):
        graph = scene_graph_from_observation(obs, scene.cat)
    assert any("holes" in w for w in graph.warnings)
    assert len(graph) >= len(scene.cat.objects) - 1  # marker-only poses are still given
    errs = [translation_error_mm(n.pose, scene.gt[n.name]) for n in graph]
    assert np.median(errs) < 30.0  # PnP alone, no depth: cm-level, but the right object in the right place


def test_depth_with_holes_and_negative_values(scene):
    obs = copy.deepcopy(scene.obs)
    rng = np.random.default_rng(0)
    for c in obs["sensor_data"]:
        d = obs["sensor_data"][c]["depth"]
        d[rng.random(d.shape) < 0.3] = 0
        d[rng.random(d.shape) < 0.01] = -5
    with pytest.warns(PerceptionWarning, match="negative"):
        graph = scene_graph_from_observation(obs, scene.cat)
    errs = [translation_error_mm(n.pose, scene.gt[n.name]) for n in graph]
    assert len(graph) >= len(scene.cat.objects) - 1 and np.median(errs) < 3.0


def test_image_without_markers_gives_an_empty_graph(scene):
    obs = copy.deepcopy(scene.obs)
    for c in obs["sensor_data"]:
        obs["sensor_data"][c]["rgb"] = np.full_like(obs["sensor_data"][c]["rgb"], 128)
    graph = scene_graph_from_observation(obs, scene.cat)
    assert len(graph) == 0 and set(graph.missing) == set(scene.cat.names())


def test_mismatched_intrinsics_shape_is_a_clear_error(scene):
    obs = copy.deepcopy(scene.obs)
    cam = next(iter(obs["sensor_param"]))
    obs["sensor_param"][cam]["intrinsic_cv"] = obs["sensor_param"][cam]["intrinsic_cv"][..., :2, :]
    with pytest.raises(ValueError, match=r"intrinsic_cv.*\(3, 3\)"):
        scene_graph_from_observation(obs, scene.cat)


def test_unknown_marker_id_is_reported_and_ignored(scene):
    import cv2

    obs = copy.deepcopy(scene.obs)
    cam = next(iter(obs["sensor_data"]))
    rgb = obs["sensor_data"][cam]["rgb"]
    img = rgb[0] if rgb.ndim == 4 else rgb
    unknown = max(scene.cat.tag_ids()) + 100
    tag = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), unknown, 64)
    img[8:104, 8:104] = 255
    img[24:88, 24:88] = tag[..., None]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        graph = scene_graph_from_observation(obs, scene.cat)
    assert any(f"marker id {unknown}" in str(w.message) for w in caught)
    assert any(f"marker id {unknown}" in w for w in graph.warnings)
    assert set(graph.names()) <= set(scene.cat.names())


@pytest.mark.parametrize("task", ["OPA-ScanItem-v1", "OPA-CupLowTable-v1"])
def test_other_task_scenes_within_tolerance(task):
    env = make_env(task)
    try:
        raw, _ = env.reset(seed=0)
        u = env.unwrapped
        obs, cat, gt = _to_numpy(raw), u.catalogue, u.ground_truth_poses()
        graph = scene_graph_from_observation(obs, cat)
        visible = _visible(obs, cat, gt)
    finally:
        env.close()
    assert visible and visible <= set(graph.names())
    t = [translation_error_mm(n.pose, gt[n.name]) for n in graph]
    r = [rotation_error_deg(n.pose, gt[n.name], cat.get(n.name).symmetry, cat.get(n.name).size) for n in graph]
    assert np.median(t) < 3.0 and np.median(r) < 2.0, (t, r)


def test_eval_runs_on_overridden_cameras_and_reports_the_public_keys():
    from perception.eval_env import CameraOverride
    from perception.evaluation import EvalConfig, evaluate

    cam = CameraOverride("cam_overhead", (0.0, 0.0, 1.2), (0.1, 0.0, 0.0))
    out = evaluate(EvalConfig("OPA-ScanItem-v1", seed=3, n=1, width=320, height=240, cameras=(cam,), occlusion=False),
                   log=lambda *_: None)
    assert out["cameras"]["cam_overhead"] == [320, 240] and out["cameras"]["cam_left"] == [320, 240]
    for key in ("detection_rate", "translation_mm_median", "rotation_deg_median", "add_success_rate", "frame_ms_median"):
        assert key in out["overall"]
    assert set(out["per_object"]) == set(make_env_catalogue_names("OPA-ScanItem-v1"))
    with pytest.raises(ValueError, match="no camera.*cam_nope"):
        evaluate(EvalConfig("OPA-ScanItem-v1", n=1, cameras=(CameraOverride("cam_nope", (0, 0, 1), (0, 0, 0)),)))


def make_env_catalogue_names(task):
    from opa_tasks.catalogue import catalogue_for

    return catalogue_for(task).names()
