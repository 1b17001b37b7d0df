"""Compiled hot loops of the robust estimator (numba, cached on disk).

Everything here works in Hartley-normalised coordinates and knows nothing of files, images or
the command line. :mod:`homog_cli.robust` validates the input, normalises it, calls
:func:`ransac_loop` once, and polishes the result.

The loop is generic over the model through ``kind`` (the homography is kind 0, the affine map
kind 1): each model brings five functions (see "the models" below), and only their dispatchers
name the models.
Callers reach these functions through :func:`homog_cli._native.kernels`: ``pip install`` compiles
the entry points ahead of time (:data:`homog_cli._native.SIGNATURES`), so a process need not import
numba; without that build, numba compiles one specialisation of each and caches it on disk
(``cache=True``), so a second process loads machine code instead of compiling again.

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
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._native import MODEL_AFFINE, MODEL_HOMOGRAPHY, SCORE_MAGSAC, SCORE_MSAC  # noqa: F401 - shared with callers

# MAGSAC++ for 2-D residuals (2 degrees of freedom, as OpenCV uses for homographies):
# sigma_max = tau_max / K with K = sqrt of the 0.99 quantile of chi^2(2).
MAGSAC_K = 3.034854258770293
_SQRT_PI = math.sqrt(math.pi)
_SQRT_PI_2 = _SQRT_PI / 2.0


@njit
def _upper_gamma_05(x):
    """Upper incomplete gamma Gamma(1/2, x) = sqrt(pi) erfc(sqrt(x))."""
    return _SQRT_PI * math.erfc(math.sqrt(x))


@njit
def _magsac_loss(r2, sigma_max, gamma_k):
    """MAGSAC++ loss of a squared residual (2 DoF), up to a constant factor.

    ``sigma_max^2 / 2 * gamma(3/2, x) + r^2 / 4 * (Gamma(1/2, x) - Gamma(1/2, K^2 / 2))`` with
    ``x = r^2 / (2 sigma_max^2)``: increasing up to ``K sigma_max``, and its derivative in ``r^2``,
    ``(Gamma(1/2, x) - Gamma(1/2, K^2 / 2)) / 4``, is the sigma-consensus++ weight.
    """
    x = r2 / (2.0 * sigma_max * sigma_max)
    sx = math.sqrt(x)
    lower_15 = _SQRT_PI_2 * math.erf(sx) - sx * math.exp(-x)
    return sigma_max * sigma_max / 2.0 * lower_15 + r2 / 4.0 * (_SQRT_PI * math.erfc(sx) - gamma_k)


@njit
def point_gain(r2, thr2, kind, sigma_max, gamma_k, loss_max):
    """Score one point adds: 0 beyond the score radius (``thr2``), up to 1 for a perfect fit."""
    if r2 >= thr2:
        return 0.0
    if kind == SCORE_MSAC:
        return 1.0 - r2 / thr2
    return 1.0 - _magsac_loss(r2, sigma_max, gamma_k) / loss_max


@njit
def point_weight(r2, thr2, kind, sigma_max, gamma_k):
    """IRLS weight of one point (MSAC: Tukey's biweight; MAGSAC++: sigma-consensus++), 0 past ``thr2``."""
    if r2 >= thr2:
        return 0.0
    if kind == SCORE_MSAC:
        t = 1.0 - r2 / thr2
        return t * t
    return _upper_gamma_05(r2 / (2.0 * sigma_max * sigma_max)) - gamma_k


# ----------------------------------------------------------------------------- models
# ----------------------------------------------------------------------------- the models
# A model is five functions: its sample size, its sample screen, its minimal solver, its residual
# and its weighted fit. The dispatchers below (sample_size, sample_ok, solve_minimal, residual2,
# weighted_fit) are the only places that name the models: the loop, the scores and the local
# optimisation are generic, so adding a model adds its five functions and one line to each
# dispatcher. All of them are inlined (inline="always"): as separate compiled functions, the call
# per point made an estimate 40% slower (1.2 -> 1.7 ms on 500 points); inlined, it is as before.
# (Numba's first-class functions would remove the dispatchers, but do not mix with its on-disk
# cache, which saves every process 20-60 s of compilation.)
@njit(inline="always")
def sample_size(kind):
    if kind == MODEL_AFFINE:
        return 3
    return 4


@njit(inline="always")
def residual2(kind, M, x, y, u, v):
    """Squared one-way transfer error of (x, y) -> (u, v) under the model ``M`` (3x3).

    Both models are 3x3 maps, so they share one residual (an affine ``M`` has ``w = 1``)."""
    return _transfer_residual2(M, x, y, u, v)


@njit(inline="always")
def sample_ok(kind, xs, xd, idx):
    """Screen a minimal sample: no collinear/repeated triple, the same orientation in both images."""
    if kind == MODEL_AFFINE:
        return _affine_sample_ok(xs, xd, idx)
    return _homography_sample_ok(xs, xd, idx)


@njit(inline="always")
def solve_minimal(kind, xs, xd, idx, M, A, b):
    """Minimal solver into ``M`` (3x3); False if the sample is singular."""
    if kind == MODEL_AFFINE:
        return _affine_solve(xs, xd, idx, M, A, b)
    return _homography_solve(xs, xd, idx, M, A, b)


@njit(inline="always")
def weighted_fit(kind, xs, xd, w, M):
    """Weighted least squares on all points with w > 0, into ``M``; False if degenerate."""
    if kind == MODEL_AFFINE:
        return _affine_fit(xs, xd, w, M)
    return _homography_fit(xs, xd, w, M)


@njit(inline="always")
def _transfer_residual2(M, x, y, u, v):
    w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
    if not (abs(w) > 1e-300):
        return np.inf
    px = (M[0, 0] * x + M[0, 1] * y + M[0, 2]) / w
    py = (M[1, 0] * x + M[1, 1] * y + M[1, 2]) / w
    dx = px - u
    dy = py - v
    return dx * dx + dy * dy


@njit
def _collinear(ax, ay, bx, by, cx, cy):
    e1x = bx - ax
    e1y = by - ay
    e2x = cx - ax
    e2y = cy - ay
    cross = e1x * e2y - e1y * e2x
    scale = math.sqrt((e1x * e1x + e1y * e1y) * (e2x * e2x + e2y * e2y))
    return abs(cross) <= 1e-6 * scale, cross


@njit(inline="always")
def _affine_sample_ok(xs, xd, idx):
    c1, s1 = _collinear(xs[idx[0], 0], xs[idx[0], 1], xs[idx[1], 0], xs[idx[1], 1], xs[idx[2], 0], xs[idx[2], 1])
    c2, s2 = _collinear(xd[idx[0], 0], xd[idx[0], 1], xd[idx[1], 0], xd[idx[1], 1], xd[idx[2], 0], xd[idx[2], 1])
    return not c1 and not c2 and (s1 > 0) == (s2 > 0)


@njit(inline="always")
def _homography_sample_ok(xs, xd, idx):
    for t in range(4):
        # triples (0,1,2), (0,1,3), (0,2,3), (1,2,3)
        a = 0 if t < 3 else 1
        b = 1 if t < 2 else 2
        c = 2 if t == 0 else 3
        ia, ib, ic = idx[a], idx[b], idx[c]
        c1, s1 = _collinear(xs[ia, 0], xs[ia, 1], xs[ib, 0], xs[ib, 1], xs[ic, 0], xs[ic, 1])
        if c1:
            return False
        c2, s2 = _collinear(xd[ia, 0], xd[ia, 1], xd[ib, 0], xd[ib, 1], xd[ic, 0], xd[ic, 1])
        if c2 or (s1 > 0) != (s2 > 0):
            return False
    return True


@njit
def _solve_linear(A, b, n):
    """Gaussian elimination with partial pivoting on an n x n system (in place). False if singular."""
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale = max(scale, abs(A[i, j]))
    for col in range(n):
        piv = col
        best = abs(A[col, col])
        for r in range(col + 1, n):
            if abs(A[r, col]) > best:
                best = abs(A[r, col])
                piv = r
        if best <= 1e-12 * scale:
            return False
        if piv != col:
            for j in range(n):
                tmp = A[col, j]
                A[col, j] = A[piv, j]
                A[piv, j] = tmp
            tmp = b[col]
            b[col] = b[piv]
            b[piv] = tmp
        inv = 1.0 / A[col, col]
        for r in range(col + 1, n):
            f = A[r, col] * inv
            if f != 0.0:
                for j in range(col, n):
                    A[r, j] -= f * A[col, j]
                b[r] -= f * b[col]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= A[i, j] * b[j]
        b[i] = s / A[i, i]
    return True


@njit(inline="always")
def _clear_system(A, b, n):
    """Zero the leading n x n block of ``A`` and n entries of ``b`` (buffers reused per sample)."""
    for i in range(n):
        b[i] = 0.0
        for j in range(n):
            A[i, j] = 0.0


@njit(inline="always")
def _affine_solve(xs, xd, idx, M, A, b):
    """The 6x6 system of three correspondences."""
    _clear_system(A, b, 6)
    for k in range(3):
        x, y = xs[idx[k], 0], xs[idx[k], 1]
        A[2 * k, 0] = x
        A[2 * k, 1] = y
        A[2 * k, 2] = 1.0
        A[2 * k + 1, 3] = x
        A[2 * k + 1, 4] = y
        A[2 * k + 1, 5] = 1.0
        b[2 * k] = xd[idx[k], 0]
        b[2 * k + 1] = xd[idx[k], 1]
    if not _solve_linear(A, b, 6):
        return False
    M[0, 0], M[0, 1], M[0, 2] = b[0], b[1], b[2]
    M[1, 0], M[1, 1], M[1, 2] = b[3], b[4], b[5]
    M[2, 0], M[2, 1], M[2, 2] = 0.0, 0.0, 1.0
    return True


@njit(inline="always")
def _homography_solve(xs, xd, idx, M, A, b):
    """The homography of four correspondences, through the projective bases they define.

    With ``P = [p1 p2 p3]`` (homogeneous source points as columns), ``c = adj(P) p4`` and the same
    ``Q``, ``d`` for the destination points, ``H ~ Q diag(d_i / c_i) adj(P)`` maps each ``p_k`` to
    ``q_k`` (Hartley & Zisserman, Sec. 2.3 and Exercise 2.4): about 120 multiplications, no
    pivoting, against an 8x8 elimination; and no ``h33 = 1`` assumption, so a homography with
    ``h33 = 0`` is solved too. Scaled so that its largest entry is 1. ``A`` and ``b`` are unused
    (kept for the affine solver's signature). False when a triple is collinear (some ``c_i`` or
    ``d_i`` is 0) or the result is not finite.
    """
    i0, i1, i2, i3 = idx[0], idx[1], idx[2], idx[3]
    # adj(P) rows are cross products of P's columns: adj(P)[r] = p_(r+1) x p_(r+2).
    x0, y0 = xs[i0, 0], xs[i0, 1]
    x1, y1 = xs[i1, 0], xs[i1, 1]
    x2, y2 = xs[i2, 0], xs[i2, 1]
    x3, y3 = xs[i3, 0], xs[i3, 1]
    # columns p0, p1, p2 = (x, y, 1); rows of adj(P): p1 x p2, p2 x p0, p0 x p1
    a00, a01, a02 = y1 - y2, x2 - x1, x1 * y2 - x2 * y1
    a10, a11, a12 = y2 - y0, x0 - x2, x2 * y0 - x0 * y2
    a20, a21, a22 = y0 - y1, x1 - x0, x0 * y1 - x1 * y0
    c0 = a00 * x3 + a01 * y3 + a02
    c1 = a10 * x3 + a11 * y3 + a12
    c2 = a20 * x3 + a21 * y3 + a22
    u0, v0 = xd[i0, 0], xd[i0, 1]
    u1, v1 = xd[i1, 0], xd[i1, 1]
    u2, v2 = xd[i2, 0], xd[i2, 1]
    u3, v3 = xd[i3, 0], xd[i3, 1]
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
    h = np.empty(9)
    for c in range(3):
        r0 = s0 * (a00 if c == 0 else (a01 if c == 1 else a02))
        r1 = s1 * (a10 if c == 0 else (a11 if c == 1 else a12))
        r2 = s2 * (a20 if c == 0 else (a21 if c == 1 else a22))
        h[c] = u0 * r0 + u1 * r1 + u2 * r2
        h[3 + c] = v0 * r0 + v1 * r1 + v2 * r2
        h[6 + c] = r0 + r1 + r2
    big = 0.0
    for k in range(9):
        if not np.isfinite(h[k]):
            return False
        big = max(big, abs(h[k]))
    if not big > 0.0:
        return False
    # h33 = 1 when it is not tiny (the project's convention), else the largest entry = 1.
    scale = h[8] if abs(h[8]) > 1e-8 * big else big
    for k in range(9):
        M[k // 3, k % 3] = h[k] / scale
    return True


@njit
def _weighted_count(w):
    cnt = 0
    for i in range(w.shape[0]):
        if w[i] > 0:
            cnt += 1
    return cnt


@njit(inline="always")
def _affine_fit(xs, xd, w, M):
    """Weighted linear least squares."""
    n = xs.shape[0]
    cnt = _weighted_count(w)
    if cnt < 3:
        return False
    N = np.zeros((3, 3))
    rx = np.zeros(3)
    ry = np.zeros(3)
    for i in range(n):
        if w[i] <= 0:
            continue
        a = (xs[i, 0], xs[i, 1], 1.0)
        for p in range(3):
            rx[p] += w[i] * a[p] * xd[i, 0]
            ry[p] += w[i] * a[p] * xd[i, 1]
            for q in range(3):
                N[p, q] += w[i] * a[p] * a[q]
    N2 = N.copy()
    if not _solve_linear(N, rx, 3) or not _solve_linear(N2, ry, 3):
        return False
    M[0, 0], M[0, 1], M[0, 2] = rx[0], rx[1], rx[2]
    M[1, 0], M[1, 1], M[1, 2] = ry[0], ry[1], ry[2]
    M[2, 0], M[2, 1], M[2, 2] = 0.0, 0.0, 1.0
    return True


@njit(inline="always")
def _homography_fit(xs, xd, w, M):
    """Weighted DLT: the smallest eigenvector of the 9x9 normal matrix (points already normalised)."""
    n = xs.shape[0]
    if _weighted_count(w) < 4:
        return False
    N = np.zeros((9, 9))
    r1 = np.zeros(9)
    r2 = np.zeros(9)
    for i in range(n):
        wi = w[i]
        if wi <= 0:
            continue
        x, y = xs[i, 0], xs[i, 1]
        u, v = xd[i, 0], xd[i, 1]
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
                N[p, q] += a1 * r1[q] + a2 * r2[q]
    for p in range(9):
        for q in range(p):
            N[p, q] = N[q, p]
    _, second, hi = _smallest_eigenvector(N, r1)  # r1 (free now) takes the eigenvector
    if not (second > 1e-12 * max(hi, 1e-300)):
        return False
    for i in range(9):
        M[i // 3, i % 3] = r1[i]
    return True


@njit
def _smallest_eigenvector(N, v):
    """Eigen-decomposition of the symmetric 9x9 ``N`` (destroyed) by cyclic Jacobi rotations.

    Writes the unit eigenvector of the smallest eigenvalue into ``v`` and returns the smallest,
    second-smallest and largest eigenvalues. Jacobi's method (Golub & Van Loan, "Matrix
    Computations", 4th ed., section 8.5) instead of LAPACK's ``syevd``: a compiled call into
    LAPACK makes numba import SciPy's LAPACK bindings in every process (0.2 s), and for a 9x9
    positive semi-definite matrix Jacobi is as accurate, small eigenvalues included (Demmel &
    Veselic 1992), at 10-20 microseconds.
    """
    n = 9
    V = np.zeros((n, n))
    for i in range(n):
        V[i, i] = 1.0
    for sweep in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = N[p, q]
                app = N[p, p]
                aqq = N[q, q]
                # Rotate only while the entry matters against the two diagonal ones (the
                # relative criterion keeps small eigenvalues accurate).
                if abs(apq) <= 1e-18 * math.sqrt(abs(app * aqq)) or apq == 0.0:
                    continue
                rotated = True
                tau = (aqq - app) / (2.0 * apq)
                if tau >= 0.0:
                    t = 1.0 / (tau + math.sqrt(1.0 + tau * tau))
                else:
                    t = -1.0 / (-tau + math.sqrt(1.0 + tau * tau))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = t * c
                for k in range(n):
                    akp = N[k, p]
                    akq = N[k, q]
                    N[k, p] = c * akp - s * akq
                    N[k, q] = s * akp + c * akq
                for k in range(n):
                    apk = N[p, k]
                    aqk = N[q, k]
                    N[p, k] = c * apk - s * aqk
                    N[q, k] = s * apk + c * aqk
                N[p, q] = 0.0
                N[q, p] = 0.0
                for k in range(n):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
        if not rotated:
            break
    lo = 0
    hi = 0
    for i in range(1, n):
        if N[i, i] < N[lo, lo]:
            lo = i
        if N[i, i] > N[hi, hi]:
            hi = i
    second = np.inf
    for i in range(n):
        if i != lo and N[i, i] < second:
            second = N[i, i]
    for i in range(n):
        v[i] = V[i, lo]
    return N[lo, lo], second, N[hi, hi]


# ----------------------------------------------------------------------------- scoring
@njit
def score_model(kind, M, xs, xd, order, thr2, score2, score_kind, sigma_max, gamma_k, loss_max, best_score,
                sprt_A, eps, delta):
    """Score ``M`` over the points in ``order``; stop early when it cannot win.

    ``thr2`` is the squared inlier threshold (inlier count, SPRT), ``score2`` the squared radius
    of the score. Returns (score, inliers, tested, rejected). Two early exits: the exact bound (even if every
    remaining point scored 1 the model would not beat ``best_score``) and Wald's SPRT (the
    likelihood ratio of 'bad model' against 'good model' exceeds ``sprt_A``; Chum & Matas 2008).
    """
    n = order.shape[0]
    score = 0.0
    inl = 0
    lam = 1.0
    use_sprt = sprt_A > 0.0 and 0.0 < eps < 1.0
    up = delta / eps if use_sprt else 1.0
    down = (1.0 - delta) / (1.0 - eps) if use_sprt else 1.0
    for j in range(n):
        i = order[j]
        r2 = residual2(kind, M, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1])
        if r2 < score2:
            score += point_gain(r2, score2, score_kind, sigma_max, gamma_k, loss_max)
        if r2 < thr2:
            inl += 1
            if use_sprt:
                lam *= up
        elif use_sprt:
            lam *= down
        if use_sprt and lam > sprt_A:
            return score, inl, j + 1, True
        if score + (n - j - 1) < best_score:
            return score, inl, j + 1, True
    return score, inl, n, False


@njit
def _sprt_threshold(eps, delta, t_model, models_per_sample):
    """Wald's decision threshold A (Chum & Matas 2008, eq. 2 and its fixed-point iteration)."""
    C = (1.0 - delta) * math.log((1.0 - delta) / (1.0 - eps)) + delta * math.log(delta / eps)
    K = t_model * C / models_per_sample + 1.0
    A = K
    for _ in range(10):
        A = K + math.log(A)
    return A


@njit(cache=True, nogil=True)
def adaptive_iterations(inlier_ratio, sample_size, confidence, good_sample_reject, max_iters):
    """Iterations for ``confidence`` that one all-inlier sample was drawn (Hartley & Zisserman, eq. 4.18).

    ``good_sample_reject`` is the chance that SPRT throws away a good model; it lowers the rate
    of useful samples so the bound stays honest.
    """
    p_good = inlier_ratio**sample_size * (1.0 - good_sample_reject)
    if p_good <= 0.0:
        return max_iters
    if p_good >= 1.0:
        return 1
    k = math.log(1.0 - confidence) / math.log(1.0 - p_good)
    if k >= max_iters:
        return max_iters
    return max(1, int(math.ceil(k)))


# ----------------------------------------------------------------------------- local optimisation
@njit
def local_optimise(kind, xs, xd, order, M, score, thr2, score2, score_kind, sigma_max, gamma_k, loss_max,
                   lo_iters, out):
    """Iterated weighted least squares with a shrinking threshold (LO+, Lebeda et al. 2012).

    Starts from ``M`` (score ``score``); each round fits on the points within ``m`` score radii
    (``m`` from 2 down to 1) with the score's IRLS weights and keeps the fit if it scores better.
    The best model goes to ``out``; returns its score.
    """
    n = xs.shape[0]
    w = np.zeros(n)
    cur = M.copy()
    best = M.copy()
    best_score = score
    cand = np.zeros((3, 3))
    for it in range(lo_iters):
        # The radius shrinks from twice the score radius to once: a model from a sample with one
        # outlier is right near its three good points, and the wide first rounds let it grow.
        m = 2.0 - (it / max(1, lo_iters - 1))
        t2 = score2 * m * m
        smax = sigma_max * m
        for i in range(n):
            r2 = residual2(kind, cur, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1])
            w[i] = point_weight(r2, t2, score_kind, smax, gamma_k)
        if not weighted_fit(kind, xs, xd, w, cand):
            break
        s, _, _, _ = score_model(kind, cand, xs, xd, order, thr2, score2, score_kind, sigma_max, gamma_k,
                                 loss_max, -1.0, -1.0, 0.5, 0.5)
        cur[:, :] = cand
        if s > best_score:
            best_score = s
            best[:, :] = cand
    out[:, :] = best
    return best_score


# ----------------------------------------------------------------------------- the loop
#: Support below which the loop keeps a rival model (see :func:`ransac_loop`), and the fraction of
#: the best score from which a distinct model counts as one.
RIVAL_MAX_INLIERS = 50
RIVAL_FRACTION = 0.7


@njit
def _distinct(kind, A, B, xs, xd, thr2):
    """Whether most inliers of ``A`` are not inliers of ``B`` (a different structure, not a
    perturbed copy of the same one)."""
    own = 0
    shared = 0
    for i in range(xs.shape[0]):
        if residual2(kind, A, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1]) < thr2:
            own += 1
            if residual2(kind, B, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1]) < thr2:
                shared += 1
    return own > 0 and shared <= own // 2


