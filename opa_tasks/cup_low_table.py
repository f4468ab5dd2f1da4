"""OPA-CupLowTable-v1: carry a cup of water upright across low tables, staying low."""
from __future__ import annotations

import numpy as np

from opa_tasks.base import OPATaskEnv, SceneLayout, at, tcp_down, yaw_pose
from opa_tasks.building import build_scenery, floor_parts, table_parts, wall_parts
from opa_tasks.catalogue import ObjectSpec, ShapePart, TaskCatalogue, register_catalogue, ring_markers, top_marker
from opa_tasks.poses import Pose
from opa_tasks.preference import Preference
from opa_tasks.registration import register_task

TASK_ID = "OPA-CupLowTable-v1"
FLOOR_Z = -0.75  # the robot stands on a 0.75 m pedestal whose top is world z = 0
LOW_TABLE_HEIGHT = 0.5  # low tables: their tops are at z = -0.25
TOP = (0.34, 0.34)
CUP_D, CUP_H = 0.074, 0.095
TABLES = ("start_table", "middle_table", "end_table")
TABLE_Y = (-0.40, 0.0, 0.40)
TABLE_X = -0.02
CARRY_Z = 0.15  # TCP height of the nominal (high) carry


def _low_table(name: str, first_id: int, color) -> ObjectSpec:
    """A low table; its frame is the centre of its top board (the surface is 2 cm above)."""
    board, *legs = table_parts(TOP, LOW_TABLE_HEIGHT, color=color)
    half = board.size[2] / 2
    return ObjectSpec(
        name, "preference", "box", board.size, radius=0.3, color=color, static=True, symmetry="box",
        markers=(top_marker(first_id, 0.09, half, x=0.1), top_marker(first_id + 1, 0.09, half, x=-0.1)),
        parts=tuple(ShapePart(p.shape, p.size, at(p.pose.p[0], p.pose.p[1], p.pose.p[2] + half), p.color) for p in legs),
    )


def make_catalogue() -> TaskCatalogue:
    water, mug = (0.25, 0.55, 1.0, 1), (0.15, 0.55, 0.6, 1)  # a teal mug, so it reads as a cup next to its white tags
    cup = ObjectSpec(
        "cup", "carried", "cylinder", (CUP_D, CUP_D, CUP_H), radius=0.08, color=mug, symmetry="cylinder_z",
        markers=ring_markers(80, 0.045, CUP_D / 2, -0.012),
        parts=(
            ShapePart("cylinder", (CUP_D * 0.88, CUP_D * 0.88, 0.004), at(0, 0, CUP_H / 2 - 0.012), water),  # water surface
            # handle between two markers (at -45 deg) so it hides neither
            ShapePart("box", (0.02, 0.014, 0.05), yaw_pose(0.7071 * (CUP_D / 2 + 0.01), -0.7071 * (CUP_D / 2 + 0.01), -0.01, -np.pi / 4), mug),
        ),
    )
    colors = ((0.55, 0.38, 0.25, 1), (0.45, 0.3, 0.2, 1), (0.55, 0.38, 0.25, 1))
    tables = tuple(_low_table(n, 90 + 2 * i, c) for i, (n, c) in enumerate(zip(TABLES, colors)))
    return register_catalogue(TaskCatalogue(TASK_ID, (cup,) + tables))


CATALOGUE = make_catalogue()
CARRIED_OFFSET = Pose([0.0, 0.0, 0.03], [0.0, 1.0, 0.0, 0.0])  # cup centre 3 cm past the TCP, upright


@register_task(TASK_ID)
class CupLowTableEnv(OPATaskEnv):
    """
    **Task Description:**
    The Panda, on a pedestal, carries a full cup of water (held upright from above) from the start
    table over the middle table to the end table; the three tables are low (tops 0.25 m below the
    robot's base). Hidden preference (default): stay low - pass 0.12 m above the middle table's top
    (distance from the cup centre to the centre of its top board); orientation is not part of
    the preference (``care_orientation=False``; the nominal carry is already upright).

    **Randomizations:** (``options={"scene": "new", "scene_seed": s}``; ``"train"`` is fixed)
    - each table x in [-0.06, 0.04], y within +-0.04 m of its nominal row position, yaw +-0.3
    - start TCP above the start table at z in [0.08, 0.22], goal TCP above the end table at z in [0.08, 0.22], yaw +-0.5
    - ``randomize_preference``: target one of the three tables, distance in [0.08, 0.2] m

    **Success Conditions:**
    - the cup ends within 5 cm of its goal position above the end table (``goal_reached``), and
    - at some step it was within 5 cm of the preferred distance to the target table (``preference_met_ever``).
    """

    CATALOGUE = CATALOGUE
    DEFAULT_PREFERENCE = Preference("middle_table", 0.12, (1.0, 0.0, 0.0, 0.0), care_orientation=False)
    CARRIED_OFFSET = CARRIED_OFFSET
    GRIP_WIDTH = CUP_D

    def _build_scenery(self):
        build_scenery(self.scene, "floor", floor_parts(FLOOR_Z))
        build_scenery(self.scene, "walls", wall_parts(FLOOR_Z), collision=False)
        grey = (0.35, 0.36, 0.4, 1)
        build_scenery(self.scene, "pedestal", (ShapePart("box", (0.3, 0.3, -FLOOR_Z), at(-0.615, 0, FLOOR_Z / 2), grey),))
        # a rug under the tables makes the low-table area read as a room, not a workshop
        build_scenery(self.scene, "rug", (ShapePart("box", (0.8, 1.5, 0.006), at(TABLE_X, 0, FLOOR_Z + 0.003), (0.55, 0.2, 0.2, 1)),))

    def _make_layout(self, tables, start_z, start_yaw, goal_z, goal_yaw) -> SceneLayout:
        top_z = FLOOR_Z + LOW_TABLE_HEIGHT - 0.02  # board centre
        poses = {n: yaw_pose(x, y, top_z, yaw) for n, (x, y, yaw) in zip(TABLES, tables)}
        s, g = poses["start_table"].p, poses["end_table"].p
        return SceneLayout(poses, tcp_down(s[0], s[1], start_z, start_yaw), tcp_down(g[0], g[1], goal_z, goal_yaw))

    def _train_layout(self) -> SceneLayout:
        return self._make_layout([(TABLE_X, y, 0.0) for y in TABLE_Y], CARRY_Z, 0.0, CARRY_Z, 0.0)

    def _sample_layout(self, rng) -> SceneLayout:
        u = rng.uniform
        tables = [(u(-0.06, 0.04), y + u(-0.04, 0.04), u(-0.3, 0.3)) for y in TABLE_Y]
        return self._make_layout(tables, u(0.08, 0.22), u(-0.5, 0.5), u(0.08, 0.22), u(-0.5, 0.5))

    def _sample_preference(self, rng) -> Preference:
        return Preference(str(rng.choice(TABLES)), float(rng.uniform(0.08, 0.2)), (1.0, 0.0, 0.0, 0.0), care_orientation=False)

    def _camera_poses(self):
        return {
            "cam_left": ((0.3, -1.0, 0.6), (-0.1, -0.05, -0.12)),
            "cam_right": ((0.3, 1.0, 0.6), (-0.1, 0.05, -0.12)),
            "cam_overhead": ((0.2, 0.0, 1.1), (-0.02, 0.0, -0.25)),
        }

    def _render_camera_pose(self):
        return (0.85, -1.1, 0.55), (-0.2, 0.0, -0.12)
