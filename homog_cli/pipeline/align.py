"""The pair pipeline, :func:`align_pair`: a loop over a plan of attempts
(:mod:`homog_cli.pipeline.attempt`). The cheap attempt first (SIFT, ratio test, our RANSAC,
guided matching), and its tracked refit when it is ``suspect`` (the tracks may verify it, for a
fraction of the escalation's cost); while nothing is ``ok``, the escalation's steps, cheap views first (ASIFT's
affine view synthesis on small copies with few tilts, then larger copies and more tilts, as MODS
does), each followed by guided matching of the first features under its H, stopping at the first
``ok``; a pair whose first steps find nothing that chance would not give is refused as "no
overlap found" there (:mod:`.overlap`). Then the best attempt's H is refined by tracking at full
resolution, the refit taken only on evidence it did not make (:mod:`.select`). The reported
verdict is :func:`homog_cli.quality.assess`'s on the attempt kept.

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
from ..quality import STRUCTURAL, Verdict
from .attempt import Attempt, PairImages, features_attempt, guided_attempt, track_attempt
from .overlap import EVIDENCE_LOG_NFA, chance_only, log_nfa, overlap_evidence
from .result import PairResult, no_overlap_message
from .select import choose, report

__all__ = ["align_pair"]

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


def _steps(cfg: Config):
    """The escalation's plan: ``(detector, config)`` per step, cheap first (ASIFT once per view
    step of ``pipeline.asift_views``; the first attempt's detector is not retried)."""
    for det in cfg.pipeline.escalation:
        if det != "asift":
            if det != cfg.features.detector:
                yield det, cfg
            continue
        for size, tilt in cfg.pipeline.asift_views:
            yield det, dataclasses.replace(cfg, features=dataclasses.replace(cfg.features, asift_max_size=size,
                                                                              asift_max_tilt=tilt))


def _escalation(first: Attempt, pair: PairImages, cfg: Config, rng):
    """The escalation's plan, one step at a time: each step's attempt, followed by guided matching
    of the first attempt's features under its H when it found one (the full-resolution features
    are usually more precise than those of ASIFT's smaller copy). Yields each step's attempts."""
    for det, step_cfg in _steps(cfg):
        att = features_attempt(pair, step_cfg, det, rng)
        if det == "asift":
            att.effective["features"]["asift_views"] = [step_cfg.features.asift_max_size,
                                                        step_cfg.features.asift_max_tilt]
        step = [att]
        if att.robust is not None and att.verdict != Verdict.FAILED and len(first.keypoints[0]):
            step.append(guided_attempt(first, att.robust.H, pair.size_a, cfg, rng, f"{det}+guided"))
        yield step


