# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
# cython: nonecheck=False, embedsignature=True
"""Compiled hot loops of the robust estimator (Cython, GIL released around every loop).

Everything here works in Hartley-normalised coordinates on C-contiguous float64 arrays and knows
nothing of files, images or the command line. Callers never reach these functions directly: they
go through :mod:`homog_cli._boundary`, which converts every argument to the exact dtype, shape and
contiguity (or raises :class:`~homog_cli.errors.InvalidInputError`), so that no input can crash
the interpreter. Each ``def`` below still checks the shapes it indexes (a ``ValueError`` if a
caller skips the boundary): with bounds checks off, a wrong shape would read past an array.

The loop is generic over the model through ``kind`` (the homography is kind 0, the affine map
kind 1): each model brings its sample size, sample screen, minimal solver, residual and weighted
fit, and only the dispatchers (``_sample_ok``, ``_solve_minimal``, ``_weighted_fit``) name the
models. Every helper is ``inline`` and ``nogil``: the loop, the scores and the local optimisation
are one piece of machine code per call.

References
----------
M. Fischler and R. Bolles, "Random sample consensus", CACM 1981.
P. Torr and A. Zisserman, "MLESAC", CVIU 2000 (the truncated quadratic MSAC score).
O. Chum, J. Matas and J. Kittler, "Locally optimized RANSAC", DAGM 2003; K. Lebeda, J. Matas and
O. Chum, "Fixing the locally optimized RANSAC", BMVC 2012 (iterated least squares with a
shrinking threshold).
O. Chum and J. Matas, "Matching with PROSAC", CVPR 2005.
O. Chum and J. Matas, "Optimal randomized RANSAC", PAMI 2008 (SPRT model verification).
D. Barath, J. Noskova, M. Ivashechkin and J. Matas, "MAGSAC++", CVPR 2020 (the marginalised score).
R. Hartley and A. Zisserman, *Multiple View Geometry*, 2nd ed., 2004 (normalisation, the minimal
solver through projective bases, Levenberg-Marquardt, covariance).
G. Marsaglia, "Xorshift RNGs", J. Stat. Softw. 2003; S. Vigna, "An experimental exploration of
Marsaglia's xorshift generators, scrambled", ACM TOMS 2016; D. Lemire, "Fast random integer
generation in an interval", ACM TOMACS 2019 (the sampler).
"""

import numpy as np

from .errors import InvalidInputError

from libc.math cimport ceil, erf, erfc, exp, fabs, isfinite, log, sqrt, INFINITY, NAN
from libc.stdint cimport int64_t, uint64_t
from libc.stdlib cimport free, malloc
from libc.string cimport memcpy, memset

# Model and score kinds: the same numbers as homog_cli._boundary's constants.
cdef enum:
    _MSAC = 0
    _MAGSAC = 1
    _HOMOGRAPHY = 0
    _AFFINE = 1

# MAGSAC++ for 2-D residuals (2 degrees of freedom, as OpenCV uses for homographies):
# sigma_max = tau_max / K with K = sqrt of the 0.99 quantile of chi^2(2).
cdef double MAGSAC_K = 3.034854258770293
cdef double SQRT_PI = 1.7724538509055159
cdef double SQRT_PI_2 = 0.88622692545275794

# SPRT (Chum & Matas 2008): the cost of a hypothesis in units of one point check, which sets Wald's
# threshold. Measured on bench_estimator's 90%-outlier band (10 trials a cell, time against
# USAC_MAGSAC, success at 3 px): 100 gave 1.78x and 0.79, 50 1.71x and 0.79, 30 1.57x and 0.80, 20
# 1.51x and 0.78, 12 1.54x and 0.77 (a smaller threshold rejects more good models, and the
# stopping rule then draws more samples). With the staged screen a hypothesis costs about 45
# point checks of draws and 3 of solving.
cdef double SPRT_T_MODEL = 30.0
# A good model's inlier ratio and a bad one's start at these lower bounds (OpenCV's USAC starts
# there too) and are learnt as the run goes.
cdef double SPRT_EPS0 = 0.02
cdef double SPRT_DELTA0 = 0.008
# PROSAC's T_N: the number of samples after which it draws uniformly (Chum & Matas 2005).
cdef double PROSAC_T_N = 200000.0


# ----------------------------------------------------------------------------- scores
cdef inline double _upper_gamma_05(double x) noexcept nogil:
    """Upper incomplete gamma Gamma(1/2, x) = sqrt(pi) erfc(sqrt(x))."""
    return SQRT_PI * erfc(sqrt(x))


cdef inline double _magsac_loss(double r2, double sigma_max, double gamma_k) noexcept nogil:
    """MAGSAC++ loss of a squared residual (2 DoF), up to a constant factor.

    ``sigma_max^2 / 2 * gamma(3/2, x) + r^2 / 4 * (Gamma(1/2, x) - Gamma(1/2, K^2 / 2))`` with
    ``x = r^2 / (2 sigma_max^2)``: increasing up to ``K sigma_max``, and its derivative in ``r^2``,
    ``(Gamma(1/2, x) - Gamma(1/2, K^2 / 2)) / 4``, is the sigma-consensus++ weight.
    """
    cdef double x = r2 / (2.0 * sigma_max * sigma_max)
    cdef double sx = sqrt(x)
    cdef double lower_15 = SQRT_PI_2 * erf(sx) - sx * exp(-x)
    return sigma_max * sigma_max / 2.0 * lower_15 + r2 / 4.0 * (SQRT_PI * erfc(sx) - gamma_k)


cdef inline double _point_gain(double r2, double thr2, int kind, double sigma_max, double gamma_k,
                               double loss_max) noexcept nogil:
    """Score one point adds: 0 beyond the score radius (``thr2``), up to 1 for a perfect fit."""
    if r2 >= thr2:
        return 0.0
    if kind == _MSAC:
        return 1.0 - r2 / thr2
    return 1.0 - _magsac_loss(r2, sigma_max, gamma_k) / loss_max


cdef inline double _point_weight(double r2, double thr2, int kind, double sigma_max,
                                 double gamma_k) noexcept nogil:
    """IRLS weight of one point (MSAC: Tukey's biweight; MAGSAC++: sigma-consensus++), 0 past ``thr2``."""
    cdef double t
    if r2 >= thr2:
        return 0.0
    if kind == _MSAC:
        t = 1.0 - r2 / thr2
        return t * t
    return _upper_gamma_05(r2 / (2.0 * sigma_max * sigma_max)) - gamma_k


# ----------------------------------------------------------------------------- the models
cdef inline double _residual2(const double* M, double x, double y, double u, double v) noexcept nogil:
    """Squared one-way transfer error of (x, y) -> (u, v) under the 3x3 map ``M`` (row-major).

    Both models are 3x3 maps, so they share one residual (an affine ``M`` has ``w = 1``)."""
    cdef double w = M[6] * x + M[7] * y + M[8]
    cdef double iw, dx, dy
    if not (fabs(w) > 1e-300):
        return INFINITY
    iw = 1.0 / w  # one division, not two: this runs for every point of every hypothesis scored
    dx = (M[0] * x + M[1] * y + M[2]) * iw - u
    dy = (M[3] * x + M[4] * y + M[5]) * iw - v
    return dx * dx + dy * dy


cdef inline bint _same_turn(const double* xs, const double* xd, int64_t ia, int64_t ib, int64_t ic) noexcept nogil:
    """The triple turns the same way in both images (the signs of the two cross products agree).
    At high outlier ratios half the triples fail this, and it needs no more than the two cross
    products: the sampler tests it on every triple before anything else."""
    cdef double s1 = ((xs[2 * ib] - xs[2 * ia]) * (xs[2 * ic + 1] - xs[2 * ia + 1])
                      - (xs[2 * ib + 1] - xs[2 * ia + 1]) * (xs[2 * ic] - xs[2 * ia]))
    cdef double s2 = ((xd[2 * ib] - xd[2 * ia]) * (xd[2 * ic + 1] - xd[2 * ia + 1])
                      - (xd[2 * ib + 1] - xd[2 * ia + 1]) * (xd[2 * ic] - xd[2 * ia]))
    return (s1 > 0) == (s2 > 0)


cdef inline bint _apart(const double* p, int64_t ia, int64_t ib, int64_t ic) noexcept nogil:
    """The triple is not collinear in one image: the sine of its angle at the first point is above
    1e-6 (repeated points are collinear), compared in squares (``cross^2 <= 1e-12 |e1|^2 |e2|^2``)
    with no square root."""
    cdef double e1x = p[2 * ib] - p[2 * ia], e1y = p[2 * ib + 1] - p[2 * ia + 1]
    cdef double e2x = p[2 * ic] - p[2 * ia], e2y = p[2 * ic + 1] - p[2 * ia + 1]
    cdef double c = e1x * e2y - e1y * e2x
    return c * c > 1e-12 * ((e1x * e1x + e1y * e1y) * (e2x * e2x + e2y * e2y))


