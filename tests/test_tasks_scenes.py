"""New scenes are paper-scale, reachable and collision-free; the CanInspection "paper" scene set resets."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import opa_tasks  # noqa: F401  (registers the tasks)
from opa_tasks.scene_stats import min_gap, scene_stats

TASKS = ("OPA-CanInspection-v1", "OPA-ScanItem-v1", "OPA-CupLowTable-v1")
N_SCENES = 20


@pytest.mark.parametrize("task", TASKS)
def test_new_scenes_move_far_and_stay_feasible(task):
    s = scene_stats(task, N_SCENES, seed=1000)
    assert s["median_preference_displacement_m"] >= 0.2, s["preference_displacement_m"]
    assert s["median_preference_yaw_change_deg"] >= 45.0, s["preference_yaw_change_deg"]
    assert s["fraction_start_goal_moved"] >= 0.5, s["start_goal_moved"]
    assert s["all_reachable"], [seed for seed, ok in zip(s["scene_seed"], s["reachable"]) if not ok]
    assert s["all_overlap_free"], dict(zip(s["scene_seed"], s["min_gap_m"]))
    assert min(s["preference_displacement_m"]) >= 0.2 - 1e-6  # the sampler's own range
    assert max(s["tries"]) <= 200 and min(s["tries"]) >= 1


def test_rejection_sampling_is_bounded_with_a_clear_error(make_task_env, monkeypatch):
    env = make_task_env("OPA-ScanItem-v1", "state")
    try:
        monkeypatch.setattr(type(env.unwrapped), "_draw_layout", lambda self, rng: None)
        with pytest.raises(ValueError, match=r"OPA-ScanItem-v1.*200 tries.*scene_seed 5"):
            env.reset(seed=0, options={"scene": "new", "scene_seed": 5})
    finally:
        env.close()


def test_paper_scene_set_resets(make_task_env):
    env = make_task_env("OPA-CanInspection-v1", "state")
    u = env.unwrapped
    try:
        env.reset(seed=0)
        train = u.ground_truth_poses()["inspector"]
        layouts = u.scene_set("paper")
        assert len(layouts) == 5
        moved = []
        for layout in layouts:
            env.reset(seed=0, options={"scene": "new", "layout": layout})
            poses = u.ground_truth_poses()
            for name, pose in layout.object_poses.items():
                assert poses[name].distance_to(pose) < 1e-4, name
            _, tcp_pref = u.preferred_poses(layout)
            assert all(u._reachable(t) for t in (layout.start_tcp, layout.goal_tcp, tcp_pref))
            assert min_gap(env) > 0.0
            moved.append(poses["inspector"].distance_to(train))
        assert min(moved) > 0.05 and max(moved) > 0.25
        with pytest.raises(ValueError, match="unknown scene set"):
            u.scene_set("moon")
    finally:
        env.close()


def test_new_scene_sampling_is_deterministic_per_seed(make_task_env):
    env = make_task_env("OPA-CupLowTable-v1", "state")
    u = env.unwrapped
    try:
        env.reset(seed=3, options={"scene": "new", "scene_seed": 42})
        a, tries = u.ground_truth_poses(), u.layout_tries
        env.reset(seed=4, options={"scene": "new", "scene_seed": 42})
        b = u.ground_truth_poses()
        assert u.layout_tries == tries
        assert all(np.allclose(a[n].to_list(), b[n].to_list()) for n in a)
    finally:
        env.close()


@pytest.fixture(scope="module")
def scan_env_default_cameras():
    """ScanItem with its default 640x480 cameras (what the placement rule and the evaluation use)."""
    from opa_tasks.api import make

    env = make("OPA-ScanItem-v1", obs_mode="rgbd")
    yield env
    env.close()


def test_camera_matrices_are_the_rendered_cameras(scan_env_default_cameras):
    """`camera_matrices` (what the sampler's placement rule projects with, no render) equals the
    intrinsics and extrinsics SAPIEN renders the task's default cameras with."""
    from opa_tasks.arrays import to_numpy

    env = scan_env_default_cameras
    obs, _ = env.reset(seed=0)
    mats = env.unwrapped.camera_matrices()
    assert set(mats) == set(obs["sensor_param"])
    for cam, params in obs["sensor_param"].items():
        K = to_numpy(params["intrinsic_cv"])[0].astype(float)
        K[:2, 2] -= 0.5  # SAPIEN's K puts pixel corners at integers, ours pixel centres
        np.testing.assert_allclose(mats[cam][0], K, atol=1e-3)
        np.testing.assert_allclose(mats[cam][1][:3], to_numpy(params["extrinsic_cv"])[0][:3], atol=1e-5)


def test_camera_matrices_refuse_a_view_they_cannot_orient():
    from opa_tasks.visibility import look_at_camera

    with pytest.raises(ValueError, match="straight up or down"):
        look_at_camera((0.0, 0.0, 1.5), (0.0, 0.0, 0.0), 0.8, (640, 480))
    with pytest.raises(ValueError, match="field of view"):
        look_at_camera((1.0, 0.0, 1.5), (0.0, 0.0, 0.0), 0.0, (640, 480))
    with pytest.raises(ValueError, match="finite 3-vectors"):
        look_at_camera((1.0, float("nan"), 1.5), (0.0, 0.0, 0.0), 0.8, (640, 480))


def test_a_new_scene_never_puts_the_preference_object_out_of_every_cameras_view(scan_env_default_cameras):
    """ScanItem's scene 1001 first drew the scanner past the bench's end, where no camera finds a
    tag of it (perception reported it missing, so the perception run could not use the preference
    there); the sampler now redraws such a layout, and perception finds the scanner in the scene."""
    env = scan_env_default_cameras
    u = env.unwrapped
    _refused_first_draw_and_perceived_scanner(env, 1001, run_seed=0)
    for s in range(1000, 1010):  # the evaluation's scenes: every one shows its preference object
        env.reset(seed=0, options={"scene": "new", "scene_seed": s})
        assert u._preference_objects_in_view(u._layout), s


def _refused_first_draw_and_perceived_scanner(env, scene_seed: int, run_seed: int):
    """Reset ScanItem to `scene_seed`; check that the sampler refused its first admissible draw and
    that perception finds the scanner in the scene it kept. Returns the refused draw."""
    from perception.contract import MarkerIcpEstimator, observation_for

    u = env.unwrapped
    obs, _ = env.reset(seed=run_seed, options={"scene": "new", "scene_seed": scene_seed})
    rng = np.random.default_rng(scene_seed)  # the sampler's stream for this seed: its first admissible draw
    first = None
    while first is None:
        first = u._draw_layout(rng)
    assert not u._preference_objects_in_view(first)
    assert u._preference_objects_in_view(u._layout) and u.layout_tries > 1
    graph = MarkerIcpEstimator().estimate(observation_for(env, obs, f"new-{scene_seed}", run_seed, True), u.catalogue)
    assert "scanner" not in graph.missing and "scanner" in {n.name for n in graph.nodes}
    return first


def test_a_new_scene_never_hides_every_tag_of_the_preference_object_behind_the_arm(scan_env_default_cameras):
    """ScanItem's scene 72003 (run seed 71) first drew its scanner with one tag in cam_left's view, the
    arm's upper link in front of a corner of it at the start pose: the placement rule alone accepted
    it, and perception reported the scanner missing (no method can meet a preference there). The rule
    now also asks that nothing, the arm at its start pose or an object, hides the tag: the sampler
    redraws, and perception finds the scanner."""
    from opa_tasks.visibility import in_view_markers

    u = scan_env_default_cameras.unwrapped
    first = _refused_first_draw_and_perceived_scanner(scan_env_default_cameras, 72003, run_seed=71)
    placed = in_view_markers(u.catalogue, {"scanner": first.object_poses["scanner"]}, u.camera_matrices(),
                             u.CAMERA_RESOLUTION)
    assert [(m.camera, m.tag_id) for m in placed] == [("cam_left", 46)]  # in view, where nothing in the way


def test_a_segment_is_blocked_only_by_what_lies_before_its_end():
    """The occlusion geometry of the placement rule: a convex body or an object's primitive between
    the eye and a tag blocks the segment; one the segment ends on (within CLEAR_M) or misses does not."""
    from opa_tasks.poses import Pose
    from opa_tasks.visibility import CLEAR_M, convex_blocker, convex_halfspaces, sdf_blocker

    corners = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.1, 0.1) for z in (-0.1, 0.1)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    cube = convex_blocker([convex_halfspaces(corners + [1.0, 0.0, 0.0], faces)])
    eye = np.zeros(3)
    ends = np.array([[2.0, 0.0, 0.0], [0.9 + 0.5 * CLEAR_M, 0.0, 0.0], [0.8, 0.0, 0.0], [2.0, 0.5, 0.0], [2.0, 0.09, 0.09]])
    assert cube(eye, ends).tolist() == [True, False, False, False, True]
    from opa_tasks import task_class

    catalogue = task_class("OPA-ScanItem-v1").CATALOGUE  # its bin: walls 0-0.16 m high, put on the x axis
    bin_at = {"bin": Pose(np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))}
    walls = sdf_blocker(catalogue, bin_at)
    assert walls(eye, np.array([[2.0, 0.0, 0.09], [2.0, 0.0, 0.5], [0.5, 0.0, 0.09]])).tolist() == [True, False, False]


