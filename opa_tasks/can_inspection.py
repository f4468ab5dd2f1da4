"""OPA-CanInspection-v1: carry a can past a human inspector (the paper's main experiment)."""
from __future__ import annotations

import numpy as np

from typing import Optional

from opa_tasks.base import (
    MAX_CARRY_TURN,
    ROBOT_BASE,
    TCP_DOWN_Q,
    OPATaskEnv,
    SceneLayout,
    at,
    clearance,
    displaced_xy,
    draw_until,
    footprint,
    is_clear,
    moved_or_kept,
    rects_overlap,
    segment_points,
    tcp_down,
    wrap_angle,
    yaw_of,
    yaw_pose,
)
from opa_tasks.building import build_scenery, floor_parts, table_parts, wall_parts
from opa_tasks.catalogue import (
    ObjectSpec,
    ShapePart,
    TaskCatalogue,
    face_marker,
    max_tag_size,
    register_catalogue,
    ring_markers,
    top_marker,
)
from opa_tasks.poses import Pose, quat_about
from opa_tasks.preference import Preference
from opa_tasks.registration import register_task

TASK_ID = "OPA-CanInspection-v1"
TABLE_HEIGHT = 0.75  # table top is world z = 0, the floor is at z = -TABLE_HEIGHT
CAN_D, CAN_H = 0.074, 0.13
CAN_TAG = 0.045
TORSO = (0.22, 0.42, 0.56)
TORSO_Z = 0.40  # torso centre above the table top (a standing adult's chest)


def _box_distractor(name, size, color, first_id):
    x, y, z = size
    return ObjectSpec(
        name, "distractor", "box", size, radius=0.5 * float(np.linalg.norm(size)) + 0.05,
        markers=(top_marker(first_id, max_tag_size(min(x, y)) * 0.95, z / 2),
                 face_marker(first_id + 1, max_tag_size(min(x, z)) * 0.95, (0, -y / 2, 0), (0, -1, 0)),
                 face_marker(first_id + 2, max_tag_size(min(x, z)) * 0.95, (0, y / 2, 0), (0, 1, 0))),
        symmetry="box", color=color, mass=0.5,
    )


def _cyl_distractor(name, d, h, color, first_id):
    return ObjectSpec(
        name, "distractor", "cylinder", (d, d, h), radius=0.5 * float(np.hypot(d, h)) + 0.05,
        markers=(top_marker(first_id, max_tag_size(d / np.sqrt(2)) * 0.95, h / 2),),
        symmetry="cylinder_z", color=color, mass=0.3,
    )


def make_catalogue() -> TaskCatalogue:
    tx, ty, tz = TORSO
    skin, vest, trousers, helmet = (0.86, 0.69, 0.56, 1), (0.98, 0.5, 0.08, 1), (0.15, 0.2, 0.35, 1), (1.0, 0.85, 0.1, 1)
    legs_h = TABLE_HEIGHT + TORSO_Z - tz / 2
    inspector = ObjectSpec(
        "inspector", "preference", "box", TORSO, radius=0.45,
        markers=(
            face_marker(10, 0.14, (tx / 2, 0.0, 0.06), (1, 0, 0)),
            face_marker(11, 0.14, (-tx / 2, 0.0, 0.06), (-1, 0, 0)),
            top_marker(12, 0.1, tz / 2 + 0.17 + 0.07),
            # on the outer faces of the arms, seen by the side cameras
            face_marker(15, 0.068, (0.0, -ty / 2 - 0.095, 0.05), (0, -1, 0)),
            face_marker(16, 0.068, (0.0, ty / 2 + 0.095, 0.05), (0, 1, 0)),
        ),
        color=vest, static=True,
        parts=(
            ShapePart("sphere", (0.19, 0.19, 0.19), at(0, 0, tz / 2 + 0.13), skin),  # head
            ShapePart("cylinder", (0.23, 0.23, 0.07), at(0, 0, tz / 2 + 0.17 + 0.035), helmet),  # hard hat
            ShapePart("box", (0.09, 0.09, 0.5), at(0.0, ty / 2 + 0.05, 0.0), vest),  # arms
            ShapePart("box", (0.09, 0.09, 0.5), at(0.0, -ty / 2 - 0.05, 0.0), vest),
            ShapePart("box", (0.18, 0.34, legs_h), at(0, 0, -tz / 2 - legs_h / 2), trousers),
        ),
    )
    zone_tag = 0.1
    zones = [
        ObjectSpec(name, "fixture", "box", (0.16, 0.16, 0.004), radius=0.12,
                   markers=(top_marker(tid, zone_tag, 0.002),), symmetry="box", color=color, static=True)
        for name, tid, color in (("pickup_zone", 13, (0.2, 0.7, 0.3, 1)), ("dropoff_zone", 14, (0.95, 0.55, 0.1, 1)))
    ]
    can = ObjectSpec(
        "can", "carried", "cylinder", (CAN_D, CAN_D, CAN_H), radius=0.08,
        markers=ring_markers(0, CAN_TAG, CAN_D / 2, -0.02),
        symmetry="cylinder_z", color=(0.75, 0.1, 0.1, 1),
        parts=(ShapePart("cylinder", (CAN_D * 0.92, CAN_D * 0.92, 0.006), at(0, 0, CAN_H / 2 + 0.003), (0.8, 0.8, 0.82, 1)),),
    )
    distractors = (
        _box_distractor("toolbox", (0.26, 0.14, 0.12), (0.8, 0.15, 0.15, 1), 20),
        _box_distractor("parts_bin", (0.15, 0.15, 0.10), (0.15, 0.3, 0.8, 1), 23),
        _cyl_distractor("bottle", 0.085, 0.22, (0.2, 0.65, 0.3, 1), 26),
        _cyl_distractor("tape_roll", 0.12, 0.06, (0.95, 0.85, 0.2, 1), 27),
        _box_distractor("gauge_block", (0.085, 0.085, 0.085), (0.55, 0.3, 0.7, 1), 28),
    )
    return register_catalogue(TaskCatalogue(TASK_ID, (can, inspector, *zones, *distractors)))