cdef inline bint _triple_ok(const double* xs, const double* xd, int64_t ia, int64_t ib,
                            int64_t ic) noexcept nogil:
    """The triple has the same orientation in both images and is not collinear in either."""
    return _same_turn(xs, xd, ia, ib, ic) and _apart(xs, ia, ib, ic) and _apart(xd, ia, ib, ic)


cdef inline bint _homography_sample_ok(const double* xs, const double* xd, const int64_t* idx) noexcept nogil:
    # triples (0,1,2), (0,1,3), (0,2,3), (1,2,3)
    return (_triple_ok(xs, xd, idx[0], idx[1], idx[2]) and _triple_ok(xs, xd, idx[0], idx[1], idx[3])
            and _triple_ok(xs, xd, idx[0], idx[2], idx[3]) and _triple_ok(xs, xd, idx[1], idx[2], idx[3]))


cdef inline bint _sample_ok(int kind, const double* xs, const double* xd, const int64_t* idx) noexcept nogil:
    """Screen a minimal sample: no collinear/repeated triple, the same orientation in both images."""
    if kind == _AFFINE:
        return _triple_ok(xs, xd, idx[0], idx[1], idx[2])
    return _homography_sample_ok(xs, xd, idx)


cdef bint _solve_linear(double* A, int lda, double* b, int n) noexcept nogil:
    """Gaussian elimination with partial pivoting on the leading n x n block of ``A`` (row stride
    ``lda``), in place. False if singular."""
    cdef double scale = 0.0, best, tmp, inv, f, s
    cdef int i, j, r, col, piv
    for i in range(n):
        for j in range(n):
            scale = max(scale, fabs(A[i * lda + j]))
    for col in range(n):
        piv = col
        best = fabs(A[col * lda + col])
        for r in range(col + 1, n):
            if fabs(A[r * lda + col]) > best:
                best = fabs(A[r * lda + col])
                piv = r
        if best <= 1e-12 * scale:
            return False
        if piv != col:
            for j in range(n):
                tmp = A[col * lda + j]
                A[col * lda + j] = A[piv * lda + j]
                A[piv * lda + j] = tmp
            tmp = b[col]
            b[col] = b[piv]
            b[piv] = tmp
        inv = 1.0 / A[col * lda + col]
        for r in range(col + 1, n):
            f = A[r * lda + col] * inv
            if f != 0.0:
                for j in range(col, n):
                    A[r * lda + j] -= f * A[col * lda + j]
                b[r] -= f * b[col]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= A[i * lda + j] * b[j]
        b[i] = s / A[i * lda + i]
    return True


cdef inline bint _affine_solve(const double* xs, const double* xd, const int64_t* idx, double* M) noexcept nogil:
    """The 6x6 system of three correspondences."""
    cdef double A[36]
    cdef double b[6]
    cdef int k
    cdef double x, y
    memset(A, 0, sizeof(A))
    for k in range(3):
        x = xs[2 * idx[k]]
        y = xs[2 * idx[k] + 1]
        A[(2 * k) * 6 + 0] = x
        A[(2 * k) * 6 + 1] = y
        A[(2 * k) * 6 + 2] = 1.0
        A[(2 * k + 1) * 6 + 3] = x
        A[(2 * k + 1) * 6 + 4] = y
        A[(2 * k + 1) * 6 + 5] = 1.0
        b[2 * k] = xd[2 * idx[k]]
        b[2 * k + 1] = xd[2 * idx[k] + 1]
    if not _solve_linear(A, 6, b, 6):
        return False
    M[0], M[1], M[2] = b[0], b[1], b[2]
    M[3], M[4], M[5] = b[3], b[4], b[5]
    M[6], M[7], M[8] = 0.0, 0.0, 1.0
    return True


cdef inline bint _homography_solve(const double* xs, const double* xd, const int64_t* idx, double* M) noexcept nogil:
    """The homography of four correspondences, through the projective bases they define.

    With ``P = [p1 p2 p3]`` (homogeneous source points as columns), ``c = adj(P) p4`` and the same
    ``Q``, ``d`` for the destination points, ``H ~ Q diag(d_i / c_i) adj(P)`` maps each ``p_k`` to
    ``q_k`` (Hartley & Zisserman, Sec. 2.3 and Exercise 2.4): about 120 multiplications, no
    pivoting, against an 8x8 elimination; and no ``h33 = 1`` assumption, so a homography with
    ``h33 = 0`` is solved too. Scaled so that ``h33 = 1`` unless it is tiny (then the largest
    entry is 1). False when a triple is collinear (some ``c_i`` or ``d_i`` is 0) or the result is
    not finite.
    """
    cdef int64_t i0 = idx[0], i1 = idx[1], i2 = idx[2], i3 = idx[3]
    cdef double x0 = xs[2 * i0], y0 = xs[2 * i0 + 1], x1 = xs[2 * i1], y1 = xs[2 * i1 + 1]
    cdef double x2 = xs[2 * i2], y2 = xs[2 * i2 + 1], x3 = xs[2 * i3], y3 = xs[2 * i3 + 1]
    cdef double u0 = xd[2 * i0], v0 = xd[2 * i0 + 1], u1 = xd[2 * i1], v1 = xd[2 * i1 + 1]
    cdef double u2 = xd[2 * i2], v2 = xd[2 * i2 + 1], u3 = xd[2 * i3], v3 = xd[2 * i3 + 1]
    cdef double a[9]
    cdef double h[9]
    cdef double c0, c1, c2, d0, d1, d2, s0, s1, s2, r0, r1, r2, big, scale
    cdef int c, k
    # columns p0, p1, p2 = (x, y, 1); rows of adj(P): p1 x p2, p2 x p0, p0 x p1
    a[0], a[1], a[2] = y1 - y2, x2 - x1, x1 * y2 - x2 * y1
    a[3], a[4], a[5] = y2 - y0, x0 - x2, x2 * y0 - x0 * y2
    a[6], a[7], a[8] = y0 - y1, x1 - x0, x0 * y1 - x1 * y0
    c0 = a[0] * x3 + a[1] * y3 + a[2]
    c1 = a[3] * x3 + a[4] * y3 + a[5]
    c2 = a[6] * x3 + a[7] * y3 + a[8]
    d0 = (v1 - v2) * u3 + (u2 - u1) * v3 + (u1 * v2 - u2 * v1)
    d1 = (v2 - v0) * u3 + (u0 - u2) * v3 + (u2 * v0 - u0 * v2)
    d2 = (v0 - v1) * u3 + (u1 - u0) * v3 + (u0 * v1 - u1 * v0)
    if c0 == 0.0 or c1 == 0.0 or c2 == 0.0 or d0 == 0.0 or d1 == 0.0 or d2 == 0.0:
        return False
    # diag(d_i / c_i) times a common factor c0 c1 c2 (no division).
    s0 = d0 * c1 * c2
    s1 = d1 * c0 * c2
    s2 = d2 * c0 * c1
    # H = Q diag(s) adj(P), Q = [q0 q1 q2] with q = (u, v, 1).
    for c in range(3):
        r0 = s0 * a[c]
        r1 = s1 * a[3 + c]
        r2 = s2 * a[6 + c]
        h[c] = u0 * r0 + u1 * r1 + u2 * r2
        h[3 + c] = v0 * r0 + v1 * r1 + v2 * r2
        h[6 + c] = r0 + r1 + r2
    big = 0.0
    for k in range(9):
        if not isfinite(h[k]):
            return False
        big = max(big, fabs(h[k]))
    if not big > 0.0:
        return False
    # h33 = 1 when it is not tiny (the project's convention), else the largest entry = 1.
    scale = h[8] if fabs(h[8]) > 1e-8 * big else big
    for k in range(9):
        M[k] = h[k] / scale
    return True


cdef inline bint _solve_minimal(int kind, const double* xs, const double* xd, const int64_t* idx,
                                double* M) noexcept nogil:
    """Minimal solver into ``M`` (3x3); False if the sample is singular."""
    if kind == _AFFINE:
        return _affine_solve(xs, xd, idx, M)
    return _homography_solve(xs, xd, idx, M)


cdef inline int64_t _weighted_count(const double* w, int64_t n) noexcept nogil:
    cdef int64_t cnt = 0, i
    for i in range(n):
        if w[i] > 0:
            cnt += 1
    return cnt