class _Run:
    """The attempts of one :func:`align_pair` call, in the order they ran."""

    def __init__(self, pair: PairImages, cfg: Config, rng, label: str | None):
        self.pair, self.cfg, self.rng, self.label = pair, cfg, rng, label
        self.attempts: list[Attempt] = []

    def add(self, att: Attempt) -> Attempt:
        self.attempts.append(att)
        _log_attempt(att)
        return att

    def best(self, attempts=None) -> Attempt:
        """The best-ranked fit of features (a tracked refit is a refinement of one, chosen
        between by :func:`~.select.choose`)."""
        fits = [a for a in (self.attempts if attempts is None else attempts) if not a.detector.endswith("+track")]
        return max(fits, key=lambda a: a.rank())

    def escalate(self) -> dict | None:
        """Run the escalation's plan until an attempt is ``ok``. Returns the evidence against an
        overlap when its first step found none (``pipeline.overlap_probe``), which ends it."""
        first, cfg = self.attempts[0], self.cfg
        log.info("escalating: %s verdict %s; trying %s", first.detector, first.verdict,
                 ", ".join(cfg.pipeline.escalation))
        t = time.perf_counter()
        no_overlap, previous = None, None
        for k, step in enumerate(_escalation(first, self.pair, cfg, self.rng)):
            for att in step:
                self.add(att)
            if any(att.verdict == Verdict.OK for att in step):
                break
            if k == 0 and cfg.pipeline.overlap_probe:
                no_overlap = overlap_evidence(self.attempts, self.pair, cfg, (time.perf_counter() - t) * 1e3)
                if no_overlap is not None:
                    break
            # Two steps that found the geometry (support chance would not give) and leave the
            # verdict where it was for reasons of H's own geometry (an 8x scale change across
            # image a): larger views find more of the same matches, which cannot change those
            # reasons (unlike too few inliers or too large an uncertainty), and they cost the most.
            top = max(step, key=lambda a: a.rank())
            if (previous is not None and top.verdict <= previous and top.quality is not None
                    and set(top.quality.codes) <= STRUCTURAL and log_nfa(top, self.pair.size_b, cfg) < EVIDENCE_LOG_NFA):
                break
            previous = top.verdict
        s = time.perf_counter() - t
        steps = [a for a in self.attempts[1:] if not a.detector.endswith("+track")]
        top = self.best(steps) if steps else first
        log.log(NOTICE if s >= NOTICE_ESCALATION_S else logging.INFO,
                "%sescalated (%s verdict %s) to %s: %.1f s, best %s verdict %s%s", f"{self.label}: " if self.label else "",
                first.detector, first.verdict, ", ".join(cfg.pipeline.escalation), s, top.detector, top.verdict,
                " (no overlap)" if no_overlap else "")
        return no_overlap

    def fail(self, no_overlap: dict | None) -> EstimationError:
        """The error of a run in which no attempt found a homography."""
        first = self.attempts[0]
        if no_overlap is not None:
            # The message carries its counts; the error's counts are for callers.
            exc = EstimationError(no_overlap_message(no_overlap))
            exc.counts = dict(n_features_a=len(first.keypoints[0]), n_features_b=len(first.keypoints[1]),
                              n_matches=len(first.matches))
            exc.overlap = no_overlap  # for callers that name the images (no_overlap_message)
            return exc
        na, nb = (max(len(a.keypoints[k]) for a in self.attempts) for k in (0, 1))
        need = self.cfg.quality.min_inliers
        if min(na, nb) < need:
            which = " and ".join(f"{n} in image {x}" for n, x in ((na, "a"), (nb, "b")) if n < need)
            exc = EstimationError(f"too few features to align: {which} (at least {need} needed: a flat, blank or "
                                  "tiny image?)")
            exc.counts = dict(n_features_a=na, n_features_b=nb, n_matches=len(first.matches))  # said in the line
            return exc
        # One line per kind of failure, with the attempts that met it.
        kinds: dict = {}
        for a in self.attempts:
            kinds.setdefault(a.error, []).append(a.detector)
        why = "; ".join(f"{'/'.join(dict.fromkeys(dets))}: {err}" for err, dets in kinds.items())
        return EstimationError("no homography found: " + why, n_features_a=len(first.keypoints[0]),
                               n_features_b=len(first.keypoints[1]), n_matches=len(first.matches))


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
    from ..robust import check_rng

    check_rng(rng)  # before any work: a bad seed would fail every attempt, and read as "no overlap"
    cfg = config or Config()
    pc = cfg.pipeline
    t0 = time.perf_counter()
    pair = PairImages.of(image_a, image_b)
    seed = rng if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) else None
    bound_rng = seed if seed is not None else 0
    run = _Run(pair, cfg, rng, label)
    first = run.add(features_attempt(pair, cfg, cfg.features.detector, rng, keypoints))
    # Nothing to escalate on an image without four features (a blank one): ASIFT's views of it
    # find none either.
    escalated = (pc.escalate and first.verdict < Verdict.OK
                 and min(len(first.keypoints[0]), len(first.keypoints[1])) >= 4)
    early, t_track, t_early = None, 0.0, 0.0
    t_first = time.perf_counter()
    if escalated and pc.track and pc.track_before_escalating and first.verdict == Verdict.SUSPECT:
        # The tracked refit's evidence, which may raise a fit's verdict, costs a fraction of the
        # escalation's first step: a suspect first fit (a zoom's few inliers) that the tracks
        # verify needs no escalation (docs/decisions/012-tracks-before-escalating.md).
        tracked = run.add(track_attempt(first, pair, cfg, rng, corners or (None, None)))
        t_track = tracked.timings["track"]
        kept, quality, selection = choose(first, report(first, pair, cfg, bound_rng), tracked, pair, cfg, bound_rng)
        selection.update(base_attempt=0, before_escalation=True)
        early = (kept, quality, selection)
        escalated = quality.verdict != Verdict.OK
        t_early = (time.perf_counter() - t_first) * 1e3 - t_track  # its verdicts
        t_first = time.perf_counter()
    no_overlap = run.escalate() if escalated else None
    t_end = time.perf_counter()
    best = run.best()
    if best.robust is None:
        raise run.fail(no_overlap or chance_only(run.attempts, pair, cfg))
    t_verdict = time.perf_counter()
    t_late = 0.0
    if early is not None and best is first:  # its refit ran before the escalation
        kept, quality, selection = early
    elif pc.track and best.verdict != Verdict.FAILED:
        tracked = run.add(track_attempt(best, pair, cfg, rng, corners or (None, None)))
        t_late = tracked.timings["track"]
        kept, quality, selection = choose(best, report(best, pair, cfg, bound_rng), tracked, pair, cfg, bound_rng)
        selection.update(base_attempt=run.attempts.index(best), before_escalation=False)
    else:
        kept, quality, selection = best, report(best, pair, cfg, bound_rng), None
    if quality.verdict == Verdict.FAILED:
        # One plain reason instead of every check the chance model failed, when nothing tried
        # found support that chance would not give.
        ev = no_overlap or chance_only(run.attempts, pair, cfg)
        if ev is not None:
            quality = dataclasses.replace(quality, reasons=(no_overlap_message(ev),),
                                          metrics={**quality.metrics, "overlap": ev})
    if selection is not None:
        quality = dataclasses.replace(quality, metrics={**quality.metrics, "selection": selection})
    timings = {k: float(first.timings.get(k, 0.0)) for k in ("features", "matching", "estimation", "guided")}
    timings["escalation"] = (t_end - t_first) * 1e3 if escalated else 0.0
    timings["track"] = float(t_track + t_late)
    timings["verdict"] = (time.perf_counter() - t_verdict) * 1e3 - t_late + t_early
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return PairResult(
        robust=kept.robust, quality=quality, points_a=kept.src, points_b=kept.dst, scores=kept.scores,
        size_a=pair.size_a, size_b=pair.size_b, n_features_a=len(kept.keypoints[0]),
        n_features_b=len(kept.keypoints[1]), n_matches=len(kept.matches), detector=kept.detector,
        escalated=escalated, attempts=tuple(a.summary() for a in run.attempts), timings=timings, config=cfg,
        seed=seed, keypoints=kept.keypoints, work_scale=(first.keypoints[0].scale, first.keypoints[1].scale),
        effective=kept.effective)