@njit(cache=True, nogil=True)
def ransac_loop(kind, xs, xd, thr, score_thr, score_kind, confidence, max_iters, min_iters, prosac, seed,
                lo_iters, use_sprt):
    """The RANSAC loop. Returns (M, score, inliers, iterations, n_lo, n_degenerate, n_rejected).

    ``thr`` is the inlier threshold (counts, stopping rule, SPRT), ``score_thr`` the radius up to
    which residuals score (MAGSAC++: ``K sigma_max``), both in normalised units.

    ``prosac`` non-zero means the points are already sorted best-first and PROSAC's progressive
    sampling is used (Chum & Matas 2005), else uniform sampling. ``M`` is all zeros when no
    valid model was found.
    """
    n = xs.shape[0]
    m = sample_size(kind)
    np.random.seed(seed)
    thr2 = thr * thr
    score2 = score_thr * score_thr
    sigma_max = score_thr / MAGSAC_K
    gamma_k = _upper_gamma_05(MAGSAC_K * MAGSAC_K / 2.0)
    loss_max = _magsac_loss(score2, sigma_max, gamma_k)
    # SPRT checks points in a random order so that early ones are not special.
    order = np.random.permutation(n)
    # Samples come from an inline xorshift64* generator (Marsaglia 2003; Vigna 2016) mapped to
    # [0, pool) by a multiply-shift (Lemire 2019): 2 ns a number against numba's randint's 8, and
    # at 90% outliers a call draws about 110 000 samples (nine in ten fail the screen).
    rs = (np.uint64(seed) + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
    if rs == np.uint64(0):
        rs = np.uint64(1)
    best = np.zeros((3, 3))
    M = np.zeros((3, 3))
    lo_out = np.zeros((3, 3))
    A = np.zeros((8, 8))
    b = np.zeros(8)
    idx = np.zeros(m, np.int64)
    best_score = -1.0
    best_inl = 0
    # The best model distinct from the best (most of its inliers not the best's), kept while the
    # best's support is thin (fewer than RIVAL_MAX_INLIERS inliers), where a second structure
    # can be as well supported: the caller reports such ties instead of hiding them.
    rival = np.zeros((3, 3))
    rival_score = -1.0
    n_lo = 0
    n_degen = 0
    n_rej = 0
    # SPRT state: eps = inlier ratio of a good model, delta = of a bad one (learnt from rejects).
    # It starts from a lower bound of 2% inliers for a good model and 0.8% for a bad one
    # (OpenCV's USAC starts there too), and learns both as the run goes.
    eps = 0.02
    delta = 0.008
    t_model = 100.0  # cost of a hypothesis in units of one point check (the bases solver and the
    # inline sampler made a hypothesis cheap: about 80 point checks with its screened draws; 200 before,
    # which left the 90%-outlier cells 5% slower with the same successes)
    sprt_A = _sprt_threshold(eps, delta, t_model, 1.0) if use_sprt else -1.0
    good_reject = 1.0 / sprt_A if use_sprt else 0.0
    delta_sum = 0.0
    delta_cnt = 0
    k_limit = 100 * max_iters
    # PROSAC schedule
    T_N = 200000.0
    n_sub = m
    T_n = T_N
    for i in range(m):
        T_n *= (m - i) / (n - i)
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
                T_np = T_np + int(math.ceil(T_next - T_n))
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
            rs ^= rs >> np.uint64(12)
            rs ^= rs << np.uint64(25)
            rs ^= rs >> np.uint64(27)
            c = int((((rs * np.uint64(0x2545F4914F6CDD1D)) >> np.uint64(32)) * np.uint64(pool)) >> np.uint64(32))
            dup = False
            for q in range(j):
                if idx[q] == c:
                    dup = True
                    break
            if not dup:
                idx[j] = c
                j += 1
                if j == 3 and m == 4 and not _affine_sample_ok(xs, xd, idx):
                    # The screen of the triple (0, 1, 2): most samples at high outlier ratios
                    # fail there, and need no fourth point.
                    early_out = True
                    break
        if early_out or not sample_ok(kind, xs, xd, idx):
            n_degen += 1
            continue
        if not solve_minimal(kind, xs, xd, idx, M, A, b):
            n_degen += 1
            continue
        it += 1
        thin = best_inl < RIVAL_MAX_INLIERS
        # With thin support, models that could reach RIVAL_FRACTION of the best are scored in full
        # (the exact bound would cut them), so that a rival is seen whichever comes first.
        bound = max(rival_score, RIVAL_FRACTION * best_score) if thin and best_score > 0 else best_score
        s, inl, tested, rejected = score_model(kind, M, xs, xd, order, thr2, score2, score_kind, sigma_max,
                                               gamma_k, loss_max, bound, sprt_A, eps, delta)
        if rejected:
            n_rej += 1
            if use_sprt and tested > 0:
                delta_sum += inl / tested
                delta_cnt += 1
                if delta_cnt % 50 == 0 and sprt_A > 0:
                    new_delta = min(0.5, max(1e-4, delta_sum / delta_cnt))
                    if abs(new_delta - delta) / delta > 0.1:
                        delta = new_delta
                        if eps > 1.5 * delta:
                            sprt_A = _sprt_threshold(eps, delta, t_model, 1.0)
                        else:
                            sprt_A = -1.0
                        good_reject = max(good_reject, 1.0 / sprt_A)
            continue
        if s <= best_score:
            # Scored in full only under thin support (above): a rival if distinct from the best.
            # (Otherwise only a model that beats the best gets here.)
            if thin and s > rival_score and s >= RIVAL_FRACTION * best_score and _distinct(kind, M, best, xs, xd,
                                                                                                  thr2):
                rival[:, :] = M
                rival_score = s
            continue
        if thin and best_score > 0 and best_score > rival_score and _distinct(kind, best, M, xs, xd, thr2):
            rival[:, :] = best  # the old best, beaten by a different model
            rival_score = best_score
        cand_score = s
        if lo_iters > 0 and inl > m:
            cand_score = local_optimise(kind, xs, xd, order, M, s, thr2, score2, score_kind, sigma_max,
                                        gamma_k, loss_max, lo_iters, lo_out)
            n_lo += 1
            if cand_score > s:
                M[:, :] = lo_out
        best[:, :] = M
        best_score = cand_score
        best_inl = 0
        for i in range(n):
            if residual2(kind, best, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1]) < thr2:
                best_inl += 1
        ratio = best_inl / n
        if use_sprt:
            eps = min(max(ratio, 0.02), 0.999)
            if eps > 1.5 * delta:
                sprt_A = _sprt_threshold(eps, delta, t_model, 1.0)
                good_reject = max(good_reject, 1.0 / sprt_A)
        k_limit = adaptive_iterations(ratio, m, confidence, good_reject if use_sprt else 0.0, max_draws)
    if rival_score > 0 and not _distinct(kind, rival, best, xs, xd, thr2):
        rival_score = -1.0  # LO moved the best onto it
    return best, best_score, best_inl, it, n_lo, n_degen, n_rej, rival, rival_score