cdef inline bint _affine_fit(const double* xs, const double* xd, const double* w, int64_t n, double* M) noexcept nogil:
    """Weighted linear least squares."""
    cdef double N[9]
    cdef double N2[9]
    cdef double rx[3]
    cdef double ry[3]
    cdef double a[3]
    cdef int64_t i
    cdef int p, q
    if _weighted_count(w, n) < 3:
        return False
    memset(N, 0, sizeof(N))
    memset(rx, 0, sizeof(rx))
    memset(ry, 0, sizeof(ry))
    for i in range(n):
        if w[i] <= 0:
            continue
        a[0] = xs[2 * i]
        a[1] = xs[2 * i + 1]
        a[2] = 1.0
        for p in range(3):
            rx[p] += w[i] * a[p] * xd[2 * i]
            ry[p] += w[i] * a[p] * xd[2 * i + 1]
            for q in range(3):
                N[p * 3 + q] += w[i] * a[p] * a[q]
    memcpy(N2, N, sizeof(N))
    if not _solve_linear(N, 3, rx, 3) or not _solve_linear(N2, 3, ry, 3):
        return False
    M[0], M[1], M[2] = rx[0], rx[1], rx[2]
    M[3], M[4], M[5] = ry[0], ry[1], ry[2]
    M[6], M[7], M[8] = 0.0, 0.0, 1.0
    return True


cdef void _smallest_eigenvector(double* N, double* v, double* lo_val, double* second_val,
                                double* hi_val) noexcept nogil:
    """Eigen-decomposition of the symmetric 9x9 ``N`` (destroyed) by cyclic Jacobi rotations.

    Writes the unit eigenvector of the smallest eigenvalue into ``v`` and the smallest,
    second-smallest and largest eigenvalues into the three outputs. Jacobi's method (Golub & Van
    Loan, "Matrix Computations", 4th ed., section 8.5): for a 9x9 positive semi-definite matrix it
    is as accurate as LAPACK, small eigenvalues included (Demmel & Veselic 1992), at 10-20
    microseconds, and needs no LAPACK in the extension.
    """
    cdef double V[81]
    cdef int n = 9, sweep, p, q, k, i, lo, hi
    cdef bint rotated
    cdef double apq, app, aqq, tau, t, c, s, akp, akq, apk, aqk, vkp, vkq, second
    memset(V, 0, sizeof(V))
    for i in range(n):
        V[i * n + i] = 1.0
    for sweep in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = N[p * n + q]
                app = N[p * n + p]
                aqq = N[q * n + q]
                # Rotate only while the entry matters against the two diagonal ones (the
                # relative criterion keeps small eigenvalues accurate).
                if fabs(apq) <= 1e-18 * sqrt(fabs(app * aqq)) or apq == 0.0:
                    continue
                rotated = True
                tau = (aqq - app) / (2.0 * apq)
                if tau >= 0.0:
                    t = 1.0 / (tau + sqrt(1.0 + tau * tau))
                else:
                    t = -1.0 / (-tau + sqrt(1.0 + tau * tau))
                c = 1.0 / sqrt(1.0 + t * t)
                s = t * c
                for k in range(n):
                    akp = N[k * n + p]
                    akq = N[k * n + q]
                    N[k * n + p] = c * akp - s * akq
                    N[k * n + q] = s * akp + c * akq
                for k in range(n):
                    apk = N[p * n + k]
                    aqk = N[q * n + k]
                    N[p * n + k] = c * apk - s * aqk
                    N[q * n + k] = s * apk + c * aqk
                N[p * n + q] = 0.0
                N[q * n + p] = 0.0
                for k in range(n):
                    vkp = V[k * n + p]
                    vkq = V[k * n + q]
                    V[k * n + p] = c * vkp - s * vkq
                    V[k * n + q] = s * vkp + c * vkq
        if not rotated:
            break
    lo = 0
    hi = 0
    for i in range(1, n):
        if N[i * n + i] < N[lo * n + lo]:
            lo = i
        if N[i * n + i] > N[hi * n + hi]:
            hi = i
    second = INFINITY
    for i in range(n):
        if i != lo and N[i * n + i] < second:
            second = N[i * n + i]
    for i in range(n):
        v[i] = V[i * n + lo]
    lo_val[0] = N[lo * n + lo]
    second_val[0] = second
    hi_val[0] = N[hi * n + hi]


cdef bint _homography_fit(const double* xs, const double* xd, const double* w, int64_t n, double* M) noexcept nogil:
    """Weighted DLT: the smallest eigenvector of the 9x9 normal matrix (points already normalised)."""
    cdef double N[81]
    cdef double r1[9]
    cdef double r2[9]
    cdef double wi, x, y, u, v, a1, a2, lo, second, hi
    cdef int64_t i
    cdef int p, q
    if _weighted_count(w, n) < 4:
        return False
    memset(N, 0, sizeof(N))
    for i in range(n):
        wi = w[i]
        if wi <= 0:
            continue
        x = xs[2 * i]
        y = xs[2 * i + 1]
        u = xd[2 * i]
        v = xd[2 * i + 1]
        r1[0], r1[1], r1[2] = -x, -y, -1.0
        r1[3], r1[4], r1[5] = 0.0, 0.0, 0.0
        r1[6], r1[7], r1[8] = u * x, u * y, u
        r2[0], r2[1], r2[2] = 0.0, 0.0, 0.0
        r2[3], r2[4], r2[5] = -x, -y, -1.0
        r2[6], r2[7], r2[8] = v * x, v * y, v
        for p in range(9):
            a1 = wi * r1[p]
            a2 = wi * r2[p]
            for q in range(p, 9):
                N[p * 9 + q] += a1 * r1[q] + a2 * r2[q]
    for p in range(9):
        for q in range(p):
            N[p * 9 + q] = N[q * 9 + p]
    _smallest_eigenvector(N, r1, &lo, &second, &hi)  # r1 (free now) takes the eigenvector
    if not (second > 1e-12 * max(hi, 1e-300)):
        return False
    for i in range(9):
        M[i] = r1[i]
    return True


cdef inline bint _weighted_fit(int kind, const double* xs, const double* xd, const double* w, int64_t n,
                               double* M) noexcept nogil:
    """Weighted least squares on all points with w > 0, into ``M``; False if degenerate."""
    if kind == _AFFINE:
        return _affine_fit(xs, xd, w, n, M)
    return _homography_fit(xs, xd, w, n, M)


# ----------------------------------------------------------------------------- scoring
cdef double _score_model(const double* M, const double* xs, const double* xd, const int64_t* order, int64_t n,
                         double thr2, double score2, int score_kind, double sigma_max, double gamma_k,
                         double loss_max, double best_score, double sprt_A, double eps, double delta,
                         int64_t* inl_out, int64_t* tested_out, bint* rejected_out) noexcept nogil:
    """Score ``M`` over the points in ``order``; stop early when it cannot win.

    ``thr2`` is the squared inlier threshold (inlier count, SPRT), ``score2`` the squared radius
    of the score. Returns the score; the inliers, the points tested and whether it stopped early
    go to the outputs. Two early exits: the exact bound (even if every remaining point scored 1
    the model would not beat ``best_score``) and Wald's SPRT (the likelihood ratio of 'bad model'
    against 'good model' exceeds ``sprt_A``; Chum & Matas 2008).
    """
    cdef double score = 0.0, lam = 1.0, r2, x, y, w, dx, dy, num2, w2
    cdef double left = <double>n  # points not scored yet (each could add at most 1)
    # The model in registers for the whole pass (the compiler cannot know that nothing written in
    # the loop aliases M).
    cdef double m0 = M[0], m1 = M[1], m2 = M[2], m3 = M[3], m4 = M[4], m5 = M[5], m6 = M[6], m7 = M[7], m8 = M[8]
    cdef int64_t inl = 0, j, i
    cdef bint use_sprt = sprt_A > 0.0 and 0.0 < eps < 1.0
    cdef double up = delta / eps if use_sprt else 1.0
    cdef double down = (1.0 - delta) / (1.0 - eps) if use_sprt else 1.0
    for j in range(n):
        i = order[j]
        # The residual compared as |H x - w x'|^2 against radius^2 w^2: no division for the
        # points outside the score radius, nearly all of them for a wrong model (a hypothesis is
        # scored on ~30 points before SPRT rejects it, 10 000 times a call at 90% outliers).
        x = xs[2 * i]
        y = xs[2 * i + 1]
        w = m6 * x + m7 * y + m8
        dx = m0 * x + m1 * y + m2 - xd[2 * i] * w
        dy = m3 * x + m4 * y + m5 - xd[2 * i + 1] * w
        num2 = dx * dx + dy * dy
        w2 = w * w
        left -= 1.0
        if num2 < score2 * w2:  # then w != 0 and the residual is finite
            r2 = num2 / w2
            score += _point_gain(r2, score2, score_kind, sigma_max, gamma_k, loss_max)
            if r2 < thr2:
                inl += 1
                if use_sprt:
                    lam *= up
            elif use_sprt:
                lam *= down
        elif use_sprt:
            lam *= down
        if (use_sprt and lam > sprt_A) or score + left < best_score:
            inl_out[0] = inl
            tested_out[0] = j + 1
            rejected_out[0] = True
            return score
    inl_out[0] = inl
    tested_out[0] = n
    rejected_out[0] = False
    return score