def test_gripper_clearance_is_where_the_collision_check_puts_the_hand():
    """The samplers' gripper rule and the metrics' collision check agree: a TCP pose collides with
    the printer exactly when the hand (its spheres) or the carried item is deeper than the tolerance,
    and the report names the part that went deeper and how deep."""
    from opa_tasks.base import gripper_clearance
    from opa_tasks.collision import TOLERANCE_M, CollisionProbe, check_path, signed_distance
    from opa_tasks.poses import Pose
    from opa_tasks.scan_item import CARRIED_OFFSET, CATALOGUE
    from scipy.spatial.transform import Rotation

    printer, spec = Pose([0.0, 0.0, 0.06], [1.0, 0.0, 0.0, 0.0]), CATALOGUE.get("printer")
    probe = CollisionProbe.for_task(CATALOGUE)
    rng = np.random.default_rng(0)
    verdicts, parts = [], []
    for _ in range(300):
        R = Rotation.random(random_state=int(rng.integers(2**31 - 1))).as_matrix()
        tcp = Pose.from_rotation(R, rng.uniform([-0.1, -0.25, 0.1], [0.35, 0.25, 0.55]))
        hand = -gripper_clearance(spec, printer, tcp)
        item = tcp * CARRIED_OFFSET
        item_depth = -signed_distance(item.p + probe.carried_points @ item.R.T, spec, printer).min()
        report = check_path(tcp.p[None], tcp.R[None], CARRIED_OFFSET, CATALOGUE, {"printer": printer}, probe)
        assert report.any == (max(hand, item_depth) > TOLERANCE_M)
        assert report.max_depth_m == pytest.approx(max(hand, item_depth, 0.0), abs=1e-9)
        parts.append(report.first_part())
        if report.any:
            assert parts[-1] == ("gripper" if hand > item_depth else "carried")
        else:
            assert parts[-1] is None
        verdicts.append(hand > TOLERANCE_M)
    assert 0.1 < np.mean(verdicts) < 0.9  # the draws test both sides of the rule
    assert {"carried", "gripper"} <= set(parts)  # and both parts collide in some draw


