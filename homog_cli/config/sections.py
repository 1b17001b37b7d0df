"""The config's sections, one frozen dataclass each, every default declared once (the knobs users
turn: a module constant elsewhere is an internal, with its reason beside it)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InvalidInputError
from .checks import check_bool as _bool, check_choice as _choice, check_int as _int, check_number as _num
from .choices import BLENDERS, DETECTORS, MATCHERS, MAX_ITERS, METHODS, SCORES

__all__ = ["RobustConfig", "FeatureConfig", "MatchConfig", "QualityConfig", "PipelineConfig", "StitchConfig"]


def _views(value) -> tuple:
    """``asift_views`` as a tuple of ``(size, max_tilt)`` int pairs, 1 to 6 of them, each size 64
    to 4096 px and tilt 0 to 8, no step twice."""
    try:
        views = tuple((v[0], v[1]) for v in value if len(v) == 2)
        ok = len(views) == len(value)
    except (TypeError, KeyError, IndexError):
        ok = False
    if ok:
        ok = 1 <= len(views) <= 6 and all(
            isinstance(s, int) and not isinstance(s, bool) and 64 <= s <= 4096 and isinstance(t, int)
            and not isinstance(t, bool) and 0 <= t <= 8 for s, t in views) and len(set(views)) == len(views)
    if not ok:
        raise InvalidInputError(f"asift_views: expected 1 to 6 distinct [size, max_tilt] steps (size 64-4096 px, "
                                f"tilt 0-8), such as [[320, 2], [480, 3], [640, 5]]; got {value!r}")
    return views


#: ``RobustConfig.min_iters``' default, which a smaller ``max_iters`` caps.
DEFAULT_MIN_ITERS = 20


@dataclass(frozen=True)
class RobustConfig:
    """Options of the robust estimator (see :func:`homog_cli.robust.find_homography`).

    Attributes
    ----------
    threshold : float
        Inlier threshold, px of image b (one-way transfer error).
    confidence : float
        Probability, in (0, 1), that the adaptive stopping rule has drawn one all-inlier sample.
    max_iters : int
        Upper bound on the number of hypotheses: minimal samples that pass the screen (no
        collinear triple, consistent orientation) and solve, at most :data:`MAX_ITERS`.
        Screened-out samples are drawn on top, up to 100 x max_iters in all, as OpenCV's USAC
        counts.
    min_iters : int
        Lower bound (guards against a lucky early sample with an optimistic inlier ratio). A
        ``max_iters`` below the default 20 caps it; a ``min_iters`` set above ``max_iters`` is
        refused.
    score : {"msac", "magsac"}
        Hypothesis score: the truncated quadratic (MSAC) or MAGSAC++'s marginalised loss; MSAC, as
        accurate and faster, is the default (docs/decisions/001-msac-default.md).
    score_radius : float
        Radius up to which residuals contribute to the score, in thresholds (1 to 10). MAGSAC++'s
        maximum residual ``K sigma_max``; 2.5 gives OpenCV's 7.5 px at the default 3 px threshold.
        The inlier mask and the stopping rule always use ``threshold`` itself.
    local_optimisation : int
        Rounds of iterated reweighted least squares on each new best model (0 = off).
    sprt : bool
        Wald's sequential test to stop scoring hopeless hypotheses early.
    refine : bool
        Final Levenberg-Marquardt refinement on the inliers.
    method : str
        ``"homog"`` or one of OpenCV's estimators (:data:`METHODS`).
    rival_max_inliers, rival_fraction : int, float
        While the best model has fewer than ``rival_max_inliers`` inliers (thin support), the loop
        scores in full every hypothesis that could reach ``rival_fraction`` of the best score, and
        keeps the best one most of whose inliers are not the best's: a repeated structure or a
        second plane can then explain the matches as well.
    rival_support, rival_distance : float
        Such a model is reported as a rival (and the verdict becomes ``suspect``) when its support
        reaches ``rival_support`` of the result's and its corners lie more than ``rival_distance``
        thresholds away (:attr:`homog_cli.robust.RobustResult.rival`).
    """

    threshold: float = 3.0
    confidence: float = 0.999
    max_iters: int = 10000
    min_iters: int = DEFAULT_MIN_ITERS
    score: str = "msac"
    score_radius: float = 2.5
    local_optimisation: int = 5
    sprt: bool = True
    refine: bool = True
    method: str = "homog"
    rival_max_inliers: int = 50
    rival_fraction: float = 0.7
    rival_support: float = 0.8
    rival_distance: float = 2.0

    def __post_init__(self):
        _num(self, "threshold", 1e-3, 1e6)  # below a thousandth of a pixel nothing is an inlier
        _num(self, "confidence", 0.0, 1.0, lo_open=True, hi_open=True)
        _int(self, "max_iters", 1, MAX_ITERS)
        _int(self, "min_iters", 0, MAX_ITERS)
        if self.min_iters > self.max_iters:
            if self.min_iters != DEFAULT_MIN_ITERS:  # asked for both: a contradiction
                raise InvalidInputError(f"robust.min_iters: {self.min_iters} is more than max_iters ({self.max_iters})")
            object.__setattr__(self, "min_iters", self.max_iters)  # only max_iters asked for: it caps the default
        _int(self, "local_optimisation", 0, 100)
        _choice(self, "score", SCORES)
        _num(self, "score_radius", 1.0, 10.0)
        _bool(self, "sprt", "refine")
        _choice(self, "method", METHODS)
        _int(self, "rival_max_inliers", 0, 10**9)
        _num(self, "rival_fraction", 0.0, 1.0)
        _num(self, "rival_support", 0.0, 1.0, lo_open=True)
        _num(self, "rival_distance", 0.0, 1e6)


@dataclass(frozen=True)
class FeatureConfig:
    """Feature detection (see :mod:`homog_cli.features`).

    Attributes
    ----------
    detector : {"sift", "rootsift", "orb", "akaze", "brisk", "asift"}
    max_features : int
        Keep at most this many keypoints per image, strongest first (4 to 10^6).
    work_megapixels : float
        Registration resolution: detect and match on a copy scaled down to at most this many
        megapixels (0 = full size), as cv2.Stitcher's ``registrationResol``; keypoints are mapped
        back to full resolution, the feature stage's thresholds are scaled to match, and tracking
        at full resolution restores the precision. The default leaves the usual 0.3-2 MP images
        alone (docs/benchmarks.md, end to end).
    max_size : int
        Downscale for detection so that the long side is at most this many px (0 = no limit);
        keypoints are mapped back to full resolution.
    asift_max_size : int
        The same for ASIFT (affine view synthesis), which costs about 40 detections.
    asift_max_tilt : int
        ASIFT's simulated tilts are sqrt(2)^k for k = 0 .. this (0 to 8; 5, Morel and Yu's and
        OpenCV's default, simulates tilts up to 5.7 in about 41 views per image), each at several
        rotations.
    """

    detector: str = "sift"
    max_features: int = 8000
    work_megapixels: float = 2.0
    max_size: int = 0
    asift_max_size: int = 640
    asift_max_tilt: int = 5

    def __post_init__(self):
        _choice(self, "detector", DETECTORS)
        _int(self, "max_features", 4, 10**6)
        _num(self, "work_megapixels", 0.0, 1000.0)
        _int(self, "max_size", 0, 10**6)
        _int(self, "asift_max_size", 0, 10**6)
        _int(self, "asift_max_tilt", 0, 8)


@dataclass(frozen=True)
class MatchConfig:
    """Matching (see :mod:`homog_cli.features`).

    Attributes
    ----------
    matcher : {"auto", "bf", "flann"}
        Brute force, FLANN, or FLANN above 4000 descriptors.
    ratio : float
        Lowe's ratio test, in (0, 1].
    mutual : bool
        Keep only mutual nearest neighbours.
    guided : bool
        After a first estimate, re-match under it and refit (recovers matches that the ratio test
        dropped).
    guided_radius : float
        Search radius of guided matching in thresholds (px = guided_radius x threshold).
    guided_ratio : float
        Ratio test of guided matching among the candidates inside the radius (looser than
        ``ratio``: the geometry has already removed most of the confusers).
    guided_max_distance : float
        Bound on a guided match's descriptor distance, as a multiple of the 95th percentile of the
        first estimate's inliers (90th of all putative matches when re-matching under an escalated
        detector's H): it guards keypoints that have a single candidate, where no ratio applies.
    """

    matcher: str = "auto"
    ratio: float = 0.8
    mutual: bool = False
    guided: bool = True
    guided_radius: float = 2.0
    guided_ratio: float = 0.9
    guided_max_distance: float = 1.25

    def __post_init__(self):
        _choice(self, "matcher", MATCHERS)
        _num(self, "ratio", 0.0, 1.0, lo_open=True)
        _bool(self, "mutual", "guided")
        _num(self, "guided_radius", 0.0, 100.0, lo_open=True)
        _num(self, "guided_ratio", 0.0, 1.0, lo_open=True)
        _num(self, "guided_max_distance", 0.0, 100.0, lo_open=True)


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the verdict (see :mod:`homog_cli.quality`).

    The verdict a result reports comes from the evidence: ``ok`` when the 95% error bound is under
    ``max_error_px`` and nothing else speaks against it. The keys after ``max_nfa`` are the
    pipeline's triage of its attempts (which to escalate, which to keep) and do not decide the
    reported verdict.

    Attributes
    ----------
    max_error_px : float
        Largest error bound (``error_bound_px``, px of b) of an ``ok`` result; above: ``suspect``.
    min_photometric : float
        Lowest photometric agreement of the overlap (ZNCC of gradient magnitudes,
        :func:`homog_cli.features.agreement.photometric_agreement`) of an ``ok`` result.
    max_nfa : float
        Largest log10 number of false alarms of the support (:func:`homog_cli.bounds.chance_support`):
        above, the inliers are what random correspondences give: ``failed``.
    min_inliers : int
        Fewer inliers: ``failed``.
    suspect_inliers : int
        Fewer inliers: ``suspect``.
    min_inlier_ratio : float
        Lower inlier ratio (of the matches): ``suspect``.
    min_coverage : float
        Smaller fraction of image a's 8x8 grid cells holding an inlier: ``suspect``.
    max_scale_change : float
        Larger ratio of the local scales of H across image a (or of its scale to 1): ``suspect``.
    max_uncertainty : float
        Larger corner uncertainty (px, 1 sigma): ``suspect``.
    max_rmse : float
        Larger RMS transfer error of the inliers, in thresholds: ``suspect``. With Gaussian noise
        and the threshold at 3 sigma, a correct H's inliers have an RMS near 0.47 thresholds
        (sqrt(2) sigma); points spread evenly over the threshold's disc have 1/sqrt(2) = 0.71, so
        an RMS above 0.7 means no concentration at the model.
    """

    max_error_px: float = 5.0
    min_photometric: float = 0.3
    max_nfa: float = 0.0
    min_inliers: int = 12
    suspect_inliers: int = 30
    min_inlier_ratio: float = 0.1
    min_coverage: float = 0.1
    max_scale_change: float = 8.0
    max_uncertainty: float = 5.0
    max_rmse: float = 0.7

    def __post_init__(self):
        _num(self, "max_error_px", 0.0, 1e6, lo_open=True)
        _num(self, "min_photometric", -1.0, 1.0)
        _num(self, "max_nfa", -1e6, 1e6)
        _int(self, "min_inliers", 5, 10**6)
        _int(self, "suspect_inliers", 0, 10**6)
        _num(self, "min_inlier_ratio", 0.0, 1.0)
        _num(self, "min_coverage", 0.0, 1.0)
        _num(self, "max_scale_change", 1.0, 1e6)
        _num(self, "max_uncertainty", 0.0, 1e6, lo_open=True)
        _num(self, "max_rmse", 0.0, 10.0, lo_open=True)


