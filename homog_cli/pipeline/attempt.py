"""One attempt of the pair pipeline: correspondences in, a robust fit, its triage, and the
verdict it may not rise above (:func:`fit`). Where the correspondences come from is the attempt's
kind: features detected and matched (:func:`features_attempt`), features re-matched under a
known H (:func:`guided_attempt`), corners tracked at full resolution under a known H
(:func:`track_attempt`).

References
----------
J. Shi and C. Tomasi, "Good features to track", CVPR 1994 (corners that track well).
S. Baker and I. Matthews, "Lucas-Kanade 20 years on: a unifying framework", IJCV 56, 2004.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..errors import EstimationError
from ..features import (MIN_FEATURE_SIDE, Corners, Keypoints, Matches, corner_candidates, descriptor_distance, detect,
                        guided_match, match, to_grey, track)
from ..geometry import local_scale
from ..quality import Quality, Verdict, triage
from ..refine import reweight
from ..robust import RobustResult, find_homography

__all__ = ["PairImages", "Attempt", "Floor", "fit", "features_attempt", "guided_attempt", "track_attempt", "match_pair",
           "working_config", "tracking_corners"]

#: Guided matching runs after a first fit with at least this many inliers: below, the fit is too
#: weak to predict where the matches lie (a chance fit of 4-7 points).
GUIDED_MIN_INLIERS = 8
#: The descriptor-distance bound of guided matching is ``guided_max_distance`` times this
#: percentile of the first fit's inliers' distances, or of all putative matches' when re-matching
#: under an escalated detector's H: a lone candidate inside the radius must look like a match,
#: not merely be the only one.
GUIDED_INLIER_PERCENTILE = 95
GUIDED_MATCH_PERCENTILE = 90
#: The tracked patch covers what a 21 px patch covers at the registration scale, at most 61 px
#: (docs/decisions/002-tracking-at-full-resolution.md).
TRACK_WINDOW = 21
TRACK_WINDOW_MAX = 61


@dataclass(frozen=True)
class PairImages:
    """The two images as every attempt reads them: 8-bit grey, alpha masks (or None), sizes
    ``(width, height)``; :meth:`of` makes them from any image :func:`~homog_cli.features.to_grey`
    accepts.

    Raises
    ------
    EstimationError
        From :meth:`of`: an image too small to have features.
    """

    grey_a: np.ndarray
    grey_b: np.ndarray
    masks: tuple
    size_a: tuple
    size_b: tuple

    @classmethod
    def of(cls, image_a, image_b) -> "PairImages":
        grey_a, mask_a = to_grey(image_a)
        grey_b, mask_b = to_grey(image_b)
        size_a, size_b = (grey_a.shape[1], grey_a.shape[0]), (grey_b.shape[1], grey_b.shape[0])
        for name, (w, h) in (("a", size_a), ("b", size_b)):
            if min(w, h) < MIN_FEATURE_SIDE:
                raise EstimationError(f"image {name} is {w}x{h} px: too small to have features (at least "
                                      f"{MIN_FEATURE_SIDE} px on each side)")
        return cls(grey_a, grey_b, (mask_a, mask_b), size_a, size_b)


@dataclass(frozen=True)
class Floor:
    """A verdict an attempt may not rise above: ``quality``'s, from the ``label`` it refines, and
    ``why`` it is held there."""

    quality: Quality
    label: str
    why: str

    def cap(self, q: Quality) -> Quality:
        return q.capped(self.quality, self.label, self.why)


@dataclass(eq=False)  # an attempt is itself: compared by identity, never field by field
class Attempt:
    """One attempt: its correspondences (``src``, ``dst``, ``scores``, from ``matches`` of
    ``keypoints``), and after :func:`fit` its ``robust`` result and triage ``quality``, or the
    ``error`` that left it without a model."""

    detector: str
    keypoints: tuple
    matches: Matches
    src: np.ndarray
    dst: np.ndarray
    scores: np.ndarray | None
    timings: dict
    effective: dict = field(default_factory=dict)
    robust: RobustResult | None = None
    quality: Quality | None = None
    error: str | None = None
    floor: Floor | None = None

    @property
    def verdict(self) -> Verdict:
        return Verdict.FAILED if self.quality is None else self.quality.verdict

    def summary(self) -> dict:
        d = {"detector": self.detector, "n_features_a": len(self.keypoints[0]), "n_features_b": len(self.keypoints[1]),
             "n_matches": len(self.matches), "ms": round(sum(self.timings.values()), 3), "effective": self.effective}
        if self.robust is not None:
            d.update(n_inliers=self.robust.n_inliers, verdict=str(self.quality.verdict),
                     reasons=list(self.quality.reasons), H=self.robust.H.tolist())
        else:
            d.update(n_inliers=0, verdict="failed", error=self.error)
        return d

    def rank(self):
        """Verdict first, then precision: the smaller corner uncertainty, then more inliers."""
        if self.robust is None:
            return (-1, 0.0, 0)
        unc = self.robust.corner_uncertainty
        return (self.quality.verdict.rank, -(unc if unc is not None else np.inf), self.robust.n_inliers)


def fit(att: Attempt, size_a, config: Config, rng, *, what: str, refine=None, floor=None) -> Attempt:
    """The one step: fit ``att``'s correspondences (``config.robust``), optionally ``refine`` the
    result, triage it, and hold it at the floor that ``floor(att)`` names (a :class:`Floor` or
    None) when its verdict would rise above it (``att.floor`` then records it, and the reported
    verdict is held there too). A fit that cannot be made leaves ``att.error`` (prefixed by
    ``what``, which counts the correspondences) instead. Returns ``att``."""
    t0 = time.perf_counter()
    try:
        r = find_homography(att.src, att.dst, scores=att.scores, rng=rng, config=config.robust, image_size=size_a)
    except EstimationError as exc:
        att.error = f"{what}: {exc}"
    else:
        att.robust = refine(r) if refine is not None else r
        att.quality = triage(att.robust, att.src, size_a, n_matches=len(att.matches), config=config.quality)
        held = floor(att) if floor is not None else None
        if held is not None and att.quality.verdict > held.quality.verdict:
            att.floor, att.quality = held, held.cap(att.quality)
    att.timings["estimation"] = (time.perf_counter() - t0) * 1e3
    return att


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


def features_attempt(pair, config: Config, detector: str, rng, keypoints=None) -> Attempt:
    """Features of ``detector`` detected in both images of ``pair`` (or ``keypoints`` detected
    already, which are only matched), matched, fitted, and re-matched once under the fit (guided
    matching, ``matching.guided``): the guided fit is kept when it has more inliers, held at the
    first fit's verdict (guided matches are searched around its predictions, so they agree with it
    whether it is right or not: docs/decisions/003-refinements-and-evidence.md)."""
    if keypoints is not None:  # detected once per image by the caller (stitching)
        t0 = time.perf_counter()
        ka, kb = keypoints
        m = match(ka, kb, config.matching)
        timings = {"features": 0.0, "matching": (time.perf_counter() - t0) * 1e3}
    else:
        ka, kb, m, timings = match_pair(pair.grey_a, pair.grey_b, config, detector, pair.masks)
    config = working_config(config, ka, kb)
    att = Attempt(detector, (ka, kb), m, ka.points[m.idx_a], kb.points[m.idx_b], m.score, timings,
                  _feature_effective(config, ka, kb, detector))
    fit(att, pair.size_a, config, rng, what=f"{len(m)} matches from {len(ka)} and {len(kb)} features")
    if config.matching.guided and att.robust is not None and att.robust.n_inliers >= GUIDED_MIN_INLIERS:
        t1 = time.perf_counter()
        r = att.robust
        d_in = descriptor_distance(ka, kb, m.idx_a[r.inliers], m.idx_b[r.inliers])
        g = _guided_matches(ka, kb, r.H, config, float(np.percentile(d_in, GUIDED_INLIER_PERCENTILE)))
        if len(g) > r.n_inliers:
            held = Floor(att.quality, "first fit", f"{len(g)} guided matches were searched around its prediction "
                         "and cannot raise it")
            refit = fit(Attempt(detector, (ka, kb), g, ka.points[g.idx_a], kb.points[g.idx_b], g.score, {}),
                        pair.size_a, config, rng, what="guided", floor=lambda _: held)
            if refit.robust is not None and refit.robust.n_inliers > r.n_inliers:
                att.robust, att.quality, att.floor = refit.robust, refit.quality, refit.floor
                att.matches, att.src, att.dst, att.scores = g, refit.src, refit.dst, g.score
        timings["guided"] = (time.perf_counter() - t1) * 1e3
    return att


def _guided_matches(ka, kb, H, config: Config, max_distance: float) -> Matches:
    return guided_match(ka, kb, H, radius=config.matching.guided_radius * config.robust.threshold,
                        ratio=config.matching.guided_ratio, max_distance=max_distance * config.matching.guided_max_distance)


def guided_attempt(base: Attempt, H: np.ndarray, size_a, config: Config, rng, label: str) -> Attempt:
    """Guided matching of ``base``'s keypoints under ``H`` and a refit: the precision of the first
    (full-resolution) features with the geometry that a stronger detector found."""
    t0 = time.perf_counter()
    ka, kb = base.keypoints
    config = working_config(config, ka, kb)
    if len(base.matches):
        d_all = descriptor_distance(ka, kb, base.matches.idx_a, base.matches.idx_b)
        max_distance = float(np.percentile(d_all, GUIDED_MATCH_PERCENTILE))
    else:
        max_distance = np.inf
    g = _guided_matches(ka, kb, H, config, max_distance)
    att = Attempt(label, base.keypoints, g, ka.points[g.idx_a], kb.points[g.idx_b], g.score, {},
                  _feature_effective(config, ka, kb, label))
    fit(att, size_a, config, rng, what=f"{len(g)} guided matches")
    att.timings = {"guided": (time.perf_counter() - t0) * 1e3}
    return att


def _track_window(scale: float) -> int:
    """Side (odd px) of the tracked patch for an image registered at ``scale``: what a
    :data:`TRACK_WINDOW` patch covers at the registration scale, at most :data:`TRACK_WINDOW_MAX`."""
    return min(TRACK_WINDOW_MAX, int(round(TRACK_WINDOW / scale)) | 1)


def tracking_corners(grey, keypoints: Keypoints) -> Corners:
    """The corner candidates :func:`~homog_cli.pipeline.align_pair` tracks in an image whose
    features are ``keypoints``, for callers that track one image in several pairs (``corners=``)."""
    return corner_candidates(grey, keypoints.scale, _track_window(keypoints.scale))


def track_attempt(base: Attempt, pair, config: Config, rng, corners=(None, None)) -> Attempt:
    """Full-resolution tracks of corners under ``base``'s H and a refit to them (Lucas-Kanade
    refinement): features found on a downscaled copy, or localised coarsely, get sub-pixel
    precision. Only the tracks are kept: the refit has a tight threshold
    (docs/decisions/002-tracking-at-full-resolution.md).

    Half the corners come from each image (a's tracked into b under H, b's into a under H^-1):
    a track is biased where its two patches differ in sharpness or sampling, the two directions
    tend to be biased oppositely, and the pooled fit is the more accurate."""
    t0 = time.perf_counter()
    pc = config.pipeline
    H = base.robust.H
    n_a = pc.track_points // 2
    # base's H is as good as its own threshold (scaled up when its features were found on a
    # reduced copy): the tracks may move that far from its prediction.
    shift = max(config.robust.threshold, base.robust.config.threshold)
    # Corners are picked at the registration scale and tracked at full resolution.
    s_a, s_b = base.keypoints[0].scale, base.keypoints[1].scale
    use = [c if c is not None and c.scale in (1.0, s) else None for c, s in zip(corners, (s_a, s_b))]
    pa, pb = track(pair.grey_a, pair.grey_b, H, max_points=n_a, masks=pair.masks, max_shift=shift, corner_scale=s_a,
                   window=_track_window(s_a), corners=use[0], match_resolution=pc.track_match_resolution)
    qb, qa = track(pair.grey_b, pair.grey_a, np.linalg.inv(H), max_points=pc.track_points - n_a,
                   masks=pair.masks[::-1], max_shift=shift, corner_scale=s_b, window=_track_window(s_b),
                   corners=use[1], match_resolution=pc.track_match_resolution)
    pa, pb = np.vstack([pa, qa]), np.vstack([pb, qb])
    # The refit's threshold grows with the image past the registration size, by 1/sqrt(s)
    # (docs/decisions/002-tracking-at-full-resolution.md); images at or below the registration
    # size keep track_threshold.
    track_thr = pc.track_threshold / math.sqrt(min(1.0, s_a, s_b))
    m = Matches(np.arange(len(pa)), np.arange(len(pa)), np.ones(len(pa)))
    # Lucas-Kanade locates a's corners in a's pixels (b warped onto a) and b's in b's: an error
    # of a's corners in b's pixels is H's local scale times larger than where it was made.
    scale = None
    if pc.track_reweight and pc.track_scale_weights:
        scale = np.concatenate([local_scale(H, pa[:len(pa) - len(qa)]), np.ones(len(qa))])
        if not (np.isfinite(scale).all() and (scale > 0).all()):  # a track on H's horizon
            scale = None
    effective = {"robust": {"threshold": track_thr},
                 "track": {"max_shift_px": shift, "window_px": [_track_window(s_a), _track_window(s_b)],
                           "reweight_cutoff_px": shift if pc.track_reweight else None,
                           "scale_weights": scale is not None, "match_resolution": pc.track_match_resolution},
                 "quality": {"max_uncertainty": config.quality.max_uncertainty},
                 "pipeline": {"escalate": pc.escalate}}
    att = Attempt(f"{base.detector}+track", base.keypoints, m, pa, pb, None, {}, effective)
    # Out to the feature fit's threshold (the tracks' own bound, ``shift``): a scene planar to a
    # few tenths of a pixel holds several consensus sets (docs/decisions/005-reweighting.md).
    refine = None
    if pc.track_reweight:
        def refine(r):
            return reweight(r, pa, pb, cutoff=shift, steps=pc.track_reweight_steps, noise_scale=scale)

    def held(tracked: Attempt) -> Floor | None:
        # Tracks start at the prediction of base's H. Many of them agreeing to a pixel is
        # photometric evidence for it (under a wrong H, Lucas-Kanade loses most tracks and the rest
        # scatter), but a few are not: then they refine the H without raising its verdict.
        r = tracked.robust
        if r.n_inliers >= pc.track_verify_tracks and r.inlier_ratio >= pc.track_verify_fraction:
            return None
        return Floor(base.quality, "feature matches", f"{r.n_inliers} of {len(pa)} tracks agree (raising it takes "
                     f"{pc.track_verify_tracks} and {pc.track_verify_fraction:.0%})")

    fit(att, pair.size_a, dataclasses.replace(config, robust=dataclasses.replace(config.robust, threshold=track_thr)),
        rng, what=f"{len(pa)} tracks", refine=refine, floor=held)
    att.timings = {"track": (time.perf_counter() - t0) * 1e3}
    return att
