"""OPA-CupLowTable-v1: carry a cup of water upright across low tables, staying low."""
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
    rects_overlap,
    segment_points,
    tcp_down,
    wrap_angle,
    yaw_pose,
)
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

# --- new scenes (see the class docstring) ---
MIDDLE_MOVE = (0.2, 0.6)  # m, range of the middle table's displacement from its training spot
TABLE_BOX = ((-0.75, 0.15), (-0.75, 0.75))  # x, y ranges of a moved start / end table centre
TABLE_REACH = (0.4, 0.8)  # every table centre within this xy distance range of the robot base
CARRY_ZS = (0.05, 0.25)  # TCP height range of a moved start / goal (above the start / end table)
PEDESTAL_HALF = (0.15, 0.15)
MIN_MOVE = 0.3  # a moved start / goal is at least this far from its training pose
MIN_CARRY = 0.4  # m, start and goal at least this far apart (xy)
BASE_CLEAR = 0.25  # m, every straight carry line keeps this xy distance from the robot's base axis
CUP_CLEAR = 0.5 * float(np.hypot(CUP_D, CUP_H)) + 0.005  # cup centre to any table, along every carry line


def _draw_tables(rng, train: SceneLayout):
    """Moved tables (start / end under a moved start / goal, the middle one displaced), or None if a rule breaks."""
    u = rng.uniform
    (x0, x1), (y0, y1) = TABLE_BOX
    middle = displaced_xy(rng, (TABLE_X, TABLE_Y[1]), *MIDDLE_MOVE)
    tables = [(u(x0, x1), u(y0, y1), u(-np.pi, np.pi)), (middle[0], middle[1], u(-np.pi, np.pi)), (u(x0, x1), u(y0, y1), u(-np.pi, np.pi))]
    start_yaw = u(-np.pi, np.pi)
    start_z, goal_z, goal_yaw = u(*CARRY_ZS), u(*CARRY_ZS), wrap_angle(start_yaw + u(-MAX_CARRY_TURN, MAX_CARRY_TURN))
    start, goal = np.array([*tables[0][:2], start_z]), np.array([*tables[2][:2], goal_z])
    if np.linalg.norm(start - train.start_tcp.p) < MIN_MOVE or np.linalg.norm(goal - train.goal_tcp.p) < MIN_MOVE:
        return None
    if np.linalg.norm(start[:2] - goal[:2]) < MIN_CARRY:
        return None
    half = (TOP[0] / 2, TOP[1] / 2)
    for i, (x, y, yaw) in enumerate(tables):
        if not TABLE_REACH[0] <= np.hypot(x - ROBOT_BASE.p[0], y - ROBOT_BASE.p[1]) <= TABLE_REACH[1]:
            return None
        if rects_overlap((x, y), yaw, half, ROBOT_BASE.p[:2], 0.0, PEDESTAL_HALF, margin=0.04):
            return None
        for (x2, y2, yaw2) in tables[:i]:
            if rects_overlap((x, y), yaw, half, (x2, y2), yaw2, half, margin=0.04):
                return None
    return tables, start_z, start_yaw, goal_z, goal_yaw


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
    - middle table (the default target): moved from its training spot (-0.02, 0) by a distance
      uniform in [0.2, 0.6] m in a direction uniform in [-pi, pi), yaw U(-pi, pi) (a square top:
      turns by k * 90 deg look alike), no tilt
    - start and goal move in *every* new scene (the three 0.34 m tables fill the arm's reachable
      arc: the middle table cannot move 0.2 m with the other two in place): the start / end table
      centres uniform in x [-0.75, 0.15], y [-0.75, 0.75], yaw U(-pi, pi); the start / goal TCP above
      their centres at z [0.05, 0.25], cup yaw U(-pi, pi) at the start and within +-90 deg of it at
      the goal (so uniform too; no carry turns the wrist by more), each at least 0.3 m from its training
      pose, the two at least 0.4 m apart (xy)
    - every table centre 0.4-0.8 m (xy) from the robot base, the tops 4 cm clear of each other and
      of the robot's pedestal
    - a draw is rejected and redrawn (at most 200, then ``ValueError`` naming the task and seed;
      ``layout_tries`` = draws used) if the start, the goal or the default preference's preferred
      TCP pose is out of IK reach, if the cup on a straight line start -> goal, start -> preferred
      pose -> goal comes within 6.5 cm (its centre) of a table or within 0.25 m (xy) of the robot's
      base axis, or if no camera could find a tag of each table, the arm at its start pose and every
      object in the way (``OPATaskEnv._preference_objects_in_view``)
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

    def _draw_layout(self, rng) -> Optional[SceneLayout]:
        """One draw of a new scene; None when it breaks a rule (the caller draws again)."""
        train = self._train_layout()
        placed = draw_until(rng, lambda r: _draw_tables(r, train))
        if placed is None:
            return None
        tables, start_z, start_yaw, goal_z, goal_yaw = placed
        layout = self._make_layout(tables, start_z, start_yaw, goal_z, goal_yaw)
        cup_pref, tcp_pref = self.preferred_poses(layout)
        a, b = (layout.start_tcp * CARRIED_OFFSET).p, (layout.goal_tcp * CARRIED_OFFSET).p
        path = np.vstack([segment_points(a, b), segment_points(a, cup_pref.p), segment_points(cup_pref.p, b)])
        if np.linalg.norm(path[:, :2] - ROBOT_BASE.p[:2], axis=1).min() < BASE_CLEAR:
            return None  # the carry would pass through the robot's own pedestal
        for name in TABLES:
            if clearance(CATALOGUE.get(name), layout.object_poses[name], path).min() < CUP_CLEAR:
                return None
        if not all(self._reachable(t) for t in (layout.start_tcp, layout.goal_tcp, tcp_pref)):
            return None
        return layout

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
