# The models: the homography's and the affine map's residual, sample screen, minimal solver and
# weighted fit (each dispatcher, _sample_ok, _solve_minimal, _weighted_fit, names the models), and
# Hartley's normalisation.
# Included by _core.pyx (one compilation unit, so that the helpers inline into the loop).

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
    if kind == AFFINE:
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
    if kind == AFFINE:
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
    if kind == AFFINE:
        return _affine_fit(xs, xd, w, n, M)
    return _homography_fit(xs, xd, w, n, M)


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