# ----------------------------------------------------------------------------- final refinement
@njit
def _fixed_entry(M):
    """``M`` as a 9-vector scaled so that its largest-magnitude entry is 1, and that entry's index.

    Holding that entry fixed leaves a minimal 8-parameter update valid for any homography,
    ``h33 = 0`` included.
    """
    h = M.ravel().copy()
    fix = 0
    for j in range(9):
        if abs(h[j]) > abs(h[fix]):
            fix = j
    h /= h[fix]
    return h, fix


@njit
def _point_jacobian(h, fix, x, y, ju, jv):
    """Map (x, y) by ``h``; fill ``ju``, ``jv`` (8,) with the derivatives of (u, v) w.r.t. the free
    entries. Returns (u, v, ok); ok is False at the horizon."""
    den = h[6] * x + h[7] * y + h[8]
    if not (abs(den) > 1e-300):
        return 0.0, 0.0, False
    inv = 1.0 / den
    u = (h[0] * x + h[1] * y + h[2]) * inv
    v = (h[3] * x + h[4] * y + h[5]) * inv
    # d u / d h = [x, y, 1, 0, 0, 0, -u x, -u y, -u] / den; d v / d h likewise on entries 3..8.
    k = 0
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
    return u, v, True


#: Which of the six sums of ``p p^T`` (xx xy x yy y 1, see :func:`_lm_accumulate`) is entry (r, c).
_PP_ENTRY = ((0, 1, 2), (1, 3, 4), (2, 4, 5))


