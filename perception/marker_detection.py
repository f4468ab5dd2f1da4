"""tag36h11 marker detection in an RGB image.

Two back-ends are kept because the choice was made by measurement (docs/perception.md):
``aruco`` (OpenCV's aruco module, the default) and ``apriltag`` (pupil-apriltags, optional).
Both return corners in OpenCV's aruco order: the tag's top-left, top-right, bottom-right,
bottom-left as printed, in pixel coordinates with the centre of the top-left pixel at (0, 0).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import List

import numpy as np

from opa_tasks.arrays import to_numpy

BACKENDS = ("aruco", "apriltag")
APRILTAG_PIXEL_OFFSET = 0.5


@dataclass(frozen=True)
class MarkerDetection:
    """One detected tag: its id and the (4, 2) pixel corners (TL, TR, BR, BL of the printed tag)."""

    tag_id: int
    corners: np.ndarray
    camera: str = ""


def to_gray(rgb, field: str = "rgb") -> np.ndarray:
    """(H, W, 3) / (H, W, 4) / (H, W) uint8 image -> (H, W) uint8 grey; ValueError naming the problem."""
    import cv2

    img = to_numpy(rgb)
    if img.ndim == 4 and img.shape[0] == 1:  # a batch of one (ManiSkill's leading env dimension)
        img = img[0]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        gray = img
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        gray = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY) if img.dtype == np.uint8 else None
    else:
        raise ValueError(f"{field}: expected an image of shape (H, W, 3) or (H, W), got shape {tuple(img.shape)}")
    if img.dtype != np.uint8:
        raise ValueError(f"{field}: expected dtype uint8, got {img.dtype}")
    return np.ascontiguousarray(gray)


@lru_cache(maxsize=1)
def _aruco_detector():
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel corners matter: a 0.5 px corner error is ~1 mm at 0.6 m for a 4 cm tag.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMaxIterations = 30
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(dictionary, params)


@lru_cache(maxsize=1)
def _apriltag_detector():
    try:
        import pupil_apriltags
    except ImportError as exc:  # optional back-end
        raise ValueError("marker backend 'apriltag' needs the pupil-apriltags package (pip install pupil-apriltags)") from exc
    return pupil_apriltags.Detector(families="tag36h11", nthreads=1, quad_decimate=1.0, refine_edges=True)


def detect_markers(rgb, backend: str = "aruco", camera: str = "") -> List[MarkerDetection]:
    """All tag36h11 markers in ``rgb`` ((H, W, 3) uint8), sorted by tag id. No markers -> []."""
    gray = to_gray(rgb)
    if backend == "aruco":
        corners, ids, _ = _aruco_detector().detectMarkers(gray)
        found = [] if ids is None else [(int(i), c.reshape(4, 2)) for i, c in zip(ids.ravel(), corners)]
    elif backend == "apriltag":
        # pupil-apriltags wraps the other way round (TR, TL, BL, BR in the image): reorder to aruco's.
        # Its coordinates also put pixel centres at +0.5 (measured: a square edge at 99.5 reads 99.9).
        found = [(int(d.tag_id), np.asarray(d.corners)[[1, 0, 3, 2]] - APRILTAG_PIXEL_OFFSET) for d in _apriltag_detector().detect(gray)]
    else:
        raise ValueError(f"marker backend: unknown {backend!r}, allowed: {', '.join(BACKENDS)}")
    found.sort(key=lambda t: (t[0], float(t[1][:, 0].mean())))
    return [MarkerDetection(tag_id=i, corners=np.asarray(c, dtype=float), camera=camera) for i, c in found]
