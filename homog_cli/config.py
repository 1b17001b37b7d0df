"""Every default of homog, declared once, in frozen dataclasses; TOML presets load over them.

A preset file (``configs/*.toml``) has one table per section (``[robust]``, ...); a flag given on
the command line wins over the file, which wins over these defaults. Unknown sections or keys are
an error naming the valid ones.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

from .errors import InvalidInputError

__all__ = ["RobustConfig", "FeatureConfig", "MatchConfig", "QualityConfig", "PipelineConfig", "Config",
           "load_config", "config_from_dict", "METHODS", "SCORES", "DETECTORS", "MATCHERS"]

#: Estimators behind ``find_homography(method=...)``: ours and OpenCV's, like for like.
METHODS = ("homog", "opencv-ransac", "opencv-lmeds", "opencv-rho", "opencv-magsac", "opencv-accurate",
           "opencv-prosac", "opencv-default", "opencv-fast")
SCORES = ("msac", "magsac")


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
        collinear triple, consistent orientation) and solve. Screened-out samples are drawn on top,
        up to 100 x max_iters in all, as OpenCV's USAC counts.
    min_iters : int
        Lower bound (guards against a lucky early sample with an optimistic inlier ratio).
    score : {"msac", "magsac"}
        Hypothesis score: the truncated quadratic (MSAC) or MAGSAC++'s marginalised loss. MSAC is the
        default because ``benchmarks/bench_estimator.py`` measured the same median error and success
        rate for both over its 54 cells (0.541 px, 94% under 3 px) with MSAC 17% faster.
    score_radius : float
        Radius up to which residuals contribute to the score, in thresholds (>= 1). MAGSAC++'s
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
    """

    threshold: float = 3.0
    confidence: float = 0.999
    max_iters: int = 10000
    min_iters: int = 20
    score: str = "msac"
    score_radius: float = 2.5
    local_optimisation: int = 5
    sprt: bool = True
    refine: bool = True
    method: str = "homog"

    def __post_init__(self):
        check_robust(self)


def check_robust(c: RobustConfig) -> None:
    """Validate a :class:`RobustConfig`; raises InvalidInputError naming the value."""
    if not isinstance(c.threshold, (int, float)) or not (c.threshold > 0) or c.threshold != c.threshold \
            or c.threshold == float("inf"):
        raise InvalidInputError(f"threshold: expected a finite number > 0 (px), got {c.threshold!r}")
    if not isinstance(c.confidence, (int, float)) or not (0 < c.confidence < 1):
        raise InvalidInputError(f"confidence: expected a number in (0, 1), got {c.confidence!r}")
    for name in ("max_iters", "min_iters", "local_optimisation"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, int):
            raise InvalidInputError(f"{name}: expected an integer, got {v!r}")
    if not isinstance(c.score_radius, (int, float)) or not (1.0 <= c.score_radius <= 10.0):
        raise InvalidInputError(f"score_radius: expected a number from 1 to 10, got {c.score_radius!r}")
    if c.max_iters < 1:
        raise InvalidInputError(f"max_iters: expected >= 1, got {c.max_iters}")
    if c.min_iters < 0 or c.local_optimisation < 0:
        raise InvalidInputError("min_iters and local_optimisation: expected >= 0")
    if c.score not in SCORES:
        raise InvalidInputError(f"score: expected one of {', '.join(SCORES)}, got {c.score!r}")
    if c.method not in METHODS:
        raise InvalidInputError(f"method: expected one of {', '.join(METHODS)}, got {c.method!r}")


DETECTORS = ("sift", "rootsift", "orb", "akaze", "brisk", "asift")
MATCHERS = ("auto", "bf", "flann")