@dataclass(frozen=True)
class PipelineConfig:
    """The two-image pipeline (see :mod:`homog_cli.pipeline`).

    Attributes
    ----------
    escalate : bool
        When the verdict is not ``ok``, retry with the ``escalation`` detectors and keep the best
        verified result (MODS-style; Mishkin, Matas and Perdoch, CVIU 2015).
    escalation : tuple of str
        Detectors tried in order, each at most once, stopping at the first ``ok``.
    asift_views : tuple of (int, int)
        ASIFT's steps in the escalation, cheap views first: ``(long side px, max tilt)`` each (the
        tilts simulated are sqrt(2)^k, k = 0 .. max tilt), tried in order while nothing is ``ok``
        (docs/decisions/006-overlap-evidence.md).
    overlap_probe : bool
        Stop escalating, and refuse the pair as "no overlap found", when neither the first attempt
        nor the escalation's first step finds support that chance would not give (a-contrario,
        :func:`homog_cli.bounds.chance_support`): unrelated images are refused after the cheapest
        step. Off: every step runs whatever the evidence.
    max_pixels : int
        Refuse images whose header declares more pixels (checked before decoding).
    ignore_orientation : bool
        Keep images in their stored frame; by default an EXIF Orientation tag (JPEG, TIFF, WebP)
        turns them into the frame a viewer shows, as OpenCV's ``imread`` does, and every H is in
        those frames.
    track : bool
        Refine a verified H at full resolution: corners inside the overlap are tracked into the
        other image warped by H (Lucas-Kanade), and H is refitted to the tracks; taken only on
        evidence the refit did not make (``refit_photometric_gain``;
        docs/decisions/003-refinements-and-evidence.md).
    track_points : int
        Most corners tracked, half from each image.
    track_threshold : float
        Inlier threshold of the refit to the tracks, px in image b (tracks are sub-pixel), at the
        registration size: divided by the square root of the registration scale for larger images
        (docs/decisions/002-tracking-at-full-resolution.md).
    track_reweight : bool
        After the refit, reweight it over every track within the feature fit's threshold of it
        (Tukey's biweight, :func:`homog_cli.refine.reweight`): a consensus at the tight threshold
        is one part of a scene that is planar only to a few tenths of a pixel, and which part
        wins depends on the seed (docs/decisions/005-reweighting.md).
    track_reweight_steps : int
        Reweighting steps (each a weighted Levenberg-Marquardt fit); the corner error settles
        after the third.
    track_scale_weights : bool
        Reweight each track in the frame it was located in: a corner of a tracked into b is as
        precise in a's pixels as one of b is in b's, so its error in b is divided by the local
        scale of H there (docs/decisions/010-tracks-weighted-where-located.md).
    track_match_resolution : bool
        Before tracking, blur whichever image samples the overlap more finely to the other's
        resolution (:func:`homog_cli.features.resolution_blur`, from H's local scale): across a
        zoom, the patches Lucas-Kanade compares otherwise differ in detail, and the tracks are
        biased (docs/decisions/011-tracks-at-one-resolution.md).
    track_before_escalating : bool
        When the first fit is ``suspect``, track under it before escalating: when its tracked
        refit is ``ok`` (the tracks' evidence, ``track_verify_*``), there is no escalation
        (docs/decisions/012-tracks-before-escalating.md).
    track_verify_tracks, track_verify_fraction : int, float
        Tracks may raise the verdict of the fit they started at only when at least this many of
        them, and this fraction, agree: under a wrong H, Lucas-Kanade loses most tracks and the
        rest scatter (docs/decisions/003-refinements-and-evidence.md).
    refit_admit_px : float
        A refinement (the tracked refit) replaces the fit it started from when it lies within that
        fit's own 95% error bound of it, or within this many px (a feature fit localised to a
        fraction of a pixel states a bound smaller than its keypoints' bias): the base's
        correspondences, which the refinement did not use, do not contradict it.
    refit_photometric_gain : float
        ... or when the overlap agrees better under it photometrically by at least this
        (:func:`homog_cli.features.photometric_agreement`); never when its reported verdict is
        worse. A refinement outside the bound that the overlap scores worse by more than this
        does not cap the base's verdict (docs/decisions/003-refinements-and-evidence.md).
    """

    escalate: bool = True
    escalation: tuple = ("asift",)
    asift_views: tuple = ((320, 2), (480, 3), (640, 5))
    overlap_probe: bool = True
    max_pixels: int = 100_000_000
    ignore_orientation: bool = False
    track: bool = True
    track_points: int = 2000
    track_threshold: float = 1.0
    track_reweight: bool = True
    track_reweight_steps: int = 3
    track_scale_weights: bool = True
    track_match_resolution: bool = True
    track_before_escalating: bool = True
    track_verify_tracks: int = 100
    track_verify_fraction: float = 0.8
    refit_admit_px: float = 1.0
    refit_photometric_gain: float = 0.02

    def __post_init__(self):
        if isinstance(self.escalation, (str, bytes)) or not hasattr(self.escalation, "__iter__"):
            raise InvalidInputError(f"escalation: expected a list of detectors, got {self.escalation!r}")
        esc = tuple(self.escalation)
        object.__setattr__(self, "escalation", esc)
        bad = [d for d in esc if d not in DETECTORS]
        if bad:
            raise InvalidInputError(f"escalation: unknown detector {bad[0]!r}; expected {', '.join(DETECTORS)}")
        twice = sorted({d for d in esc if esc.count(d) > 1})
        if twice:  # each step is a retry: a detector tried twice only doubles the wait
            raise InvalidInputError(f"escalation: {twice[0]!r} is listed {esc.count(twice[0])} times; each detector "
                                    "at most once")
        object.__setattr__(self, "asift_views", _views(self.asift_views))
        _int(self, "max_pixels", 1, 10**12)
        _bool(self, "escalate", "overlap_probe", "ignore_orientation", "track", "track_reweight",
              "track_scale_weights", "track_match_resolution", "track_before_escalating")
        _int(self, "track_points", 8, 10**6)
        _num(self, "track_threshold", 0.0, 100.0, lo_open=True)
        _int(self, "track_reweight_steps", 1, 100)
        _int(self, "track_verify_tracks", 0, 10**6)
        _num(self, "track_verify_fraction", 0.0, 1.0)
        _num(self, "refit_admit_px", 0.0, 1e6)
        _num(self, "refit_photometric_gain", 0.0, 1.0)


