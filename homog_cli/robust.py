"""Robust estimation: our RANSAC around the 4-point solver, and OpenCV's estimators behind the same API.

:func:`find_homography` validates and normalises the correspondences (Hartley), runs the compiled
loop of :mod:`homog_cli._kernels` once (PROSAC or uniform sampling, sample screening, the
minimal solver through projective bases, MAGSAC++ or MSAC scoring with SPRT early exit, LO+ local optimisation on each new
best model, the adaptive stopping rule of Hartley & Zisserman), then refines the best model on its
inliers (Levenberg-Marquardt on the transfer error) and recomputes the inlier mask from the
returned ``H``: a point is an inlier exactly when its one-way transfer error under ``H`` is at
most ``threshold``. Conventions are those of :mod:`homog_cli.geometry`.

References
----------
R. Hartley and A. Zisserman, *Multiple View Geometry*, 2nd ed., Sec. 4.7 (RANSAC, adaptive
number of samples, Table 4.3). See :mod:`homog_cli._kernels` for the papers behind each part.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import SCHEMA_VERSION, __version__
from . import _kernels as K
from .config import METHODS, RobustConfig
from .errors import EstimationError, InvalidInputError
from .geometry import check_point_pairs, hartley_normalization, invert_similarity, normalize_homography

__all__ = ["RobustResult", "find_homography", "find_affine", "adaptive_iterations", "check_rng"]

@dataclass(frozen=True)
class RobustResult:
    """The outcome of a robust fit.

    Attributes
    ----------
    H : (3, 3) float64 array
        Maps src to dst (:mod:`homog_cli.geometry` conventions).
    inliers : (N,) bool array
        ``residuals <= threshold``.
    residuals : (N,) float64 array
        One-way transfer error of every correspondence under ``H``, px of image b.
    iterations, local_optimisations, degenerate_samples, rejected_models : int
        Loop statistics (samples drawn, LO runs, samples screened out or singular, hypotheses
        stopped early by SPRT or the score bound).
    score : float
        Score of the best hypothesis inside the loop (MAGSAC++ or MSAC units).
    corner_uncertainty : float or None
        Largest 1-sigma semi-axis (px) of the corners of ``region`` mapped by ``H``, from the
        covariance on the inliers; None with fewer than 5 inliers. Computed when first read (a
        tenth of a millisecond on 500 points that a caller who wants only ``H`` does not pay).
    region : tuple
        ``(width, height)`` whose corners the uncertainty refers to: the image size when given,
        else the bounding box of the inlier src points (from the origin).
    timings : dict
        Milliseconds: ``loop``, ``refine``, ``total``.
    config : RobustConfig
    seed : int or None
    rival : dict or None
        A second homography about as well supported as ``H`` (at least 80% of its inliers, most
        of them not ``H``'s, corners more than two thresholds away): ``n_inliers``,
        ``corner_distance_px``, ``H``. Looked for while the support is thin (under 50 inliers):
        a repeated structure or a second plane can then explain the matches as well, and the
        verdict of :func:`homog_cli.quality.assess` becomes ``suspect``.
    """

    H: np.ndarray
    inliers: np.ndarray
    residuals: np.ndarray
    iterations: int
    local_optimisations: int
    degenerate_samples: int
    rejected_models: int
    score: float
    uncertainty: object  # a float, None, or a _LazyUncertainty evaluated on first read
    region: tuple
    timings: dict
    config: RobustConfig
    seed: int | None = None
    method_detail: dict = field(default_factory=dict)
    rival: dict | None = None

    @property
    def corner_uncertainty(self) -> float | None:
        if isinstance(self.uncertainty, _LazyUncertainty):
            object.__setattr__(self, "uncertainty", self.uncertainty())
        return self.uncertainty

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean()) if self.inliers.size else 0.0

    def to_dict(self, *, include_inliers: bool = True) -> dict:
        """JSON-ready dict: H, counts, statistics, timings, the resolved config, seed and version."""
        d = {
            "H": self.H.tolist(),
            "n_points": int(self.inliers.size),
            "n_inliers": self.n_inliers,
            "inlier_ratio": self.inlier_ratio,
            "rmse": float(np.sqrt(np.mean(self.residuals[self.inliers] ** 2))) if self.n_inliers else None,
            "iterations": int(self.iterations),
            "local_optimisations": int(self.local_optimisations),
            "degenerate_samples": int(self.degenerate_samples),
            "rejected_models": int(self.rejected_models),
            "score": float(self.score),
            "corner_uncertainty": self.corner_uncertainty,
            "uncertainty_region": list(self.region),
            "timings": {k: round(float(v), 3) for k, v in self.timings.items()},
            "config": dataclasses.asdict(self.config),
            "seed": self.seed,
            "schema_version": SCHEMA_VERSION, "version": __version__,
        }
        if self.method_detail:
            d["method_detail"] = self.method_detail
        d["rival"] = self.rival
        if include_inliers:
            d["inliers"] = self.inliers.astype(bool).tolist()
        return d


def adaptive_iterations(inlier_ratio: float, confidence: float = 0.99, sample_size: int = 4,
                        max_iters: int = 10**9) -> int:
    """Samples needed so that, with probability ``confidence``, one is free of outliers.

    ``N = log(1 - p) / log(1 - w^s)`` (Hartley & Zisserman, eq. 4.18 and Table 4.3), rounded up.
    """
    return int(K.adaptive_iterations(inlier_ratio, sample_size, confidence, 0.0, max_iters))


@functools.lru_cache(maxsize=256)
def _seed32(seed: int) -> int:
    # SeedSequence costs about 7 us, a tenth of a small estimate: callers repeat a few seeds.
    return int(np.random.SeedSequence(seed).generate_state(1)[0] & 0x7FFFFFFF)


def check_rng(rng) -> None:
    """Refuse a seed the estimators cannot take, before any work: a negative int, or anything but
    an int, a numpy Generator or None.

    Raises
    ------
    InvalidInputError
    """
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        if rng < 0:
            raise InvalidInputError(f"rng: expected a non-negative seed, got {rng}")
    elif not (rng is None or isinstance(rng, np.random.Generator)):
        raise InvalidInputError(f"rng: expected an int, a numpy Generator or None, got {type(rng).__name__}")


def _seed_from(rng) -> tuple[int, int | None]:
    """A 31-bit seed for the compiled loop from ``rng`` (int, Generator or None)."""
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        if rng < 0:
            raise InvalidInputError(f"rng: expected a non-negative seed, got {rng}")
        return _seed32(int(rng)), int(rng)
    if rng is None or isinstance(rng, np.random.Generator):
        gen = np.random.default_rng(rng)
        return int(gen.integers(0, 2**31 - 1)), None
    raise InvalidInputError(f"rng: expected an int, a numpy Generator or None, got {type(rng).__name__}")


def _check_degenerate(src: np.ndarray, dst: np.ndarray, sample_size: int) -> None:
    """Raise EstimationError for data no model can be fitted to (too few distinct or collinear points)."""
    n = src.shape[0]
    n_distinct = min(np.unique(src, axis=0).shape[0], np.unique(dst, axis=0).shape[0])
    if n_distinct < sample_size:
        raise EstimationError(f"fewer than {sample_size} distinct points", n_points=n, n_distinct=n_distinct)
    for name, p in (("src", src), ("dst", dst)):
        c = p - p.mean(axis=0)
        s = np.linalg.svd(c, compute_uv=False)
        if s[1] <= 1e-9 * max(s[0], 1e-300):
            raise EstimationError(f"all {name} points are collinear", n_points=n, n_distinct=n_distinct)


_DEFAULT = RobustConfig()


def _config_from(config: RobustConfig | None, **overrides) -> RobustConfig:
    base = config or _DEFAULT
    given = {k: v for k, v in overrides.items() if v is not None}
    if not given:  # a frozen config needs no copy (and validating one costs 10 us)
        return base
    try:
        return dataclasses.replace(base, **given)
    except TypeError as exc:
        raise InvalidInputError(str(exc)) from exc


def find_homography(src, dst, *, threshold: float | None = None, confidence: float | None = None,
                    max_iters: int | None = None, scores=None, rng=0, method: str | None = None,
                    image_size: tuple | None = None, config: RobustConfig | None = None) -> RobustResult:
    """Robustly estimate the homography mapping ``src`` to ``dst``.

    Parameters
    ----------
    src, dst : (N, 2) array, N >= 4
        Corresponding points of image a and image b, px (:mod:`homog_cli.geometry` conventions).
    threshold : float, default 3.0
        Inlier threshold, px of image b (one-way transfer error).
    confidence : float, default 0.999
        In (0, 1): probability that the stopping rule has drawn an all-inlier sample.
    max_iters : int, default 10000
        At most this many hypotheses: minimal samples that pass the screen (no collinear triple,
        consistent orientation) and solve; screened-out samples are drawn on top, up to 100 x
        ``max_iters`` in all (as OpenCV's USAC counts).
    scores : (N,) array, optional
        Match quality, higher is better (e.g. negative descriptor distance ratio). When given,
        sampling is PROSAC-ordered: the best matches are tried first.
    rng : int, numpy Generator or None, default 0
        Seed of the sampler. The same inputs and ``rng`` give bit-identical results.
    method : str, default "homog"
        ``"homog"`` (ours) or an OpenCV estimator: ``"opencv-ransac"``, ``"opencv-lmeds"``,
        ``"opencv-rho"``, ``"opencv-magsac"`` (USAC_MAGSAC), ``"opencv-accurate"``
        (USAC_ACCURATE), ``"opencv-prosac"``, ``"opencv-default"``, ``"opencv-fast"``. All return
        the same result type; the inlier mask is always recomputed from the returned ``H``.
    image_size : (width, height), optional
        Size of image a, for the corner uncertainty.
    config : RobustConfig, optional
        All options at once; the keyword arguments above override it.

    Returns
    -------
    RobustResult

    Raises
    ------
    InvalidInputError
        Mismatched shapes, a width other than 2, NaN or inf (rows named),
        ``threshold <= 0``, ``confidence`` outside (0, 1), ``max_iters < 1``, an unknown method,
        or ``scores`` of the wrong shape.
    EstimationError
        Fewer than 4 correspondences; all points identical, collinear or fewer than 4 distinct; no
        model supported by more than its own minimal sample. The message carries the counts.

    Examples
    --------
    >>> import numpy as np
    >>> from homog_cli import find_homography
    >>> src = np.random.default_rng(0).uniform(0, 500, (100, 2))
    >>> dst = src * 1.5 + [10, 20]
    >>> r = find_homography(src, dst)
    >>> bool(np.allclose(r.H, [[1.5, 0, 10], [0, 1.5, 20], [0, 0, 1]]))
    True
    """
    cfg = _config_from(config, threshold=threshold, confidence=confidence, max_iters=max_iters, method=method)
    return _estimate(src, dst, cfg, scores=scores, rng=rng, image_size=image_size, model=K.Model.HOMOGRAPHY)


def find_affine(src, dst, *, threshold: float | None = None, confidence: float | None = None,
                max_iters: int | None = None, scores=None, rng=0, config: RobustConfig | None = None) -> RobustResult:
    """Robust 2-D affine map by the same loop (3-point samples); ``H`` has last row ``[0, 0, 1]``.

    Same parameters, result and errors as :func:`find_homography` (OpenCV methods excluded).
    """
    cfg = _config_from(config, threshold=threshold, confidence=confidence, max_iters=max_iters)
    if cfg.method != "homog":
        raise InvalidInputError("find_affine: only method='homog' is available")
    return _estimate(src, dst, cfg, scores=scores, rng=rng, image_size=None, model=K.Model.AFFINE)


def _checked(src, dst, scores, image_size, m: int):
    """The inputs of an estimate, checked: ``(src, dst, scores)`` as float64 arrays.

    Raises
    ------
    InvalidInputError
        Bad arrays, scores or image size.
    EstimationError
        Fewer than ``m`` correspondences: valid input that no model can be fitted to (an
        unrelated pair's 3 matches), a failed estimate, not bad input.
    """
    src, dst = check_point_pairs(src, dst)
    n = src.shape[0]
    if n < m:
        raise EstimationError(f"too few correspondences: {n} (a {'homography' if m == 4 else 'affine map'} "
                              f"needs {m})", n_points=int(n))
    if scores is not None:
        scores = np.asarray(scores, dtype=np.float64)
        if scores.shape != (n,):
            raise InvalidInputError(f"scores: expected shape ({n},), got {scores.shape}")
        if not np.isfinite(scores).all():
            raise InvalidInputError("scores: hold NaN or inf")
    if image_size is not None:
        if len(image_size) != 2 or not all(float(v) > 0 for v in image_size):
            raise InvalidInputError(f"image_size: expected (width, height) > 0, got {image_size!r}")
    return src, dst, scores


def _ours(src, dst, cfg: RobustConfig, scores, seed32: int, model) -> tuple:
    """Our loop and final fit: ``(H, H_rival or None, stats, normalisation, ms of the loop)``.

    Raises
    ------
    EstimationError
        Degenerate data, or no model with support.
    """
    t0 = time.perf_counter()
    n, m = src.shape[0], 3 if model == K.Model.AFFINE else 4
    Ta, xs, Tb, xd = K.normalise_pair(src, dst)  # one compiled pass over both sets
    if not (Ta[2, 2] and Tb[2, 2]):
        hartley_normalization(src if not Ta[2, 2] else dst)  # raises, naming the cause
        raise EstimationError("all points coincide", n_points=n, n_distinct=1)
    normalised = (Ta, xs, Tb, xd)  # in the input's order, for the uncertainty
    if scores is not None:
        order = np.argsort(-scores, kind="stable")
        xs, xd = xs[order], xd[order]
    thr_n = cfg.threshold * Tb[0, 0]
    Mn, rival_n, st = K.ransac_loop(model, xs, xd, {
        "thr": float(thr_n), "score_thr": float(thr_n * cfg.score_radius),
        "score": K.Score.MAGSAC if cfg.score == "magsac" else K.Score.MSAC, "confidence": cfg.confidence,
        "max_iters": cfg.max_iters, "min_iters": min(cfg.min_iters, cfg.max_iters), "prosac": scores is not None,
        "seed": seed32, "lo_iters": cfg.local_optimisation, "sprt": cfg.sprt,
        "rival_max_inliers": cfg.rival_max_inliers, "rival_fraction": cfg.rival_fraction})
    ms = (time.perf_counter() - t0) * 1e3
    iters = int(st["iterations"])
    stats = dict(iterations=iters, local_optimisations=int(st["n_lo"]), degenerate_samples=int(st["n_degenerate"]),
                 rejected_models=int(st["n_rejected"]), score=float(st["score"]))
    if not np.any(Mn):
        _check_degenerate(src, dst, m)  # a precise message for the usual causes
        if iters > 0:
            raise EstimationError(f"no model with support: {iters} hypotheses from valid samples, none with points "
                                  f"beyond its own sample within {cfg.threshold:g} px", n_points=n, iterations=iters,
                                  degenerate_samples=stats["degenerate_samples"])
        raise EstimationError("no valid minimal sample: every sample had a collinear triple or flipped orientation "
                              "(degenerate or mirrored correspondences)", n_points=n, iterations=iters,
                              degenerate_samples=stats["degenerate_samples"])
    Tb_inv = invert_similarity(Tb)
    H = Tb_inv @ _polish(Mn, xs, xd, thr_n, cfg, model) @ Ta
    H_rival = Tb_inv @ _polish(rival_n, xs, xd, thr_n, cfg, model) @ Ta if st["rival_score"] > 0 else None
    return H, H_rival, stats, normalised, ms


def _estimate(src, dst, cfg: RobustConfig, *, scores, rng, image_size, model) -> RobustResult:
    """:func:`find_homography` (``model`` :attr:`~homog_cli._kernels.Model.HOMOGRAPHY`) or
    :func:`find_affine`: inputs checked, the estimator run, the inlier mask recomputed from the
    returned ``H``."""
    t0 = time.perf_counter()
    m = 3 if model == K.Model.AFFINE else 4
    src, dst, scores = _checked(src, dst, scores, image_size, m)
    n = src.shape[0]
    seed32, seed_int = _seed_from(rng)
    normalised, H_rival, detail = None, None, {}
    if cfg.method != "homog":
        H, detail, stats = _opencv(src, dst, cfg)
        t_loop = t_refine = time.perf_counter()
    else:
        H, H_rival, stats, normalised, loop_ms = _ours(src, dst, cfg, scores, seed32, model)
        t_refine = time.perf_counter()
        t_loop = t0 + loop_ms / 1e3
    H = normalize_homography(H)
    if model == K.Model.AFFINE:
        H = H / H[2, 2]
    residuals = K.transfer_errors(H, src, dst)
    inliers = residuals <= cfg.threshold
    n_inl = int(inliers.sum())
    if n_inl < min(n, m + 1):
        _check_degenerate(src, dst, m)
        raise EstimationError("no model is supported by more than its minimal sample", n_points=n,
                              best_support=n_inl, iterations=stats.get("iterations", 0))
    region = _region(src, inliers, image_size)
    unc = _LazyUncertainty(H, src, dst, inliers, region, model == K.Model.HOMOGRAPHY, normalised)
    rival = _rival(H, H_rival, src, dst, n_inl, region, cfg) if H_rival is not None else None
    t_end = time.perf_counter()
    timings = {"loop": (t_loop - t0) * 1e3, "refine": (t_refine - t_loop) * 1e3, "total": (t_end - t0) * 1e3}
    return RobustResult(H=H, inliers=inliers, residuals=residuals, uncertainty=unc, region=region,
                        timings=timings, config=cfg, seed=seed_int, method_detail=detail, rival=rival, **stats)


def _rival(H, H_rival, src, dst, n_inl: int, region: tuple, cfg: RobustConfig) -> dict | None:
    """The loop's rival (a model most of whose inliers are not the result's, kept while the
    support is thin), when it is about as well supported and really elsewhere: ``{"n_inliers",
    "corner_distance_px", "H"}``, else None. Which of two such models is right the data cannot
    say; the loop keeps the one with the better score (MSAC or MAGSAC++, not the first found),
    and the verdict says that the other exists."""
    from .geometry import corner_error

    H_rival = normalize_homography(H_rival)
    support = int((K.transfer_errors(H_rival, src, dst) <= cfg.threshold).sum())
    if support < cfg.rival_support * n_inl:
        return None
    try:
        dist = corner_error(H_rival, H, *region)
    except InvalidInputError:  # the result's own H is singular: the verdict fails it; no rival to name
        return None
    if not dist > cfg.rival_distance * cfg.threshold:
        return None
    return {"n_inliers": support, "corner_distance_px": float(dist), "H": H_rival.tolist()}


#: Rounds of the final fit (each re-estimates the noise and the support) and Levenberg-Marquardt
#: iterations per round, at most (:func:`homog_cli._kernels.polish`): the support settles within
#: two or three rounds on bench_estimator's scenes, and LM converges within a few iterations.
POLISH_ROUNDS = 4
POLISH_ITERS = 15
#: The noise-adaptive final fit is kept while it keeps this fraction of the best consensus, or
#: loses at most _WIDE_SLACK points (see :func:`_polish`).
_WIDE_KEEPS = 0.85
_WIDE_SLACK = 10


def _polish(Mn: np.ndarray, xs: np.ndarray, xd: np.ndarray, thr_n: float, cfg: RobustConfig, model) -> np.ndarray:
    """Final refinement in normalised coordinates (:func:`homog_cli._kernels.final_fit`): two fits
    from the loop's model, out to a noise-adaptive radius (the accurate one when the noise is
    large: it trades a few points at the threshold for the many beyond it, keeping >= 86% of the
    consensus on bench_estimator's scenes up to sigma = 2 px) and within the threshold, which
    climbs to the largest consensus. When the wide fit keeps less than :data:`_WIDE_KEEPS` of the
    best consensus, near-model outliers have pulled it off (a foreshortened real pair: 80%); a
    loss of :data:`_WIDE_SLACK` points or fewer is noise on small sets, not a pull."""
    if not cfg.refine or model != K.Model.HOMOGRAPHY:
        return Mn
    return K.final_fit(xs, xd, Mn, thr_n, thr_n * cfg.score_radius, POLISH_ROUNDS, POLISH_ITERS, _WIDE_KEEPS,
                       _WIDE_SLACK)


def _region(src, inliers, image_size) -> tuple:
    """``(width, height)`` whose corners the uncertainty refers to (see :class:`RobustResult`)."""
    if image_size is not None:
        return (float(image_size[0]), float(image_size[1]))
    if inliers.any():
        return (float(src[inliers, 0].max()) + 1.0, float(src[inliers, 1].max()) + 1.0)
    return (1.0, 1.0)


class _LazyUncertainty:
    """The corner uncertainty of a result, computed when first asked for (picklable)."""

    def __init__(self, H, src, dst, inliers, region, homography: bool, normalised):
        self.args = (H, src, dst, inliers, region, homography, normalised)

    def __call__(self):
        return _uncertainty(*self.args)


def _uncertainty(H, src, dst, inliers, region, homography: bool, normalised=None):
    """Largest 1-sigma corner semi-axis (px) of ``region`` mapped by H, from the inliers' covariance.

    ``normalised`` = ``(Ta, xs, Tb, xd)``: a Hartley normalisation of all the points already made
    (the loop's). First-order propagation to the corners does not depend on which similarity
    normalises the problem, so reusing it saves normalising the inliers again."""
    if not homography or inliers.sum() < 5:
        return None
    from .solvers import normalised_corner_covariance

    if normalised is not None:
        Ta, xs, Tb, xd = normalised
        xs, xd = np.ascontiguousarray(xs[inliers]), np.ascontiguousarray(xd[inliers])
    else:
        try:
            Ta, xs = hartley_normalization(src[inliers])
            Tb, xd = hartley_normalization(dst[inliers])
        except EstimationError:
            return None
    cov = normalised_corner_covariance(H, Ta, xs, Tb, xd, *region)
    if not np.isfinite(cov).all():
        return None
    value = float(np.sqrt(np.linalg.eigvalsh(cov).max()))
    return value if math.isfinite(value) else None


_OPENCV_FLAGS = {
    "opencv-ransac": "RANSAC", "opencv-lmeds": "LMEDS", "opencv-rho": "RHO", "opencv-magsac": "USAC_MAGSAC",
    "opencv-accurate": "USAC_ACCURATE", "opencv-prosac": "USAC_PROSAC", "opencv-default": "USAC_DEFAULT",
    "opencv-fast": "USAC_FAST",
}
assert set(_OPENCV_FLAGS) == set(METHODS) - {"homog"}


def _opencv(src, dst, cfg: RobustConfig):
    """Run one of OpenCV's estimators; raise EstimationError when it returns nothing."""
    import cv2

    flag = getattr(cv2, _OPENCV_FLAGS[cfg.method])
    # findHomography's estimators draw from fixed internal seeds: cv2.setRNGSeed does not change
    # their results (each of the eight methods on 400 points at 75% outliers: one H for three
    # seeds), so they answer the same for every ``rng``, and OpenCV's own generator (the caller's)
    # is left alone.
    H, mask = cv2.findHomography(src, dst, flag, float(cfg.threshold), maxIters=int(cfg.max_iters),
                                 confidence=float(cfg.confidence))
    if H is None or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-300:
        raise EstimationError(f"{cfg.method} found no homography", n_points=src.shape[0])
    n_mask = int(mask.sum()) if mask is not None else 0
    stats = dict(iterations=0, local_optimisations=0, degenerate_samples=0, rejected_models=0, score=float(n_mask))
    return H.astype(np.float64), {"opencv_flag": _OPENCV_FLAGS[cfg.method], "opencv_inliers": n_mask}, stats