cdef inline double _sprt_threshold(double eps, double delta, double t_model, double models_per_sample) noexcept nogil:
    """Wald's decision threshold A (Chum & Matas 2008, eq. 2 and its fixed-point iteration)."""
    cdef double C = (1.0 - delta) * log((1.0 - delta) / (1.0 - eps)) + delta * log(delta / eps)
    cdef double K = t_model * C / models_per_sample + 1.0
    cdef double A = K
    cdef int k
    for k in range(10):
        A = K + log(A)
    return A


cdef int64_t _adaptive_iterations(double inlier_ratio, int64_t sample_size, double confidence,
                                  double good_sample_reject, int64_t max_iters) noexcept nogil:
    cdef double p_good = inlier_ratio ** sample_size * (1.0 - good_sample_reject)
    cdef double k
    if p_good <= 0.0:
        return max_iters
    if p_good >= 1.0:
        return 1
    k = log(1.0 - confidence) / log(1.0 - p_good)
    if k >= max_iters:
        return max_iters
    return max(1, <int64_t>ceil(k))


# ----------------------------------------------------------------------------- local optimisation
cdef double _local_optimise(int kind, const double* xs, const double* xd, const int64_t* order, int64_t n,
                            const double* M, double score, double thr2, double score2, int score_kind,
                            double sigma_max, double gamma_k, double loss_max, int64_t lo_iters, double* out,
                            double* w) noexcept nogil:
    """Iterated weighted least squares with a shrinking threshold (LO+, Lebeda et al. 2012).

    Starts from ``M`` (score ``score``); each round fits on the points within ``m`` score radii
    (``m`` from 2 down to 1) with the score's IRLS weights and keeps the fit if it scores better.
    The best model goes to ``out``; returns its score. ``w`` is a buffer of ``n`` weights.
    """
    cdef double cur[9]
    cdef double cand[9]
    cdef double best_score = score, m, t2, smax, s, r2
    cdef int64_t it, i, inl, tested
    cdef bint rej
    memcpy(cur, M, 9 * sizeof(double))
    memcpy(out, M, 9 * sizeof(double))
    for it in range(lo_iters):
        # The radius shrinks from twice the score radius to once: a model from a sample with one
        # outlier is right near its three good points, and the wide first rounds let it grow.
        m = 2.0 - (<double>it / max(1, lo_iters - 1))
        t2 = score2 * m * m
        smax = sigma_max * m
        for i in range(n):
            r2 = _residual2(cur, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1])
            w[i] = _point_weight(r2, t2, score_kind, smax, gamma_k)
        if not _weighted_fit(kind, xs, xd, w, n, cand):
            break
        s = _score_model(cand, xs, xd, order, n, thr2, score2, score_kind, sigma_max, gamma_k, loss_max, -1.0,
                         -1.0, 0.5, 0.5, &inl, &tested, &rej)
        memcpy(cur, cand, 9 * sizeof(double))
        if s > best_score:
            best_score = s
            memcpy(out, cand, 9 * sizeof(double))
    return best_score


# ----------------------------------------------------------------------------- the loop
cdef bint _distinct(const double* A, const double* B, const double* xs, const double* xd, int64_t n,
                    double thr2) noexcept nogil:
    """Whether most inliers of ``A`` are not inliers of ``B`` (a different structure, not a
    perturbed copy of the same one)."""
    cdef int64_t own = 0, shared = 0, i
    for i in range(n):
        if _residual2(A, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1]) < thr2:
            own += 1
            if _residual2(B, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1]) < thr2:
                shared += 1
    return own > 0 and shared <= own // 2


cdef inline uint64_t _xorshift(uint64_t* rs) noexcept nogil:
    """xorshift64* (Marsaglia 2003; Vigna 2016): the next 32 random bits, in the high half."""
    rs[0] ^= rs[0] >> 12
    rs[0] ^= rs[0] << 25
    rs[0] ^= rs[0] >> 27
    return (rs[0] * <uint64_t>0x2545F4914F6CDD1D) >> 32


cdef inline int64_t _below(uint64_t* rs, int64_t pool) noexcept nogil:
    """A uniform integer in [0, pool) by a multiply-shift (Lemire 2019); pool < 2^32."""
    return <int64_t>((_xorshift(rs) * <uint64_t>pool) >> 32)


cdef inline int64_t _below_2(uint64_t* rs, uint64_t* spare, int64_t pool) noexcept nogil:
    """:func:`_below` from half of a random number: each xorshift64* output gives two 32-bit
    halves (``spare`` holds the second, or ~0 when used), halving the generator's work per
    sample (at 90% outliers a call draws some 300 000 indices)."""
    cdef uint64_t r
    if spare[0] != <uint64_t>0xFFFFFFFFFFFFFFFF:
        r = spare[0]
        spare[0] = <uint64_t>0xFFFFFFFFFFFFFFFF
    else:
        rs[0] ^= rs[0] >> 12
        rs[0] ^= rs[0] << 25
        rs[0] ^= rs[0] >> 27
        r = rs[0] * <uint64_t>0x2545F4914F6CDD1D
        spare[0] = r & <uint64_t>0xFFFFFFFF
        r >>= 32
    return <int64_t>((r * <uint64_t>pool) >> 32)


cdef inline uint64_t _seeded(uint64_t seed, uint64_t stream) noexcept nogil:
    cdef uint64_t rs = (seed + stream) * <uint64_t>0x9E3779B97F4A7C15
    return rs if rs != 0 else 1


cdef struct LoopStats:
    double score
    int64_t inliers
    int64_t iterations
    int64_t n_lo
    int64_t n_degenerate
    int64_t n_rejected
    double rival_score


