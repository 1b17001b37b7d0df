# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
# cython: nonecheck=False, embedsignature=True
"""The argument boundary of the compiled kernels: the only functions callers reach.

Each converts every argument to the exact dtype, shape and contiguity the core indexes (or raises
:class:`~homog_cli.errors.InvalidInputError` saying what was expected), checks in C that arrays
hold no NaN or inf, creates its own outputs, and releases the GIL around the core's loop
(:mod:`homog_cli._kernels._core`). No input can crash the interpreter: with bounds checks off,
only this module stands between a wrong shape and a read past an array (tests/test_kernels.py
feeds every function float32, int, Fortran-ordered, strided, empty, NaN and wrongly shaped
arrays). The model and score numbers are the core's enums, :class:`Model` and :class:`Score`.
"""

from collections.abc import Mapping

import numpy as np

from ..errors import InvalidInputError
from ._core import BUILD, Model, Score

from libc.math cimport isfinite, INFINITY
from libc.stdint cimport int64_t, uint64_t

from . cimport _core
from ._core cimport RansacOptions, RansacStats

__all__ = ["Model", "Score", "MAX_POINTS", "MAX_ITERS", "BUILD", "adaptive_iterations", "ransac_loop", "support",
           "polish", "final_fit", "corner_covariance", "solve_4pt_batch", "screen_4pt_batch", "dlt_fit",
           "refine_transfer", "normalise_pair", "transfer_errors"]

_F64 = np.dtype(np.float64)


cdef bint _finite(const double* p, Py_ssize_t n) noexcept nogil:
    cdef Py_ssize_t i
    for i in range(n):
        if not isfinite(p[i]):
            return False
    return True