CATALOGUE = make_catalogue()
# can centre 4 cm past the TCP (fingers hold its upper part), can z up when the TCP points down
CARRIED_OFFSET = Pose([0.0, 0.0, 0.04], TCP_DOWN_Q)
CARRY_Z = 0.22  # TCP height of the nominal carry
LABEL_YAW = -np.pi / 2  # nominal carry: the can's label (+x) faces -y, away from the inspector

# nominal (training-scene) resting positions of the distractors: (x, y, yaw)
DISTRACTOR_XY = {
    "toolbox": (-0.37, -0.55, 0.2),
    "parts_bin": (0.12, -0.62, 0.0),
    "bottle": (0.12, 0.56, 0.0),
    "tape_roll": (-0.34, 0.52, 0.0),
    "gauge_block": (0.14, 0.06, 0.4),
}
# workbench extent in x: its far edge (0.28 before the paper-scale scenes) is as close to the carry
# as the training distractors allow (the gauge block's corner is at x = 0.196), so that the inspector,
# who stands beyond it, can come within the arm's reach (the preferred pose is 0.35 m from their torso)
BENCH_X = (-0.8, 0.20)
BENCH_Y = 0.8  # and half its extent in y

# --- new scenes (see the class docstring) ---
INSPECTOR_XY = (0.42, 0.0)  # training pose of the inspector's torso centre
PREF_MOVE = (0.2, 0.6)  # m, range of the inspector's displacement from its training pose
MAX_LEAN = np.deg2rad(20.0)  # forward / backward lean of the whole body, about the feet
LEGS_HALF = (0.09, 0.17)  # half extents of the legs box in the inspector frame
LEGS_GAP = 0.03  # m, the legs stand at least this far off the bench's edge
FEET_BELOW = TORSO_Z + TABLE_HEIGHT  # torso centre to the soles, along the body axis
CARRY_BOX = ((-0.45, 0.0), (-0.65, 0.65), (0.15, 0.40))  # x, y, z ranges of a moved start / goal TCP
MIN_MOVE = 0.3  # a moved start / goal is at least this far from its training pose
MIN_CARRY = 0.35  # m, start and goal at least this far apart (xy)
ARM_CLEAR = (0.3, 0.8)  # start / goal within this xy distance range of the robot base (not over it, not past reach)
BASE_CLEAR = 0.2  # m, footprint of the robot's base column (distractors keep off it)
CAN_CLEAR = 0.5 * float(np.hypot(CAN_D, CAN_H)) + 0.01  # can centre to any static body, along every carry line
DISTRACTOR_TRIES = 30


