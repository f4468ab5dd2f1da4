"""Perception refuses implausible geometry (issue 12, finding 2): broken depth, depth that
contradicts the marker's size, poses outside the workspace. The object's node then goes
missing (never seen) or stale (kept from before, not fresh), with a warning naming the camera and
the reason, never a confident pose. Real SAPIEN renders, each scene rendered once per module."""
from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest

from opa.bench.perception import _to_numpy
from perception.eval_env import make_env
from perception.metrics import translation_error_mm
from perception.pipeline import PerceptionWarning, scene_graph_from_observation
from perception.tracker import Tracker

TASK = "OPA-CanInspection-v1"


@pytest.fixture(scope="module")
def scene():
    env = make_env(TASK)
    try:
        obs = _to_numpy(env.reset(seed=0)[0])
        u = env.unwrapped
        yield obs, u.catalogue, u.ground_truth_poses()
    finally:
        env.close()


def _with_depth(obs, fn):
    o = copy.deepcopy(obs)
    for c in o["sensor_data"]:
        o["sensor_data"][c]["depth"] = fn(np.array(o["sensor_data"][c]["depth"]))
    return o


def _saturated(d):
    d[...] = 32767
    return d


def _constant_500(d):
    d[...] = 500
    return d


def _rows_saturated(d):
    d[..., ::2, :, :] = 32767  # (H, W, 1): every other row
    return d


def _perceive(obs, cat, tracker=None):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        graph = scene_graph_from_observation(obs, cat, tracker)
    assert all(issubclass(w.category, PerceptionWarning) for w in caught if "camera" in str(w.message))
    return graph


@pytest.mark.parametrize("bad, reason", [
    (_saturated, "outside the valid range"),
    (_constant_500, "depth and marker contradict"),
], ids=["all-32767mm", "constant-500mm"])
def test_broken_depth_gives_no_confident_pose(scene, bad, reason):
    obs, cat, gt = scene
    graph = _perceive(_with_depth(obs, bad), cat)
    assert len(graph) == 0 and set(graph.missing) == set(cat.names())  # nothing invented
    cams = list(obs["sensor_data"])
    for cam in cams:  # every camera is named, with the reason
        assert any(f"camera {cam!r}" in w and reason in w for w in graph.warnings), (cam, graph.warnings)


def test_every_other_row_saturated_uses_only_the_valid_rows(scene):
    obs, cat, gt = scene
    graph = _perceive(_with_depth(obs, _rows_saturated), cat)
    for cam in obs["sensor_data"]:
        assert any(f"depth[{cam!r}]" in w and "outside the camera's valid range" in w for w in graph.warnings)
    assert len(graph) >= len(cat.objects) - 1
    errs = [translation_error_mm(n.pose, gt[n.name]) for n in graph]
    assert max(errs) < 20.0 and np.median(errs) < 5.0, errs  # never metres off


def test_broken_depth_after_good_frames_leaves_tracks_stale_not_fresh(scene):
    obs, cat, gt = scene
    tracker = Tracker()
    good = _perceive(obs, cat, tracker)
    assert all(n.fresh for n in good)
    bad = _with_depth(obs, _constant_500)
    for _ in range(8):
        graph = _perceive(bad, cat, tracker)
        assert not any(n.fresh for n in graph)  # the last good pose is kept, flagged, not refreshed
    assert set(graph.stale) == {n.name for n in good}
    for n in graph:
        assert n.confidence < 0.3 and translation_error_mm(n.pose, gt[n.name]) < 20.0


def test_poses_outside_the_workspace_are_dropped(scene):
    obs, cat, _ = scene
    o = copy.deepcopy(obs)
    shift = np.array([0.0, 0.0, 10.0])  # every camera claims to be 10 m higher: objects appear under the floor
    for cam, p in o["sensor_param"].items():
        ext = np.array(p["extrinsic_cv"], dtype=np.float64).reshape(3, 4)
        ext[:, 3] -= ext[:, :3] @ shift
        p["extrinsic_cv"] = ext.reshape(np.shape(p["extrinsic_cv"])).astype(np.float32)
        if "cam2world_gl" in p:
            gl = np.array(p["cam2world_gl"], dtype=np.float64).reshape(4, 4)
            gl[:3, 3] += shift
            p["cam2world_gl"] = gl.reshape(np.shape(p["cam2world_gl"])).astype(np.float32)
    graph = _perceive(o, cat)
    assert len(graph) == 0
    assert any("outside the workspace" in w and "camera(s)" in w for w in graph.warnings), graph.warnings


def test_icp_reports_how_far_it_moved_from_the_marker_pose():
    """The pipeline drops a measurement whose ICP solution contradicts the marker pose
    (PerceptionConfig.icp_disagree_m); refine_icp reports that distance even when it rejects it."""
    from opa_tasks.catalogue import catalogue_for
    from opa_tasks.poses import Pose
    from perception.refinement import IcpConfig, ModelCloud, refine_icp

    cat = catalogue_for(TASK)
    model = ModelCloud(cat.model_points("toolbox", 6000, seed=0))
    true = Pose(np.array([0.3, 0.1, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]))
    scene_pts = true.transform_points(cat.model_points("toolbox", 3000, seed=1))
    off = Pose(true.p + np.array([0.012, 0.0, 0.0]), true.q)  # a marker pose 12 mm off
    res = refine_icp(scene_pts, model, off, IcpConfig(max_corr_m=0.01))
    assert not res.accepted and res.pose is off and 0.006 < res.shift_m < 0.02, res
