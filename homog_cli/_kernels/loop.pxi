# The loop: local optimisation, SPRT's adaptation, rivals, and the RANSAC loop itself.
# Included by _core.pyx (one compilation unit, so that the helpers inline into the loop).

# SPRT (Chum & Matas 2008): the cost of a hypothesis in units of one point check, which sets Wald's
# threshold (docs/decisions/007-sprt-model-cost.md). With the staged screen a hypothesis costs
# about 45 point checks of draws and 3 of solving.
cdef double SPRT_T_MODEL = 30.0
# A good model's inlier ratio and a bad one's start at these lower bounds (OpenCV's USAC starts
# there too) and are learnt as the run goes.
cdef double SPRT_EPS0 = 0.02
cdef double SPRT_DELTA0 = 0.008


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


cdef struct Sprt:
    bint on
    double eps           # a good model's inlier ratio
    double delta         # a bad one's, learnt from the models rejected
    double A             # Wald's threshold (-1: off)
    double good_reject   # the chance of rejecting a good model, which the stopping rule allows for
    double delta_sum
    int64_t delta_cnt


cdef inline void _sprt_start(Sprt* s, bint on) noexcept nogil:
    s.on = on
    s.eps = SPRT_EPS0
    s.delta = SPRT_DELTA0
    s.A = _sprt_threshold(s.eps, s.delta, SPRT_T_MODEL, 1.0) if on else -1.0
    s.good_reject = 1.0 / s.A if on else 0.0
    s.delta_sum = 0.0
    s.delta_cnt = 0


cdef inline void _sprt_rejected(Sprt* s, int64_t inl, int64_t tested) noexcept nogil:
    """Learn a bad model's inlier ratio from one rejected after ``tested`` points (``inl`` inliers)."""
    cdef double new_delta
    if not (s.on and tested > 0):
        return
    s.delta_sum += <double>inl / tested
    s.delta_cnt += 1
    if s.delta_cnt % 50 == 0 and s.A > 0:
        new_delta = min(0.5, max(1e-4, s.delta_sum / s.delta_cnt))
        if fabs(new_delta - s.delta) / s.delta > 0.1:
            s.delta = new_delta
            if s.eps > 1.5 * s.delta:
                s.A = _sprt_threshold(s.eps, s.delta, SPRT_T_MODEL, 1.0)
            else:
                s.A = -1.0
            s.good_reject = max(s.good_reject, 1.0 / s.A)


cdef inline void _sprt_best(Sprt* s, double ratio) noexcept nogil:
    """A new best model with inlier ratio ``ratio``: a good model's ratio is at least that."""
    if not s.on:
        return
    s.eps = min(max(ratio, SPRT_EPS0), 0.999)
    if s.eps > 1.5 * s.delta:
        s.A = _sprt_threshold(s.eps, s.delta, SPRT_T_MODEL, 1.0)
        s.good_reject = max(s.good_reject, 1.0 / s.A)


cdef inline int64_t _inliers_below(const double* M, const double* xs, const double* xd, int64_t n,
                                   double thr2) noexcept nogil:
    cdef int64_t cnt = 0, i
    for i in range(n):
        if _residual2(M, xs[2 * i], xs[2 * i + 1], xd[2 * i], xd[2 * i + 1]) < thr2:
            cnt += 1
    return cnt