cdef str _shape_text(tuple shape):
    return "(" + ", ".join("N" if s < 0 else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


cdef object _array(object a, str name, tuple shape, Py_ssize_t min_rows=0):
    """``a`` as a C-contiguous float64 array of ``shape`` (1 to 3 dimensions; -1: any length), all
    finite. An array that already is one passes through its buffer, with no copy and no Python-level
    attribute lookups (about 0.3 us)."""
    cdef int nd = len(shape), k
    cdef const double[::1] v1
    cdef const double[:, ::1] v2
    cdef const double[:, :, ::1] v3
    cdef Py_ssize_t dims[3]
    cdef Py_ssize_t want
    cdef const double* data = NULL
    cdef Py_ssize_t size = 0
    arr = a
    for attempt in range(2):
        try:
            if nd == 1:
                v1 = arr
                dims[0] = v1.shape[0]
                size = dims[0]
                data = &v1[0] if size else NULL
            elif nd == 2:
                v2 = arr
                dims[0], dims[1] = v2.shape[0], v2.shape[1]
                size = dims[0] * dims[1]
                data = &v2[0, 0] if size else NULL
            else:
                v3 = arr
                dims[0], dims[1], dims[2] = v3.shape[0], v3.shape[1], v3.shape[2]
                size = dims[0] * dims[1] * dims[2]
                data = &v3[0, 0, 0] if size else NULL
            break
        except (ValueError, TypeError, BufferError):
            if attempt:
                raise InvalidInputError(f"{name}: expected shape {_shape_text(shape)}, got {np.shape(arr)}") from None
            if np.iscomplexobj(a):
                raise InvalidInputError(f"{name}: expected real numbers, got complex {np.asarray(a).dtype}") from None
            try:
                arr = np.ascontiguousarray(a, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(f"{name}: expected an array of numbers of shape {_shape_text(shape)} "
                                        f"({exc})") from None
            if arr.ndim != nd:
                raise InvalidInputError(f"{name}: expected shape {_shape_text(shape)}, got {arr.shape}") from None
    for k in range(nd):
        want = shape[k]
        if want >= 0 and dims[k] != want:
            raise InvalidInputError(f"{name}: expected shape {_shape_text(shape)}, got {np.shape(arr)}")
    if dims[0] < min_rows:
        raise InvalidInputError(f"{name}: expected at least {min_rows} rows, got {dims[0]}")
    if size and not _finite(data, size):
        raise InvalidInputError(f"{name}: holds NaN or inf")
    return arr


cdef tuple _pair(object src, object dst, str a="src", str b="dst", Py_ssize_t min_rows=0):
    src = _array(src, a, (-1, 2), min_rows)
    dst = _array(dst, b, (-1, 2), min_rows)
    if src.shape[0] != dst.shape[0]:
        raise InvalidInputError(f"{a} and {b}: expected the same number of points, got {src.shape[0]} and "
                                f"{dst.shape[0]}")
    return src, dst


cdef double _number(object v, str name, double lo=-INFINITY, double hi=INFINITY) except? -1.0:
    cdef double x
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name}: expected a number, got {v!r}") from None
    if not (isfinite(x) and lo <= x <= hi):
        raise InvalidInputError(f"{name}: expected a finite number from {lo:g} to {hi:g}, got {v!r}")
    return x


cdef int64_t _integer(object v, str name, int64_t lo, int64_t hi) except? -1:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise InvalidInputError(f"{name}: expected an integer, got {v!r}")
    if not lo <= v <= hi:
        raise InvalidInputError(f"{name}: expected an integer from {lo} to {hi}, got {v!r}")
    return <int64_t>v


#: Most points a kernel takes (indices are 64-bit, the sampler's pool below 2^32).
MAX_POINTS = 2**31 - 1
#: Most hypotheses of one loop (config.MAX_ITERS): 100 x as many samples must fit in 64 bits.
MAX_ITERS = 10**8


def adaptive_iterations(inlier_ratio, sample_size, confidence, good_sample_reject, max_iters):
    """Iterations for ``confidence`` that one all-inlier sample was drawn (Hartley & Zisserman, eq. 4.18,
    Table 4.3). ``good_sample_reject`` is the chance that SPRT throws away a good model; it lowers
    the rate of useful samples so the bound stays honest. At most ``max_iters``.

    Raises
    ------
    InvalidInputError
        A ratio, confidence or rejection rate outside [0, 1] (confidence in (0, 1)), a sample size
        outside 1..10 or ``max_iters`` below 1.
    """
    cdef double w = _number(inlier_ratio, "inlier_ratio", 0.0, 1.0)
    cdef int64_t m = _integer(sample_size, "sample_size", 1, 10)
    cdef double p = _number(confidence, "confidence", 0.0, 1.0)
    cdef double g = _number(good_sample_reject, "good_sample_reject", 0.0, 1.0)
    cdef int64_t cap = _integer(max_iters, "max_iters", 1, 2**62)
    if not 0.0 < p < 1.0:
        raise InvalidInputError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    return _core.adaptive_iterations(w, m, p, g, cap)


def ransac_loop(model, xs, xd, options):
    """The RANSAC loop on normalised points: ``(M, rival, stats)``.

    ``model`` is a :class:`Model`; ``options`` a mapping of the fields of the core's
    ``RansacOptions`` (``_core.pxd``): ``thr`` is the inlier threshold (counts, stopping rule,
    SPRT), ``score_thr`` the radius up to which residuals score (MAGSAC++: ``K sigma_max``), both
    in normalised units; ``score`` a :class:`Score`; ``confidence``, ``max_iters``, ``min_iters``;
    ``prosac`` means the points are already sorted best-first and PROSAC's progressive sampling is
    used (Chum & Matas 2005), else uniform sampling; ``seed``; ``lo_iters`` (rounds of local
    optimisation); ``sprt``; while the best model has fewer than ``rival_max_inliers`` inliers,
    the loop keeps the best model distinct from it (most of its inliers not the best's) that
    scores at least ``rival_fraction`` of the best. ``M`` is all zeros when no valid model was
    found; ``stats`` the core's ``RansacStats`` as a dict (``score``, ``inliers``, ``iterations``,
    ``n_lo``, ``n_degenerate``, ``n_rejected``, ``rival_score``: -1 without a rival). The samples
    and the order in which SPRT checks points come from ``seed`` alone.
    """
    cdef int k = <int>_integer(model, "model", Model.HOMOGRAPHY, Model.AFFINE)
    xs, xd = _pair(xs, xd, "xs", "xd", 3 if k == Model.AFFINE else 4)
    cdef int64_t n = xs.shape[0]
    if n > MAX_POINTS:
        raise InvalidInputError(f"xs: at most {MAX_POINTS} points, got {n}")
    cdef RansacOptions o = _options(options)
    best = np.zeros((3, 3))
    rival = np.zeros((3, 3))
    order = np.empty(n, np.int64)
    wbuf = np.empty(n)
    cdef const double[:, ::1] xs_v = xs
    cdef const double[:, ::1] xd_v = xd
    cdef double[:, ::1] best_v = best
    cdef double[:, ::1] rival_v = rival
    cdef int64_t[::1] order_v = order
    cdef double[::1] w_v = wbuf
    cdef RansacStats stats
    with nogil:
        _core.ransac(k, &xs_v[0, 0], &xd_v[0, 0], n, &o, &order_v[0], &w_v[0], &best_v[0, 0], &rival_v[0, 0], &stats)
    return best, rival, stats


_OPTIONS = ("thr", "score_thr", "score", "confidence", "max_iters", "min_iters", "prosac", "seed", "lo_iters", "sprt",
            "rival_max_inliers", "rival_fraction")


cdef RansacOptions _options(object options) except *:
    """The loop's options from a mapping, every field checked."""
    cdef RansacOptions o
    if not isinstance(options, Mapping):
        raise InvalidInputError(f"options: expected a mapping of {', '.join(_OPTIONS)}, got {type(options).__name__}")
    unknown = sorted(str(k) for k in set(options) - set(_OPTIONS))
    missing = [k for k in _OPTIONS if k not in options]
    if unknown or missing:
        raise InvalidInputError(f"options: expected exactly {', '.join(_OPTIONS)}"
                                + (f"; unknown {', '.join(unknown)}" if unknown else "")
                                + (f"; missing {', '.join(missing)}" if missing else ""))
    o.thr = _number(options["thr"], "thr", 0.0, 1e300)
    o.score_thr = _number(options["score_thr"], "score_thr", 0.0, 1e300)
    if not (o.thr > 0 and o.score_thr >= o.thr):
        raise InvalidInputError(f"thr, score_thr: expected 0 < thr <= score_thr, got {options['thr']!r}, "
                                f"{options['score_thr']!r}")
    o.score = <int>_integer(options["score"], "score", Score.MSAC, Score.MAGSAC)
    o.confidence = _number(options["confidence"], "confidence", 0.0, 1.0)
    if not 0.0 < o.confidence < 1.0:
        raise InvalidInputError(f"confidence: expected a number in (0, 1), got {options['confidence']!r}")
    o.max_iters = _integer(options["max_iters"], "max_iters", 1, MAX_ITERS)
    o.min_iters = _integer(options["min_iters"], "min_iters", 0, MAX_ITERS)
    o.seed = <uint64_t>_integer(options["seed"], "seed", 0, 2**63 - 1)
    o.lo_iters = _integer(options["lo_iters"], "lo_iters", 0, 1000)
    o.rival_max_inliers = _integer(options["rival_max_inliers"], "rival_max_inliers", 0, MAX_POINTS)
    o.rival_fraction = _number(options["rival_fraction"], "rival_fraction", 0.0, 1.0)
    o.prosac = bool(options["prosac"])
    o.sprt = bool(options["sprt"])
    return o


def support(xs, xd, M, thr):
    """Number of points whose one-way transfer error under the homography ``M`` is at most ``thr``."""
    xs, xd = _pair(xs, xd, "xs", "xd")
    M = _array(M, "M", (3, 3))
    cdef double t = _number(thr, "thr", 0.0, 1e300)
    cdef int64_t n = xs.shape[0], out = 0
    if n == 0:
        return 0
    cdef const double[:, ::1] a = xs
    cdef const double[:, ::1] b = xd
    cdef const double[:, ::1] m = M
    with nogil:
        out = _core.support(&a[0, 0], &b[0, 0], n, &m[0, 0], t)
    return out


def polish(xs, xd, M, thr, max_radius, rounds, iters):
    """Final fit from ``M``: iteratively reweighted LM with a radius set by the estimated noise;
    returns the refined ``(3, 3)`` model (``M`` is not changed).

    Each round estimates the residual scale from the points within ``max_radius`` (the median
    transfer error of a 2-D Gaussian residual is 1.1774 sigma), fits on the points within
    ``clip(4 sigma, thr, max_radius)`` (past the 0.999 radius of a 2-D Gaussian: residuals mix the
    noise of both images, mapped by a Jacobian that varies, so their tail is heavier) with full
    weight and a taper beyond it, and stops when the support no longer changes. In normalised
    units.
    """
    xs, xd = _pair(xs, xd, "xs", "xd")
    out = np.array(_array(M, "M", (3, 3)))
    cdef double t = _number(thr, "thr", 0.0, 1e300)
    cdef double r = _number(max_radius, "max_radius", 0.0, 1e300)
    cdef int64_t nr = _integer(rounds, "rounds", 0, 1000), ni = _integer(iters, "iters", 0, 10000)
    cdef int64_t n = xs.shape[0]
    cdef int status = 0
    if n == 0:
        return out
    cdef const double[:, ::1] a = xs
    cdef const double[:, ::1] b = xd
    cdef double[:, ::1] m = out
    with nogil:
        status = _core.polish(&a[0, 0], &b[0, 0], n, &m[0, 0], t, r, nr, ni)
    if status < 0:
        raise MemoryError("polish: out of memory")
    return out


def final_fit(xs, xd, M, thr, max_radius, rounds, iters, keeps, slack):
    """The estimator's final fit from the loop's model ``M`` (normalised units): :func:`polish` out to
    ``max_radius`` (the noise-adaptive fit) and within ``thr`` (which climbs to the largest
    consensus), keeping the wide fit unless it loses more than ``1 - keeps`` of the best consensus
    and more than ``slack`` points (near-model outliers pulled it), then the better supported of
    the tight fit and ``M``. Returns the chosen ``(3, 3)`` model (``M`` is not changed)."""
    xs, xd = _pair(xs, xd, "xs", "xd")
    out = np.array(_array(M, "M", (3, 3)))
    cdef double t = _number(thr, "thr", 0.0, 1e300)
    cdef double r = _number(max_radius, "max_radius", 0.0, 1e300)
    cdef int64_t nr = _integer(rounds, "rounds", 0, 1000), ni = _integer(iters, "iters", 0, 10000)
    cdef double kp = _number(keeps, "keeps", 0.0, 1.0)
    cdef int64_t sl = _integer(slack, "slack", 0, MAX_POINTS)
    cdef int64_t n = xs.shape[0]
    cdef int status = 0
    if n == 0:
        return out
    cdef const double[:, ::1] a = xs
    cdef const double[:, ::1] b = xd
    cdef double[:, ::1] m = out
    with nogil:
        status = _core.final_fit(&a[0, 0], &b[0, 0], n, &m[0, 0], t, r, nr, ni, kp, sl)
    if status < 0:
        raise MemoryError("final_fit: out of memory")
    return out


def corner_covariance(xs, xd, w, M, corners, sigma2):
    """First-order covariance ``(K, 2, 2)`` of ``corners`` ``(K, 2)`` mapped by ``M``, from the
    points with w > 0: ``sigma^2 (J^T J)^-1`` with the entry of largest magnitude held (a minimal
    parameterisation; the result does not depend on which); sigma^2 is ``sigma2`` when it is
    >= 0, else estimated from the residuals, ``RSS / (2n - 8)``. All in normalised units. Entries
    are NaN when the normal matrix is singular or a corner meets the horizon (Hartley &
    Zisserman, Sec. 5.2)."""
    xs, xd = _pair(xs, xd, "xs", "xd")
    w = _array(w, "w", (xs.shape[0],))
    M = _array(M, "M", (3, 3))
    corners = _array(corners, "corners", (-1, 2))
    cdef double s2 = _number(sigma2, "sigma2", -INFINITY, 1e300)
    cdef int64_t n = xs.shape[0], nc = corners.shape[0]
    out = np.full((nc, 2, 2), np.nan)
    if n == 0 or nc == 0:
        return out
    cdef const double[:, ::1] a = xs
    cdef const double[:, ::1] b = xd
    cdef const double[::1] wv = w
    cdef const double[:, ::1] m = M
    cdef const double[:, ::1] c = corners
    cdef double[:, :, ::1] o = out
    with nogil:
        _core.corner_covariance(&a[0, 0], &b[0, 0], &wv[0], n, &m[0, 0], &c[0, 0], nc, s2, &o[0, 0, 0])
    return out


def solve_4pt_batch(xs, xd, screen):
    """The loop's minimal solver on B samples ``(B, 4, 2)``: ``(M (B, 3, 3), ok (B,) bool)``; with
    ``screen``, samples that fail the loop's screen are not solved. Non-finite samples are not
    solved either (``ok`` False), not refused: a batch may hold a few."""
    def _samples(a, name):
        if np.iscomplexobj(a):
            raise InvalidInputError(f"{name}: expected real numbers")
        try:
            arr = np.ascontiguousarray(a, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name}: expected an array of shape (B, 4, 2) ({exc})") from None
        if arr.ndim != 3 or arr.shape[1:] != (4, 2):
            raise InvalidInputError(f"{name}: expected shape (B, 4, 2), got {arr.shape}")
        return arr
    xs, xd = _samples(xs, "xs"), _samples(xd, "xd")
    if xs.shape != xd.shape:
        raise InvalidInputError(f"xs and xd: expected the same shape, got {xs.shape} and {xd.shape}")
    cdef int64_t B = xs.shape[0]
    M = np.zeros((B, 3, 3))
    ok = np.zeros(B, np.bool_)
    if B == 0:
        return M, ok
    cdef const double[:, :, ::1] a = xs
    cdef const double[:, :, ::1] b = xd
    cdef double[:, :, ::1] m = M
    cdef unsigned char[::1] okv = ok.view(np.uint8)
    cdef bint scr = bool(screen)
    with nogil:
        _core.solve_samples(&a[0, 0, 0], &b[0, 0, 0], B, scr, &m[0, 0, 0], &okv[0])
    return M, ok


def screen_4pt_batch(xs, xd):
    """The loop's sample screen on B samples ``(B, 4, 2)``: ``(B,)`` bool (a collinear or repeated
    triple, or one whose orientation flips between the images, fails)."""
    xs = _array(xs, "xs", (-1, 4, 2))
    xd = _array(xd, "xd", (xs.shape[0], 4, 2))
    cdef int64_t B = xs.shape[0]
    ok = np.zeros(B, np.bool_)
    if B == 0:
        return ok
    cdef const double[:, :, ::1] a = xs
    cdef const double[:, :, ::1] b = xd
    cdef unsigned char[::1] okv = ok.view(np.uint8)
    with nogil:
        _core.screen_samples(&a[0, 0, 0], &b[0, 0, 0], B, &okv[0])
    return ok


def dlt_fit(xs, xd, w):
    """The loop's weighted DLT on normalised points (the smallest eigenvector of the 9x9 normal
    matrix): the ``(3, 3)`` model, or None when fewer than 4 points carry weight or the points are
    degenerate (the second-smallest eigenvalue near zero: the solution is not unique)."""
    xs, xd = _pair(xs, xd, "xs", "xd")
    w = _array(w, "w", (xs.shape[0],))
    cdef int64_t n = xs.shape[0]
    cdef bint good = False
    if n == 0:
        return None
    M = np.zeros((3, 3))
    cdef const double[:, ::1] a = xs
    cdef const double[:, ::1] b = xd
    cdef const double[::1] wv = w
    cdef double[:, ::1] m = M
    with nogil:
        good = _core.dlt_fit(&a[0, 0], &b[0, 0], &wv[0], n, &m[0, 0])
    return M if good else None


def refine_transfer(xs, xd, w, M, iters):
    """Weighted Levenberg-Marquardt on the one-way transfer error (normalised points) from ``M``:
    ``(refined (3, 3) model, final weighted cost)``; ``M`` is not changed."""
    xs, xd = _pair(xs, xd, "xs", "xd")
    w = _array(w, "w", (xs.shape[0],))
    out = np.array(_array(M, "M", (3, 3)))
    cdef int64_t it = _integer(iters, "iters", 0, 10000)
    cdef int64_t n = xs.shape[0]
    cdef double cost = 0.0
    if n == 0:
        return out, 0.0
    cdef const double[:, ::1] a = xs
    cdef const double[:, ::1] b = xd
    cdef const double[::1] wv = w
    cdef double[:, ::1] m = out
    with nogil:
        cost = _core.refine_lm(&a[0, 0], &b[0, 0], &wv[0], n, &m[0, 0], it, 1e-10)
    return out, cost


def normalise_pair(src, dst):
    """Hartley normalisation of both point sets at once: ``(Ta, xs, Tb, xd)``; a T of zeros where
    all points coincide (Hartley, "In defense of the eight-point algorithm", PAMI 1997)."""
    src, dst = _pair(src, dst)
    cdef int64_t n = src.shape[0]
    xs = np.empty((n, 2))
    xd = np.empty((n, 2))
    Ta = np.zeros((3, 3))
    Tb = np.zeros((3, 3))
    if n == 0:
        return Ta, xs, Tb, xd
    cdef const double[:, ::1] a = src
    cdef const double[:, ::1] b = dst
    cdef double[:, ::1] xs_v = xs, xd_v = xd, Ta_v = Ta, Tb_v = Tb
    with nogil:
        _core.hartley(&a[0, 0], n, &xs_v[0, 0], &Ta_v[0, 0])
        _core.hartley(&b[0, 0], n, &xd_v[0, 0], &Tb_v[0, 0])
    return Ta, xs, Tb, xd


def transfer_errors(H, src, dst):
    """One-way transfer error of every correspondence (inf at the horizon), px of b: ``(N,)``."""
    H = _array(H, "H", (3, 3))
    src, dst = _pair(src, dst)
    cdef int64_t n = src.shape[0]
    out = np.empty(n)
    if n == 0:
        return out
    cdef const double[:, ::1] h = H
    cdef const double[:, ::1] a = src
    cdef const double[:, ::1] b = dst
    cdef double[::1] o = out
    with nogil:
        _core.transfer_errors(&h[0, 0], &a[0, 0], &b[0, 0], n, &o[0])
    return out