cdef void _ransac(int kind, const double* xs, const double* xd, int64_t n, double thr, double score_thr,
                  int score_kind, double confidence, int64_t max_iters, int64_t min_iters, bint prosac,
                  uint64_t seed, int64_t lo_iters, bint use_sprt, int64_t rival_max_inliers, double rival_fraction,
                  int64_t* order, double* wbuf, double* best, double* rival, LoopStats* st) noexcept nogil:
    cdef int64_t m = 3 if kind == _AFFINE else 4
    cdef double thr2 = thr * thr
    cdef double score2 = score_thr * score_thr
    cdef double sigma_max = score_thr / MAGSAC_K
    cdef double gamma_k = _upper_gamma_05(MAGSAC_K * MAGSAC_K / 2.0)
    cdef double loss_max = _magsac_loss(score2, sigma_max, gamma_k)
    cdef uint64_t rs, ro, spare
    cdef int64_t i, j, q, c, tmp, pool, fixed, it, draws, max_draws, k_limit, n_sub, T_np, best_inl
    cdef int64_t n_lo = 0, n_degen = 0, n_rej = 0, inl, tested, delta_cnt
    cdef int64_t idx[4]
    cdef double M[9]
    cdef double lo_out[9]
    cdef double best_score = -1.0, rival_score = -1.0, s, cand_score, bound, ratio
    cdef double eps, delta, sprt_A, good_reject, delta_sum, new_delta, T_n, T_next, s1
    cdef bint dup, early_out, rejected, thin

    # SPRT checks points in a random order so that early ones are not special: a Fisher-Yates
    # shuffle from its own stream of the seed.
    ro = _seeded(seed, 2)
    for i in range(n):
        order[i] = i
    for i in range(n - 1, 0, -1):
        j = _below(&ro, i + 1)
        tmp = order[i]
        order[i] = order[j]
        order[j] = tmp
    # Samples come from an inline xorshift64* generator mapped to [0, pool) by a multiply-shift:
    # 2 ns a number, and at 90% outliers a call draws about 110 000 samples (nine in ten fail
    # the screen).
    rs = _seeded(seed, 1)
    spare = <uint64_t>0xFFFFFFFFFFFFFFFF
    memset(best, 0, 9 * sizeof(double))
    memset(rival, 0, 9 * sizeof(double))
    best_inl = 0
    # SPRT state: eps = inlier ratio of a good model, delta = of a bad one (learnt from rejects).
    eps = SPRT_EPS0
    delta = SPRT_DELTA0
    sprt_A = _sprt_threshold(eps, delta, SPRT_T_MODEL, 1.0) if use_sprt else -1.0
    good_reject = 1.0 / sprt_A if use_sprt else 0.0
    delta_sum = 0.0
    delta_cnt = 0
    k_limit = 100 * max_iters
    # PROSAC schedule
    n_sub = m
    T_n = PROSAC_T_N
    for i in range(m):
        T_n *= <double>(m - i) / <double>(n - i)
    T_np = 1
    # ``it`` counts hypotheses (samples that pass the screen and solve), which ``max_iters`` caps,
    # as OpenCV's USAC counts; ``draws`` counts every sample, which the stopping rule of Hartley
    # and Zisserman is about. Screened-out samples are cheap and known to be contaminated.
    it = 0
    draws = 0
    max_draws = 100 * max_iters
    while (draws < k_limit or it < min_iters) and it < max_iters and draws < max_draws:
        draws += 1
        # --- draw a sample
        if prosac and n_sub < n:
            if draws == T_np and n_sub < n:
                T_next = T_n * (n_sub + 1) / (n_sub + 1 - m)
                n_sub += 1
                T_np = T_np + <int64_t>ceil(T_next - T_n)
                T_n = T_next
            if T_np < draws:
                pool = n_sub
                fixed = -1
            else:
                pool = n_sub - 1
                fixed = n_sub - 1
        else:
            pool = n
            fixed = -1
        j = 0
        if fixed >= 0:
            idx[0] = fixed
            j = 1
        early_out = False
        while j < m:
            c = _below_2(&rs, &spare, pool)
            dup = False
            for q in range(j):
                if idx[q] == c:
                    dup = True
                    break
            if not dup:
                idx[j] = c
                j += 1
                if j == 3 and m == 4 and not _same_turn(xs, xd, idx[0], idx[1], idx[2]):
                    # The orientation of the triple (0, 1, 2): most samples at high outlier
                    # ratios fail there, and need no fourth point.
                    early_out = True
                    break
        if early_out:
            n_degen += 1
            continue
        if m == 4:
            # The homography's screen in the order of what fails most often and costs least: the
            # orientation of the three other triples, then no triple collinear in either image.
            if not (_same_turn(xs, xd, idx[0], idx[1], idx[3]) and _same_turn(xs, xd, idx[0], idx[2], idx[3])
                    and _same_turn(xs, xd, idx[1], idx[2], idx[3])
                    and _apart(xs, idx[0], idx[1], idx[2]) and _apart(xd, idx[0], idx[1], idx[2])
                    and _apart(xs, idx[0], idx[1], idx[3]) and _apart(xd, idx[0], idx[1], idx[3])
                    and _apart(xs, idx[0], idx[2], idx[3]) and _apart(xd, idx[0], idx[2], idx[3])
                    and _apart(xs, idx[1], idx[2], idx[3]) and _apart(xd, idx[1], idx[2], idx[3])):
                n_degen += 1
                continue
        elif not _sample_ok(kind, xs, xd, idx):
            n_degen += 1
            continue
        if not _solve_minimal(kind, xs, xd, idx, M):
            n_degen += 1
            continue
        it += 1
        thin = best_inl < rival_max_inliers
        # With thin support, models that could reach rival_fraction of the best are scored in full
        # (the exact bound would cut them), so that a rival is seen whichever comes first.
        bound = max(rival_score, rival_fraction * best_score) if thin and best_score > 0 else best_score
        s = _score_model(M, xs, xd, order, n, thr2, score2, score_kind, sigma_max, gamma_k, loss_max, bound,
                         sprt_A, eps, delta, &inl, &tested, &rejected)
        if rejected:
            n_rej += 1
            if use_sprt and tested > 0:
                delta_sum += <double>inl / tested
                delta_cnt += 1
                if delta_cnt % 50 == 0 and sprt_A > 0:
                    new_delta = min(0.5, max(1e-4, delta_sum / delta_cnt))
                    if fabs(new_delta - delta) / delta > 0.1:
                        delta = new_delta
                        if eps > 1.5 * delta:
                            sprt_A = _sprt_threshold(eps, delta, SPRT_T_MODEL, 1.0)
                        else:
                            sprt_A = -1.0
                        good_reject = max(good_reject, 1.0 / sprt_A)
            continue
        if s <= best_score:
            # Scored in full only under thin support (above): a rival if distinct from the best.
            # (Otherwise only a model that beats the best gets here.)
            if thin and s > rival_score and s >= rival_fraction * best_score and _distinct(M, best, xs, xd, n, thr2):
                memcpy(rival, M, 9 * sizeof(double))
                rival_score = s
            continue
        if thin and best_score > 0 and best_score > rival_score and _distinct(best, M, xs, xd, n, thr2):
            memcpy(rival, best, 9 * sizeof(double))  # the old best, beaten by a different model
            rival_score = best_score
        cand_score = s
        if lo_iters > 0 and inl > m:
            cand_score = _local_optimise(kind, xs, xd, order, n, M, s, thr2, score2, score_kind, sigma_max,
                                         gamma_k, loss_max, lo_iters, lo_out, wbuf)
            n_lo += 1
            if cand_score > s:
                memcpy(M, lo_out, 9 * sizeof(double))
        memcpy(best, M, 9 * sizeof(double))
        best_score = cand_score
        best_inl = 0
        for i in range(n):
            if _residual2(best, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1]) < thr2:
                best_inl += 1
        ratio = <double>best_inl / n
        if use_sprt:
            eps = min(max(ratio, SPRT_EPS0), 0.999)
            if eps > 1.5 * delta:
                sprt_A = _sprt_threshold(eps, delta, SPRT_T_MODEL, 1.0)
                good_reject = max(good_reject, 1.0 / sprt_A)
        k_limit = _adaptive_iterations(ratio, m, confidence, good_reject if use_sprt else 0.0, max_draws)
    if rival_score > 0 and not _distinct(rival, best, xs, xd, n, thr2):
        rival_score = -1.0  # LO moved the best onto it
    st.score = best_score
    st.inliers = best_inl
    st.iterations = it
    st.n_lo = n_lo
    st.n_degenerate = n_degen
    st.n_rejected = n_rej
    st.rival_score = rival_score


# ----------------------------------------------------------------------------- final refinement
cdef int _fixed_entry(const double* M, double* h) noexcept nogil:
    """``M`` as a 9-vector scaled so that its largest-magnitude entry is 1 (into ``h``), and that
    entry's index. Holding that entry fixed leaves a minimal 8-parameter update valid for any
    homography, ``h33 = 0`` included."""
    cdef int fix = 0, j
    cdef double d
    for j in range(9):
        h[j] = M[j]
    for j in range(9):
        if fabs(h[j]) > fabs(h[fix]):
            fix = j
    d = h[fix]
    for j in range(9):
        h[j] /= d
    return fix


cdef bint _point_jacobian(const double* h, int fix, double x, double y, double* ju, double* jv) noexcept nogil:
    """Fill ``ju``, ``jv`` (8,) with the derivatives of (u, v), (x, y) mapped by ``h``, w.r.t. the
    free entries; False at the horizon."""
    cdef double den = h[6] * x + h[7] * y + h[8]
    cdef double inv, u, v, base
    cdef int k = 0, j, r, c
    if not (fabs(den) > 1e-300):
        return False
    inv = 1.0 / den
    u = (h[0] * x + h[1] * y + h[2]) * inv
    v = (h[3] * x + h[4] * y + h[5]) * inv
    # d u / d h = [x, y, 1, 0, 0, 0, -u x, -u y, -u] / den; d v / d h likewise on entries 3..8.
    for j in range(9):
        if j == fix:
            continue
        r = j // 3
        c = j % 3
        base = x if c == 0 else (y if c == 1 else 1.0)
        if r == 0:
            ju[k] = base * inv
            jv[k] = 0.0
        elif r == 1:
            ju[k] = 0.0
            jv[k] = base * inv
        else:
            ju[k] = -u * base * inv
            jv[k] = -v * base * inv
        k += 1
    return True


# Which of the six sums of ``p p^T`` (xx xy x yy y 1, see _lm_accumulate) is entry (r, c).
cdef int _PP_ENTRY[9]
_PP_ENTRY[:] = [0, 1, 2, 1, 3, 4, 2, 4, 5]


