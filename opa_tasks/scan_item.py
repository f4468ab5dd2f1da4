"""OPA-ScanItem-v1: carry a printed item from a 3D printer to a cleaning bin, under a scanner (the paper's example)."""
from __future__ import annotations

import numpy as np

from typing import Optional

from opa_tasks.base import (
    MAX_CARRY_TURN,
    ROBOT_BASE,
    OPATaskEnv,
    SceneLayout,
    at,
    clearance,
    displaced_xy,
    draw_until,
    gripper_clearance,
    moved_or_kept,
    rects_overlap,
    segment_points,
    tcp_down,
    wrap_angle,
    yaw_pose,
)
from opa_tasks.building import build_scenery, floor_parts, table_parts, wall_parts
from opa_tasks.catalogue import ObjectSpec, ShapePart, TaskCatalogue, face_marker, register_catalogue, ring_markers, top_marker
from opa_tasks.poses import Pose, quat_about
from opa_tasks.preference import Preference
from opa_tasks.registration import register_task

TASK_ID = "OPA-ScanItem-v1"
TABLE_HEIGHT = 0.75
ITEM = (0.06, 0.06, 0.10)  # printed part, long axis = its z
SCANNER = (0.16, 0.16, 0.12)
SCANNER_Z = 0.68  # scanner body centre above the bench: high enough for the arm to pass under it
POST_X = 0.26  # gantry post, relative to the scanner (on the far side of the path)
PRINTER_BASE = (0.30, 0.30, 0.12)
BED_X = -0.04  # print bed centre relative to the printer base
BIN = (0.26, 0.24, 0.16)

FRAME, DARK, ORANGE = (0.2, 0.2, 0.22, 1), (0.08, 0.08, 0.1, 1), (0.95, 0.45, 0.1, 1)


def _printer() -> ObjectSpec:
    bx, by, bz = PRINTER_BASE
    post_h, fx = 0.36, bx / 2 + 0.03  # the frame stands behind the base, out of the wrist's way
    parts = [
        ShapePart("box", (0.22, 0.22, 0.008), at(BED_X, 0, bz / 2 + 0.004), DARK),  # print bed
        ShapePart("box", (0.06, by, 0.02), at(bx / 2 + 0.03, 0, -bz / 2 + 0.01), FRAME),  # frame foot
    ]
    for sy in (-1, 1):
        parts.append(ShapePart("box", (0.03, 0.03, post_h), at(fx, sy * (by / 2 - 0.015), -bz / 2 + post_h / 2), ORANGE))
    parts += [
        ShapePart("box", (0.03, by, 0.03), at(fx, 0, -bz / 2 + post_h - 0.015), ORANGE),  # top bar
        ShapePart("box", (0.06, 0.07, 0.06), at(fx - 0.045, 0.05, -bz / 2 + post_h - 0.04), FRAME),  # print head
        ShapePart("cylinder", (0.12, 0.12, 0.05), at(fx, 0.0, -bz / 2 + post_h + 0.06), (0.2, 0.75, 0.4, 1)),  # filament spool
    ]
    return ObjectSpec(
        "printer", "fixture", "box", PRINTER_BASE, radius=0.25, color=FRAME, static=True, symmetry="none",
        markers=(
            face_marker(40, 0.09, (0.0, -by / 2, 0.0), (0, -1, 0)),
            face_marker(41, 0.09, (0.0, by / 2, 0.0), (0, 1, 0)),
            face_marker(42, 0.09, (-bx / 2, 0.0, 0.0), (-1, 0, 0)),
        ),
        parts=tuple(parts),
    )