@njit
def _lm_accumulate(xs, xd, w, h, fix, JtJ, Jtr):
    """Weighted cost and normal equations of the one-way transfer error, H entry ``fix`` held.

    With ``p = (x, y, 1)``, ``d`` the denominator and ``(u, v)`` the mapped point, the Jacobian
    rows are ``[p, 0, -u p] / d`` and ``[0, p, -v p] / d``, so ``J^T W J`` is made of five 3x3
    blocks, ``a p p^T`` times ``1``, ``-u``, ``-v`` and ``u^2 + v^2`` (``a = w / d^2``; the two
    diagonal blocks are equal, the off-diagonal one between u and v is zero): 24 sums a point
    instead of the 72 of the 8x8 upper triangle, 2-3x faster, which is most of the final fit and
    of the covariance.
    """
    S = np.zeros((4, 6))  # sums of a p p^T times 1, u, v, u^2 + v^2 (entries xx xy x yy y 1)
    g = np.zeros(9)
    cost = 0.0
    for i in range(xs.shape[0]):
        wi = w[i]
        if wi <= 0.0:
            continue
        x = xs[i, 0]
        y = xs[i, 1]
        den = h[6] * x + h[7] * y + h[8]
        if not (abs(den) > 1e-300):
            return np.inf
        inv = 1.0 / den
        u = (h[0] * x + h[1] * y + h[2]) * inv
        v = (h[3] * x + h[4] * y + h[5]) * inv
        ru = u - xd[i, 0]
        rv = v - xd[i, 1]
        cost += wi * (ru * ru + rv * rv)
        a = wi * inv * inv
        pxx = a * x * x
        pxy = a * x * y
        px = a * x
        pyy = a * y * y
        py = a * y
        uv2 = u * u + v * v
        for k, f in ((0, 1.0), (1, u), (2, v), (3, uv2)):
            S[k, 0] += f * pxx
            S[k, 1] += f * pxy
            S[k, 2] += f * px
            S[k, 3] += f * pyy
            S[k, 4] += f * py
            S[k, 5] += f * a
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
    F = np.zeros((9, 9))
    for r in range(3):
        for c2 in range(3):
            e = _PP_ENTRY[r][c2]
            F[r, c2] = S[0, e]
            F[3 + r, 3 + c2] = S[0, e]
            F[r, 6 + c2] = -S[1, e]
            F[6 + r, c2] = -S[1, e]
            F[3 + r, 6 + c2] = -S[2, e]
            F[6 + r, 3 + c2] = -S[2, e]
            F[6 + r, 6 + c2] = S[3, e]
    kp = 0
    for p in range(9):
        if p == fix:
            continue
        Jtr[kp] = g[p]
        kq = 0
        for q in range(9):
            if q == fix:
                continue
            JtJ[kp, kq] = F[p, q]
            kq += 1
        kp += 1
    return cost


