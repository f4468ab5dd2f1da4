"""OPA-CanInspection-v1: carry a can past a human inspector (the paper's main experiment)."""
from __future__ import annotations

import numpy as np

from opa_tasks.base import TCP_DOWN_Q, OPATaskEnv, SceneLayout, at, footprint, is_clear, tcp_down, yaw_pose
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
from opa_tasks.poses import Pose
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
BENCH_X = (-0.8, 0.28)  # workbench extent in x (its y extent is +-0.8)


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
    - start TCP x in [-0.12, 0.04], y in [-0.38, -0.25], z in [0.16, 0.28], label yaw -pi/2 +- 0.5
    - goal TCP x in [-0.12, 0.04], y in [0.25, 0.38], z in [0.16, 0.28], same yaw range;
      the pick-up / drop-off zones lie under the start / goal
    - inspector x in [0.38, 0.46], y in [-0.20, 0.20], facing yaw pi +- 0.4
    - each distractor within +-0.04 m of its nominal spot (no overlaps), yaw uniform in [-pi, pi]
    - ``randomize_preference``: distance in [0.28, 0.45] m, label yaw pi +- 0.6 in the inspector frame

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

    def _sample_layout(self, rng) -> SceneLayout:
        u = rng.uniform
        start = tcp_down(u(-0.12, 0.04), u(-0.38, -0.25), u(0.16, 0.28), LABEL_YAW + u(-0.5, 0.5))
        goal = tcp_down(u(-0.12, 0.04), u(0.25, 0.38), u(0.16, 0.28), LABEL_YAW + u(-0.5, 0.5))
        inspector = yaw_pose(u(0.38, 0.46), u(-0.2, 0.2), TORSO_Z, np.pi + u(-0.4, 0.4))
        # distractors: rejection-sample around their spots so none overlaps a zone, the can or another
        taken = [(start.p[:2], footprint(CATALOGUE.get("pickup_zone"))), (goal.p[:2], footprint(CATALOGUE.get("dropoff_zone")))]
        distractors = {}
        for name, (x0, y0, _) in DISTRACTOR_XY.items():
            r = footprint(CATALOGUE.get(name))
            for _ in range(50):
                xy = np.array([x0 + u(-0.04, 0.04), y0 + u(-0.04, 0.04)])
                if is_clear(xy, r, taken):
                    break
            else:
                xy = np.array([x0, y0])  # the nominal spot is clear of every zone position
            taken.append((xy, r))
            distractors[name] = (float(xy[0]), float(xy[1]), u(-np.pi, np.pi))
        return self._make_layout(start, goal, inspector, distractors)

    def _sample_preference(self, rng) -> Preference:
        yaw = np.pi + rng.uniform(-0.6, 0.6)
        return Preference("inspector", float(rng.uniform(0.28, 0.45)), (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))))

    def _camera_poses(self):
        return {
            "cam_left": ((-0.55, -0.85, 0.95), (0.1, -0.12, 0.15)),
            "cam_right": ((-0.55, 0.85, 0.95), (0.1, 0.12, 0.15)),
            "cam_overhead": ((-0.10, 0.0, 1.45), (0.05, 0.0, 0.0), 0.85),  # wider: the whole bench
        }

    def _render_camera_pose(self):
        return (-0.75, -1.35, 1.0), (0.05, 0.05, 0.15)
