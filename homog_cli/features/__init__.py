"""Features (OpenCV), by job: ``detection`` (grey conversion, detectors, the registration scale),
``matching`` (nearest neighbours, ratio test, guided matching), ``tracking`` (corners tracked at
full resolution under a known H) and ``drawing`` (a picture of correspondences). Knows OpenCV,
not files. This face hands on the names callers use."""

from __future__ import annotations

from .detection import DETECTORS, MIN_FEATURE_SIDE, Keypoints, detect, detection_scale, registration_scale, to_bgr8, to_grey
from .drawing import draw_matches
from .matching import Matches, descriptor_distance, guided_match, knn_l2, match, radius_pairs
from .tracking import (CORNER_BLOCK, CORNER_QUALITY, Corners, corner_candidates, pick_corners, refine_matches,
                       resolution_blur, track)

__all__ = ["DETECTORS", "MIN_FEATURE_SIDE", "Keypoints", "detect", "detection_scale", "registration_scale", "to_bgr8", "to_grey",
           "draw_matches", "Matches", "descriptor_distance", "guided_match", "knn_l2", "match", "radius_pairs",
           "CORNER_BLOCK", "CORNER_QUALITY", "Corners", "corner_candidates", "pick_corners", "refine_matches", "resolution_blur", "track"]
