"""The pair pipeline, by job: ``result`` (:class:`PairResult` and its JSON), ``attempt`` (one
step: correspondences in, fit, triage, the verdict it may not rise above; features, guided
matches and tracks as its sources), ``overlap`` (is there anything to align?) and ``align``
(:func:`align_pair`, a loop over a plan of attempts). This face hands on the names callers use.
"""

from __future__ import annotations

from .align import align_pair
from .attempt import match_pair, tracking_corners, working_config
from .result import PairResult, no_overlap_message

__all__ = ["PairResult", "align_pair", "match_pair", "no_overlap_message", "tracking_corners", "working_config"]
