# Sampling: the xorshift64* generator, integers below a bound, and PROSAC's progressive
# schedule with the homography's staged sample screen (Chum & Matas 2005).
# Included by _core.pyx (one compilation unit, so that the helpers inline into the loop).

# PROSAC's T_N: the number of samples after which it draws uniformly (Chum & Matas 2005).
cdef double PROSAC_T_N = 200000.0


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


cdef struct Sampler:
    uint64_t rs        # the generator's state
    uint64_t spare     # the second half of its last output, or ~0 when used
    int64_t m          # sample size
    int64_t n          # points
    int64_t n_sub      # PROSAC: the points drawn from so far (the best-first prefix)
    int64_t T_np       # PROSAC: the draw at which the prefix grows next
    double T_n
    bint prosac


cdef inline void _sampler_start(Sampler* s, uint64_t seed, int64_t m, int64_t n, bint prosac) noexcept nogil:
    cdef int64_t i
    # Samples come from an inline xorshift64* generator mapped to [0, pool) by a multiply-shift:
    # 2 ns a number, and at 90% outliers a call draws about 110 000 samples (nine in ten fail
    # the screen).
    s.rs = _seeded(seed, 1)
    s.spare = <uint64_t>0xFFFFFFFFFFFFFFFF
    s.m = m
    s.n = n
    s.prosac = prosac
    s.n_sub = m
    s.T_n = PROSAC_T_N
    for i in range(m):
        s.T_n *= <double>(m - i) / <double>(n - i)
    s.T_np = 1


cdef inline void _shuffle(int64_t* order, int64_t n, uint64_t seed) noexcept nogil:
    """``order`` = a random permutation of 0..n-1 (Fisher-Yates, from its own stream of the seed):
    SPRT checks points in this order, so that early ones are not special."""
    cdef uint64_t ro = _seeded(seed, 2)
    cdef int64_t i, j, tmp
    for i in range(n):
        order[i] = i
    for i in range(n - 1, 0, -1):
        j = _below(&ro, i + 1)
        tmp = order[i]
        order[i] = order[j]
        order[j] = tmp


cdef inline bint _draw(Sampler* s, int model, const double* xs, const double* xd, int64_t draws,
                       int64_t* idx) noexcept nogil:
    """Draw sample number ``draws`` (uniformly, or by PROSAC's schedule) into ``idx``; False when
    it fails the model's sample screen."""
    cdef int64_t pool, fixed, j = 0, q, c, m = s.m
    cdef double T_next
    cdef bint dup
    if s.prosac and s.n_sub < s.n:
        if draws == s.T_np and s.n_sub < s.n:
            T_next = s.T_n * (s.n_sub + 1) / (s.n_sub + 1 - m)
            s.n_sub += 1
            s.T_np = s.T_np + <int64_t>ceil(T_next - s.T_n)
            s.T_n = T_next
        if s.T_np < draws:
            pool = s.n_sub
            fixed = -1
        else:
            pool = s.n_sub - 1
            fixed = s.n_sub - 1
    else:
        pool = s.n
        fixed = -1
    if fixed >= 0:
        idx[0] = fixed
        j = 1
    while j < m:
        c = _below_2(&s.rs, &s.spare, pool)
        dup = False
        for q in range(j):
            if idx[q] == c:
                dup = True
                break
        if not dup:
            idx[j] = c
            j += 1
            if j == 3 and m == 4 and not _same_turn(xs, xd, idx[0], idx[1], idx[2]):
                # The orientation of the triple (0, 1, 2): most samples at high outlier ratios
                # fail there, and need no fourth point.
                return False
    if m == 4:
        # The homography's screen in the order of what fails most often and costs least: the
        # orientation of the three other triples, then no triple collinear in either image.
        return (_same_turn(xs, xd, idx[0], idx[1], idx[3]) and _same_turn(xs, xd, idx[0], idx[2], idx[3])
                and _same_turn(xs, xd, idx[1], idx[2], idx[3])
                and _apart(xs, idx[0], idx[1], idx[2]) and _apart(xd, idx[0], idx[1], idx[2])
                and _apart(xs, idx[0], idx[1], idx[3]) and _apart(xd, idx[0], idx[1], idx[3])
                and _apart(xs, idx[0], idx[2], idx[3]) and _apart(xd, idx[0], idx[2], idx[3])
                and _apart(xs, idx[1], idx[2], idx[3]) and _apart(xd, idx[1], idx[2], idx[3]))
    return _sample_ok(model, xs, xd, idx)