# The authors' five exp1 test scenes (Alvinosaur/opa_comparison, src/exp1/globals.py @ 1c0ab3d, index 1-5;
# poses in their Panda base frame), mapped onto this bench: each scene's change *relative to their
# training scene* (index 0) is mirrored in y (their carry runs +y -> -y, ours -y -> +y) and applied to
# our training scene, then adjusted as little as needed to be reachable and collision-free here:
# - start / goal (scenes 3-5 move them): displacements applied, clamped into CARRY_BOX and pushed
#   out to 0.3 m from the robot base; the can stays upright and takes the turn about the vertical of
#   their start orientation change (their grasps are arbitrary rotations, ours is a top grasp).
# - inspector: their horizontal displacement is applied to the torso centre (their height change is
#   dropped: our inspector stands on the floor); their orientation change is split into a turn about
#   the vertical (the facing change) and a tilt, whose forward part becomes the lean, clipped to
#   +-20 deg (the sideways part is dropped); then the nearest admissible pose is taken: torso shifted
#   on a 2 cm grid and facing turned in 10 deg steps, cost = shift + 0.2 m per 45 deg of turn, where
#   the legs clear the bench and the reach / clearance rules of `_carry_ok` hold.
# - distractors (they have none): our training spots; one breaking a rule moves to the nearest
#   (2 cm grid) spot that does not.
# Rows: start TCP xyz, goal TCP xyz, can label yaw (deg), inspector torso xy, facing yaw (deg),
# lean (deg), distractors moved from DISTRACTOR_XY. Mapped values and adjustments: docs/tasks.md.
PAPER_SCENES = (
    # 1: inspector +0.30 y, turned +21.9 deg, lean +48.9 -> +20
    ((0.0, -0.32, 0.22), (0.0, 0.32, 0.22), -90.0, (0.42, 0.30), -158.1, 20.0, {}),
    # 2: inspector -0.10 y -> shifted +0.02 x, turned -16.5 deg, lean -8.3
    ((0.0, -0.32, 0.22), (0.0, 0.32, 0.22), -90.0, (0.44, -0.10), 163.5, -8.3, {}),
    # 3: start (0.40, 0.43, 0.40) -> x clamped to 0; goal (-0.30, -0.155, 0.82) -> z clamped to 0.40;
    #    inspector (0.32, 0.20) -> shifted (+0.10, -0.10), turned +99.9 -> +89.9 deg, lean +84.9 -> +20
    ((0.0, 0.43, 0.40), (-0.30, -0.155, 0.40), 30.8, (0.42, 0.10), -90.1, 20.0,
     {"bottle": (0.14, 0.58, 0.0), "gauge_block": (0.12, 0.04, 0.4)}),
    # 4: start / goal as 3; inspector (-0.18, 0.10) -> shifted +0.42 x, turned -7.8 deg, lean +117.6 -> +20
    ((0.0, 0.43, 0.40), (-0.30, -0.155, 0.40), 118.1, (0.24, 0.10), 172.2, 20.0,
     {"bottle": (0.14, 0.58, 0.0), "gauge_block": (0.12, 0.06, 0.4)}),
    # 5: start (-0.80, -0.17, 0.50) -> clamped to x -0.45, z 0.40, then out to 0.3 m from the base;
    #    goal (-0.10, -0.155, -0.28) -> z clamped to 0.15; inspector (0.02, -0.05) -> shifted
    #    (+0.40, +0.08), turned -77.9 -> -87.9 deg, lean -23.8 -> -20
    ((-0.406, -0.215, 0.40), (-0.10, -0.155, 0.15), 94.7, (0.42, 0.03), 92.1, -20.0, {"gauge_block": (0.04, 0.02, 0.4)}),
)


def inspector_pose(x: float, y: float, yaw: float, lean: float = 0.0) -> Pose:
    """Torso-centre pose of an inspector facing `yaw` (rad), leaning `lean` (rad, + = forward) with the soles on the floor.

    The torso centre is at (x, y); the body pivots about the soles, so its height drops with the lean.
    """
    rot = yaw_pose(0, 0, 0, yaw) * Pose(np.zeros(3), quat_about("y", lean))
    return Pose(np.array([x, y, FEET_BELOW * np.cos(lean) - TABLE_HEIGHT]), rot.q)


