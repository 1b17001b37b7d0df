"""The pair pipeline, :func:`align_pair`: a loop over a plan of attempts
(:mod:`homog_cli.pipeline.attempt`). The cheap attempt first (SIFT, ratio test, our RANSAC,
guided matching); while its verdict is not ``ok`` and the images show an overlap
(:mod:`.overlap`), the escalation's detectors (ASIFT by default: affine view synthesis for large
viewpoint changes, as in MODS), each followed by guided matching of the first features under its
H, until one is ``ok``; then the best attempt's H refined by tracking at full resolution. The
reported verdict is :func:`homog_cli.quality.assess`'s on the kept attempt.

References
----------
D. Mishkin, J. Matas and M. Perdoch, "MODS: Fast and robust method for two-view matching",
CVIU 141, 2015.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from .. import NOTICE
from ..config import Config
from ..errors import EstimationError
from ..geometry import corner_error
from ..quality import Verdict, assess
from .attempt import Attempt, PairImages, features_attempt, guided_attempt, track_attempt
from .overlap import overlap_evidence
from .result import PairResult, no_overlap_message

__all__ = ["align_pair", "tracks_contradict"]

log = logging.getLogger("homog.pipeline")

#: An escalation that takes at least this long (s) says so at the default log level: a user
#: waiting seconds for a result is told why; a quick one stays quiet, at -v.
NOTICE_ESCALATION_S = 1.0


def _log_attempt(att: Attempt) -> None:
    """With -v: one line per attempt, its counts and time."""
    if not log.isEnabledFor(logging.INFO):
        return
    s = att.summary()
    times = ", ".join(f"{k} {v:.0f} ms" for k, v in att.timings.items())
    log.info("%s: %d / %d features, %d matches, %d inliers, verdict %s (%s)%s", s["detector"], s["n_features_a"],
             s["n_features_b"], s["n_matches"], s["n_inliers"], s["verdict"], times,
             f": {s['error']}" if s.get("error") else "")


def _escalation(first: Attempt, pair: PairImages, cfg: Config, rng):
    """The escalation's plan, one step at a time: each detector of ``pipeline.escalation`` in
    turn, followed by guided matching of the first attempt's features under its H when it found
    one (the full-resolution features are usually more precise than those of ASIFT's smaller
    copy). Yields each step's attempts as they run."""
    for det in cfg.pipeline.escalation:
        if det == cfg.features.detector:
            continue
        att = features_attempt(pair, cfg, det, rng)
        step = [att]
        if att.robust is not None and att.verdict != Verdict.FAILED and len(first.keypoints[0]):
            step.append(guided_attempt(first, att.robust.H, pair.size_a, cfg, rng, f"{det}+guided"))
        yield step


def tracks_contradict(tracked: Attempt, base: Attempt, size_a, sigmas: float) -> bool:
    """Whether a verified tracked refit lies further from the feature fit it started at than that
    fit's own uncertainty allows (``sigmas``, ``pipeline.track_contradiction``, at the corners of
    image a): the corner uncertainty measures the noise of the inliers, not their bias, and
    tracks that agree with one another and place the corners many sigmas away say that the
    feature fit is the biased one (docs/decisions/003-refinements-and-evidence.md)."""
    if tracked.robust is None or base.robust is None or tracked.rank()[0] < base.rank()[0]:
        return False
    sigma = base.robust.corner_uncertainty
    if sigma is None:
        return False
    return corner_error(tracked.robust.H, base.robust.H, *size_a) > sigmas * sigma


class _Run:
    """The attempts of one :func:`align_pair` call, in the order they ran, and its timings."""

    def __init__(self, pair: PairImages, cfg: Config, rng, label: str | None):
        self.pair, self.cfg, self.rng, self.label = pair, cfg, rng, label
        self.attempts: list[Attempt] = []
        self.t0 = time.perf_counter()
        self.marks = {}

    def add(self, att: Attempt) -> Attempt:
        self.attempts.append(att)
        _log_attempt(att)
        return att

    def best(self, attempts=None) -> Attempt:
        return max(self.attempts if attempts is None else attempts, key=lambda a: a.rank())

    def escalate(self) -> None:
        """Run the escalation's plan until an attempt is ``ok``."""
        first, cfg = self.attempts[0], self.cfg
        log.info("escalating: %s verdict %s; trying %s", first.detector, first.verdict,
                 ", ".join(cfg.pipeline.escalation))
        t = time.perf_counter()
        for step in _escalation(first, self.pair, cfg, self.rng):
            for att in step:
                self.add(att)
            if any(att.verdict == Verdict.OK for att in step):
                break
        s = time.perf_counter() - t
        top = self.best(self.attempts[1:]) if len(self.attempts) > 1 else first
        log.log(NOTICE if s >= NOTICE_ESCALATION_S else logging.INFO,
                "%sescalated (%s verdict %s) to %s: %.1f s, best %s verdict %s", f"{self.label}: " if self.label else "",
                first.detector, first.verdict, ", ".join(cfg.pipeline.escalation), s, top.detector, top.verdict)

    def refine(self, best: Attempt, corners) -> Attempt:
        """Track under ``best``'s H: the tracked refit is kept when it ranks higher (at least as
        well verified and more certain) or contradicts the H it started from."""
        tracked = self.add(track_attempt(best, self.pair, self.cfg, self.rng, corners or (None, None)))
        kept = self.best()
        if kept is not tracked and tracks_contradict(tracked, best, self.pair.size_a,
                                                      self.cfg.pipeline.track_contradiction):
            kept = tracked
        return kept

    def fail(self, no_overlap: dict | None) -> EstimationError:
        """The error of a run in which no attempt found a homography."""
        first = self.attempts[0]
        counts = dict(n_features_a=len(first.keypoints[0]), n_features_b=len(first.keypoints[1]),
                      n_matches=len(first.matches))
        if no_overlap is not None:
            exc = EstimationError(no_overlap_message(no_overlap), **counts)
            exc.overlap = no_overlap  # for callers that name the images (no_overlap_message)
            return exc
        return EstimationError("no homography found: " + "; ".join(f"{a.detector}: {a.error}" for a in self.attempts),
                               **counts)


