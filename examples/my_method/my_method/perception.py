"""A noisy-ground-truth pose estimator: the simulator's poses plus Gaussian error.

A stand-in for a perception module of known accuracy (here 5 mm per axis, 2 degrees per axis).
It reads `observation.ground_truth`, which a real perception method must not; a real one reads
`observation.views` (RGB, depth in mm, intrinsics K, OpenCV camera -> world extrinsics).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from opa_tasks.poses import Pose
from perception.contract import CameraObservation
from perception.scene_graph import graph_from_poses
from perception.scene_graph import SceneGraph


class NoisyGroundTruth:
    uses_cameras = False  # it renders nothing (True, the default, gives it every camera's RGB-D frame)
    pos_std_m = 0.005
    rot_std_deg = 2.0

    def estimate(self, observation: CameraObservation, catalogue) -> SceneGraph:
        rng = np.random.default_rng(observation.seed)  # one seed per scene: deterministic runs
        poses = {}
        for name, pose in observation.ground_truth.items():
            turn = Rotation.from_rotvec(np.radians(self.rot_std_deg) * rng.standard_normal(3))
            poses[name] = Pose.from_rotation(turn * pose.rotation, pose.p + self.pos_std_m * rng.standard_normal(3))
        return graph_from_poses(catalogue, poses, source="perception")