@dataclass(frozen=True)
class StitchConfig:
    """Stitching many images (see :mod:`homog_cli.mosaic` and :mod:`homog_cli.compose`).

    Attributes
    ----------
    detect_scale : float
        Features are detected on copies scaled by at most this (in (0, 1]), relying on tracking
        for full-resolution precision; 1 = full size. Ignored (full size) when ``track`` is off.
    prescreen_features : int
        Each pair is first matched on this many features of each image (evenly chosen), so that
        pairs that share nothing cost almost nothing: full matching is the dearest step, and most
        pairs of a strip or grid do not overlap.
    prescreen_matches : int
        A pair goes on to full verification with at least this many pre-screen matches (a real
        overlap keeps 12 or more of 600 on the synthetic strips) ...
    prescreen_inliers : int
        ... and at least this many of them consistent with one homography (at twice the
        threshold): look-alike blobs give matches, not a consensus (7 at most between views of a
        grid that share nothing, 12 or more between neighbours).
    max_partners : int
        With more than ``max_partners + 1`` images, each image is verified only with the images
        its features vote for most (:func:`homog_cli.mosaic.votes.image_votes`), at most this
        many, and its best 2 whatever their votes; every pair below that. A grid view overlaps 8
        neighbours, a zoomed-out one a few more.
    min_votes : int
        ... of which only those with at least this many votes both ways.
    vote_neighbours : int
        A feature votes for the image of its nearest neighbour among its ``vote_neighbours``
        nearest, when that one is closer than ``vote_ratio`` times the last of them (which stands
        for a non-match; a point seen in up to ``vote_neighbours - 1`` images keeps its votes).
    vote_ratio : float
    min_overlap : float
        After the first verification, untried pairs whose footprints, placed by the verified
        pairs, overlap by at least this fraction of the smaller image are verified too: they close
        the loops that the votes missed.
    adjust : bool
        Adjust every transform jointly over every verified pair (robust least squares), so that
        loops close, when the verified pairs contain a loop.
    adjust_points : int
        Most inlier correspondences of one pair that the adjustment uses (evenly chosen).
    adjust_loss_scale : float or "auto"
        px: the soft-L1 loss of the adjustment is quadratic below it and linear above; ``"auto"``:
        half the correspondences' robust noise scale, nearly an L1 cost (see
        :func:`homog_cli.mosaic.adjust_transforms`; docs/decisions/008-adjustment-loss.md).
    adjust_max_residual : float
        px: a pair whose median residual stays above this after the adjustment disagrees with the
        others and is left out (unless it is an image's only link).
    adjust_max_evaluations : int
        Residual evaluations of one adjustment at most.
    blend : {"feather", "multiband", "none"}
    gain : bool
        Equalise exposure first (Brown and Lowe's gain compensation).
    crop : bool
        Keep the largest rectangle fully covered.
    seams : bool
        Cut overlaps along dynamic-programming seams.
    """

    detect_scale: float = 0.5
    prescreen_features: int = 600
    prescreen_matches: int = 12
    prescreen_inliers: int = 10
    max_partners: int = 12
    min_votes: int = 12
    vote_neighbours: int = 16
    vote_ratio: float = 0.8
    min_overlap: float = 0.1
    adjust: bool = True
    adjust_points: int = 200
    adjust_loss_scale: float | str = "auto"
    adjust_max_residual: float = 3.0
    adjust_max_evaluations: int = 100
    blend: str = "feather"
    gain: bool = False
    crop: bool = False
    seams: bool = False

    def __post_init__(self):
        _num(self, "detect_scale", 0.0, 1.0, lo_open=True)
        for name in ("prescreen_features", "prescreen_matches", "prescreen_inliers", "max_partners", "adjust_points"):
            _int(self, name, 4, 10**6)
        _int(self, "min_votes", 0, 10**6)
        _int(self, "vote_neighbours", 2, 1000)
        _num(self, "vote_ratio", 0.0, 1.0, lo_open=True)
        _num(self, "min_overlap", 0.0, 1.0, lo_open=True)
        _bool(self, "adjust", "gain", "crop", "seams")
        if self.adjust_loss_scale != "auto":
            try:
                _num(self, "adjust_loss_scale", 0.0, 1e6, lo_open=True)
            except InvalidInputError:
                raise InvalidInputError(f"adjust_loss_scale: expected \"auto\" or a number in (0, 1e+06], "
                                        f"got {self.adjust_loss_scale!r}") from None
        _num(self, "adjust_max_residual", 0.0, 1e6, lo_open=True)
        _int(self, "adjust_max_evaluations", 1, 10**6)
        _choice(self, "blend", BLENDERS)
