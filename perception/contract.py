"""The pose-estimator contract: one scene's camera observation + the catalogue -> a `SceneGraph`.

An estimator is an object with `estimate(observation, catalogue) -> SceneGraph` (a class is
built with no arguments). `opa eval adaptation --poses` takes the two built-in ones below (the
marker + ICP pipeline, ground truth) or an outside one (`module:attr`, or an entry point of the
group `opa.perception`); docs/benchmark.md states the contract for authors. Units and frames are
the suite's everywhere: metres, world frame, quaternions wxyz; cameras in the OpenCV convention
(x right, y down, z forward), see `perception.camera.CameraView`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np

from opa_tasks.poses import Pose
from perception.camera import CameraView
from perception.scene_graph import SceneGraph, graph_from_poses


@dataclass(frozen=True)
class CameraObservation:
    """What an estimator is given for one scene, the robot at its start pose.

    views: every task camera (`CameraView`: rgb (H, W, 3) uint8, depth_mm (H, W) int16 millimetres
        (0: no reading), K (3, 3) OpenCV intrinsics in pixels, T_world_cam (4, 4) OpenCV camera ->
        world, metres); empty when the estimator says `uses_cameras = False` (nothing is rendered).
    raw: the ManiSkill observation the views were read from (sensor_data + sensor_param), or {}.
    ground_truth: the simulator's world poses of the objects. Only for oracle and noise-model
        estimators (ground truth itself, the example's noisy ground truth); a perception method
        that reads it is not evaluating perception.
    scene: the scene's label ("original", "new-<seed>", "<set>-<index>"); seed: a seed fixed by
        the run seed and the scene, for estimators that draw random numbers (deterministic runs).
    """

    views: Tuple[CameraView, ...]
    raw: dict = field(default_factory=dict)
    ground_truth: Dict[str, Pose] = field(default_factory=dict)
    scene: str = ""
    seed: int = 0


def uses_cameras(estimator) -> bool:
    """Whether `estimator` needs the camera views (rendered RGB-D): its `uses_cameras`, default yes."""
    return bool(getattr(estimator, "uses_cameras", True))


class GroundTruthEstimator:
    """The simulator's poses (`--poses gt`): the upper bound every estimator is compared with."""

    uses_cameras = False

    def estimate(self, observation: CameraObservation, catalogue) -> SceneGraph:
        return graph_from_poses(catalogue, observation.ground_truth, "ground_truth")


class MarkerIcpEstimator:
    """The suite's perception (`--poses perception`): fiducial markers -> PnP -> depth ICP, one frame."""

    uses_cameras = True

    def estimate(self, observation: CameraObservation, catalogue) -> SceneGraph:
        from perception.pipeline import scene_graph_from_observation

        return scene_graph_from_observation(observation.raw, catalogue)


def check_scene_graph(graph, catalogue, who: str) -> SceneGraph:
    """What an estimator returned, checked: a SceneGraph of catalogue objects with finite poses
    (ValueError naming the estimator `who`, the object and what was expected)."""
    if not isinstance(graph, SceneGraph):
        raise ValueError(f"{who}: estimate() returned {type(graph).__name__}, expected perception.scene_graph.SceneGraph")
    names = set(catalogue.names())
    for node in graph.nodes:
        if node.name not in names:
            raise ValueError(f"{who}: object {node.name!r} is not in the catalogue {sorted(names)}")
        pose = node.pose
        if not isinstance(pose, Pose):
            raise ValueError(f"{who}: object {node.name!r}: pose is {type(pose).__name__}, expected opa_tasks.poses.Pose")
        if not (np.isfinite(pose.p).all() and np.isfinite(pose.q).all()):
            raise ValueError(f"{who}: object {node.name!r}: pose has non-finite values (p {pose.p}, q {pose.q})")
    return graph


def observation_for(env, obs: Optional[dict], scene: str, seed: int, uses_cameras: bool) -> CameraObservation:
    """The `CameraObservation` of the env's current state (its reset observation `obs`)."""
    from perception.camera import camera_views

    views = tuple(camera_views(obs)) if uses_cameras else ()
    return CameraObservation(views, dict(obs) if uses_cameras else {}, dict(env.unwrapped.ground_truth_poses()),
                             scene, int(seed))