cdef double _lm_accumulate(const double* xs, const double* xd, const double* w, int64_t n, const double* h,
                           int fix, double* JtJ, double* Jtr) noexcept nogil:
    """Weighted cost and normal equations (8x8 into ``JtJ``, 8 into ``Jtr``) of the one-way
    transfer error, H entry ``fix`` held.

    With ``p = (x, y, 1)``, ``d`` the denominator and ``(u, v)`` the mapped point, the Jacobian
    rows are ``[p, 0, -u p] / d`` and ``[0, p, -v p] / d``, so ``J^T W J`` is made of five 3x3
    blocks, ``a p p^T`` times ``1``, ``-u``, ``-v`` and ``u^2 + v^2`` (``a = w / d^2``; the two
    diagonal blocks are equal, the off-diagonal one between u and v is zero): 24 sums a point
    instead of the 72 of the 8x8 upper triangle, 2-3x faster, which is most of the final fit and
    of the covariance. The cost is infinite when a point with weight meets the horizon.
    """
    cdef double S[24]  # sums of a p p^T times 1, u, v, u^2 + v^2 (entries xx xy x yy y 1), 4 x 6
    cdef double g[9]
    cdef double F[81]
    cdef double cost = 0.0, wi, x, y, den, inv, u, v, ru, rv, a, pxx, pxy, px, pyy, py, uv2, f, c, gu, gv, gw
    cdef double fk[4]
    cdef int64_t i
    cdef int k, r, c2, e, p, q, kp, kq
    memset(S, 0, sizeof(S))
    memset(g, 0, sizeof(g))
    for i in range(n):
        wi = w[i]
        if wi <= 0.0:
            continue
        x = xs[2 * i]
        y = xs[2 * i + 1]
        den = h[6] * x + h[7] * y + h[8]
        if not (fabs(den) > 1e-300):
            return INFINITY
        inv = 1.0 / den
        u = (h[0] * x + h[1] * y + h[2]) * inv
        v = (h[3] * x + h[4] * y + h[5]) * inv
        ru = u - xd[2 * i]
        rv = v - xd[2 * i + 1]
        cost += wi * (ru * ru + rv * rv)
        a = wi * inv * inv
        pxx = a * x * x
        pxy = a * x * y
        px = a * x
        pyy = a * y * y
        py = a * y
        uv2 = u * u + v * v
        fk[0] = 1.0
        fk[1] = u
        fk[2] = v
        fk[3] = uv2
        for k in range(4):
            f = fk[k]
            S[k * 6 + 0] += f * pxx
            S[k * 6 + 1] += f * pxy
            S[k * 6 + 2] += f * px
            S[k * 6 + 3] += f * pyy
            S[k * 6 + 4] += f * py
            S[k * 6 + 5] += f * a
        c = wi * inv
        gu = c * ru
        gv = c * rv
        gw = -c * (u * ru + v * rv)
        g[0] += gu * x
        g[1] += gu * y
        g[2] += gu
        g[3] += gv * x
        g[4] += gv * y
        g[5] += gv
        g[6] += gw * x
        g[7] += gw * y
        g[8] += gw
    # Assemble the 9x9 normal matrix from the blocks, then drop the held entry.
    memset(F, 0, sizeof(F))
    for r in range(3):
        for c2 in range(3):
            e = _PP_ENTRY[r * 3 + c2]
            F[r * 9 + c2] = S[e]
            F[(3 + r) * 9 + 3 + c2] = S[e]
            F[r * 9 + 6 + c2] = -S[6 + e]
            F[(6 + r) * 9 + c2] = -S[6 + e]
            F[(3 + r) * 9 + 6 + c2] = -S[12 + e]
            F[(6 + r) * 9 + 3 + c2] = -S[12 + e]
            F[(6 + r) * 9 + 6 + c2] = S[18 + e]
    kp = 0
    for p in range(9):
        if p == fix:
            continue
        Jtr[kp] = g[p]
        kq = 0
        for q in range(9):
            if q == fix:
                continue
            JtJ[kp * 8 + kq] = F[p * 9 + q]
            kq += 1
        kp += 1
    return cost


cdef double _refine_lm(const double* xs, const double* xd, const double* w, int64_t n, double* M, int64_t iters,
                       double tol) noexcept nogil:
    """Weighted Levenberg-Marquardt on the one-way transfer error, in place on ``M`` (3x3).

    The entry of largest magnitude is held at its value (8 free parameters), which works for any
    homography, ``h33 = 0`` included. Stops after a step that lowers the cost by less than ``tol``
    of it. Returns the final weighted cost.
    """
    cdef double h[9]
    cdef double cand[9]
    cdef double JtJ[64]
    cdef double Jtr[8]
    cdef double JtJ_new[64]
    cdef double Jtr_new[8]
    cdef double A[64]
    cdef double b[8]
    cdef double cost, new_cost, lam = -1.0, mx, rel = 0.0
    cdef int fix = _fixed_entry(M, h), p, q, j, k, tr
    cdef int64_t it
    cdef bint improved
    cost = _lm_accumulate(xs, xd, w, n, h, fix, JtJ, Jtr)
    for it in range(iters):
        if lam < 0:
            mx = 0.0
            for p in range(8):
                mx = max(mx, JtJ[p * 8 + p])
            lam = 1e-4 * max(mx, 1e-300)
        improved = False
        for tr in range(8):
            for p in range(8):
                b[p] = -Jtr[p]
                for q in range(8):
                    A[p * 8 + q] = JtJ[p * 8 + q]
                A[p * 8 + p] += lam * max(JtJ[p * 8 + p], 1e-12)
            if not _solve_linear(A, 8, b, 8):
                lam *= 10.0
                continue
            k = 0
            for j in range(9):
                if j == fix:
                    cand[j] = h[j]
                else:
                    cand[j] = h[j] + b[k]
                    k += 1
            new_cost = _lm_accumulate(xs, xd, w, n, cand, fix, JtJ_new, Jtr_new)
            if new_cost < cost:
                rel = (cost - new_cost) / max(cost, 1e-300)
                memcpy(h, cand, sizeof(h))
                cost = new_cost
                memcpy(JtJ, JtJ_new, sizeof(JtJ))
                memcpy(Jtr, Jtr_new, sizeof(Jtr))
                lam = max(lam * 0.1, 1e-15)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < tol:
            break
    for j in range(9):
        M[j] = h[j]
    return cost


cdef int64_t _support(const double* xs, const double* xd, int64_t n, const double* M, double thr) noexcept nogil:
    cdef double thr2 = thr * thr
    cdef int64_t cnt = 0, i
    for i in range(n):
        if _residual2(M, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1]) <= thr2:
            cnt += 1
    return cnt


cdef double _kth(double* a, int64_t n, int64_t k) noexcept nogil:
    """The k-th smallest of ``a[:n]`` (0-based; ``a`` is reordered), by Hoare's selection."""
    cdef int64_t lo = 0, hi = n - 1, i, j
    cdef double pivot, t
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