def _scanner() -> ObjectSpec:
    sx, sy, sz = SCANNER
    beam_z = sz / 2 + 0.02
    post_h = SCANNER_Z + beam_z + 0.02
    grey, light = (0.55, 0.57, 0.6, 1), (0.3, 0.8, 1.0, 1)
    return ObjectSpec(
        "scanner", "preference", "box", SCANNER, radius=0.3, color=(0.9, 0.9, 0.92, 1), static=True,
        markers=(
            face_marker(43, 0.09, (0.0, -sy / 2, 0.0), (0, -1, 0)),
            face_marker(44, 0.09, (0.0, sy / 2, 0.0), (0, 1, 0)),
            face_marker(45, 0.09, (-sx / 2, 0.0, 0.0), (-1, 0, 0)),
            face_marker(46, 0.075, (POST_X - 0.05, 0.0, -0.2), (-1, 0, 0)),  # on the post, facing the robot
            top_marker(55, 0.06, beam_z + 0.02),  # on the beam right above the scanner, for the overhead camera
        ),
        parts=(
            ShapePart("cylinder", (0.09, 0.09, 0.02), at(0, 0, -sz / 2 - 0.01), DARK),  # lens, looking down
            ShapePart("box", (0.12, 0.02, 0.004), at(0, 0, -sz / 2 - 0.002), light),  # scan line light
            ShapePart("box", (POST_X + 0.1, 0.08, 0.04), at(POST_X / 2, 0, beam_z), grey),  # beam
            ShapePart("box", (0.1, 0.1, post_h), at(POST_X, 0, beam_z + 0.02 - post_h / 2), grey),  # post
            ShapePart("box", (0.14, 0.26, 0.02), at(POST_X, 0, -SCANNER_Z + 0.01), grey),  # foot
        ),
    )


def _bin() -> ObjectSpec:
    x, y, z = BIN
    t = 0.012
    blue = (0.15, 0.45, 0.75, 1)
    walls = (
        ShapePart("box", (t, y, z), at(x / 2 - t / 2, 0, 0), blue),
        ShapePart("box", (t, y, z), at(-x / 2 + t / 2, 0, 0), blue),
        ShapePart("box", (x, t, z), at(0, y / 2 - t / 2, 0), blue),
        ShapePart("box", (x, t, z), at(0, -y / 2 + t / 2, 0), blue),
    )
    return ObjectSpec(
        "bin", "fixture", "box", (x, y, t), radius=0.2, color=blue, static=True, symmetry="none",
        markers=(
            face_marker(47, 0.11, (0.0, -y / 2, z / 2 - 0.01), (0, -1, 0)),
            face_marker(48, 0.11, (0.0, y / 2, z / 2 - 0.01), (0, 1, 0)),
            face_marker(49, 0.11, (-x / 2, 0.0, z / 2 - 0.01), (-1, 0, 0)),
        ),
        parts=tuple(ShapePart(p.shape, p.size, at(p.pose.p[0], p.pose.p[1], z / 2), p.color) for p in walls),
    )


def make_catalogue() -> TaskCatalogue:
    item = ObjectSpec(
        "item", "carried", "box", ITEM, radius=0.08, color=(0.9, 0.92, 0.95, 1), symmetry="box",
        markers=ring_markers(50, 0.046, ITEM[0] / 2, 0.0) + (top_marker(54, 0.045, ITEM[2] / 2),),
    )
    return register_catalogue(TaskCatalogue(TASK_ID, (item, _scanner(), _printer(), _bin())))


CATALOGUE = make_catalogue()
# The item lies on its side in the fingers: its long axis (z) along the TCP's x, centre 3 cm past the TCP.
# columns: item x = TCP z (down), item y = -TCP y, item z = TCP x
CARRIED_OFFSET = Pose.from_rotation(np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]), [0.0, 0.0, 0.03])
CARRY_Z = 0.22

