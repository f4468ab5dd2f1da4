"""The collision check's hand (`opa eval adaptation --hand-model`): the hull is the simulator's
hand, it sees the hand's ends where the spheres on the TCP's axis do not, and it is part of a run's
identity."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from opa.evaluation.config import EvalConfig
from opa.evaluation.hand_model import HULL_LINKS, collision_probe, hull_extent, hull_points_tcp
from opa_tasks import make, task_class
from opa_tasks.collision import check_path
from opa_tasks.poses import Pose

TASK = "OPA-CanInspection-v1"
CATALOGUE = task_class(TASK).CATALOGUE


def test_the_hull_is_the_simulators_collision_shape_of_the_hand_in_the_tcp_frame():
    env = make(TASK)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        links = {l.name: l for l in u.agent.robot.get_links()}
        tcp = Pose.from_sapien(links["panda_hand_tcp"].pose)
        ours = hull_points_tcp()
        hulls = u.link_collision_hulls()
        for name in HULL_LINKS:
            (v,) = [v for _, link, v, _ in hulls if link == name]  # one convex mesh per link
            sim = (tcp.inv() * Pose.from_sapien(links[name].pose)).transform_points(v)
            gap, _ = cKDTree(ours[name]).query(sim)
            assert gap.max() < 1e-5, (name, gap.max())  # every vertex PhysX collides with is one of ours
    finally:
        env.close()
    lo, hi = hull_extent()  # the hand is 21 cm across the fingers' travel, 3.7-12.9 cm up from the TCP
    np.testing.assert_allclose([lo[1], hi[1], hi[2], lo[2]], [-0.104, 0.100, -0.037, -0.129], atol=2e-3)


def _hand_end_in_the_toolbox(depth_m: float):
    """A TCP pose (axes as the world's) whose hand's +y end is `depth_m` inside the toolbox's -y
    face, the hand at the box's mid-height; the spheres on the axis stay 4-5 cm outside."""
    spec = CATALOGUE.get("toolbox")  # a 26 x 14 x 12 cm box at the origin
    box = Pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    lo, hi = hull_extent()
    tcp = np.array([0.0, -spec.size[1] / 2 + depth_m - hi[1], -(lo[2] + hi[2]) / 2])
    return tcp[None], np.eye(3)[None], {"toolbox": box}


def test_the_hands_end_inside_an_object_collides_with_the_hull_not_with_the_spheres():
    offset = Pose(np.array([0.0, 0.0, 0.02]), np.array([1.0, 0.0, 0.0, 0.0]))
    P, R, poses = _hand_end_in_the_toolbox(0.01)
    spheres = check_path(P, R, offset, CATALOGUE, poses, collision_probe(CATALOGUE, "spheres"))
    hull = check_path(P, R, offset, CATALOGUE, poses, collision_probe(CATALOGUE, "hull"))
    assert not spheres.any and spheres.max_depth_m == 0.0
    assert hull.any and hull.first_object() == "toolbox" and hull.first_part() == "gripper"
    assert hull.max_depth_m == pytest.approx(0.01, abs=1e-4)  # the hand's end, no deeper
    P, R, poses = _hand_end_in_the_toolbox(-0.01)  # 1 cm outside: clear for both
    assert not check_path(P, R, offset, CATALOGUE, poses, collision_probe(CATALOGUE, "hull")).any


def test_the_hull_flags_whatever_the_spheres_flag():
    rng = np.random.default_rng(0)
    offset = Pose(np.array([0.0, 0.0, 0.02]), np.array([1.0, 0.0, 0.0, 0.0]))
    poses = {"toolbox": Pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))}
    P = rng.uniform(-0.3, 0.3, (400, 3))
    R = np.stack([Pose.from_list(list(p) + list(q / np.linalg.norm(q))).R
                  for p, q in zip(P, rng.normal(size=(400, 4)))])
    s = check_path(P, R, offset, CATALOGUE, poses, collision_probe(CATALOGUE, "spheres"))
    h = check_path(P, R, offset, CATALOGUE, poses, collision_probe(CATALOGUE, "hull"))
    assert s.collided.any() and (h.depth_m >= s.depth_m).all() and (h.collided >= s.collided).all()
    assert h.collided.sum() > s.collided.sum()


