"""Perception: tag36h11 markers -> PnP -> depth check -> ICP -> tracking -> SceneGraph (docs/perception.md).

Entry points: ``perception.pipeline.scene_graph_from_observation`` (a ManiSkill rgbd observation
and the task catalogue -> ``perception.scene_graph.SceneGraph``) and
``perception.pipeline.ground_truth_scene_graph`` (the same structure from simulator state).
Importing this package is cheap: OpenCV and open3d are imported where they are used.
"""