@njit
def refine_lm(xs, xd, w, M, iters, tol=1e-10):
    """Weighted Levenberg-Marquardt on the one-way transfer error, in place on ``M`` (3x3).

    The entry of largest magnitude is held at its value (8 free parameters), which works for any
    homography, ``h33 = 0`` included. Stops after a step that lowers the cost by less than ``tol``
    of it. Returns the final weighted cost.
    """
    h, fix = _fixed_entry(M)
    JtJ = np.zeros((8, 8))
    Jtr = np.zeros(8)
    A = np.zeros((8, 8))
    b = np.zeros(8)
    cand = np.zeros(9)
    cost = _lm_accumulate(xs, xd, w, h, fix, JtJ, Jtr)
    lam = -1.0
    for _ in range(iters):
        if lam < 0:
            mx = 0.0
            for p in range(8):
                mx = max(mx, JtJ[p, p])
            lam = 1e-4 * max(mx, 1e-300)
        improved = False
        for _try in range(8):
            for p in range(8):
                b[p] = -Jtr[p]
                for q in range(8):
                    A[p, q] = JtJ[p, q]
                A[p, p] += lam * max(JtJ[p, p], 1e-12)
            if not _solve_linear(A, b, 8):
                lam *= 10.0
                continue
            k = 0
            for j in range(9):
                if j == fix:
                    cand[j] = h[j]
                else:
                    cand[j] = h[j] + b[k]
                    k += 1
            JtJ_new = np.zeros((8, 8))
            Jtr_new = np.zeros(8)
            new_cost = _lm_accumulate(xs, xd, w, cand, fix, JtJ_new, Jtr_new)
            if new_cost < cost:
                rel = (cost - new_cost) / max(cost, 1e-300)
                h[:] = cand
                cost = new_cost
                JtJ[:, :] = JtJ_new
                Jtr[:] = Jtr_new
                lam = max(lam * 0.1, 1e-15)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < tol:
            break
    for j in range(9):
        M[j // 3, j % 3] = h[j]
    return cost


@njit(cache=True, nogil=True)
def support(xs, xd, M, thr):
    """Number of points whose one-way transfer error under the homography ``M`` is at most ``thr``."""
    thr2 = thr * thr
    n = 0
    for i in range(xs.shape[0]):
        if residual2(MODEL_HOMOGRAPHY, M, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1]) <= thr2:
            n += 1
    return n