def _half_extents(spec, yaw: float):
    """Half extents (x, y) in the world of an object's main body turned `yaw` about z (a cylinder: its radius)."""
    hx, hy = spec.size[0] / 2, spec.size[1] / 2
    if spec.shape == "cylinder":
        return hx, hx
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return c * hx + s * hy, s * hx + c * hy


def _carry_pair(rng, train: SceneLayout):
    """A moved (start, goal) TCP pair, or None if the two are too close or either breaks a rule."""
    start_yaw = rng.uniform(-np.pi, np.pi)
    goal_yaw = wrap_angle(start_yaw + rng.uniform(-MAX_CARRY_TURN, MAX_CARRY_TURN))
    start, goal = _carry_pose(rng, train.start_tcp, start_yaw), _carry_pose(rng, train.goal_tcp, goal_yaw)
    if start is None or goal is None or np.linalg.norm(start.p[:2] - goal.p[:2]) < MIN_CARRY:
        return None
    return start, goal


def _carry_pose(rng, train: Pose, yaw: float) -> Optional[Pose]:
    """A start / goal TCP drawn uniformly in CARRY_BOX, >= MIN_MOVE from `train`, can yaw `yaw`; None if it breaks a rule."""
    (x0, x1), (y0, y1), (z0, z1) = CARRY_BOX
    p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(z0, z1)])
    r = np.linalg.norm(p[:2] - ROBOT_BASE.p[:2])
    if np.linalg.norm(p - train.p) < MIN_MOVE or not ARM_CLEAR[0] <= r <= ARM_CLEAR[1]:
        return None
    return tcp_down(*p, yaw)