# --- new scenes (see the class docstring) ---
BENCH = ((-0.8, 0.4), (-0.7, 0.7))  # workbench top, x and y extents
SCANNER_MOVE = (0.2, 0.6)  # m, range of the scanner's displacement from its training pose (0, 0)
FOOT = ((POST_X, 0.0), (0.07, 0.13))  # gantry foot on the bench: centre in the scanner frame, half extents
PRINTER_RECT = ((0.03, 0.0), (0.18, 0.15))  # printer base + frame seen from above: centre in its frame, half extents
BIN_RECT = ((0.0, 0.0), (BIN[0] / 2, BIN[1] / 2))
PEDESTAL = ((-0.615, 0.0), (0.12, 0.12))  # the robot's base column, seen from above
FIXTURE_BOX = ((-0.45, 0.25), (-0.6, 0.6))  # x, y ranges of a moved printer / bin centre
START_Z, GOAL_Z = (0.20, 0.34), (0.24, 0.36)  # TCP heights of a moved start (item above the bed) / goal (above the bin walls)
PRINTER_YAW = 0.6  # rad: a moved printer faces away from the robot within this, so its frame never stands in the arm's way
MIN_MOVE = 0.3  # a moved start / goal is at least this far from its training pose
MIN_CARRY = 0.4  # m, start and goal at least this far apart (xy)
ARM_CLEAR = (0.3, 0.8)  # start / goal within this xy distance range of the robot base
ITEM_CLEAR = 0.035  # item centre to any static body along every carry line (its half thickness + 5 mm)
GRIPPER_CLEAR = 0.005  # the gripper (the collision check's hand spheres) to a fixture at the preferred pose: the same 5 mm


def _rect(pose, local):
    """World (centre xy, yaw, half extents) of a rectangle given in an object's frame."""
    (cx, cy), half = local
    c = pose * at(cx, cy, 0.0)
    return c.p[:2], float(np.arctan2(pose.R[1, 0], pose.R[0, 0])), half


def _on_bench(rect, margin: float = 0.0) -> bool:
    (x0, x1), (y0, y1) = BENCH
    c, yaw, (hx, hy) = rect
    ex = abs(np.cos(yaw)) * hx + abs(np.sin(yaw)) * hy
    ey = abs(np.sin(yaw)) * hx + abs(np.cos(yaw)) * hy
    return x0 + ex + margin <= c[0] <= x1 - ex - margin and y0 + ey + margin <= c[1] <= y1 - ey - margin


def _draw_fixtures(rng, train: SceneLayout):
    """Moved printer and bin with the start / goal over them (any item yaw), or None if a rule breaks."""
    u = rng.uniform
    (x0, x1), (y0, y1) = FIXTURE_BOX
    pxy = np.array([u(x0, x1), u(y0, y1)])
    away = np.arctan2(pxy[1] - ROBOT_BASE.p[1], pxy[0] - ROBOT_BASE.p[0])
    printer = yaw_pose(pxy[0], pxy[1], PRINTER_BASE[2] / 2, away + u(-PRINTER_YAW, PRINTER_YAW))
    bin_ = yaw_pose(u(x0, x1), u(y0, y1), 0.006, u(-np.pi, np.pi))
    start_yaw = u(-np.pi, np.pi)
    start_z, goal_z, goal_yaw = u(*START_Z), u(*GOAL_Z), wrap_angle(start_yaw + u(-MAX_CARRY_TURN, MAX_CARRY_TURN))
    bed = (printer * at(BED_X, 0.0, 0.0)).p
    start, goal = np.array([bed[0], bed[1], start_z]), np.array([bin_.p[0], bin_.p[1], goal_z])
    if np.linalg.norm(start - train.start_tcp.p) < MIN_MOVE or np.linalg.norm(goal - train.goal_tcp.p) < MIN_MOVE:
        return None
    if np.linalg.norm(start[:2] - goal[:2]) < MIN_CARRY:
        return None
    if not all(ARM_CLEAR[0] <= np.linalg.norm(p[:2] - ROBOT_BASE.p[:2]) <= ARM_CLEAR[1] for p in (start, goal)):
        return None
    pr, br = _rect(printer, PRINTER_RECT), _rect(bin_, BIN_RECT)
    if not (_on_bench(pr) and _on_bench(br)) or rects_overlap(*pr, *br, margin=0.06):
        return None
    return printer, bin_, start_z, start_yaw, goal_z, goal_yaw