@njit(cache=True, nogil=True)
def polish(xs, xd, M, thr, max_radius, rounds, iters):
    """Final fit: iteratively reweighted LM with a radius set by the estimated noise.

    Each round estimates the residual scale from the points within ``max_radius`` (the median
    transfer error of a 2-D Gaussian residual is 1.1774 sigma), fits on the points within
    ``clip(4 sigma, thr, max_radius)`` (past the 0.999 radius of a 2-D Gaussian: residuals mix the
    noise of both images, mapped by a Jacobian that varies, so their tail is heavier) with full weight and a
    taper beyond it, and stops when the support no longer changes. In normalised units.
    """
    n = xs.shape[0]
    w = np.zeros(n)
    r = np.empty(n)
    prev_cnt = -1
    for _ in range(rounds):
        for i in range(n):
            r[i] = math.sqrt(residual2(MODEL_HOMOGRAPHY, M, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1]))
        near = r[r < max_radius]
        if near.shape[0] < 5:
            break
        sigma = np.median(near) / 1.1774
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
        refine_lm(xs, xd, w, M, iters, 1e-6)
        if cnt == prev_cnt:
            break
        prev_cnt = cnt
    return M


@njit(cache=True, nogil=True)
def corner_covariance(xs, xd, w, M, corners, sigma2_given):
    """First-order covariance (4, 2, 2) of ``corners`` mapped by ``M``, from the points with w > 0.

    ``sigma^2 (J^T J)^-1`` with the entry of largest magnitude held (a minimal parameterisation;
    the result does not depend on which); sigma^2 is ``sigma2_given`` when it is >= 0, else
    estimated from the residuals, ``RSS / (2n - 8)``. All in normalised units. Entries are NaN
    when the normal matrix is singular.
    """
    h, fix = _fixed_entry(M)
    JtJ = np.zeros((8, 8))
    Jtr = np.zeros(8)
    cost = _lm_accumulate(xs, xd, w, h, fix, JtJ, Jtr)
    n = _weighted_count(w)
    out = np.full((corners.shape[0], 2, 2), np.nan)
    if sigma2_given >= 0:
        if n < 4 or not np.isfinite(cost):
            return out
        sigma2 = sigma2_given
    else:
        if n < 5 or not np.isfinite(cost):
            return out
        sigma2 = cost / (2 * n - 8)
    inv = np.zeros((8, 8))
    for c in range(8):
        A = JtJ.copy()
        e = np.zeros(8)
        e[c] = 1.0
        if not _solve_linear(A, e, 8):
            return out
        inv[:, c] = e
    ju = np.zeros(8)
    jv = np.zeros(8)
    for k in range(corners.shape[0]):
        _, _, ok = _point_jacobian(h, fix, corners[k, 0], corners[k, 1], ju, jv)
        if not ok:
            return np.full((corners.shape[0], 2, 2), np.nan)
        # J inv J^T by loops: a compiled ``@`` would load SciPy's BLAS bindings (0.2 s a process).
        uu = 0.0
        uv = 0.0
        vv = 0.0
        for p in range(8):
            for q in range(8):
                uu += ju[p] * inv[p, q] * ju[q]
                uv += ju[p] * inv[p, q] * jv[q]
                vv += jv[p] * inv[p, q] * jv[q]
        out[k, 0, 0] = sigma2 * uu
        out[k, 0, 1] = sigma2 * uv
        out[k, 1, 0] = sigma2 * uv
        out[k, 1, 1] = sigma2 * vv
    return out


