"""Two-image pipeline: features -> matches -> robust estimation -> guided matching -> verdict,
with escalation for hard pairs and tracking for precision.

:func:`align_pair` is the main job of homog. The cheap path (SIFT, ratio test, our RANSAC, one
round of guided matching) runs first; only when its verdict is not ``ok`` does it escalate to
the detectors of ``config.pipeline.escalation`` (ASIFT by default: affine view synthesis, for
large viewpoint changes, as in MODS) and keep the best verified result. Last, the kept H is
refined by tracking corners at full resolution into image b warped by it (Lucas-Kanade, after
matching the two views' tone curves) and refitting with a tight threshold: keypoints are
localised to a few tenths of a pixel, tracks under a good H to a few hundredths.

References
----------
D. Mishkin, J. Matas and M. Perdoch, "MODS: Fast and robust method for two-view matching",
CVIU 141, 2015.
J. Shi and C. Tomasi, "Good features to track", CVPR 1994 (corners that track well).
S. Baker and I. Matthews, "Lucas-Kanade 20 years on: a unifying framework", IJCV 56, 2004.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import SCHEMA_VERSION
from .io import code_version
from .config import Config
from .errors import EstimationError, InvalidInputError
from .features import (MIN_FEATURE_SIDE, Corners, Keypoints, Matches, corner_candidates, descriptor_distance,
                       detect, guided_match, match, to_grey, track)
from .geometry import corner_error
from .quality import Quality, assess
from .robust import RobustResult, find_homography, reweight

__all__ = ["PairResult", "align_pair", "match_pair", "working_config"]

log = logging.getLogger("homog.pipeline")

_RANK = {"ok": 2, "suspect": 1, "failed": 0}
#: An escalation that takes at least this long (s) says so at the default log level: a user
#: waiting seconds for a result is told why; a quick one (nothing to detect) stays quiet, at -v.
NOTICE_ESCALATION_S = 1.0

#: Evidence of overlap (``pipeline.overlap_probe``): a model's support is evidence when its log10
#: number of false alarms (:func:`homog_cli.bounds.chance_support`) is below this. Measured on the
#: 20 real pairs and their cross-sequence pairs: the probe on related pairs <= -129 (graf 1-5 and
#: 1-6, whose SIFT attempts fail at +1.9 and +3.3 like unrelated pairs do), on unrelated ones
#: >= -0.4; -20 leaves a margin on both sides.
EVIDENCE_LOG_NFA = -20.0

#: The probe: ASIFT on copies with a 192 px long side, tilts up to 2.8 (17 views), 2000 features
#: (5000 pooled): 0.2-0.4 s on the real pairs, against 4-7 s for the full ASIFT escalation.
PROBE_SIZE, PROBE_MAX_TILT, PROBE_FEATURES = 192, 3, 2000
#: Guided matching runs after a first fit with at least this many inliers: below, the fit is too
#: weak to predict where the matches lie (a chance fit of 4-7 points).
GUIDED_MIN_INLIERS = 8
#: The descriptor-distance bound of guided matching is ``guided_max_distance`` times this
#: percentile of the first fit's inliers' distances (:func:`_attempt`), or of all putative
#: matches' when re-matching under an escalated detector's H (:func:`_guided_attempt`): a lone
#: candidate inside the radius must look like a match, not merely be the only one.
GUIDED_INLIER_PERCENTILE = 95
GUIDED_MATCH_PERCENTILE = 90
#: The tracked patch covers what a 21 px patch covers at the registration scale, at most 61 px
#: (:func:`_track_window`): on 12 MP copies of the real pairs, 21 px patches left boat 1-2 5.4 px
#: off, scaled ones 2.9 px; graf 1-2 3.3 -> 2.5 px.
TRACK_WINDOW = 21
TRACK_WINDOW_MAX = 61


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
        return None if self.quality.verdict == "failed" else self.robust.H

    @property
    def verdict(self) -> str:
        return self.quality.verdict

    def failure(self, name_a: str = "image a", name_b: str = "image b") -> str:
        """One line saying why a failed result failed: ``no overlap found between A and B (best: N
        matches, M inliers)`` when there was no evidence of an overlap, else its reasons."""
        ev = self.quality.metrics.get("overlap")
        if ev:
            return no_overlap_message(ev, name_a, name_b)
        return "estimation failed: " + "; ".join(self.quality.reasons)

    def to_dict(self) -> dict:
        """The JSON ``homog estimate --json`` prints."""
        r = self.robust
        failed = self.quality.verdict == "failed"
        return {
            # A failed estimate is never dressed as a result: its candidate is only in ``attempts``.
            "H": None if failed else r.H.tolist(),
            "verdict": self.quality.verdict,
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


@dataclass
class _Attempt:
    detector: str
    keypoints: tuple
    matches: Matches
    robust: RobustResult | None
    quality: Quality | None
    src: np.ndarray
    dst: np.ndarray
    scores: np.ndarray
    error: str | None
    timings: dict
    effective: dict = field(default_factory=dict)
    # (quality, label, why): a verdict this attempt may not rise above (see _kept_verdict).
    floor: tuple | None = None

    def summary(self) -> dict:
        d = {"detector": self.detector, "n_features_a": len(self.keypoints[0]), "n_features_b": len(self.keypoints[1]),
             "n_matches": len(self.matches), "ms": round(sum(self.timings.values()), 3), "effective": self.effective}
        if self.robust is not None:
            d.update(n_inliers=self.robust.n_inliers, verdict=self.quality.verdict,
                     reasons=list(self.quality.reasons), H=self.robust.H.tolist())
        else:
            d.update(n_inliers=0, verdict="failed", error=self.error)
        return d

    def rank(self):
        """Verdict first, then precision: the smaller corner uncertainty, then more inliers."""
        if self.robust is None:
            return (-1, 0.0, 0)
        unc = self.robust.corner_uncertainty
        return (_RANK[self.quality.verdict], -(unc if unc is not None else np.inf), self.robust.n_inliers)


def match_pair(grey_a, grey_b, config: Config, detector: str, masks=(None, None)):
    """Detect and match one pair of grey images: ``(keypoints_a, keypoints_b, matches, timings)``."""
    t0 = time.perf_counter()
    ka = detect(grey_a, config.features, masks[0], detector=detector)
    kb = detect(grey_b, config.features, masks[1], detector=detector)
    t1 = time.perf_counter()
    m = match(ka, kb, config.matching)
    t2 = time.perf_counter()
    return ka, kb, m, {"features": (t1 - t0) * 1e3, "matching": (t2 - t1) * 1e3}


def working_config(config: Config, ka: Keypoints, kb: Keypoints) -> Config:
    """The config of a feature attempt on keypoints detected at a reduced scale.

    Thresholds are px of full-resolution image b, but keypoints found on a copy scaled by ``s``
    are localised about ``1 / s`` times worse in those px: the inlier threshold (and with it the
    guided-matching radius and the RMSE bound) and the corner-uncertainty bound of the verdict are
    divided by ``s``, so that a working image is judged as a full-size one would be. Tracking then
    works at full resolution with the configured thresholds.
    """
    s = min(ka.scale, kb.scale)
    if not 0 < s < 1:
        return config
    return dataclasses.replace(
        config, robust=dataclasses.replace(config.robust, threshold=config.robust.threshold / s),
        quality=dataclasses.replace(config.quality, max_uncertainty=config.quality.max_uncertainty / s))


def _feature_effective(config: Config, ka: Keypoints, kb: Keypoints, detector: str) -> dict:
    """What a feature attempt ran with (``config`` already through :func:`working_config`)."""
    return {"features": {"detector": detector, "work_scale": [round(float(ka.scale), 6), round(float(kb.scale), 6)]},
            "robust": {"threshold": config.robust.threshold},
            "matching": {"guided_radius_px": config.matching.guided_radius * config.robust.threshold},
            "quality": {"max_uncertainty": config.quality.max_uncertainty},
            "pipeline": {"escalate": config.pipeline.escalate}}


def _attempt(grey_a, grey_b, masks, size_a, config: Config, detector: str, rng, keypoints=None) -> _Attempt:
    if keypoints is not None:  # detected once per image by the caller (stitching)
        t0 = time.perf_counter()
        ka, kb = keypoints
        m = match(ka, kb, config.matching)
        timings = {"features": 0.0, "matching": (time.perf_counter() - t0) * 1e3}
    else:
        ka, kb, m, timings = match_pair(grey_a, grey_b, config, detector, masks)
    config = working_config(config, ka, kb)
    src, dst, scores = ka.points[m.idx_a], kb.points[m.idx_b], m.score
    att = _Attempt(detector, (ka, kb), m, None, None, src, dst, scores, None, timings,
                   _feature_effective(config, ka, kb, detector))
    t0 = time.perf_counter()
    first = None  # the quality of the fit before guided matching, when guided matching replaced it
    try:
        r = find_homography(src, dst, scores=scores, rng=rng, config=config.robust, image_size=size_a)
    except (EstimationError, InvalidInputError) as exc:
        att.error = f"{len(m)} matches from {len(ka)} and {len(kb)} features: {exc}"
        timings["estimation"] = (time.perf_counter() - t0) * 1e3
        return att
    t1 = time.perf_counter()
    timings["estimation"] = (t1 - t0) * 1e3
    if config.matching.guided and r.n_inliers >= GUIDED_MIN_INLIERS:
        # Guided matching: search around the prediction of the first H, with a descriptor
        # distance bound taken from the accepted inliers so lone candidates are still checked.
        d_in = descriptor_distance(ka, kb, m.idx_a[r.inliers], m.idx_b[r.inliers])
        g = guided_match(ka, kb, r.H, radius=config.matching.guided_radius * config.robust.threshold,
                         ratio=config.matching.guided_ratio,
                         max_distance=float(np.percentile(d_in, GUIDED_INLIER_PERCENTILE))
                         * config.matching.guided_max_distance)
        if len(g) > r.n_inliers:
            gsrc, gdst = ka.points[g.idx_a], kb.points[g.idx_b]
            try:
                r2 = find_homography(gsrc, gdst, scores=g.score, rng=rng, config=config.robust, image_size=size_a)
            except (EstimationError, InvalidInputError):
                r2 = None
            if r2 is not None and r2.n_inliers > r.n_inliers:
                first = assess(r, src, size_a, n_matches=len(m), config=config.quality, final=False)
                r, src, dst, scores, m = r2, gsrc, gdst, g.score, g
        timings["guided"] = (time.perf_counter() - t1) * 1e3
    att.robust, att.src, att.dst, att.scores, att.matches = r, src, dst, scores, m
    att.quality = assess(r, src, size_a, n_matches=len(m), config=config.quality, final=False)
    if first is not None and _RANK[att.quality.verdict] > _RANK[first.verdict]:
        # Guided matches are searched around the first H's predictions, so they agree with it
        # whether it is right or not: they refine a verified H, they cannot verify one. Around a
        # wrong first H (graf 1-5 with seeds 1, 4 and 5: 8-10 chance inliers), descriptor
        # neighbours inside the radius gave 34 of 71 "inliers" 21.6 px off the truth, verdict ok,
        # where escalation would have found it (1.7 px).
        att.floor = (first, "first fit", f"{len(m)} guided matches were searched around its prediction and "
                     "cannot raise it")
        att.quality = _kept_verdict(att.quality, *att.floor)
    return att


def _kept_verdict(q: Quality, base: Quality, label: str, why_kept: str) -> Quality:
    """``q`` (a refinement's quality) with ``base``'s lower verdict. The reasons name the
    refinement's own numbers first (those the result reports), then ``base``'s that set the
    verdict, labelled, then why it was kept."""
    return dataclasses.replace(q, verdict=base.verdict, reasons=tuple(q.reasons) + tuple(
        f"{label}: {why}" for why in base.reasons) + (f"verdict of the {label} kept: {why_kept}",))


def _guided_attempt(base: _Attempt, H: np.ndarray, size_a, config: Config, rng, label: str) -> _Attempt:
    """Guided matching of ``base``'s keypoints under ``H`` and a refit: the precision of the first
    (full-resolution) features with the geometry that a stronger detector found."""
    t0 = time.perf_counter()
    ka, kb = base.keypoints
    config = working_config(config, ka, kb)
    if len(base.matches):
        d_all = descriptor_distance(ka, kb, base.matches.idx_a, base.matches.idx_b)
        max_distance = float(np.percentile(d_all, GUIDED_MATCH_PERCENTILE)) * config.matching.guided_max_distance
    else:
        max_distance = np.inf
    g = guided_match(ka, kb, H, radius=config.matching.guided_radius * config.robust.threshold,
                     ratio=config.matching.guided_ratio,
                     max_distance=max_distance)
    src, dst = ka.points[g.idx_a], kb.points[g.idx_b]
    att = _Attempt(label, base.keypoints, g, None, None, src, dst, g.score, None, {},
                   _feature_effective(config, ka, kb, label))
    try:
        r = find_homography(src, dst, scores=g.score, rng=rng, config=config.robust, image_size=size_a)
    except (EstimationError, InvalidInputError) as exc:
        att.error = f"{len(g)} guided matches: {exc}"
    else:
        att.robust = r
        att.quality = assess(r, src, size_a, n_matches=len(g), config=config.quality, final=False)
    att.timings = {"guided": (time.perf_counter() - t0) * 1e3}
    return att


def _track_window(scale: float) -> int:
    """Side (odd px) of the tracked patch for an image registered at ``scale``: what a
    :data:`TRACK_WINDOW` patch covers at the registration scale, at most :data:`TRACK_WINDOW_MAX`."""
    return min(TRACK_WINDOW_MAX, int(round(TRACK_WINDOW / scale)) | 1)


def tracking_corners(grey, keypoints: Keypoints) -> Corners:
    """The corner candidates :func:`align_pair` tracks in an image whose features are
    ``keypoints``, for callers that track one image in several pairs (``corners=``)."""
    return corner_candidates(grey, keypoints.scale, _track_window(keypoints.scale))


def _track_attempt(base: _Attempt, grey_a, grey_b, masks, size_a, config: Config, rng,
                   corners=(None, None)) -> _Attempt:
    """Full-resolution tracks of corners under ``base``'s H and a refit to them (Lucas-Kanade
    refinement): features found on a downscaled copy, or localised coarsely, get sub-pixel
    precision. Only the tracks are kept: the refit has a tight threshold.

    Half the corners come from each image (a's tracked into b under H, b's into a under H^-1):
    a track is biased where its two patches differ in sharpness or sampling, the two directions
    tend to be biased oppositely, and the pooled fit is the more accurate (on five of the
    synthetic suite's pairs, 0.05-0.57 px against 0.09-0.90 px for one direction)."""
    t0 = time.perf_counter()
    pc = config.pipeline
    H = base.robust.H
    n_a = pc.track_points // 2
    # base's H is as good as its own threshold (scaled up when its features were found on a
    # reduced copy): the tracks may move that far from its prediction.
    shift = max(config.robust.threshold, base.robust.config.threshold)
    # Corners are picked at the registration scale (a 12 MP image: on its 2 MP copy) and tracked
    # at full resolution.
    s_a, s_b = base.keypoints[0].scale, base.keypoints[1].scale
    # The tracked patch covers what a 21 px patch covers at the registration scale: an image larger
    # than that need not have more texture per patch than its copy (on 12 MP copies of the real
    # pairs, 21 px patches left boat 1-2 5.4 px off, scaled ones 2.9 px; graf 1-2 3.3 -> 2.5 px).
    # Rejecting refits where fewer than half the tracks agree helped some of those pairs and broke
    # graf 1-3 (3.3 -> 20 px): not done. (The refit's threshold is scaled too, by less: below.)
    use = [c if c is not None and c.scale in (1.0, s) else None for c, s in zip(corners, (s_a, s_b))]
    pa, pb = track(grey_a, grey_b, H, max_points=n_a, masks=masks, max_shift=shift, corner_scale=s_a,
                   window=_track_window(s_a), corners=use[0])
    qb, qa = track(grey_b, grey_a, np.linalg.inv(H), max_points=pc.track_points - n_a, masks=masks[::-1],
                   max_shift=shift, corner_scale=s_b, window=_track_window(s_b), corners=use[1])
    pa, pb = np.vstack([pa, qa]), np.vstack([pb, qb])
    # The refit's threshold grows with the image past the registration size, by 1/sqrt(s): tracks
    # on an image registered at scale s scatter between 1x (detail at full resolution) and 1/s
    # times as far (none beyond the copy, as in an enlargement), and a 1 px cut then keeps a subset
    # that one local structure fits. On the 12 MP copies of the real pairs (s = 0.4): 1 px left
    # boat 1-2 4.61 px off, graf 1-2 3.13, v_dogman 1-3 5.58; 1/s fixed those (1.93, 1.75, 2.15)
    # but followed graf 1-3's wrong feature H (20.6 px, where 1 px had pulled it to 3.1); 1/sqrt(s)
    # gives 1.43, 2.07, 2.15 and 3.5 (27 MP: boat 1-2 4.0, graf 1-3 5.6 px). Images at or below the
    # registration size keep track_threshold.
    track_thr = pc.track_threshold / math.sqrt(min(1.0, s_a, s_b))
    m = Matches(np.arange(len(pa)), np.arange(len(pa)), np.ones(len(pa)))
    effective = {"robust": {"threshold": track_thr},
                 "track": {"max_shift_px": shift, "window_px": [_track_window(s_a), _track_window(s_b)],
                           "reweight_cutoff_px": shift if pc.track_reweight else None},
                 "quality": {"max_uncertainty": config.quality.max_uncertainty},
                 "pipeline": {"escalate": pc.escalate}}
    att = _Attempt(f"{base.detector}+track", base.keypoints, m, None, None, pa, pb, m.score, None, {}, effective)
    try:
        r = find_homography(pa, pb, rng=rng, config=dataclasses.replace(config.robust, threshold=track_thr),
                            image_size=size_a)
    except (EstimationError, InvalidInputError) as exc:
        att.error = f"{len(pa)} tracks: {exc}"
    else:
        if pc.track_reweight:
            # Out to the feature fit's threshold (the tracks' own bound, ``shift``): on the large
            # copies of the real pairs the tight consensus alone left boat 1-2 at 27 MP 4.0-9.2 px
            # off over seeds 0-4 (two near-planes compete), reweighted 1.7-2.2 px; graf 1-2 at 27 MP
            # 3.3-3.5 -> 2.8 px; no pair worse by more than 0.5 px (v_dogman 1-2 at 27 MP, 8.7 -> 9.1).
            r = reweight(r, pa, pb, cutoff=shift, steps=pc.track_reweight_steps)
        att.robust = r
        q = assess(r, pa, size_a, n_matches=len(pa), config=config.quality, final=False)
        strong = r.n_inliers >= pc.track_verify_tracks and r.inlier_ratio >= pc.track_verify_fraction
        if _RANK[q.verdict] > _RANK[base.quality.verdict] and not strong:
            # Tracks start at the prediction of base's H. Many of them agreeing to a pixel is
            # photometric evidence for it (under a wrong H, Lucas-Kanade loses most tracks and the
            # rest scatter: 7-39 tracks, 24-67% consistent, on unrelated views), but a few are not:
            # then they refine the H without raising its verdict.
            att.floor = (base.quality, "feature matches", f"{r.n_inliers} of {len(pa)} tracks agree (raising it "
                         f"takes {pc.track_verify_tracks} and {pc.track_verify_fraction:.0%})")
            q = _kept_verdict(q, *att.floor)
        att.quality = q
    att.timings = {"track": (time.perf_counter() - t0) * 1e3}
    return att


def _tracks_contradict(tracked: _Attempt, base: _Attempt, size_a, sigmas: float) -> bool:
    """Whether a verified tracked refit lies further from the feature fit it started at than that
    fit's own uncertainty allows (``sigmas``, ``pipeline.track_contradiction``, at the corners of
    image a).

    The corner uncertainty measures the noise of the inliers, not their bias: a feature fit that a
    strong viewpoint change biases is as certain of itself as a right one (graf 1-3 at 12 MP,
    registered at 3 MP: 20.4 px off the truth, uncertainty 1.32 px), and its tracks, which measure
    it at full resolution, are then no more certain (3.8 px off, uncertainty 1.33 px). Tracks that
    agree with one another to within their threshold and place the corners 13 sigmas from the
    feature fit say that the feature fit is the biased one."""
    if tracked.robust is None or base.robust is None or tracked.rank()[0] < base.rank()[0]:
        return False
    sigma = base.robust.corner_uncertainty
    if sigma is None:
        return False
    return corner_error(tracked.robust.H, base.robust.H, *size_a) > sigmas * sigma


def _log_attempt(att: _Attempt) -> None:
    """With -v: one line per stage, its counts and time."""
    if not log.isEnabledFor(logging.INFO):
        return
    s = att.summary()
    times = ", ".join(f"{k} {v:.0f} ms" for k, v in att.timings.items())
    log.info("%s: %d / %d features, %d matches, %d inliers, verdict %s (%s)%s", s["detector"], s["n_features_a"],
             s["n_features_b"], s["n_matches"], s["n_inliers"], s["verdict"], times,
             f": {s['error']}" if s.get("error") else "")


def _log_nfa(att: _Attempt, size_b, cfg: Config) -> float:
    """log10 NFA of an attempt's best model (inf without one), at the attempt's working threshold."""
    from .bounds import chance_support

    if att.robust is None:
        return math.inf
    threshold = working_config(cfg, *att.keypoints).robust.threshold
    return chance_support(len(att.matches), att.robust.n_inliers, threshold, size_b[0] * size_b[1])


def _overlap_evidence(first: _Attempt, grey_a, grey_b, masks, size_a, size_b, cfg: Config, rng,
                      label: str | None = None) -> dict | None:
    """None when the images show evidence of an overlap (escalation may find it), else what was
    found: the first attempt's support and that of a quick ASIFT probe, both explainable by chance.

    The first attempt is evidence when its support is meaningful (:data:`EVIDENCE_LOG_NFA`);
    otherwise ASIFT runs on small copies (:data:`PROBE_SIZE`, :data:`PROBE_MAX_TILT`), which finds
    hundreds of inliers on wide-baseline pairs whose SIFT attempt found 6 or 7, and as few as
    unrelated images give on unrelated ones.
    """
    first_nfa = _log_nfa(first, size_b, cfg)
    if first_nfa < EVIDENCE_LOG_NFA:
        return None
    probe_cfg = dataclasses.replace(cfg, features=dataclasses.replace(
        cfg.features, asift_max_size=PROBE_SIZE, asift_max_tilt=PROBE_MAX_TILT,
        max_features=min(cfg.features.max_features, PROBE_FEATURES)))
    t0 = time.perf_counter()
    ka, kb, m, _ = match_pair(grey_a, grey_b, probe_cfg, "asift", masks)
    wcfg = working_config(probe_cfg, ka, kb)
    try:
        r = find_homography(ka.points[m.idx_a], kb.points[m.idx_b], scores=m.score, rng=rng, config=wcfg.robust,
                            image_size=size_a)
        k = r.n_inliers
    except (EstimationError, InvalidInputError):
        k = 0
    from .bounds import chance_support

    probe_nfa = chance_support(len(m), k, wcfg.robust.threshold, size_b[0] * size_b[1])
    ms = (time.perf_counter() - t0) * 1e3
    log.info("%soverlap probe (asift at %d px): %d matches, %d inliers, log10 NFA %.1f, %.0f ms", f"{label}: " if label else "", PROBE_SIZE,
             len(m), k, probe_nfa, ms)
    if probe_nfa < EVIDENCE_LOG_NFA:
        return None
    fr = first.robust
    return {"found": False, "matches": len(first.matches), "inliers": 0 if fr is None else int(fr.n_inliers),
            "log_nfa": _finite(first_nfa), "probe": {"matches": len(m), "inliers": int(k), "log_nfa": _finite(probe_nfa),
                                                   "ms": round(ms, 3)}}


def _finite(x: float):
    return None if not math.isfinite(x) else round(float(x), 3)


def no_overlap_message(ev: dict, name_a: str | None = None, name_b: str | None = None) -> str:
    """``no overlap found [between A and B] (best: N matches, M inliers; an ASIFT probe: ...)``
    from the evidence that :func:`align_pair` records under ``quality.metrics["overlap"]`` (or
    ``EstimationError.overlap``): the reason itself, and with names the CLI's one line."""
    where = f" between {name_a} and {name_b}" if name_a and name_b else ""
    return (f"no overlap found{where} (best: {ev['matches']} matches, {ev['inliers']} inliers, as many as "
            f"chance gives; an ASIFT probe: {ev['probe']['matches']} matches, {ev['probe']['inliers']} inliers)")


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
        Both images' corner candidates for tracking (:func:`~homog_cli.features.corner_candidates`
        at the keypoints' scale), when the caller tracks each image in several pairs.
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
        Images of an unsupported shape or dtype.
    EstimationError
        No attempt produced any homography (too few features or matches, degenerate matches);
        the message carries the features and matches counted.
    """
    cfg = config or Config()
    t0 = time.perf_counter()
    grey_a, mask_a = to_grey(image_a)
    grey_b, mask_b = to_grey(image_b)
    size_a = (grey_a.shape[1], grey_a.shape[0])
    size_b = (grey_b.shape[1], grey_b.shape[0])
    for name, (w, h) in (("a", size_a), ("b", size_b)):
        if min(w, h) < MIN_FEATURE_SIDE:
            raise EstimationError(f"image {name} is {w}x{h} px: too small to have features (at least "
                                  f"{MIN_FEATURE_SIDE} px on each side)")
    seed = rng if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) else None

    attempts = [_attempt(grey_a, grey_b, (mask_a, mask_b), size_a, cfg, cfg.features.detector, rng, keypoints)]
    _log_attempt(attempts[0])
    escalated = False
    t_first = time.perf_counter()
    no_overlap = None  # the evidence against an overlap, when the probe found none
    if cfg.pipeline.escalate and attempts[0].rank()[0] < _RANK["ok"] and cfg.pipeline.overlap_probe \
            and "asift" in cfg.pipeline.escalation:
        no_overlap = _overlap_evidence(attempts[0], grey_a, grey_b, (mask_a, mask_b), size_a, size_b, cfg, rng,
                                       label)
    t_probe = time.perf_counter()
    if cfg.pipeline.escalate and attempts[0].rank()[0] < _RANK["ok"] and no_overlap is None:
        escalated = True
        log.info("escalating: %s verdict %s; trying %s", attempts[0].detector, attempts[0].summary()["verdict"],
                 ", ".join(cfg.pipeline.escalation))
        for det in cfg.pipeline.escalation:
            if det == cfg.features.detector:
                continue
            att = _attempt(grey_a, grey_b, (mask_a, mask_b), size_a, cfg, det, rng)
            attempts.append(att)
            _log_attempt(att)
            if att.robust is not None and att.quality.verdict != "failed" and len(attempts[0].keypoints[0]):
                # The escalated detector (ASIFT runs on a smaller copy) found the geometry; the
                # full-resolution features matched under it are usually more precise.
                attempts.append(_guided_attempt(attempts[0], att.robust.H, size_a, cfg, rng, f"{det}+guided"))
                _log_attempt(attempts[-1])
            if max(a.rank()[0] for a in attempts[1:]) == _RANK["ok"]:
                break
    t_end = time.perf_counter()
    if escalated:
        from . import NOTICE

        top = max(attempts[1:], key=lambda a: a.rank()) if len(attempts) > 1 else attempts[0]
        log.log(NOTICE if t_end - t_probe >= NOTICE_ESCALATION_S else logging.INFO,
                "%sescalated (%s verdict %s) to %s: %.1f s, best %s verdict %s", f"{label}: " if label else "",
                attempts[0].detector,
                attempts[0].summary()["verdict"], ", ".join(cfg.pipeline.escalation), t_end - t_probe, top.detector,
                top.summary()["verdict"])
    best = max(attempts, key=lambda a: a.rank())
    t_track = 0.0
    if cfg.pipeline.track and best.robust is not None and best.quality.verdict != "failed":
        tracked = _track_attempt(best, grey_a, grey_b, (mask_a, mask_b), size_a, cfg, rng, corners or (None, None))
        attempts.append(tracked)
        _log_attempt(tracked)
        t_track = tracked.timings["track"]
        # Kept when at least as well verified and more certain (the rank's second key), or when
        # it contradicts the H it started from (below).
        base, best = best, max(attempts, key=lambda a: a.rank())
        if best is not tracked and _tracks_contradict(tracked, base, size_a, cfg.pipeline.track_contradiction):
            best = tracked
    if best.robust is None:
        first = attempts[0]
        if no_overlap is not None:
            exc = EstimationError(no_overlap_message(no_overlap), n_features_a=len(first.keypoints[0]),
                                  n_features_b=len(first.keypoints[1]), n_matches=len(first.matches))
            exc.overlap = no_overlap  # for callers that name the images (no_overlap_message)
            raise exc
        raise EstimationError(
            "no homography found: " + "; ".join(f"{a.detector}: {a.error}" for a in attempts),
            n_features_a=len(first.keypoints[0]), n_features_b=len(first.keypoints[1]),
            n_matches=len(first.matches))
    # The reported verdict: from the evidence, on the kept attempt (the attempts' own are triage).
    t_verdict = time.perf_counter()
    quality = assess(best.robust, best.src, size_a, n_matches=len(best.matches), config=cfg.quality,
                     points_b=best.dst, size_b=size_b, images=(grey_a, grey_b), final=True,
                     rng=seed if seed is not None else 0)
    if best.floor is not None and _RANK[quality.verdict] > _RANK[best.floor[0].verdict]:
        quality = _kept_verdict(quality, *best.floor)
    if no_overlap is not None and quality.verdict == "failed":
        # One plain reason instead of every check the chance model failed.
        quality = dataclasses.replace(quality, reasons=(no_overlap_message(no_overlap),),
                                      metrics={**quality.metrics, "overlap": no_overlap})
    timings = {k: float(attempts[0].timings.get(k, 0.0)) for k in ("features", "matching", "estimation", "guided")}
    timings["escalation"] = (t_end - t_probe) * 1e3 if escalated else 0.0  # the probe apart
    timings["probe"] = (t_probe - t_first) * 1e3
    timings["track"] = t_track
    timings["verdict"] = (time.perf_counter() - t_verdict) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return PairResult(
        robust=best.robust, quality=quality, points_a=best.src, points_b=best.dst, scores=best.scores,
        size_a=size_a, size_b=size_b, n_features_a=len(best.keypoints[0]), n_features_b=len(best.keypoints[1]),
        n_matches=len(best.matches), detector=best.detector, escalated=escalated,
        attempts=tuple(a.summary() for a in attempts), timings=timings, config=cfg, seed=seed,
        keypoints=best.keypoints, work_scale=(attempts[0].keypoints[0].scale, attempts[0].keypoints[1].scale),
        effective=best.effective)
