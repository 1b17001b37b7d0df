"""Is there anything to align? Evidence of an overlap is support that chance would not give: a
model whose log10 number of false alarms (:func:`homog_cli.bounds.chance_support`) is below
:data:`EVIDENCE_LOG_NFA`. It is read off the attempts the pipeline makes anyway (the first one,
then the escalation's first, cheapest step), never off a separate probe, so that a pair is refused
only on the evidence of the escalation itself (docs/decisions/006-overlap-evidence.md)."""

from __future__ import annotations

import math

from ..bounds import chance_support
from ..config import Config
from .attempt import Attempt, working_config

__all__ = ["overlap_evidence", "chance_only", "log_nfa", "EVIDENCE_LOG_NFA"]

#: A model's support is evidence of an overlap when its log10 number of false alarms is below this
#: (support at chance level is near 0; the middle of the thresholds that separate related from
#: unrelated pairs, by leave-one-sequence-out: docs/decisions/006-overlap-evidence.md).
EVIDENCE_LOG_NFA = -10.0


def log_nfa(att: Attempt, size_b, cfg: Config) -> float:
    """log10 NFA of an attempt's best model (inf without one), at the attempt's working threshold."""
    if att.robust is None:
        return math.inf
    threshold = working_config(cfg, *att.keypoints).robust.threshold
    return chance_support(len(att.matches), att.robust.n_inliers, threshold, size_b[0] * size_b[1])


def _finite(x: float):
    return None if not math.isfinite(x) else round(float(x), 3)


def _summary(att: Attempt, nfa: float) -> dict:
    d = {"detector": att.detector, "matches": len(att.matches),
         "inliers": 0 if att.robust is None else int(att.robust.n_inliers), "log_nfa": _finite(nfa)}
    views = att.effective.get("features", {}).get("asift_views")
    if views:
        d["views"] = list(views)
    return d


def chance_only(attempts: list[Attempt], pair, cfg: Config) -> dict | None:
    """None when an attempt found support that chance would not give (or an image has too few
    features, fewer than ``quality.min_inliers``, to tell), else the evidence against an overlap: the first attempt's (``matches``, ``inliers``, ``log_nfa``) and, when it ran, the
    escalation's best (``escalation``), as ``quality.metrics["overlap"]`` records it."""
    first_kp = attempts[0].keypoints
    if min(len(first_kp[0]), len(first_kp[1])) < cfg.quality.min_inliers:
        # Too few features to tell (a flat or blank image): that is the reason, not "no overlap".
        return None
    nfas = [log_nfa(a, pair.size_b, cfg) for a in attempts]
    if any(x < EVIDENCE_LOG_NFA for x in nfas):
        return None
    first = _summary(attempts[0], nfas[0])
    ev = {"found": False, "matches": first["matches"], "inliers": first["inliers"], "log_nfa": first["log_nfa"],
          "escalated": any(not a.detector.endswith("+track") for a in attempts[1:])}
    later = [(n, a) for n, a in zip(nfas[1:], attempts[1:]) if not a.detector.endswith(("+guided", "+track"))]
    if later:
        n, a = min(later, key=lambda na: na[0])
        ev["escalation"] = _summary(a, n)
    return ev


def overlap_evidence(attempts: list[Attempt], pair, cfg: Config, ms: float) -> dict | None:
    """After the escalation's first step: the evidence against an overlap (:func:`chance_only`,
    with the step's time in ``escalation.ms``), or None when there is an overlap to pursue."""
    ev = chance_only(attempts, pair, cfg)
    if ev is not None and "escalation" in ev:
        ev["escalation"]["ms"] = round(ms, 3)
    return ev