# ----------------------------------------------------------------------------- public solver entry points
# Cached entry points behind homog_cli.solvers: the same code the estimator's loop runs.
@njit(cache=True, nogil=True)
def solve_4pt_batch(xs, xd, screen, M, ok):
    """The minimal solver on B samples ``xs[s], xd[s]`` of shape (4, 2): screened (when
    ``screen``) by :func:`sample_ok`, solved by :func:`solve_minimal`, into ``M`` (B, 3, 3) and
    ``ok`` (B,)."""
    A = np.zeros((8, 8))
    b = np.zeros(8)
    idx = np.arange(4)
    for s in range(xs.shape[0]):
        good = True
        for k in range(4):
            for c in range(2):
                if not (np.isfinite(xs[s, k, c]) and np.isfinite(xd[s, k, c])):
                    good = False
        if good and screen:
            good = sample_ok(MODEL_HOMOGRAPHY, xs[s], xd[s], idx)
        if good:
            good = solve_minimal(MODEL_HOMOGRAPHY, xs[s], xd[s], idx, M[s], A, b)
        ok[s] = good


@njit(cache=True, nogil=True)
def dlt_fit(xs, xd, w, M):
    """The weighted DLT of :func:`weighted_fit` (normalised points) into ``M``; False if degenerate."""
    return weighted_fit(MODEL_HOMOGRAPHY, xs, xd, w, M)


