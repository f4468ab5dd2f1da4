"""OPA-ScanItem-v1: carry a printed item from a 3D printer to a cleaning bin, under a scanner (the paper's example)."""
from __future__ import annotations

import numpy as np

from opa_tasks.base import OPATaskEnv, SceneLayout, at, tcp_down, yaw_pose
from opa_tasks.building import build_scenery, floor_parts, table_parts, wall_parts
from opa_tasks.catalogue import ObjectSpec, ShapePart, TaskCatalogue, face_marker, register_catalogue, ring_markers, top_marker
from opa_tasks.poses import Pose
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
    - printer x in [-0.08, 0.08], y in [-0.44, -0.34], yaw +-0.3; start TCP above its bed, z in [0.20, 0.26], yaw +-0.4
    - scanner (with its gantry) x in [-0.06, 0.06], y in [-0.08, 0.08], yaw +-0.3
    - bin x in [-0.10, 0.04], y in [0.34, 0.42], yaw +-0.3; goal TCP above it, z in [0.22, 0.28], yaw +-0.4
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

    def _sample_layout(self, rng) -> SceneLayout:
        u = rng.uniform
        return self._make_layout(
            yaw_pose(u(-0.08, 0.08), u(-0.44, -0.34), PRINTER_BASE[2] / 2, u(-0.3, 0.3)),
            yaw_pose(u(-0.06, 0.06), u(-0.08, 0.08), SCANNER_Z, u(-0.3, 0.3)),
            yaw_pose(u(-0.10, 0.04), u(0.34, 0.42), 0.006, u(-0.3, 0.3)),
            u(0.20, 0.26), u(-0.4, 0.4), u(0.22, 0.28), u(-0.4, 0.4),
        )

    def _sample_preference(self, rng) -> Preference:
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        return Preference("scanner", float(rng.uniform(0.2, 0.32)), (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))))

    def _camera_poses(self):
        return {
            "cam_left": ((0.25, -1.0, 0.95), (-0.05, -0.12, 0.2)),
            "cam_right": ((-0.30, 1.0, 0.95), (0.05, 0.12, 0.2)),
            "cam_overhead": ((-0.45, 0.0, 1.55), (0.05, 0.0, 0.05)),
        }

    def _render_camera_pose(self):
        return (0.75, -1.05, 0.9), (-0.05, 0.0, 0.25)