cdef double _median(double* a, int64_t n) noexcept nogil:
    """Median of ``a[:n]`` (reordered), as numpy's: the mean of the two middle values for even n."""
    cdef double hi_v = _kth(a, n, n // 2)
    cdef double lo_v
    cdef int64_t i
    if n % 2:
        return hi_v
    # After selecting n // 2, everything before it is <= it: the lower middle is their maximum.
    lo_v = a[0]
    for i in range(1, n // 2):
        if a[i] > lo_v:
            lo_v = a[i]
    return (lo_v + hi_v) / 2.0


cdef int _polish(const double* xs, const double* xd, int64_t n, double* M, double thr, double max_radius,
                 int64_t rounds, int64_t iters) noexcept nogil:
    """See :func:`polish`; -1 when memory runs out."""
    cdef double* w = <double*>malloc(3 * max(n, 1) * sizeof(double))
    cdef double* r
    cdef double* near
    cdef int64_t prev_cnt = -1, cnt, m, i, rd
    cdef double sigma, radius, t
    if w == NULL:
        return -1
    r = w + n
    near = r + n
    for rd in range(rounds):
        m = 0
        for i in range(n):
            r[i] = sqrt(_residual2(M, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1]))
            if r[i] < max_radius:
                near[m] = r[i]
                m += 1
        if m < 5:
            break
        # The median transfer error of a 2-D Gaussian residual is 1.1774 sigma.
        sigma = _median(near, m) / 1.1774
        radius = min(max(4.0 * sigma, thr), max_radius)
        # Full weight inside the 0.99 radius (least squares is what Gaussian noise wants), then a
        # biweight taper to zero at 1.5 radii so that the support does not jump.
        cnt = 0
        for i in range(n):
            if r[i] <= radius:
                w[i] = 1.0
                cnt += 1
            elif r[i] < 1.5 * radius:
                t = (r[i] - radius) / (0.5 * radius)
                t = 1.0 - t * t
                w[i] = t * t
                cnt += 1
            else:
                w[i] = 0.0
        if cnt < 5:
            break
        # Near the optimum LM converges quadratically: inside the loop a step that lowers the cost
        # by less than 1e-6 of it leaves the next ~1e-13 (measured on bench_estimator's scenes),
        # far below what the noise moves; 1e-10 paid one more pass over the points per fit.
        _refine_lm(xs, xd, w, n, M, iters, 1e-6)
        if cnt == prev_cnt:
            break
        prev_cnt = cnt
    free(w)
    return 0


cdef int _final_fit(const double* xs, const double* xd, int64_t n, double* M, double thr, double max_radius,
                    int64_t rounds, int64_t iters, double keeps, int64_t slack) noexcept nogil:
    """The estimator's final fit from the loop's model ``M`` (in place; see :func:`final_fit`); -1
    when memory runs out."""
    cdef double wide[9]
    cdef double tight[9]
    cdef int64_t s_wide, s_tight, s_loop, best
    memcpy(wide, M, sizeof(wide))
    if _polish(xs, xd, n, wide, thr, max_radius, rounds, iters) < 0:
        return -1
    s_wide = _support(xs, xd, n, wide, thr)
    if s_wide >= keeps * n or n - s_wide <= slack:
        # No consensus can exceed n: the rule below would keep the wide fit whatever the tight one
        # reaches, so it is not computed (the same result; at low outlier ratios it halves the
        # final refinement).
        memcpy(M, wide, sizeof(wide))
        return 0
    memcpy(tight, M, sizeof(tight))
    if _polish(xs, xd, n, tight, thr, thr, rounds, iters) < 0:
        return -1
    s_loop = _support(xs, xd, n, M, thr)
    s_tight = _support(xs, xd, n, tight, thr)
    best = max(s_loop, s_tight)
    if s_wide >= keeps * best or best - s_wide <= slack:
        memcpy(M, wide, sizeof(wide))
    elif s_tight >= s_loop:
        memcpy(M, tight, sizeof(tight))
    return 0


cdef void _corner_covariance(const double* xs, const double* xd, const double* w, int64_t n, const double* M,
                             const double* corners, int64_t nc, double sigma2_given, double* out) noexcept nogil:
    cdef double h[9]
    cdef double JtJ[64]
    cdef double Jtr[8]
    cdef double A[64]
    cdef double e[8]
    cdef double inv[64]
    cdef double ju[8]
    cdef double jv[8]
    cdef double cost, sigma2, uu, uv, vv
    cdef int fix = _fixed_entry(M, h), c, p, q
    cdef int64_t cnt, k
    for k in range(4 * nc):
        out[k] = NAN
    cost = _lm_accumulate(xs, xd, w, n, h, fix, JtJ, Jtr)
    cnt = _weighted_count(w, n)
    if sigma2_given >= 0:
        if cnt < 4 or not isfinite(cost):
            return
        sigma2 = sigma2_given
    else:
        if cnt < 5 or not isfinite(cost):
            return
        sigma2 = cost / (2 * cnt - 8)
    for c in range(8):
        memcpy(A, JtJ, sizeof(A))
        memset(e, 0, sizeof(e))
        e[c] = 1.0
        if not _solve_linear(A, 8, e, 8):
            return
        for p in range(8):
            inv[p * 8 + c] = e[p]
    for k in range(nc):
        if not _point_jacobian(h, fix, corners[2 * k], corners[2 * k + 1], ju, jv):
            for c in range(4 * nc):
                out[c] = NAN
            return
        uu = 0.0
        uv = 0.0
        vv = 0.0
        for p in range(8):
            for q in range(8):
                uu += ju[p] * inv[p * 8 + q] * ju[q]
                uv += ju[p] * inv[p * 8 + q] * jv[q]
                vv += jv[p] * inv[p * 8 + q] * jv[q]
        out[4 * k + 0] = sigma2 * uu
        out[4 * k + 1] = sigma2 * uv
        out[4 * k + 2] = sigma2 * uv
        out[4 * k + 3] = sigma2 * vv


# ----------------------------------------------------------------------------- per-call set-up
cdef bint _hartley_into(const double* p, int64_t n, double* out, double* T) noexcept nogil:
    cdef double cx = 0.0, cy = 0.0, d = 0.0, s, dx, dy
    cdef int64_t i
    memset(T, 0, 9 * sizeof(double))
    for i in range(n):
        cx += p[2 * i]
        cy += p[2 * i + 1]
    cx /= n
    cy /= n
    for i in range(n):
        dx = p[2 * i] - cx
        dy = p[2 * i + 1] - cy
        d += sqrt(dx * dx + dy * dy)
    d /= n
    if not (isfinite(d) and d > 1e-12 * max(1.0, max(fabs(cx), fabs(cy)))):
        return False
    s = sqrt(2.0) / d
    for i in range(n):
        out[2 * i] = (p[2 * i] - cx) * s
        out[2 * i + 1] = (p[2 * i + 1] - cy) * s
    T[0] = s
    T[4] = s
    T[2] = -s * cx
    T[5] = -s * cy
    T[8] = 1.0
    return True


# ----------------------------------------------------------------------------- corner spacing
cdef int64_t _spaced(const double* points, int64_t n, double min_dist, int64_t max_n, double x0, double y0,
                     double cell, int64_t reach, int64_t gw, int64_t gh, int64_t* head, int64_t* nxt,
                     int64_t* keep) noexcept nogil:
    cdef double d2 = min_dist * min_dist, px, py, dx, dy
    cdef int64_t k = 0, i, cx, cy, gx, gy, j, c
    cdef bint free_
    for i in range(gw * gh):
        head[i] = -1
    for i in range(n):
        nxt[i] = -1
    for i in range(n):
        if k >= max_n:
            break
        px = points[2 * i]
        py = points[2 * i + 1]
        cx = <int64_t>((px - x0) / cell)
        cy = <int64_t>((py - y0) / cell)
        free_ = True
        for gy in range(max(0, cy - reach), min(gh, cy + reach + 1)):
            for gx in range(max(0, cx - reach), min(gw, cx + reach + 1)):
                j = head[gy * gw + gx]
                while j >= 0:
                    dx = points[2 * j] - px
                    dy = points[2 * j + 1] - py
                    if dx * dx + dy * dy < d2:
                        free_ = False
                        break
                    j = nxt[j]
                if not free_:
                    break
            if not free_:
                break
        if free_:
            c = cy * gw + cx
            nxt[i] = head[c]
            head[c] = i
            keep[k] = i
            k += 1
    return k


# ============================================================================= the boundary
# The only functions callers reach. Each converts every argument to the exact dtype, shape and
# contiguity the kernels index (or raises InvalidInputError saying what was expected), checks in C
# that arrays hold no NaN or inf, creates its own outputs, and releases the GIL around the kernel.
# No input can crash the interpreter: with bounds checks off, only this section stands between a
# wrong shape and a read past an array (tests/test_kernels.py feeds every function float32, int,
# Fortran-ordered, strided, empty, NaN and wrongly shaped arrays).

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
    return _adaptive_iterations(w, m, p, g, cap)


def ransac_loop(kind, xs, xd, thr, score_thr, score_kind, confidence, max_iters, min_iters, prosac, seed, lo_iters,
                use_sprt, rival_max_inliers, rival_fraction):
    """The RANSAC loop on normalised points: ``(M, score, inliers, iterations, n_lo, n_degenerate,
    n_rejected, rival, rival_score)``.

    ``thr`` is the inlier threshold (counts, stopping rule, SPRT), ``score_thr`` the radius up to
    which residuals score (MAGSAC++: ``K sigma_max``), both in normalised units. ``prosac``
    means the points are already sorted best-first and PROSAC's progressive sampling is used
    (Chum & Matas 2005), else uniform sampling. ``M`` is all zeros when no valid model was found.
    While the best model has fewer than ``rival_max_inliers`` inliers, the loop keeps the best
    model distinct from it (most of its inliers not the best's) that scores at least
    ``rival_fraction`` of the best: ``rival`` and ``rival_score`` (-1 when none). The samples and
    the order in which SPRT checks points come from ``seed`` alone.
    """
    cdef int k = <int>_integer(kind, "kind", _HOMOGRAPHY, _AFFINE)
    xs, xd = _pair(xs, xd, "xs", "xd", 3 if k == _AFFINE else 4)
    cdef int64_t n = xs.shape[0]
    if n > MAX_POINTS:
        raise InvalidInputError(f"xs: at most {MAX_POINTS} points, got {n}")
    cdef double t = _number(thr, "thr", 0.0, 1e300)
    cdef double st_ = _number(score_thr, "score_thr", 0.0, 1e300)
    if not (t > 0 and st_ >= t):
        raise InvalidInputError(f"thr, score_thr: expected 0 < thr <= score_thr, got {thr!r}, {score_thr!r}")
    cdef int sk = <int>_integer(score_kind, "score_kind", _MSAC, _MAGSAC)
    cdef double conf = _number(confidence, "confidence", 0.0, 1.0)
    if not 0.0 < conf < 1.0:
        raise InvalidInputError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    cdef int64_t mi = _integer(max_iters, "max_iters", 1, MAX_ITERS)
    cdef int64_t mn = _integer(min_iters, "min_iters", 0, MAX_ITERS)
    cdef uint64_t sd = <uint64_t>_integer(seed, "seed", 0, 2**63 - 1)
    cdef int64_t lo = _integer(lo_iters, "lo_iters", 0, 1000)
    cdef int64_t rmi = _integer(rival_max_inliers, "rival_max_inliers", 0, MAX_POINTS)
    cdef double rf = _number(rival_fraction, "rival_fraction", 0.0, 1.0)
    cdef bint pr = bool(prosac), sp = bool(use_sprt)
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
    cdef LoopStats stats
    with nogil:
        _ransac(k, &xs_v[0, 0], &xd_v[0, 0], n, t, st_, sk, conf, mi, mn, pr, sd, lo, sp, rmi, rf, &order_v[0],
                &w_v[0], &best_v[0, 0], &rival_v[0, 0], &stats)
    return (best, stats.score, stats.inliers, stats.iterations, stats.n_lo, stats.n_degenerate, stats.n_rejected,
            rival, stats.rival_score)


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
        out = _support(&a[0, 0], &b[0, 0], n, &m[0, 0], t)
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
        status = _polish(&a[0, 0], &b[0, 0], n, &m[0, 0], t, r, nr, ni)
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
        status = _final_fit(&a[0, 0], &b[0, 0], n, &m[0, 0], t, r, nr, ni, kp, sl)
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
        _corner_covariance(&a[0, 0], &b[0, 0], &wv[0], n, &m[0, 0], &c[0, 0], nc, s2, &o[0, 0, 0])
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
    cdef int64_t B = xs.shape[0], s, k
    M = np.zeros((B, 3, 3))
    ok = np.zeros(B, np.bool_)
    if B == 0:
        return M, ok
    cdef const double[:, :, ::1] a = xs
    cdef const double[:, :, ::1] b = xd
    cdef double[:, :, ::1] m = M
    cdef unsigned char[::1] okv = ok.view(np.uint8)
    cdef int64_t idx[4]
    cdef bint good, scr = bool(screen)
    idx[0], idx[1], idx[2], idx[3] = 0, 1, 2, 3
    with nogil:
        for s in range(B):
            good = True
            for k in range(8):
                if not (isfinite((&a[s, 0, 0])[k]) and isfinite((&b[s, 0, 0])[k])):
                    good = False
            if good and scr:
                good = _homography_sample_ok(&a[s, 0, 0], &b[s, 0, 0], idx)
            if good:
                good = _homography_solve(&a[s, 0, 0], &b[s, 0, 0], idx, &m[s, 0, 0])
            okv[s] = good
    return M, ok


def screen_4pt_batch(xs, xd):
    """The loop's sample screen on B samples ``(B, 4, 2)``: ``(B,)`` bool (a collinear or repeated
    triple, or one whose orientation flips between the images, fails)."""
    xs = _array(xs, "xs", (-1, 4, 2))
    xd = _array(xd, "xd", (xs.shape[0], 4, 2))
    cdef int64_t B = xs.shape[0], s
    ok = np.zeros(B, np.bool_)
    if B == 0:
        return ok
    cdef const double[:, :, ::1] a = xs
    cdef const double[:, :, ::1] b = xd
    cdef unsigned char[::1] okv = ok.view(np.uint8)
    cdef int64_t idx[4]
    idx[0], idx[1], idx[2], idx[3] = 0, 1, 2, 3
    with nogil:
        for s in range(B):
            okv[s] = _homography_sample_ok(&a[s, 0, 0], &b[s, 0, 0], idx)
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
        good = _homography_fit(&a[0, 0], &b[0, 0], &wv[0], n, &m[0, 0])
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
        cost = _refine_lm(&a[0, 0], &b[0, 0], &wv[0], n, &m[0, 0], it, 1e-10)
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
        _hartley_into(&a[0, 0], n, &xs_v[0, 0], &Ta_v[0, 0])
        _hartley_into(&b[0, 0], n, &xd_v[0, 0], &Tb_v[0, 0])
    return Ta, xs, Tb, xd


def transfer_errors(H, src, dst):
    """One-way transfer error of every correspondence (inf at the horizon), px of b: ``(N,)``."""
    H = _array(H, "H", (3, 3))
    src, dst = _pair(src, dst)
    cdef int64_t n = src.shape[0], i
    cdef double r2
    out = np.empty(n)
    if n == 0:
        return out
    cdef const double[:, ::1] h = H
    cdef const double[:, ::1] a = src
    cdef const double[:, ::1] b = dst
    cdef double[::1] o = out
    with nogil:
        for i in range(n):
            r2 = _residual2(&h[0, 0], a[i, 0], a[i, 1], b[i, 0], b[i, 1])
            o[i] = sqrt(r2) if isfinite(r2) else INFINITY
    return out


def spaced_subset(points, min_dist, max_n):
    """Indices of the points kept by greedy spacing: in the given order (strongest first), a point
    is kept when no point kept before lies closer than ``min_dist``; at most ``max_n`` of them.

    The rule of OpenCV's ``goodFeaturesToTrack`` (its ``minDistance``), on a grid of cells
    ``min_dist`` wide (enlarged when the points' bounding box would need over ~4 million cells),
    each holding a linked list of the points kept in it, so that a point is compared with the
    points of its 3x3 cells only.
    """
    points = _array(points, "points", (-1, 2))
    cdef double d = _number(min_dist, "min_dist", 0.0, 1e300)
    cdef int64_t cap = _integer(max_n, "max_n", 0, MAX_POINTS)
    cdef int64_t n = points.shape[0], i
    if n == 0 or cap == 0:
        return np.zeros(0, np.int64)
    cdef const double[:, ::1] p = points
    cdef double x0 = p[0, 0], y0 = p[0, 1], x1 = x0, y1 = y0
    for i in range(n):
        x0 = min(x0, p[i, 0])
        x1 = max(x1, p[i, 0])
        y0 = min(y0, p[i, 1])
        y1 = max(y1, p[i, 1])
    cdef double cell = max(d, 1e-9)
    while ((x1 - x0) / cell + 1.0) * ((y1 - y0) / cell + 1.0) > 4.0e6:
        cell *= 2.0
    cdef int64_t reach = <int64_t>ceil(d / cell)  # cells to search each side (1 unless min_dist > cell)
    cdef int64_t gw = <int64_t>((x1 - x0) / cell) + 1
    cdef int64_t gh = <int64_t>((y1 - y0) / cell) + 1
    head = np.empty(gw * gh, np.int64)
    nxt = np.empty(n, np.int64)
    keep = np.empty(min(n, cap), np.int64)
    cdef int64_t[::1] head_v = head, nxt_v = nxt, keep_v = keep
    cdef int64_t k
    with nogil:
        k = _spaced(&p[0, 0], n, d, cap, x0, y0, cell, reach, gw, gh, &head_v[0], &nxt_v[0], &keep_v[0])
    return keep[:k]



# ============================================================================= the build
cdef extern from *:
    """
    #ifndef HOMOG_SOURCE_DIGEST
    #define HOMOG_SOURCE_DIGEST ""
    #endif
    #if defined(__AVX512F__)
    #define HOMOG_ISA "AVX-512 (built for the building machine: HOMOG_NATIVE=1)"
    #elif defined(__AVX2__)
    #define HOMOG_ISA "AVX2 (built for the building machine: HOMOG_NATIVE=1)"
    #elif defined(__AVX__)
    #define HOMOG_ISA "AVX (built for the building machine: HOMOG_NATIVE=1)"
    #elif defined(__x86_64__)
    #define HOMOG_ISA "x86-64 baseline (portable)"
    #elif defined(__aarch64__)
    #define HOMOG_ISA "AArch64 baseline (portable)"
    #else
    #define HOMOG_ISA "the compiler's default target"
    #endif
    #if defined(__clang__)
    #define HOMOG_CC "clang " __clang_version__
    #elif defined(__GNUC__)
    #define HOMOG_CC "gcc " __VERSION__
    #elif defined(_MSC_VER)
    #define HOMOG_CC "msvc"
    #else
    #define HOMOG_CC "unknown compiler"
    #endif
    """
    const char* HOMOG_SOURCE_DIGEST
    const char* HOMOG_ISA
    const char* HOMOG_CC
    const char* __PYX_ABI_VERSION

#: What this build is: its Cython and compiler, the instructions it may use, and the SHA-256 of the
#: ``_kernels.pyx`` it was built from (``homog --version`` prints it).
BUILD = {"cython": __PYX_ABI_VERSION.decode().replace("_", "."), "compiler": HOMOG_CC.decode(),
         "instructions": HOMOG_ISA.decode(), "source_sha256": HOMOG_SOURCE_DIGEST.decode()}


def _refuse_if_stale():
    """In a source checkout (``_kernels.pyx`` beside this module), refuse to load a build made
    from another version of it: an edited checkout must never run stale machine code (``pip
    install -e .`` rebuilds). An installed wheel has no source beside it and is its own truth."""
    import hashlib
    import os

    src = os.path.join(os.path.dirname(__file__), "_kernels.pyx")
    if BUILD["source_sha256"] and os.path.exists(src):
        with open(src, "rb") as fh:
            current = hashlib.sha256(fh.read()).hexdigest()
        if current != BUILD["source_sha256"]:
            raise ImportError("homog_cli._kernels was built from another version of _kernels.pyx; rebuild it "
                              "with: pip install -e .")


_refuse_if_stale()