@njit(cache=True, nogil=True)
def refine_transfer(xs, xd, w, M, iters):
    """:func:`refine_lm` (one-way transfer error, normalised points) in place on ``M``; the final cost."""
    return refine_lm(xs, xd, w, M, iters)


@njit(cache=True, nogil=True)
def screen_4pt_batch(xs, xd, ok):
    """:func:`sample_ok` on B samples of shape (4, 2) into ``ok`` (B,)."""
    idx = np.arange(4)
    for s in range(xs.shape[0]):
        ok[s] = sample_ok(MODEL_HOMOGRAPHY, xs[s], xd[s], idx)


# ----------------------------------------------------------------------------- per-call set-up
@njit
def _hartley_into(p, out):
    n = p.shape[0]
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += p[i, 0]
        cy += p[i, 1]
    cx /= n
    cy /= n
    d = 0.0
    for i in range(n):
        d += math.sqrt((p[i, 0] - cx) ** 2 + (p[i, 1] - cy) ** 2)
    d /= n
    if not (math.isfinite(d) and d > 1e-12 * max(1.0, abs(cx), abs(cy))):
        return np.zeros((3, 3))
    s = math.sqrt(2.0) / d
    for i in range(n):
        out[i, 0] = (p[i, 0] - cx) * s
        out[i, 1] = (p[i, 1] - cy) * s
    T = np.zeros((3, 3))
    T[0, 0] = s
    T[1, 1] = s
    T[0, 2] = -s * cx
    T[1, 2] = -s * cy
    T[2, 2] = 1.0
    return T


@njit(cache=True, nogil=True)
def normalise_pair(src, dst):
    """Hartley normalisation of both point sets at once (as :func:`homog_cli.geometry.
    hartley_normalization`): ``(Ta, xs, Tb, xd)``; a T of zeros where all points coincide."""
    xs = np.empty_like(src)
    xd = np.empty_like(dst)
    Ta = _hartley_into(src, xs)
    Tb = _hartley_into(dst, xd)
    return Ta, xs, Tb, xd


@njit(cache=True, nogil=True)
def transfer_errors(H, src, dst):
    """One-way transfer error of every correspondence (inf at the horizon), as
    :func:`homog_cli.geometry.transfer_error`."""
    n = src.shape[0]
    out = np.empty(n)
    for i in range(n):
        r2 = _transfer_residual2(H, src[i, 0], src[i, 1], dst[i, 0], dst[i, 1])
        out[i] = math.sqrt(r2) if math.isfinite(r2) else np.inf
    return out


# ----------------------------------------------------------------------------- corner spacing
@njit(cache=True, nogil=True)
def spaced_subset(points, min_dist, max_n):
    """Indices of the points kept by greedy spacing: in the given order (strongest first), a point
    is kept when no point kept before lies closer than ``min_dist``; at most ``max_n`` of them.

    The rule of OpenCV's ``goodFeaturesToTrack`` (its ``minDistance``), on a grid of cells
    ``min_dist`` wide (enlarged when the points' bounding box would need over ~4 million cells),
    each holding a linked list of the points kept in it, so that a point is compared with the
    points of its 3x3 cells only.
    """
    n = points.shape[0]
    keep = np.empty(min(n, max(max_n, 0)), np.int64)
    if n == 0 or max_n <= 0:
        return keep[:0]
    x0 = points[0, 0]
    y0 = points[0, 1]
    x1 = x0
    y1 = y0
    for i in range(n):
        x0 = min(x0, points[i, 0])
        x1 = max(x1, points[i, 0])
        y0 = min(y0, points[i, 1])
        y1 = max(y1, points[i, 1])
    cell = max(min_dist, 1e-9)
    while ((x1 - x0) / cell + 1.0) * ((y1 - y0) / cell + 1.0) > 4.0e6:
        cell *= 2.0
    reach = int(math.ceil(min_dist / cell))  # cells to search each side (1 unless min_dist > cell)
    gw = int((x1 - x0) / cell) + 1
    gh = int((y1 - y0) / cell) + 1
    head = np.full(gw * gh, -1, np.int64)
    nxt = np.full(n, -1, np.int64)
    d2 = min_dist * min_dist
    k = 0
    for i in range(n):
        if k >= max_n:
            break
        px = points[i, 0]
        py = points[i, 1]
        cx = int((px - x0) / cell)
        cy = int((py - y0) / cell)
        free = True
        for gy in range(max(0, cy - reach), min(gh, cy + reach + 1)):
            for gx in range(max(0, cx - reach), min(gw, cx + reach + 1)):
                j = head[gy * gw + gx]
                while j >= 0:
                    dx = points[j, 0] - px
                    dy = points[j, 1] - py
                    if dx * dx + dy * dy < d2:
                        free = False
                        break
                    j = nxt[j]
                if not free:
                    break
            if not free:
                break
        if free:
            c = cy * gw + cx
            nxt[i] = head[c]
            head[c] = i
            keep[k] = i
            k += 1
    return keep[:k]
