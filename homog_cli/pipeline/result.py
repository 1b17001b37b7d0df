"""The result of the pair pipeline: :class:`PairResult` and its JSON, and the one line a failure
without an overlap is told in."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import SCHEMA_VERSION
from ..config import Config
from ..io import code_version
from ..quality import Quality, Verdict
from ..robust import RobustResult

__all__ = ["PairResult", "no_overlap_message"]


@dataclass(frozen=True)
class PairResult:
    """Everything :func:`align_pair` found.

    Attributes
    ----------
    H : (3, 3) array or None
        Maps image a to image b (:mod:`homog_cli.geometry` conventions); None when the verdict is
        ``failed`` (as the CLI's ``"H": null``): a failure is never dressed as a result. The
        rejected candidate stays in ``robust.H`` and ``attempts`` for a caller who wants to look.
    robust : RobustResult
        The estimate on ``points_a``/``points_b`` (for a failed result, the best candidate).
    quality : Quality
    points_a, points_b : (M, 2) arrays
        The final correspondences (``robust.inliers`` marks the inliers).
    scores : (M,) array
    size_a, size_b : (width, height)
    n_features_a, n_features_b, n_matches : int
        Of the attempt that was kept (for a ``+track`` attempt, ``n_matches`` counts the tracked
        corners, and ``points_a``/``points_b`` are those tracks).
    detector : str
        The detector of the attempt that was kept; ``+guided`` when the full-resolution features
        were re-matched under an escalated detector's H, ``+track`` when tracking refined it.
    escalated : bool
        Whether escalation ran.
    attempts : tuple of dict
        One summary per attempt (detector, counts, verdict, ms).
    timings : dict
        Milliseconds: ``features``, ``matching``, ``estimation``, ``guided``, ``probe`` (the overlap
        probe), ``escalation``, ``track``, ``verdict``, ``total``.
    config : Config
    seed : int or None
    work_scale : (float, float)
        Registration scales of images a and b (``features.work_megapixels``; 1 = full size), that
        of :attr:`homog_cli.features.Keypoints.scale`.
    effective : dict
        The values the kept estimate ran with where the pipeline derived them from ``config``
        (``robust.threshold`` and ``quality.max_uncertainty`` scaled to the registration scale, the
        tracked refit's threshold, shift bound, patch sizes and reweighting cutoff, whether
        escalation was allowed), nested by section: with ``config`` they say what ran.
    """

    robust: RobustResult
    quality: Quality
    points_a: np.ndarray
    points_b: np.ndarray
    scores: np.ndarray
    size_a: tuple
    size_b: tuple
    n_features_a: int
    n_features_b: int
    n_matches: int
    detector: str
    escalated: bool
    attempts: tuple
    timings: dict
    config: Config
    seed: int | None = None
    keypoints: tuple = field(default=(), repr=False)
    work_scale: tuple = (1.0, 1.0)
    effective: dict = field(default_factory=dict)

    @property
    def H(self) -> np.ndarray | None:
        return None if self.quality.verdict == Verdict.FAILED else self.robust.H

    @property
    def verdict(self) -> Verdict:
        return self.quality.verdict

    def failure(self, name_a: str = "image a", name_b: str = "image b") -> str:
        """One line saying why a failed result failed: ``no overlap found between A and B (best: N
        matches, M inliers)`` when there was no evidence of an overlap, else its reasons."""
        ev = self.quality.metrics.get("overlap")
        if ev:
            return no_overlap_message(ev, name_a, name_b)
        return "estimation failed: " + "; ".join(self.quality.reasons)

    def error(self, name_a: str = "image a", name_b: str = "image b"):
        """The :class:`~homog_cli.errors.EstimationError` a failed result is raised as: its one line
        (:meth:`failure`), with the counts in ``counts`` (and in the message, unless it is the
        no-overlap line, which says its counts itself)."""
        from ..errors import EstimationError

        counts = dict(n_features_a=self.n_features_a, n_features_b=self.n_features_b, n_matches=self.n_matches,
                      n_inliers=self.robust.n_inliers)
        if self.quality.metrics.get("overlap"):
            exc = EstimationError(self.failure(name_a, name_b))
            exc.counts = counts
            return exc
        return EstimationError(self.failure(name_a, name_b), **counts)

    def to_dict(self) -> dict:
        """The JSON ``homog estimate --json`` prints."""
        r = self.robust
        failed = self.quality.verdict == Verdict.FAILED
        return {
            # A failed estimate is never dressed as a result: its candidate is only in ``attempts``.
            "H": None if failed else r.H.tolist(),
            "verdict": str(self.quality.verdict),
            "reasons": list(self.quality.reasons),
            "quality": self.quality.metrics,
            "size_a": list(self.size_a),
            "size_b": list(self.size_b),
            "n_features_a": self.n_features_a,
            "n_features_b": self.n_features_b,
            "n_matches": self.n_matches,
            "n_inliers": r.n_inliers,
            "inlier_ratio": r.inlier_ratio,
            "corner_uncertainty": r.corner_uncertainty,
            "error_bound_px": self.quality.metrics.get("error_bound_px"),
            "overlap_error_bound_px": self.quality.metrics.get("overlap_error_bound_px"),
            "photometric": self.quality.metrics.get("photometric"),
            "detector": self.detector,
            "work_scale": [round(float(s), 6) for s in self.work_scale],
            "escalated": self.escalated,
            "attempts": list(self.attempts),
            "estimator": {"iterations": r.iterations, "local_optimisations": r.local_optimisations,
                          "degenerate_samples": r.degenerate_samples, "rejected_models": r.rejected_models},
            "timings": {k: round(float(v), 3) for k, v in self.timings.items()},
            "config": self.config.to_dict(),
            "effective": self.effective,
            "seed": self.seed,
            "schema_version": SCHEMA_VERSION, "version": code_version(),
        }


def no_overlap_message(ev: dict, name_a: str | None = None, name_b: str | None = None) -> str:
    """``no overlap found [between A and B] (best: N matches, M inliers, as many as chance gives;
    ASIFT at 320 px: ...)`` from the evidence that :func:`align_pair` records under
    ``quality.metrics["overlap"]`` (or ``EstimationError.overlap``): the reason itself, and with
    names the CLI's one line. Without escalation it says that escalating would try harder."""
    where = f" between {name_a} and {name_b}" if name_a and name_b else ""
    text = f"no overlap found{where} (best: {ev['matches']} matches, {ev['inliers']} inliers, as many as chance gives"
    esc = ev.get("escalation")
    if esc:
        how = f"ASIFT at {esc['views'][0]} px" if esc.get("views") else esc["detector"]
        text += f"; {how}: {esc['matches']} matches, {esc['inliers']} inliers"
    elif not ev.get("escalated"):
        text += "; escalation is off: --escalate tries harder"
    return text + ")"