@register_task(TASK_ID)
class CanInspectionEnv(OPATaskEnv):
    """
    **Task Description:**
    The Panda carries a can (held from above, label = the marker facing the can's +x) from the
    pick-up zone to the drop-off zone on a workbench. A human inspector (torso, arms, head, hard
    hat; a static body proxy) stands at the far edge of the bench, facing the robot; five
    distractors of different sizes (toolbox, parts bin, bottle, tape roll, gauge block) stand on the
    bench. Hidden preference (default): present the can 0.35 m from the inspector's torso with its
    label facing them (relative orientation = 180 deg about the inspector's z).

    **Randomizations:** (``options={"scene": "new", "scene_seed": s}``; ``"train"`` is fixed)
    - inspector: torso centre moved from its training spot (0.42, 0) by a distance uniform in
      [0.2, 0.6] m in a direction uniform in [-pi, pi), facing yaw pi + U(-pi, pi), leaning
      U(-20, 20) deg forward / backward (pivoting about the soles, which stay on the floor); kept
      only where the legs cross the bench top 3 cm or more outside it (the inspector stands beyond
      its far edge x = 0.20 and may lean over it). Accepted turns are mostly towards or away from
      the carry: a sideways inspector's arm is usually where the preferred pose would be (rejected)
    - start and goal: for every even ``scene_seed`` (half of any run of consecutive seeds), each
      TCP uniform in x [-0.45, 0.0], y [-0.65, 0.65], z [0.15, 0.40], pointing down, can yaw
      U(-pi, pi) at the start and within +-90 deg of it at the goal (so uniform too; no carry turns
      the wrist by more), at least 0.3 m from its training pose, 0.3-0.8 m (xy) from the robot base, the two
      at least 0.35 m apart; odd seeds keep the training start and goal. The pick-up / drop-off
      zones lie under them
    - distractors: each at a uniformly drawn free spot of the bench, yaw U(-pi, pi): off the robot's
      base column, the zones, the other distractors, the straight carry lines start -> goal,
      start -> preferred pose -> goal (can radius + 2 cm) and the space under the inspector
    - a draw is rejected and redrawn (at most 200, then ``ValueError`` naming the task and seed;
      ``layout_tries`` = draws used) if the start, the goal or the default preference's preferred
      TCP pose is out of IK reach, if the can on any of those straight lines comes within 8.5 cm of
      the inspector's body (its centre to a part), or the hand at the preferred pose within 5 cm
      of it, or if no camera could find a tag of the inspector, the arm at its start pose and every
      object in the way (``OPATaskEnv._preference_objects_in_view``)
    - ``randomize_preference``: distance in [0.28, 0.45] m, label yaw pi +- 0.6 in the inspector frame
    - ``scene_set("paper")``: the authors' five exp1 test scenes mapped onto this bench (see
      ``PAPER_SCENES``)

    **Success Conditions:**
    - the can ends within 5 cm of its goal position above the drop-off zone (``goal_reached``), and
    - at some step the can was within 5 cm of the preferred distance to the inspector with an
      orientation error below 0.35 rad (``preference_met_ever``).
    """

    CATALOGUE = CATALOGUE
    DEFAULT_PREFERENCE = Preference("inspector", 0.35, (0.0, 0.0, 0.0, 1.0))
    CARRIED_OFFSET = CARRIED_OFFSET
    GRIP_WIDTH = CAN_D
    CAMERA_FOV = 0.72  # a little narrower than the default: larger can tags, the bench still in view

    def _build_scenery(self):
        build_scenery(self.scene, "floor", floor_parts(-TABLE_HEIGHT))
        build_scenery(self.scene, "walls", wall_parts(-TABLE_HEIGHT), collision=False)
        build_scenery(self.scene, "workbench", table_parts((BENCH_X[1] - BENCH_X[0], 1.6), TABLE_HEIGHT, color=(0.62, 0.6, 0.56, 1)),
                      Pose([sum(BENCH_X) / 2, 0.0, 0.0], [1, 0, 0, 0]))

    def _make_layout(self, start, goal, inspector, distractors) -> SceneLayout:
        poses = {
            "inspector": inspector,
            "pickup_zone": yaw_pose(start.p[0], start.p[1], 0.002),
            "dropoff_zone": yaw_pose(goal.p[0], goal.p[1], 0.002),
        }
        for name, (x, y, yaw) in distractors.items():
            h = CATALOGUE.get(name).size[2]
            poses[name] = yaw_pose(x, y, h / 2 + 1e-3, yaw)
        return SceneLayout(poses, start, goal)

    def _train_layout(self) -> SceneLayout:
        return self._make_layout(
            tcp_down(0.0, -0.32, CARRY_Z, LABEL_YAW), tcp_down(0.0, 0.32, CARRY_Z, LABEL_YAW),
            yaw_pose(0.42, 0.0, TORSO_Z, np.pi), DISTRACTOR_XY,
        )

    def _draw_layout(self, rng) -> Optional[SceneLayout]:
        """One draw of a new scene; None when it breaks a rule (the caller draws again)."""
        train = self._train_layout()
        ends = moved_or_kept(self.scene_seed, rng, lambda r: _carry_pair(r, train), (train.start_tcp, train.goal_tcp))
        if ends is None:
            return None
        start, goal = ends
        inspector = draw_until(rng, self._draw_inspector)
        if inspector is None:
            return None
        corridor = self._carry_ok(start, goal, inspector)
        if corridor is None:
            return None
        distractors = self._place_distractors(rng, corridor, inspector)
        return None if distractors is None else self._make_layout(start, goal, inspector, distractors)

    def _carry_ok(self, start: Pose, goal: Pose, inspector: Pose):
        """The can's (start, goal, preferred) positions if start, goal and the preferred TCP pose are reachable and
        the straight lines start -> goal, start -> preferred -> goal (and the hand there) clear the inspector; else None."""
        can_pref, tcp_pref = self.preferred_poses(self._make_layout(start, goal, inspector, DISTRACTOR_XY))
        spec = CATALOGUE.get("inspector")
        a, b = (start * CARRIED_OFFSET).p, (goal * CARRIED_OFFSET).p
        path = np.vstack([segment_points(a, b), segment_points(a, can_pref.p), segment_points(can_pref.p, b)])
        hand = tcp_pref.p - 0.07 * tcp_pref.R[:, 2]  # the hand sits behind the TCP, along its -z
        if clearance(spec, inspector, path).min() < CAN_CLEAR or clearance(spec, inspector, hand).min() < 0.05:
            return None
        if not (self._reachable(start) and self._reachable(goal) and self._reachable(tcp_pref)):
            return None
        return a, b, can_pref.p

    def _draw_inspector(self, rng) -> Optional[Pose]:
        """The inspector moved PREF_MOVE from its training pose, any facing, leaning; None if the legs would cross the bench."""
        xy = displaced_xy(rng, INSPECTOR_XY, *PREF_MOVE)
        inspector = inspector_pose(xy[0], xy[1], np.pi + rng.uniform(-np.pi, np.pi), rng.uniform(-MAX_LEAN, MAX_LEAN))
        return inspector if self._inspector_ok(inspector) else None

    def _inspector_ok(self, inspector: Pose) -> bool:
        """The legs stand off the bench (they cross its top outside it) and the inspector stays on the floor by it."""
        axis = inspector.R[:, 2]
        s = inspector.p[2] / axis[2]  # along the body axis down to the bench top (z = 0)
        legs_xy = inspector.p[:2] - s * axis[:2]
        bench = ((BENCH_X[0] + BENCH_X[1]) / 2, 0.0), 0.0, ((BENCH_X[1] - BENCH_X[0]) / 2, BENCH_Y)
        return not rects_overlap(legs_xy, yaw_of(inspector), LEGS_HALF, *bench, margin=LEGS_GAP)

    def _distractor_taken(self, corridor):
        """Footprints a distractor keeps off: the robot's base column and the two zones."""
        a, b, _ = corridor
        return [(np.array(ROBOT_BASE.p[:2]), BASE_CLEAR), (np.asarray(a)[:2], footprint(CATALOGUE.get("pickup_zone"))),
                (np.asarray(b)[:2], footprint(CATALOGUE.get("dropoff_zone")))]

    def _distractor_ok(self, name: str, xy, yaw: float, taken, corridor, inspector: Pose) -> bool:
        """A distractor at `xy` turned `yaw` stands on the bench, clear of `taken`, off the straight carry lines and not under the inspector."""
        spec = CATALOGUE.get(name)
        r, h = footprint(spec), spec.size[2]
        ex, ey = _half_extents(spec, yaw)
        if not (BENCH_X[0] + ex <= xy[0] <= BENCH_X[1] - ex and abs(xy[1]) <= BENCH_Y - ey) or not is_clear(xy, r, taken):
            return False
        # off the straight carry lines wherever the can would come down to the distractor's height
        a, b, pref = corridor
        line = np.vstack([segment_points(a, b), segment_points(a, pref), segment_points(pref, b)])
        low = line[line[:, 2] - CAN_H / 2 < h + 0.02]
        if len(low) and np.linalg.norm(low[:, :2] - xy, axis=1).min() < r + CAN_D / 2 + 0.02:
            return False
        column = segment_points([xy[0], xy[1], 0.0], [xy[0], xy[1], h], step=0.03)
        return clearance(CATALOGUE.get("inspector"), inspector, column).min() >= r + 0.02

    def _place_distractors(self, rng, corridor, inspector):
        """Every distractor at a uniformly drawn free spot of the bench (any yaw), or None if one finds none."""
        taken, out = self._distractor_taken(corridor), {}
        for name in DISTRACTOR_XY:
            r = footprint(CATALOGUE.get(name))
            for _ in range(DISTRACTOR_TRIES):
                xy = np.array([rng.uniform(BENCH_X[0] + r, BENCH_X[1] - r), rng.uniform(-BENCH_Y + r, BENCH_Y - r)])
                yaw = rng.uniform(-np.pi, np.pi)
                if self._distractor_ok(name, xy, yaw, taken, corridor, inspector):
                    break
            else:
                return None
            taken.append((xy, r))
            out[name] = (float(xy[0]), float(xy[1]), float(yaw))
        return out

    SCENE_SETS = ("paper",)

    def _scene_set_layouts(self, name: str):
        layouts = []
        for start, goal, label, xy, facing, lean, moved in PAPER_SCENES:
            yaw = np.deg2rad(label)
            inspector = inspector_pose(xy[0], xy[1], np.deg2rad(facing), np.deg2rad(lean))
            layouts.append(self._make_layout(tcp_down(*start, yaw), tcp_down(*goal, yaw), inspector, {**DISTRACTOR_XY, **moved}))
        return layouts

    def _sample_preference(self, rng) -> Preference:
        yaw = np.pi + rng.uniform(-0.6, 0.6)
        return Preference("inspector", float(rng.uniform(0.28, 0.45)), tuple(quat_about("z", yaw)))

    def _camera_poses(self):
        return {
            "cam_left": ((-0.55, -0.85, 0.95), (0.1, -0.12, 0.15)),
            "cam_right": ((-0.55, 0.85, 0.95), (0.1, 0.12, 0.15)),
            "cam_overhead": ((-0.10, 0.0, 1.45), (0.05, 0.0, 0.0), 0.85),  # wider: the whole bench
        }

    def _render_camera_pose(self):
        return (-0.75, -1.35, 1.0), (0.05, 0.05, 0.15)