@dataclass(frozen=True)
class FeatureConfig:
    """Feature detection (see :mod:`homog_cli.features`).

    Attributes
    ----------
    detector : {"sift", "rootsift", "orb", "akaze", "brisk", "asift"}
    max_features : int
        Keep at most this many keypoints per image, strongest first.
    work_megapixels : float
        Registration resolution: detect and match on a copy scaled down to at most this many
        megapixels (0 = full size), as cv2.Stitcher's ``registrationResol``; keypoints are mapped
        back to full resolution, the feature stage's thresholds are scaled to match, and tracking
        at full resolution restores the precision. The default is chosen by
        ``benchmarks/bench_end_to_end.py`` (README): it leaves the usual 0.3-2 MP images alone.
    max_size : int
        Downscale for detection so that the long side is at most this many px (0 = no limit);
        keypoints are mapped back to full resolution.
    asift_max_size : int
        The same for ASIFT (affine view synthesis), which costs about 40 detections.
    """

    detector: str = "sift"
    max_features: int = 8000
    work_megapixels: float = 2.0
    max_size: int = 0
    asift_max_size: int = 640

    def __post_init__(self):
        if self.detector not in DETECTORS:
            raise InvalidInputError(f"detector: expected one of {', '.join(DETECTORS)}, got {self.detector!r}")
        wm = self.work_megapixels
        if isinstance(wm, bool) or not isinstance(wm, (int, float)) or not 0 <= wm <= 1000:
            raise InvalidInputError(f"work_megapixels: expected a number from 0 (full size) to 1000, got {wm!r}")
        for name in ("max_features", "max_size", "asift_max_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0 or (name == "max_features" and v < 4):
                raise InvalidInputError(f"{name}: expected a non-negative integer (max_features >= 4), got {v!r}")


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
        if self.matcher not in MATCHERS:
            raise InvalidInputError(f"matcher: expected one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if not isinstance(self.ratio, (int, float)) or not 0 < self.ratio <= 1:
            raise InvalidInputError(f"ratio: expected a number in (0, 1], got {self.ratio!r}")
        if not isinstance(self.guided_radius, (int, float)) or not self.guided_radius > 0:
            raise InvalidInputError(f"guided_radius: expected a number > 0, got {self.guided_radius!r}")
        if not isinstance(self.guided_ratio, (int, float)) or not 0 < self.guided_ratio <= 1:
            raise InvalidInputError(f"guided_ratio: expected a number in (0, 1], got {self.guided_ratio!r}")
        if not isinstance(self.guided_max_distance, (int, float)) or not self.guided_max_distance > 0:
            raise InvalidInputError(f"guided_max_distance: expected a number > 0, got {self.guided_max_distance!r}")


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the verdict (see :mod:`homog_cli.quality`).

    Attributes
    ----------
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

    min_inliers: int = 12
    suspect_inliers: int = 30
    min_inlier_ratio: float = 0.1
    min_coverage: float = 0.1
    max_scale_change: float = 8.0
    max_uncertainty: float = 5.0
    max_rmse: float = 0.7


@dataclass(frozen=True)
class PipelineConfig:
    """The two-image pipeline (see :mod:`homog_cli.pipeline`).

    Attributes
    ----------
    escalate : bool
        When the verdict is not ``ok``, retry with the ``escalation`` detectors and keep the best
        verified result (MODS-style; Mishkin, Matas and Perdoch, CVIU 2015).
    escalation : tuple of str
        Detectors tried in order, stopping at the first ``ok``.
    max_pixels : int
        Refuse images whose header declares more pixels (checked before decoding).
    ignore_orientation : bool
        Keep images in their stored frame; by default an EXIF Orientation tag (JPEG, TIFF, WebP)
        turns them into the frame a viewer shows, as OpenCV's ``imread`` does, and every H is in
        those frames.
    track : bool
        Refine a verified H at full resolution: corners inside the overlap are tracked into the
        other image warped by H (Lucas-Kanade), and H is refitted to the tracks; kept when the
        refit is at least as well verified and more certain.
    track_points : int
        Most corners tracked, half from each image.
    track_threshold : float
        Inlier threshold of the refit to the tracks, px in image b (tracks are sub-pixel), at the
        registration size: divided by the square root of the registration scale for larger images
        (see the README's phone-sized photos).
    track_reweight : bool
        After the refit, reweight it over every track within the feature fit's threshold of it
        (Tukey's biweight, :func:`homog_cli.robust.reweight`): a consensus at the tight threshold
        is one part of a scene that is planar only to a few tenths of a pixel, and which part
        wins depends on the seed (boat 1-2 at 27 MP: 4.0-9.2 px over five seeds, reweighted
        1.7-2.2 px).
    stitch_detect_scale : float
        Stitching detects features on copies scaled by this (in (0, 1]) and relies on tracking
        for full-resolution precision; 1 = full size. Ignored (full size) when ``track`` is off.
    stitch_prescreen_features : int
        Stitching first matches this many features of each image (evenly chosen) to skip pairs
        that share nothing: full matching is the dearest step, and most pairs of a strip or grid
        do not overlap.
    stitch_prescreen_matches : int
        A pair goes on to full verification with at least this many pre-screen matches (a real
        overlap keeps 12 or more of 600 on the synthetic strips).
    stitch_prescreen_inliers : int
        ... and with at least this many of them consistent with one homography (at twice the
        threshold): look-alike blobs give matches, not a consensus (7 at most between views of a
        grid that share nothing, 12 or more between neighbours).
    stitch_max_partners : int
        Stitching more than ``stitch_max_partners + 1`` images verifies, for each image, only the
        images that its features vote for most (:func:`homog_cli.features.image_votes`), at most
        this many (at least 2 each); every pair below that. A grid view overlaps 8 neighbours, a
        zoomed-out one a few more.
    stitch_min_overlap : float
        After the first verification, untried pairs whose footprints, placed by the verified
        pairs, overlap by at least this fraction of the smaller image are verified too: they close
        the loops that the votes missed.
    stitch_adjust : bool
        Adjust every transform jointly over every verified pair (robust least squares), so that
        loops close, when the verified pairs contain a loop.
    stitch_adjust_points : int
        Most inlier correspondences of one pair that the adjustment uses (evenly chosen).
    """

    escalate: bool = True
    escalation: tuple = ("asift",)
    max_pixels: int = 100_000_000
    ignore_orientation: bool = False
    track: bool = True
    track_points: int = 2000
    track_threshold: float = 1.0
    track_reweight: bool = True
    stitch_detect_scale: float = 0.5
    stitch_prescreen_features: int = 600
    stitch_prescreen_matches: int = 12
    stitch_prescreen_inliers: int = 10
    stitch_max_partners: int = 12
    stitch_min_overlap: float = 0.1
    stitch_adjust: bool = True
    stitch_adjust_points: int = 200

    def __post_init__(self):
        esc = tuple(self.escalation)
        object.__setattr__(self, "escalation", esc)
        bad = [d for d in esc if d not in DETECTORS]
        if bad:
            raise InvalidInputError(f"escalation: unknown detector {bad[0]!r}; expected {', '.join(DETECTORS)}")
        if isinstance(self.max_pixels, bool) or not isinstance(self.max_pixels, int) or self.max_pixels < 1:
            raise InvalidInputError(f"max_pixels: expected a positive integer, got {self.max_pixels!r}")
        for name in ("escalate", "ignore_orientation", "track", "track_reweight", "stitch_adjust"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if isinstance(self.track_points, bool) or not isinstance(self.track_points, int) or self.track_points < 8:
            raise InvalidInputError(f"track_points: expected an integer >= 8, got {self.track_points!r}")
        for name in ("stitch_prescreen_features", "stitch_prescreen_matches", "stitch_prescreen_inliers",
                     "stitch_max_partners",
                     "stitch_adjust_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 4:
                raise InvalidInputError(f"{name}: expected an integer >= 4, got {v!r}")
        for name, lo, hi in (("track_threshold", 0.0, 100.0), ("stitch_detect_scale", 0.0, 1.0),
                             ("stitch_min_overlap", 0.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < v <= hi:
                raise InvalidInputError(f"{name}: expected a number in ({lo:g}, {hi:g}], got {v!r}")


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration; one attribute per section of a TOML preset."""

    robust: RobustConfig = field(default_factory=RobustConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    matching: MatchConfig = field(default_factory=MatchConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _section_from_dict(cls, values: dict, where: str):
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - valid)
    if unknown:
        raise InvalidInputError(f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(valid))}")
    try:
        return cls(**values)
    except TypeError as exc:
        raise InvalidInputError(f"{where}: {exc}") from exc


def config_from_dict(data: dict, base: Config | None = None, where: str = "config") -> Config:
    """Merge a nested dict (as parsed from TOML) over ``base`` (default: the built-in defaults)."""
    base = base or Config()
    sections = {f.name: f for f in fields(Config)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise InvalidInputError(f"{where}: unknown section {unknown[0]!r}; valid sections: {', '.join(sections)}")
    updates = {}
    for name, value in data.items():
        if not isinstance(value, dict):
            raise InvalidInputError(f"{where}: [{name}] must be a table of keys")
        current = dataclasses.asdict(getattr(base, name))
        current.update(value)
        updates[name] = _section_from_dict(type(getattr(base, name)), current, f"{where} [{name}]")
    return dataclasses.replace(base, **updates)


def load_config(text: str, where: str = "config") -> Config:
    """Parse TOML text (with :mod:`tomllib`) into a :class:`Config` over the defaults."""
    import tomllib

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInputError(f"{where}: not valid TOML ({exc})") from exc
    return config_from_dict(data, where=where)