def test_scan_item_never_asks_for_a_preferred_pose_with_the_gripper_in_a_fixture(make_task_env, monkeypatch):
    """ScanItem's preference turns the gripper on its side. In scene 17002 the first admissible draw,
    without the gripper rule, puts the hand inside the printer's frame at the preferred pose (every
    OPA trial there collided with the printer); the sampler now redraws it, and no scene of a run of
    seeds asks for such a pose."""
    from opa_tasks import scan_item
    from opa_tasks.base import gripper_clearance

    env = make_task_env("OPA-ScanItem-v1", "state")
    u = env.unwrapped

    def gripper_gaps(layout):
        _, tcp = u.preferred_poses(layout)
        return [gripper_clearance(scan_item.CATALOGUE.get(n), layout.object_poses[n], tcp) for n in ("printer", "bin")]

    try:
        env.reset(seed=0, options={"scene": "new", "scene_seed": 17002})
        ruled = u._layout
        assert min(gripper_gaps(ruled)) >= scan_item.GRIPPER_CLEAR
        with monkeypatch.context() as m:
            m.setattr(scan_item, "GRIPPER_CLEAR", -np.inf)  # the rule off: the old sampler
            env.reset(seed=0, options={"scene": "new", "scene_seed": 17002})
            unruled = u._layout
        assert min(gripper_gaps(unruled)) < 0.0
        assert not np.allclose(unruled.object_poses["scanner"].p, ruled.object_poses["scanner"].p)
        for s in range(1000, 1012):
            env.reset(seed=0, options={"scene": "new", "scene_seed": s})
            assert min(gripper_gaps(u._layout)) >= scan_item.GRIPPER_CLEAR, s
    finally:
        env.close()
