# Scores: MSAC's truncated quadratic and MAGSAC++'s marginalised loss, their IRLS weights, the
# scoring of one model with its early exits (the exact bound, Wald's SPRT), and the stopping rule.
# Included by _core.pyx (one compilation unit, so that the helpers inline into the loop).

# MAGSAC++ for 2-D residuals (2 degrees of freedom, as OpenCV uses for homographies):
# sigma_max = tau_max / K with K = sqrt of the 0.99 quantile of chi^2(2).
cdef double MAGSAC_K = 3.034854258770293
cdef double SQRT_PI = 1.7724538509055159
cdef double SQRT_PI_2 = 0.88622692545275794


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
    if kind == MSAC:
        return 1.0 - r2 / thr2
    return 1.0 - _magsac_loss(r2, sigma_max, gamma_k) / loss_max


cdef inline double _point_weight(double r2, double thr2, int kind, double sigma_max,
                                 double gamma_k) noexcept nogil:
    """IRLS weight of one point (MSAC: Tukey's biweight; MAGSAC++: sigma-consensus++), 0 past ``thr2``."""
    cdef double t
    if r2 >= thr2:
        return 0.0
    if kind == MSAC:
        t = 1.0 - r2 / thr2
        return t * t
    return _upper_gamma_05(r2 / (2.0 * sigma_max * sigma_max)) - gamma_k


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
