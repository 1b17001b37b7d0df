"""Refinements of a robust fit: an M-estimate from a consensus fit (:func:`reweight`), for
correspondences that one homography explains only to a few tenths of a pixel (tracks on a scene
that is nearly planar). Conventions are those of :mod:`homog_cli.geometry`."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from . import _kernels as K
from .errors import InvalidInputError
from .geometry import check_point_pairs, invert_similarity, normalize_homography
from .robust import RobustResult, _LazyUncertainty

__all__ = ["reweight"]


#: Levenberg-Marquardt iterations of one step of :func:`reweight` at most: each stops earlier
#: once the cost settles (a relative decrease under 1e-10), after 3-6 on the tracks of real pairs.
REWEIGHT_ITERS = 30


def reweight(result: RobustResult, src, dst, cutoff: float, *, steps: int = 3,
             noise_scale=None) -> RobustResult:
    """M-estimate of the homography from a robust homography fit (not an affine one): iteratively
    reweighted least squares with Tukey's biweight on the one-way transfer error, starting at
    ``result.H``.

    A consensus fit keeps the largest set that one homography explains within its threshold. A
    scene that is planar only to a few tenths of a pixel (depth within a distant view, a zoom
    lens's moving centre, grass in the wind) holds several such sets; which one the loop keeps
    then depends on the seed, and each is biased towards its own part of the image. Reweighting
    from the winner out to a wider ``cutoff`` fits all of them at once, with weights falling
    smoothly to 0 at ``cutoff``: it stays in the winner's basin (points beyond ``cutoff`` of it
    carry no weight) and no longer depends on which set won.

    Parameters
    ----------
    result : RobustResult
        A fit of ``src`` to ``dst`` (:func:`find_homography`).
    src, dst : (N, 2) arrays
        The correspondences of ``result``, px.
    cutoff : float
        Transfer error (px of image b, or of each point's own frame with ``noise_scale``)
        beyond which a point carries no weight; the weight of a point at error ``e`` is
        ``(1 - (e / cutoff)^2)^2``.
    steps : int
        Reweighting steps.
    noise_scale : (N,) array, optional
        Per point, how many px of b one px of its localisation noise is (positive): for a
        point located in image a and mapped by ``H``, the local scale of ``H`` there
        (:func:`~homog_cli.geometry.local_scale`); 1 for a point located in b. Each error is
        divided by it before the biweight and each weight by its square, so that the fit is
        the weighted least squares of noise that is the same in every point's own frame
        (the maximum-likelihood weighting of heteroscedastic errors; Hartley and Zisserman,
        *Multiple View Geometry*, 2nd ed., Sec. 4.2.6). None: 1 for all, the one-way error.

    Returns
    -------
    RobustResult
        ``result`` with the reweighted ``H`` and its residuals, inlier mask (at
        ``result.config.threshold``, as always) and corner uncertainty; ``method_detail`` gains
        ``reweight_cutoff`` and ``reweight_points`` (points with weight). ``result`` itself
        when fewer than 5 points carry weight, or when the inliers would drop below 5 or the
        fit is degenerate.

    Raises
    ------
    InvalidInputError
        ``cutoff <= 0``, ``steps < 1``, or a ``noise_scale`` that is not N positive numbers.

    References
    ----------
    A. E. Beaton and J. W. Tukey, "The fitting of power series, meaning polynomials, illustrated
    on band-spectroscopic data", Technometrics 16(2), 1974 (the biweight). P. J. Huber, *Robust
    Statistics*, Wiley, 1981, Sec. 7.8 (iteratively reweighted least squares).
    """
    if not (isinstance(cutoff, (int, float)) and math.isfinite(cutoff) and cutoff > 0):
        raise InvalidInputError(f"cutoff: expected a positive number, got {cutoff!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InvalidInputError(f"steps: expected an integer >= 1, got {steps!r}")
    t0 = time.perf_counter()
    src, dst = check_point_pairs(src, dst)
    if noise_scale is None:
        s = np.ones(len(src))
    else:
        s = np.asarray(noise_scale, dtype=np.float64).reshape(-1)
        if s.shape != (len(src),) or not (np.isfinite(s).all() and (s > 0).all()):
            raise InvalidInputError(f"noise_scale: expected {len(src)} positive finite numbers, got shape {s.shape}")
    # One normalisation for every step: each is then one compiled weighted Levenberg-Marquardt
    # fit (refine_homography's, without its per-call checks).
    Ta, xs, Tb, xd = K.normalise_pair(src, dst)
    if not (Ta[2, 2] and Tb[2, 2]):
        return result
    M = Tb @ result.H @ invert_similarity(Ta)
    M /= np.linalg.norm(M)
    H = result.H
    for _ in range(steps):
        e = K.transfer_errors(H, src, dst) / s
        w = (1.0 - np.minimum(e / cutoff, 1.0) ** 2) ** 2 / s**2  # 0 from the cutoff on
        if np.count_nonzero(w) < 5:
            return result
        M, _ = K.refine_transfer(xs, xd, w, M, REWEIGHT_ITERS)
        if not np.isfinite(M).all():
            return result
        H = normalize_homography(invert_similarity(Tb) @ M @ Ta)
    residuals = K.transfer_errors(H, src, dst)
    inliers = residuals <= result.config.threshold
    if inliers.sum() < 5:
        return result
    unc = _LazyUncertainty(H, src, dst, inliers, result.region, True, (Ta, xs, Tb, xd))
    timings = dict(result.timings)
    timings["reweight"] = (time.perf_counter() - t0) * 1e3
    timings["total"] = timings.get("total", 0.0) + timings["reweight"]
    detail = dict(result.method_detail, reweight_cutoff=float(cutoff), reweight_points=int(np.count_nonzero(w)))
    return dataclasses.replace(result, H=H, inliers=inliers, residuals=residuals, uncertainty=unc,
                               timings=timings, method_detail=detail)