cdef void _ransac(int model, const double* xs, const double* xd, int64_t n, const RansacOptions* o,
                  int64_t* order, double* wbuf, double* best, double* rival, RansacStats* st) noexcept nogil:
    """The loop (see :func:`homog_cli._kernels.ransac_loop`): the best model into ``best``, a rival
    into ``rival``, the statistics into ``st``. ``order`` and ``wbuf`` are buffers of ``n``."""
    cdef int64_t m = 3 if model == AFFINE else 4
    cdef double thr2 = o.thr * o.thr
    cdef double score2 = o.score_thr * o.score_thr
    cdef double sigma_max = o.score_thr / MAGSAC_K
    cdef double gamma_k = _upper_gamma_05(MAGSAC_K * MAGSAC_K / 2.0)
    cdef double loss_max = _magsac_loss(score2, sigma_max, gamma_k)
    cdef Sampler smp
    cdef Sprt sprt
    cdef int64_t it = 0, draws = 0, max_draws = 100 * o.max_iters, k_limit = 100 * o.max_iters, best_inl = 0
    cdef int64_t n_lo = 0, n_degen = 0, n_rej = 0, inl, tested
    cdef int64_t idx[4]
    cdef double M[9]
    cdef double lo_out[9]
    cdef double best_score = -1.0, rival_score = -1.0, s, cand_score, bound
    cdef bint rejected, thin
    _shuffle(order, n, o.seed)
    _sampler_start(&smp, o.seed, m, n, o.prosac)
    _sprt_start(&sprt, o.sprt)
    memset(best, 0, 9 * sizeof(double))
    memset(rival, 0, 9 * sizeof(double))
    # ``it`` counts hypotheses (samples that pass the screen and solve), which ``max_iters`` caps,
    # as OpenCV's USAC counts; ``draws`` counts every sample, which the stopping rule of Hartley
    # and Zisserman is about. Screened-out samples are cheap and known to be contaminated.
    while (draws < k_limit or it < o.min_iters) and it < o.max_iters and draws < max_draws:
        draws += 1
        if not (_draw(&smp, model, xs, xd, draws, idx) and _solve_minimal(model, xs, xd, idx, M)):
            n_degen += 1
            continue
        it += 1
        thin = best_inl < o.rival_max_inliers
        # With thin support, models that could reach rival_fraction of the best are scored in full
        # (the exact bound would cut them), so that a rival is seen whichever comes first.
        bound = max(rival_score, o.rival_fraction * best_score) if thin and best_score > 0 else best_score
        s = _score_model(M, xs, xd, order, n, thr2, score2, o.score, sigma_max, gamma_k, loss_max, bound,
                         sprt.A, sprt.eps, sprt.delta, &inl, &tested, &rejected)
        if rejected:
            n_rej += 1
            _sprt_rejected(&sprt, inl, tested)
            continue
        if s <= best_score:
            # Scored in full only under thin support (above): a rival if distinct from the best.
            if thin and s > rival_score and s >= o.rival_fraction * best_score and _distinct(M, best, xs, xd, n,
                                                                                             thr2):
                memcpy(rival, M, 9 * sizeof(double))
                rival_score = s
            continue
        if thin and best_score > 0 and best_score > rival_score and _distinct(best, M, xs, xd, n, thr2):
            memcpy(rival, best, 9 * sizeof(double))  # the old best, beaten by a different model
            rival_score = best_score
        cand_score = s
        if o.lo_iters > 0 and inl > m:
            cand_score = _local_optimise(model, xs, xd, order, n, M, s, thr2, score2, o.score, sigma_max,
                                         gamma_k, loss_max, o.lo_iters, lo_out, wbuf)
            n_lo += 1
            if cand_score > s:
                memcpy(M, lo_out, 9 * sizeof(double))
        memcpy(best, M, 9 * sizeof(double))
        best_score = cand_score
        best_inl = _inliers_below(best, xs, xd, n, thr2)
        _sprt_best(&sprt, <double>best_inl / n)
        k_limit = _adaptive_iterations(<double>best_inl / n, m, o.confidence, sprt.good_reject if o.sprt else 0.0,
                                       max_draws)
    if rival_score > 0 and not _distinct(rival, best, xs, xd, n, thr2):
        rival_score = -1.0  # LO moved the best onto it
    st.score = best_score
    st.inliers = best_inl
    st.iterations = it
    st.n_lo = n_lo
    st.n_degenerate = n_degen
    st.n_rejected = n_rej
    st.rival_score = rival_score
