"""Is there anything to align? The evidence of an overlap between two images, from the first
attempt's support and, when that is what chance gives, a quick ASIFT probe on small copies
(docs/decisions/006-overlap-evidence.md)."""

from __future__ import annotations

import dataclasses
import logging
import math
import time

from ..bounds import chance_support
from ..config import Config
from ..errors import EstimationError
from ..robust import find_homography
from .attempt import Attempt, match_pair, working_config

__all__ = ["overlap_evidence", "log_nfa", "EVIDENCE_LOG_NFA"]

log = logging.getLogger("homog.pipeline")

#: A model's support is evidence of an overlap when its log10 number of false alarms
#: (:func:`homog_cli.bounds.chance_support`) is below this.
EVIDENCE_LOG_NFA = -20.0
#: The probe: ASIFT on copies with a 192 px long side, tilts up to 2.8 (17 views), 2000 features.
PROBE_SIZE, PROBE_MAX_TILT, PROBE_FEATURES = 192, 3, 2000


def log_nfa(att: Attempt, size_b, cfg: Config) -> float:
    """log10 NFA of an attempt's best model (inf without one), at the attempt's working threshold."""
    if att.robust is None:
        return math.inf
    threshold = working_config(cfg, *att.keypoints).robust.threshold
    return chance_support(len(att.matches), att.robust.n_inliers, threshold, size_b[0] * size_b[1])


def _finite(x: float):
    return None if not math.isfinite(x) else round(float(x), 3)


def overlap_evidence(first: Attempt, pair, cfg: Config, rng, label: str | None = None) -> dict | None:
    """None when the images show evidence of an overlap (escalation may find it), else what was
    found: the first attempt's support and that of a quick ASIFT probe, both explainable by chance
    (``matches``, ``inliers``, ``log_nfa``, ``probe``), as ``quality.metrics["overlap"]`` records it.

    The first attempt is evidence when its support is meaningful (:data:`EVIDENCE_LOG_NFA`);
    otherwise ASIFT runs on small copies (:data:`PROBE_SIZE`, :data:`PROBE_MAX_TILT`).
    """
    first_nfa = log_nfa(first, pair.size_b, cfg)
    if first_nfa < EVIDENCE_LOG_NFA:
        return None
    probe_cfg = dataclasses.replace(cfg, features=dataclasses.replace(
        cfg.features, asift_max_size=PROBE_SIZE, asift_max_tilt=PROBE_MAX_TILT,
        max_features=min(cfg.features.max_features, PROBE_FEATURES)))
    t0 = time.perf_counter()
    ka, kb, m, _ = match_pair(pair.grey_a, pair.grey_b, probe_cfg, "asift", pair.masks)
    wcfg = working_config(probe_cfg, ka, kb)
    try:
        k = find_homography(ka.points[m.idx_a], kb.points[m.idx_b], scores=m.score, rng=rng, config=wcfg.robust,
                            image_size=pair.size_a).n_inliers
    except EstimationError:
        k = 0
    probe_nfa = chance_support(len(m), k, wcfg.robust.threshold, pair.size_b[0] * pair.size_b[1])
    ms = (time.perf_counter() - t0) * 1e3
    log.info("%soverlap probe (asift at %d px): %d matches, %d inliers, log10 NFA %.1f, %.0f ms",
             f"{label}: " if label else "", PROBE_SIZE, len(m), k, probe_nfa, ms)
    if probe_nfa < EVIDENCE_LOG_NFA:
        return None
    fr = first.robust
    return {"found": False, "matches": len(first.matches), "inliers": 0 if fr is None else int(fr.n_inliers),
            "log_nfa": _finite(first_nfa), "probe": {"matches": len(m), "inliers": int(k),
                                                   "log_nfa": _finite(probe_nfa), "ms": round(ms, 3)}}