def align_pair(image_a, image_b, config: Config | None = None, *, rng=0, keypoints=None,
               corners=None, label: str | None = None) -> PairResult:
    """Estimate the homography mapping image a to image b.

    Parameters
    ----------
    image_a, image_b : arrays
        As :func:`~homog_cli.features.to_grey` accepts: grey, BGR or BGRA; 8 bits, 16 bits or
        float. An alpha channel masks where features are detected.
    config : Config, optional
        Every option (:mod:`homog_cli.config`); the defaults otherwise.
    rng : int, numpy Generator or None
        Seed of the robust estimator; the same inputs and seed give the same result.
    keypoints : (Keypoints, Keypoints), optional
        Features of both images already detected with ``config.features`` (the first attempt then
        only matches); escalation detects its own.
    corners : (Corners, Corners), optional
        Both images' corner candidates for tracking
        (:func:`~homog_cli.pipeline.tracking_corners`), when the caller tracks each image in
        several pairs.
    label : str, optional
        Names the pair in log lines (escalation, the overlap probe), for callers that align many.

    Returns
    -------
    PairResult
        With ``quality.verdict`` ``ok`` or ``suspect``, or ``failed`` with its reasons and
        ``H = None`` (the best candidate found is still in ``robust``, so that a caller can look
        at it; :meth:`PairResult.failure` says why in one line).

    Raises
    ------
    InvalidInputError
        Images of an unsupported shape or dtype, or a bad ``rng``.
    EstimationError
        No attempt produced any homography (too few features or matches, degenerate matches);
        the message carries the features and matches counted.
    """
    cfg = config or Config()
    pc = cfg.pipeline
    t0 = time.perf_counter()
    pair = PairImages.of(image_a, image_b)
    seed = rng if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) else None
    run = _Run(pair, cfg, rng, label)
    first = run.add(features_attempt(pair, cfg, cfg.features.detector, rng, keypoints))
    t_first = time.perf_counter()
    hard = pc.escalate and first.verdict < Verdict.OK
    no_overlap = None  # the evidence against an overlap, when the probe found none
    if hard and pc.overlap_probe and "asift" in pc.escalation:
        no_overlap = overlap_evidence(first, pair, cfg, rng, label)
    t_probe = time.perf_counter()
    escalated = hard and no_overlap is None
    if escalated:
        run.escalate()
    t_end = time.perf_counter()
    best = run.best()
    if pc.track and best.robust is not None and best.verdict != Verdict.FAILED:
        best = run.refine(best, corners)
    if best.robust is None:
        raise run.fail(no_overlap)
    # The reported verdict: from the evidence, on the kept attempt (the attempts' own are triage).
    t_verdict = time.perf_counter()
    quality = assess(best.robust, best.src, pair.size_a, n_matches=len(best.matches), config=cfg.quality,
                     points_b=best.dst, size_b=pair.size_b, images=(pair.grey_a, pair.grey_b),
                     rng=seed if seed is not None else 0)
    if best.floor is not None:
        quality = best.floor.cap(quality)
    if no_overlap is not None and quality.verdict == Verdict.FAILED:
        # One plain reason instead of every check the chance model failed.
        quality = dataclasses.replace(quality, reasons=(no_overlap_message(no_overlap),),
                                      metrics={**quality.metrics, "overlap": no_overlap})
    timings = {k: float(first.timings.get(k, 0.0)) for k in ("features", "matching", "estimation", "guided")}
    timings["escalation"] = (t_end - t_probe) * 1e3 if escalated else 0.0  # the probe apart
    timings["probe"] = (t_probe - t_first) * 1e3
    timings["track"] = float(run.attempts[-1].timings.get("track", 0.0))
    timings["verdict"] = (time.perf_counter() - t_verdict) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return PairResult(
        robust=best.robust, quality=quality, points_a=best.src, points_b=best.dst, scores=best.scores,
        size_a=pair.size_a, size_b=pair.size_b, n_features_a=len(best.keypoints[0]),
        n_features_b=len(best.keypoints[1]), n_matches=len(best.matches), detector=best.detector,
        escalated=escalated, attempts=tuple(a.summary() for a in run.attempts), timings=timings, config=cfg,
        seed=seed, keypoints=best.keypoints, work_scale=(first.keypoints[0].scale, first.keypoints[1].scale),
        effective=best.effective)