def _draw_scanner(rng, printer: Pose, bin_: Pose) -> Optional[Pose]:
    """The scanner moved SCANNER_MOVE from its training pose, any yaw, its gantry foot on the bench and clear of the fixtures."""
    xy = displaced_xy(rng, (0.0, 0.0), *SCANNER_MOVE)
    scanner = yaw_pose(xy[0], xy[1], SCANNER_Z, rng.uniform(-np.pi, np.pi))
    foot = _rect(scanner, FOOT)
    if not _on_bench(foot):
        return None
    for other in (_rect(printer, PRINTER_RECT), _rect(bin_, BIN_RECT), (np.array(PEDESTAL[0]), 0.0, PEDESTAL[1])):
        if rects_overlap(*foot, *other, margin=0.06):
            return None
    return scanner


@register_task(TASK_ID)
class ScanItemEnv(OPATaskEnv):
    """
    **Task Description:**
    The Panda takes a freshly printed item (a 6x6x10 cm part, held lying on its side) from the bed of
    a 3D printer to a cleaning bin. Between them a downward-facing scanner hangs from a gantry (post
    on the far side of the bench, beam over the path). Hidden preference (default): pass 0.25 m from
    the scanner body holding the item upright relative to the scanner (relative orientation = identity:
    the item's long axis along the scanner's up axis).

    **Randomizations:** (``options={"scene": "new", "scene_seed": s}``; ``"train"`` is fixed)
    - scanner (with its gantry): moved from its training spot (0, 0) by a distance uniform in
      [0.2, 0.6] m in a direction uniform in [-pi, pi), yaw U(-pi, pi) (the post turns with it), height
      fixed (the post stands on the bench; no tilt: a gantry stands upright); kept only where the
      gantry foot is on the bench and 6 cm clear of the printer, the bin and the robot's base
    - start and goal: for every even ``scene_seed`` (half of any run of consecutive seeds), the
      printer and the bin each at a centre uniform in x [-0.45, 0.25], y [-0.6, 0.6] (on the bench, 6 cm
      apart); the printer faces away from the robot within +-0.6 rad (its frame never stands in the
      arm's way), the bin any yaw; the start TCP is over the print bed at z [0.20, 0.34], the goal
      over the bin at z [0.24, 0.36], item yaw about the TCP z U(-pi, pi) at the start and within
      +-90 deg of it at the goal (so uniform too; no carry turns the wrist by more), each at least 0.3 m
      from its training pose and 0.3-0.8 m (xy) from the robot base, the two at least 0.4 m apart;
      odd seeds keep the training printer, bin, start and goal
    - a draw is rejected and redrawn (at most 200, then ``ValueError`` naming the task and seed;
      ``layout_tries`` = draws used) if the start, the goal or the default preference's preferred
      TCP pose is out of IK reach, if the item on a straight line start -> goal, start -> preferred
      pose -> goal comes within 3.5 cm of the gantry, at the start / goal / preferred pose within
      3.5 cm of the printer or bin, or the hand at the preferred pose within 5 cm of the gantry or
      (the collision check's hand spheres, ``gripper_clearance``) within 5 mm of the printer or bin,
      or if no camera could find a tag of the scanner, the arm at its start pose and every object in
      the way (``OPATaskEnv._preference_objects_in_view``)
    - ``randomize_preference``: distance in [0.2, 0.32] m, upright with a yaw in [-pi/2, pi/2] about the scanner's z

    **Success Conditions:**
    - the item ends within 5 cm of its goal position above the bin (``goal_reached``), and
    - at some step it was within 5 cm of the preferred distance to the scanner with an orientation
      error below 0.35 rad (``preference_met_ever``).
    """

    CATALOGUE = CATALOGUE
    DEFAULT_PREFERENCE = Preference("scanner", 0.25, (1.0, 0.0, 0.0, 0.0))
    CARRIED_OFFSET = CARRIED_OFFSET
    GRIP_WIDTH = ITEM[1]

    def _build_scenery(self):
        build_scenery(self.scene, "floor", floor_parts(-TABLE_HEIGHT))
        build_scenery(self.scene, "walls", wall_parts(-TABLE_HEIGHT), collision=False)
        build_scenery(self.scene, "workbench", table_parts((1.2, 1.4), TABLE_HEIGHT, color=(0.62, 0.6, 0.56, 1)),
                      Pose([-0.2, 0.0, 0.0], [1, 0, 0, 0]))

    def _make_layout(self, printer, scanner, bin_, start_z, start_yaw, goal_z, goal_yaw) -> SceneLayout:
        bed = printer * at(BED_X, 0.0, 0.0)
        start = tcp_down(bed.p[0], bed.p[1], start_z, start_yaw)
        goal = tcp_down(bin_.p[0], bin_.p[1], goal_z, goal_yaw)
        poses = {"printer": printer, "scanner": scanner, "bin": bin_}
        return SceneLayout(poses, start, goal)

    def _train_layout(self) -> SceneLayout:
        return self._make_layout(
            yaw_pose(0.0, -0.38, PRINTER_BASE[2] / 2), yaw_pose(0.0, 0.0, SCANNER_Z), yaw_pose(0.0, 0.40, 0.006),
            CARRY_Z, 0.0, CARRY_Z, 0.0,
        )

    def _draw_layout(self, rng) -> Optional[SceneLayout]:
        """One draw of a new scene; None when it breaks a rule (the caller draws again)."""
        train = self._train_layout()
        kept = (train.object_poses["printer"], train.object_poses["bin"], train.start_tcp.p[2], 0.0, train.goal_tcp.p[2], 0.0)
        fixtures = moved_or_kept(self.scene_seed, rng, lambda r: _draw_fixtures(r, train), kept)
        if fixtures is None:
            return None
        printer, bin_, start_z, start_yaw, goal_z, goal_yaw = fixtures
        scanner = draw_until(rng, lambda r: _draw_scanner(r, printer, bin_))
        if scanner is None:
            return None
        layout = self._make_layout(printer, scanner, bin_, start_z, start_yaw, goal_z, goal_yaw)
        item_pref, tcp_pref = self.preferred_poses(layout)
        a, b = (layout.start_tcp * CARRIED_OFFSET).p, (layout.goal_tcp * CARRIED_OFFSET).p
        path = np.vstack([segment_points(a, b), segment_points(a, item_pref.p), segment_points(item_pref.p, b)])
        hand = tcp_pref.p - 0.07 * tcp_pref.R[:, 2]  # the hand sits behind the TCP, along its -z
        # the gantry must leave every straight carry line free; the printer and the bin only the item's own
        # poses (both are low: lifting over them is the simple detour, and the training carry itself grazes the bin)
        if clearance(CATALOGUE.get("scanner"), scanner, path).min() < ITEM_CLEAR:
            return None
        for name in ("printer", "bin"):
            if clearance(CATALOGUE.get(name), layout.object_poses[name], np.vstack([a, b, item_pref.p])).min() < ITEM_CLEAR:
                return None
        if clearance(CATALOGUE.get("scanner"), scanner, hand).min() < 0.05:
            return None
        # the preference turns the gripper on its side: where it points, it must not stand in a fixture
        if any(gripper_clearance(CATALOGUE.get(n), layout.object_poses[n], tcp_pref) < GRIPPER_CLEAR for n in ("printer", "bin")):
            return None
        if not all(self._reachable(t) for t in (layout.start_tcp, layout.goal_tcp, tcp_pref)):
            return None
        return layout

    def _sample_preference(self, rng) -> Preference:
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        return Preference("scanner", float(rng.uniform(0.2, 0.32)), tuple(quat_about("z", yaw)))

    def _camera_poses(self):
        return {
            "cam_left": ((0.25, -1.0, 0.95), (-0.05, -0.12, 0.2)),
            "cam_right": ((-0.30, 1.0, 0.95), (0.05, 0.12, 0.2)),
            "cam_overhead": ((-0.45, 0.0, 1.55), (0.05, 0.0, 0.05)),
        }

    def _render_camera_pose(self):
        return (0.75, -1.05, 0.9), (-0.05, 0.0, 0.25)