def test_the_broad_phase_leaves_every_depth_as_the_brute_force_check_gives_it():
    """check_path skips the hand's points at waypoints where a sphere around the whole hand is clear
    of an object; over random poses among the scanner task's objects, every depth is still the
    deepest of all the hand's points' (0 where none touches)."""
    from opa_tasks.collision import CollisionProbe, signed_distance

    cat = task_class("OPA-ScanItem-v1").CATALOGUE
    rng = np.random.default_rng(1)
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    poses = {o.name: Pose(rng.uniform(-0.4, 0.4, 3), ident) for o in cat.objects if o.name != cat.carried.name}
    P = rng.uniform(-0.5, 0.5, (300, 3))
    R = np.stack([Pose.from_list(list(p) + list(q / np.linalg.norm(q))).R for p, q in zip(P, rng.normal(size=(300, 4)))])
    hull = collision_probe(cat, "hull")
    hand_only = CollisionProbe(np.array([[0.0, 0.0, 50.0]]), hull.hand_centres, hull.hand_radii)  # carried far off
    report = check_path(P, R, Pose(np.zeros(3), ident), cat, poses, hand_only)
    pts = P[:, None] + np.einsum("tij,hj->thi", R, hull.hand_centres)
    brute = np.zeros(len(P))
    for name, pose in poses.items():
        brute = np.maximum(brute, np.maximum(hull.hand_radii - signed_distance(pts, cat.get(name), pose), 0).max(1))
    assert 0 < (brute > 0).sum() < len(P)  # some touch, some do not
    np.testing.assert_array_equal(report.depth_m, brute)


def test_the_hand_model_is_part_of_a_runs_identity_and_checked():
    from opa.cli.framework import DEFAULT_HAND_MODEL as CLI_DEFAULT, HAND_MODELS as CLI_MODELS
    from opa.evaluation.config import DEFAULT_HAND_MODEL, HAND_MODELS

    assert CLI_MODELS == HAND_MODELS and CLI_DEFAULT == DEFAULT_HAND_MODEL == "hull"
    assert EvalConfig(task=TASK, methods=("opa",), budgets=(1.0,)).identity()["hand_model"] == "hull"
    spheres = EvalConfig(task=TASK, methods=("opa",), budgets=(1.0,), hand_model="spheres")
    assert "hand_model" not in spheres.identity()  # files from before the option keep their identity
    with pytest.raises(ValueError, match="--hand-model must be one of"):
        EvalConfig(task=TASK, methods=("opa",), budgets=(1.0,), hand_model="box")
    with pytest.raises(ValueError, match="--hand-model must be one of"):
        collision_probe(CATALOGUE, "mesh")


def test_the_protocols_metrics_take_the_hull_unless_told_the_spheres():
    """`trajectory_metrics` without a probe (the feasibility screen's `opa demo` and `opa tasks stats`
    use) checks the protocol's hand: a plan whose hand's end is 1 cm inside the toolbox collides;
    with the spheres it is clear."""
    from opa.evaluation.metrics import trajectory_metrics
    from opa_tasks.preference import Preference
    from policies.planning.trajopt import Trajectory

    P, R, poses = _hand_end_in_the_toolbox(0.01)
    tcp = Trajectory(np.repeat(P, 2, axis=0), np.repeat(R, 2, axis=0))
    offset = Pose(np.array([0.0, 0.0, 0.02]), np.array([1.0, 0.0, 0.0, 0.0]))
    pref = Preference(target="toolbox", distance=0.3)
    goal = Pose(P[0] + offset.p, np.array([1.0, 0.0, 0.0, 0.0]))
    default = trajectory_metrics(tcp, offset, poses, pref, goal, CATALOGUE)
    spheres = trajectory_metrics(tcp, offset, poses, pref, goal, CATALOGUE, probe=collision_probe(CATALOGUE, "spheres"))
    assert default.collided and default.collision_object == "toolbox" and default.collision_part == "gripper"
    assert not spheres.collided
