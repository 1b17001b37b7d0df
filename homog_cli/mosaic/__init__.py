"""Many images of one plane, by job: ``votes`` (which images share features), ``graph``
(candidate pairs, the spanning tree, chains), ``verification`` (pairs through the pipeline on
threads, a pool or dask), ``adjustment`` (every transform refined jointly), ``registration``
(every image into one reference) and ``stitch`` (then composition by :mod:`homog_cli.compose`). This face hands on the names
callers use."""

from __future__ import annotations

from .adjustment import Adjustment, adjust_transforms
from .graph import candidate_pairs
from .registration import Registration, describe_best, register_views
from .stitch import StitchReport, StitchResult, stitch_images
from .votes import image_votes

__all__ = ["Adjustment", "adjust_transforms", "candidate_pairs", "Registration", "StitchReport", "StitchResult", "describe_best", "register_views",
           "stitch_images", "image_votes"]
