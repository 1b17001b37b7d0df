"""Compiled hot loops of the robust estimator (numba, cached on disk).

Everything here works in Hartley-normalised coordinates and knows nothing of files, images or
the command line. :mod:`homog_cli.robust` validates the input, normalises it, calls
:func:`ransac_loop` once, and polishes the result.

The loop is generic over the model through ``model_kind`` (the sample size, minimal solver,
residual and weighted fit are chosen by it); the homography is kind 0, the affine map kind 1.
Numba compiles one specialisation and caches it (``cache=True``), so a second process loads
machine code instead of compiling again.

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

SCORE_MSAC = 0
SCORE_MAGSAC = 1

MODEL_HOMOGRAPHY = 0
MODEL_AFFINE = 1

# sqrt of the 0.99 quantile of chi^2 with 4 degrees of freedom: MAGSAC++'s sigma_max = tau / K.
MAGSAC_K = 3.643721188696
_SQRT_PI_2 = math.sqrt(math.pi) / 2.0


@njit(cache=True)
def _upper_gamma_15(x):
    """Upper incomplete gamma Gamma(3/2, x) in closed form."""
    sx = math.sqrt(x)
    return _SQRT_PI_2 * math.erfc(sx) + sx * math.exp(-x)


@njit(cache=True)
def _magsac_loss(r2, sigma_max, gamma_k):
    """MAGSAC++ loss of a squared residual (4 DoF), up to a constant factor.

    ``sigma_max^2 / 2 * gamma(5/2, x) + r^2 / 4 * (Gamma(3/2, x) - Gamma(3/2, k^2 / 2))`` with
    ``x = r^2 / (2 sigma_max^2)``: increasing up to the threshold, and its derivative in ``r^2``
    is the sigma-consensus++ weight ``(Gamma(3/2, x) - Gamma(3/2, k^2 / 2)) / 4``.
    """
    x = r2 / (2.0 * sigma_max * sigma_max)
    sx = math.sqrt(x)
    ex = math.exp(-x)
    lower_15 = _SQRT_PI_2 * math.erf(sx) - sx * ex
    lower_25 = 1.5 * lower_15 - x * sx * ex
    upper_15 = _SQRT_PI_2 * math.erfc(sx) + sx * ex
    return sigma_max * sigma_max / 2.0 * lower_25 + r2 / 4.0 * (upper_15 - gamma_k)


@njit(cache=True)
def point_gain(r2, thr2, kind, sigma_max, gamma_k, loss_max):
    """Score one point adds: 0 beyond the threshold, up to 1 for a perfect fit."""
    if r2 >= thr2:
        return 0.0
    if kind == SCORE_MSAC:
        return 1.0 - r2 / thr2
    return 1.0 - _magsac_loss(r2, sigma_max, gamma_k) / loss_max


@njit(cache=True)
def point_weight(r2, thr2, kind, sigma_max, gamma_k):
    """IRLS weight of one point in local optimisation (MSAC: Tukey; MAGSAC++: sigma-consensus++)."""
    if r2 >= thr2:
        return 0.0
    if kind == SCORE_MSAC:
        t = 1.0 - r2 / thr2
        return t * t  # Tukey's biweight: smooth, so a wide LO radius does not let outliers pull hard
    return _upper_gamma_15(r2 / (2.0 * sigma_max * sigma_max)) - gamma_k


# ----------------------------------------------------------------------------- models
@njit(cache=True)
def residual2(kind, M, x, y, u, v):
    """Squared one-way transfer error of (x, y) -> (u, v) under the model ``M`` (3x3)."""
    w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
    if kind == MODEL_HOMOGRAPHY and not (abs(w) > 1e-300):
        return np.inf
    px = (M[0, 0] * x + M[0, 1] * y + M[0, 2]) / w
    py = (M[1, 0] * x + M[1, 1] * y + M[1, 2]) / w
    dx = px - u
    dy = py - v
    return dx * dx + dy * dy


@njit(cache=True)
def _collinear(ax, ay, bx, by, cx, cy):
    e1x = bx - ax
    e1y = by - ay
    e2x = cx - ax
    e2y = cy - ay
    cross = e1x * e2y - e1y * e2x
    scale = math.sqrt((e1x * e1x + e1y * e1y) * (e2x * e2x + e2y * e2y))
    return abs(cross) <= 1e-6 * scale, cross


@njit(cache=True)
def sample_ok(kind, xs, xd, idx):
    """Screen a minimal sample: no collinear/repeated triple, the same orientation in both images."""
    if kind == MODEL_AFFINE:
        c1, s1 = _collinear(xs[idx[0], 0], xs[idx[0], 1], xs[idx[1], 0], xs[idx[1], 1], xs[idx[2], 0], xs[idx[2], 1])
        c2, s2 = _collinear(xd[idx[0], 0], xd[idx[0], 1], xd[idx[1], 0], xd[idx[1], 1], xd[idx[2], 0], xd[idx[2], 1])
        return not c1 and not c2 and (s1 > 0) == (s2 > 0)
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


@njit(cache=True)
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


@njit(cache=True)
def solve_minimal(kind, xs, xd, idx, M, A, b):
    """Minimal solver into ``M`` (3x3). Homography: the 8x8 system with h33 = 1. False if singular."""
    if kind == MODEL_AFFINE:
        for i in range(6):
            b[i] = 0.0
            for j in range(6):
                A[i, j] = 0.0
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
    for i in range(8):
        b[i] = 0.0
        for j in range(8):
            A[i, j] = 0.0
    for k in range(4):
        x, y = xs[idx[k], 0], xs[idx[k], 1]
        u, v = xd[idx[k], 0], xd[idx[k], 1]
        r = 2 * k
        A[r, 0] = x
        A[r, 1] = y
        A[r, 2] = 1.0
        A[r, 6] = -x * u
        A[r, 7] = -y * u
        b[r] = u
        A[r + 1, 3] = x
        A[r + 1, 4] = y
        A[r + 1, 5] = 1.0
        A[r + 1, 6] = -x * v
        A[r + 1, 7] = -y * v
        b[r + 1] = v
    if not _solve_linear(A, b, 8):
        return False
    for i in range(8):
        if not np.isfinite(b[i]):
            return False
        M[i // 3, i % 3] = b[i]
    M[2, 2] = 1.0
    return True


@njit(cache=True)
def weighted_fit(kind, xs, xd, w, M):
    """Weighted least squares on all points with w > 0, into ``M``. False if degenerate.

    Homography: weighted DLT (smallest eigenvector of the 9x9 normal matrix; the points are
    already normalised). Affine: weighted linear least squares.
    """
    n = xs.shape[0]
    cnt = 0
    for i in range(n):
        if w[i] > 0:
            cnt += 1
    if kind == MODEL_AFFINE:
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
    if cnt < 4:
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
    vals, vecs = np.linalg.eigh(N)
    if not (vals[1] > 1e-12 * max(vals[8], 1e-300)):
        return False
    for i in range(9):
        M[i // 3, i % 3] = vecs[i, 0]
    return True


# ----------------------------------------------------------------------------- scoring
@njit(cache=True)
def score_model(kind, M, xs, xd, order, thr2, score_kind, sigma_max, gamma_k, loss_max, best_score,
                sprt_A, eps, delta):
    """Score ``M`` over the points in ``order``; stop early when it cannot win.

    Returns (score, inliers, tested, rejected). Two early exits: the exact bound (even if every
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
        if r2 < thr2:
            inl += 1
            score += point_gain(r2, thr2, score_kind, sigma_max, gamma_k, loss_max)
            if use_sprt:
                lam *= up
        elif use_sprt:
            lam *= down
        if use_sprt and lam > sprt_A:
            return score, inl, j + 1, True
        if score + (n - j - 1) < best_score:
            return score, inl, j + 1, True
    return score, inl, n, False


@njit(cache=True)
def _sprt_threshold(eps, delta, t_model, models_per_sample):
    """Wald's decision threshold A (Chum & Matas 2008, eq. 2 and its fixed-point iteration)."""
    C = (1.0 - delta) * math.log((1.0 - delta) / (1.0 - eps)) + delta * math.log(delta / eps)
    K = t_model * C / models_per_sample + 1.0
    A = K
    for _ in range(10):
        A = K + math.log(A)
    return A


@njit(cache=True)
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
@njit(cache=True)
def local_optimise(kind, xs, xd, order, M, score, thr2, score_kind, sigma_max, gamma_k, loss_max,
                   lo_iters, out):
    """Iterated weighted least squares with a shrinking threshold (LO+, Lebeda et al. 2012).

    Starts from ``M`` (score ``score``); each round fits on the points within ``m * threshold``
    (``m`` from 3 down to 1) with the score's IRLS weights and keeps the fit if it scores better.
    The best model goes to ``out``; returns its score.
    """
    n = xs.shape[0]
    w = np.zeros(n)
    cur = M.copy()
    best = M.copy()
    best_score = score
    cand = np.zeros((3, 3))
    for it in range(lo_iters):
        # The radius shrinks from 3 thresholds to 1: a model from a sample with one outlier is
        # right near its three good points, and the wide first rounds let it grow from there.
        m = 3.0 - 2.0 * (it / max(1, lo_iters - 1))
        t2 = thr2 * m * m
        smax = sigma_max * m
        for i in range(n):
            r2 = residual2(kind, cur, xs[i, 0], xs[i, 1], xd[i, 0], xd[i, 1])
            w[i] = point_weight(r2, t2, score_kind, smax, gamma_k)
        if not weighted_fit(kind, xs, xd, w, cand):
            break
        s, _, _, _ = score_model(kind, cand, xs, xd, order, thr2, score_kind, sigma_max, gamma_k, loss_max,
                                 -1.0, -1.0, 0.5, 0.5)
        cur[:, :] = cand
        if s > best_score:
            best_score = s
            best[:, :] = cand
    out[:, :] = best
    return best_score


# ----------------------------------------------------------------------------- the loop
@njit(cache=True)
def ransac_loop(kind, xs, xd, thr, score_kind, confidence, max_iters, min_iters, prosac, seed,
                lo_iters, use_sprt):
    """The RANSAC loop. Returns (M, score, inliers, iterations, n_lo, n_degenerate, n_rejected).

    ``prosac`` non-zero means the points are already sorted best-first and PROSAC's progressive
    sampling is used (Chum & Matas 2005), else uniform sampling. ``M`` is all zeros when no
    valid model was found.
    """
    n = xs.shape[0]
    m = 4 if kind == MODEL_HOMOGRAPHY else 3
    np.random.seed(seed)
    thr2 = thr * thr
    sigma_max = thr / MAGSAC_K
    gamma_k = _upper_gamma_15(MAGSAC_K * MAGSAC_K / 2.0)
    loss_max = _magsac_loss(thr2, sigma_max, gamma_k)
    # SPRT checks points in a random order so that early ones are not special.
    order = np.random.permutation(n)
    best = np.zeros((3, 3))
    M = np.zeros((3, 3))
    lo_out = np.zeros((3, 3))
    A = np.zeros((8, 8))
    b = np.zeros(8)
    idx = np.zeros(m, np.int64)
    best_score = -1.0
    best_inl = 0
    n_lo = 0
    n_degen = 0
    n_rej = 0
    # SPRT state: eps = inlier ratio of a good model, delta = of a bad one (learnt from rejects).
    # It is off until a first model has been scored in full: a test tuned to a guessed inlier
    # ratio would throw away the early, partly right models that local optimisation grows.
    eps = 0.0
    delta = 0.01
    t_model = 200.0  # cost of a hypothesis in units of one point check
    sprt_A = -1.0
    good_reject = 0.0
    delta_sum = 0.0
    delta_cnt = 0
    k_limit = max_iters
    # PROSAC schedule
    T_N = 200000.0
    n_sub = m
    T_n = T_N
    for i in range(m):
        T_n *= (m - i) / (n - i)
    T_np = 1
    it = 0
    while it < k_limit or it < min_iters:
        if it >= max_iters:
            break
        it += 1
        # --- draw a sample
        if prosac and n_sub < n:
            if it == T_np and n_sub < n:
                T_next = T_n * (n_sub + 1) / (n_sub + 1 - m)
                n_sub += 1
                T_np = T_np + int(math.ceil(T_next - T_n))
                T_n = T_next
            if T_np < it:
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
        while j < m:
            c = np.random.randint(0, pool)
            dup = False
            for q in range(j):
                if idx[q] == c:
                    dup = True
                    break
            if not dup:
                idx[j] = c
                j += 1
        if not sample_ok(kind, xs, xd, idx):
            n_degen += 1
            continue
        if not solve_minimal(kind, xs, xd, idx, M, A, b):
            n_degen += 1
            continue
        s, inl, tested, rejected = score_model(kind, M, xs, xd, order, thr2, score_kind, sigma_max, gamma_k,
                                               loss_max, best_score, sprt_A, eps, delta)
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
        if s > best_score:
            cand_score = s
            if lo_iters > 0 and inl >= 2 * m:
                cand_score = local_optimise(kind, xs, xd, order, M, s, thr2, score_kind, sigma_max, gamma_k,
                                            loss_max, lo_iters, lo_out)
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
                eps = min(ratio, 0.999)
                if eps > 1.5 * delta:
                    sprt_A = _sprt_threshold(eps, delta, t_model, 1.0)
                    good_reject = max(good_reject, 1.0 / sprt_A)
            k_limit = adaptive_iterations(ratio, m, confidence, good_reject if use_sprt else 0.0, max_iters)
    return best, best_score, best_inl, it, n_lo, n_degen, n_rej
