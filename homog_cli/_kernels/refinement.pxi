# Refinement: Levenberg-Marquardt on the one-way transfer error (the entry of largest magnitude
# held), support counts, order statistics, the noise-adaptive polish and final fit, and the
# first-order corner covariance.
# Included by _core.pyx (one compilation unit, so that the helpers inline into the loop).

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
    transfer error, H entry ``fix`` held: :func:`_lm_sums`, then :func:`_lm_assemble`."""
    cdef double S[24]
    cdef double g[9]
    cdef double cost = _lm_sums(xs, xd, w, n, h, S, g)
    if isfinite(cost):
        _lm_assemble(S, g, fix, JtJ, Jtr)
    return cost


cdef double _lm_sums(const double* xs, const double* xd, const double* w, int64_t n, const double* h,
                     double* S, double* g) noexcept nogil:
    """Weighted cost of the one-way transfer error and the sums its normal equations are made of:
    ``S`` (24) and the gradient ``g`` (9, all entries).

    With ``p = (x, y, 1)``, ``d`` the denominator and ``(u, v)`` the mapped point, the Jacobian
    rows are ``[p, 0, -u p] / d`` and ``[0, p, -v p] / d``, so ``J^T W J`` is made of five 3x3
    blocks, ``a p p^T`` times ``1``, ``-u``, ``-v`` and ``u^2 + v^2`` (``a = w / d^2``; the two
    diagonal blocks are equal, the off-diagonal one between u and v is zero): 24 sums a point
    instead of the 72 of the 8x8 upper triangle, 2-3x faster, which is most of the final fit and
    of the covariance. The cost is infinite when a point with weight meets the horizon.
    """
    # S: sums of a p p^T times 1, u, v, u^2 + v^2 (entries xx xy x yy y 1), 4 x 6.
    cdef double cost = 0.0, wi, x, y, den, inv, u, v, ru, rv, a, pxx, pxy, px, pyy, py, uv2, f, c, gu, gv, gw
    cdef double fk[4]
    cdef int64_t i
    cdef int k
    memset(S, 0, 24 * sizeof(double))
    memset(g, 0, 9 * sizeof(double))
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
    return cost


cdef void _lm_assemble(const double* S, const double* g, int fix, double* JtJ, double* Jtr) noexcept nogil:
    """The 9x9 normal matrix from the sums of :func:`_lm_sums`, with entry ``fix`` dropped: 8x8
    into ``JtJ``, the gradient's 8 free entries into ``Jtr``."""
    cdef double F[81]
    cdef int r, c2, e, p, q, kp, kq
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
