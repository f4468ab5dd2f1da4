"""Scoring perception against simulator ground truth (`opa eval perception`): which objects a
camera really shows, and per object and frame the errors of the scene graph's pose and of the
marker-only pose.

Which objects *can* be seen is decided by `opa_tasks.visibility` from ground truth and the rendered
depth with this evaluation's thresholds (a marker is visible when its black square lies on the
rendered surface, faces the camera within ``MAX_GRAZING_DEG`` and spans at least
``MIN_MARKER_PX``), so the detection rate counts only objects a camera really shows.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from opa_tasks.poses import Pose
from opa_tasks.visibility import FINDABLE, VisibilityThresholds, visible_markers
from perception.camera import CameraView
from perception.depth import check_depth, depth_image_m
from perception.metrics import add_metric, rotation_error_deg, translation_error_mm
from perception.pipeline import PerceptionResult

# what a good detector can still find (looser than the conformance tests' "clearly visible"): the
# one definition is the tasks' (new scenes are only drawn where a camera could find the preference object)
EVAL_VISIBILITY = FINDABLE
MIN_MARKER_PX = FINDABLE.min_side_px  # projected black-square side below which a tag is not expected to be found
MAX_GRAZING_DEG = FINDABLE.max_angle_deg
VISIBLE_DEPTH_TOL_M = FINDABLE.depth_tol_m
ADD_THRESHOLD = 0.1  # x diameter


def visible_tags(view: CameraView, catalogue, gt: Dict[str, Pose],
                 th: VisibilityThresholds = EVAL_VISIBILITY) -> Dict[str, List[int]]:
    """Tags of each object that this camera really shows (ground truth + rendered depth)."""
    out: Dict[str, List[int]] = {}
    if view.depth_mm is None:
        return out
    depth = depth_image_m(check_depth(view.depth_mm, view.name).depth_mm)
    for m in visible_markers(catalogue, gt, view.name, view.K, view.T_cam_world, depth, th):
        out.setdefault(m.object_name, []).append(m.tag_id)
    return out


@dataclass
class ObjectRecord:
    name: str
    frame: str  # "rest" or "occluding"
    visible: bool
    detected: bool
    in_graph: bool
    fresh: bool
    translation_mm: float = float("nan")
    rotation_deg: float = float("nan")
    add_m: float = float("nan")
    add_ok: bool = False
    marker_translation_mm: float = float("nan")
    marker_rotation_deg: float = float("nan")
    icp_accepted: Optional[bool] = None


def score_frame(res: PerceptionResult, views, catalogue, gt, frame: str) -> List[ObjectRecord]:
    vis: Dict[str, List[int]] = {}
    for v in views:
        for name, tags in visible_tags(v, catalogue, gt).items():
            vis.setdefault(name, []).extend(tags)
    recs = []
    for obj in catalogue.objects:
        if obj.name not in gt:
            continue
        node, est = res.graph.get(obj.name), res.estimates.get(obj.name)
        r = ObjectRecord(obj.name, frame, obj.name in vis, est is not None, node is not None, bool(node and node.fresh))
        if node is not None:
            pts = catalogue.model_points(obj.name, 500, seed=1)
            r.translation_mm = translation_error_mm(node.pose, gt[obj.name])
            r.rotation_deg = rotation_error_deg(node.pose, gt[obj.name], obj.symmetry, obj.size)
            r.add_m = add_metric(node.pose, gt[obj.name], pts, obj.symmetry)
            r.add_ok = r.add_m < ADD_THRESHOLD * catalogue.diameter(obj.name)
        if est is not None:
            r.marker_translation_mm = translation_error_mm(est.marker_pose, gt[obj.name])
            r.marker_rotation_deg = rotation_error_deg(est.marker_pose, gt[obj.name], obj.symmetry, obj.size)
            r.icp_accepted = None if est.icp is None else est.icp.accepted
        recs.append(r)
    return recs


def _stats(recs: List[ObjectRecord]) -> dict:
    def q(vals, p):
        vals = [v for v in vals if np.isfinite(v)]
        return float(np.percentile(vals, p)) if vals else None

    visible = [r for r in recs if r.visible]
    posed = [r for r in recs if r.in_graph]
    hidden = [r for r in recs if not r.visible]
    icp = [r.icp_accepted for r in recs if r.icp_accepted is not None]
    return {
        "n_records": len(recs),
        "n_visible": len(visible),
        "detection_rate": float(np.mean([r.detected for r in visible])) if visible else None,
        "false_detection_rate_hidden": float(np.mean([r.detected for r in hidden])) if hidden else None,
        "translation_mm_median": q([r.translation_mm for r in posed], 50),
        "translation_mm_p90": q([r.translation_mm for r in posed], 90),
        "rotation_deg_median": q([r.rotation_deg for r in posed], 50),
        "rotation_deg_p90": q([r.rotation_deg for r in posed], 90),
        "add_success_rate": float(np.mean([r.add_ok for r in posed])) if posed else None,
        "marker_only_translation_mm_median": q([r.marker_translation_mm for r in recs], 50),
        "marker_only_rotation_deg_median": q([r.marker_rotation_deg for r in recs], 50),
        "icp_accept_rate": float(np.mean(icp)) if icp else None,
    }


def summary(recs: List[ObjectRecord], names: Sequence[str]) -> dict:
    """`overall` and `per_object` statistics of a list of records."""
    return {"overall": _stats(recs), "per_object": {n: _stats([r for r in recs if r.name == n]) for n in names}}
