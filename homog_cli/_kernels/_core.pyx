# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
# cython: nonecheck=False, embedsignature=True
"""The compiled core of the robust estimator (Cython, GIL released): one compilation unit made of
includes split as PoseLib splits its estimators, so that every helper inlines into the loop.

* ``scores.pxi``: MSAC and MAGSAC++ scores and weights, scoring one model with its early exits,
  the stopping rule;
* ``models.pxi``: the homography's and the affine map's residual, sample screen, minimal solver
  and weighted fit, and Hartley's normalisation;
* ``sampling.pxi``: the generator, PROSAC's schedule and the staged sample screen;
* ``loop.pxi``: local optimisation, SPRT's adaptation, rivals, the loop;
* ``refinement.pxi``: Levenberg-Marquardt, the final fit, the corner covariance.

Everything works in Hartley-normalised coordinates on C-contiguous float64 buffers and knows
nothing of images or Python objects; the module also says what build it is (:data:`BUILD`) and,
in a source checkout, refuses to load when its sources have changed since. The entry points declared in ``_core.pxd`` are
reached only through :mod:`homog_cli._kernels._boundary`, which converts every argument (no input
can crash the interpreter: with bounds checks off, it stands between a wrong shape and a read
past an array).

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

from libc.math cimport ceil, erf, erfc, exp, fabs, isfinite, log, sqrt, INFINITY, NAN
from libc.stdint cimport int64_t, uint64_t
from libc.stdlib cimport free, malloc
from libc.string cimport memcpy, memset

include "scores.pxi"
include "models.pxi"
include "sampling.pxi"
include "loop.pxi"
include "refinement.pxi"


# ----------------------------------------------------------------------------- the entry points
cdef int64_t adaptive_iterations(double inlier_ratio, int64_t sample_size, double confidence,
                                 double good_sample_reject, int64_t max_iters) noexcept nogil:
    return _adaptive_iterations(inlier_ratio, sample_size, confidence, good_sample_reject, max_iters)


cdef void ransac(int model, const double* xs, const double* xd, int64_t n, const RansacOptions* opt,
                 int64_t* order, double* wbuf, double* best, double* rival, RansacStats* st) noexcept nogil:
    _ransac(model, xs, xd, n, opt, order, wbuf, best, rival, st)


cdef int64_t support(const double* xs, const double* xd, int64_t n, const double* M, double thr) noexcept nogil:
    return _support(xs, xd, n, M, thr)


cdef int polish(const double* xs, const double* xd, int64_t n, double* M, double thr, double max_radius,
                int64_t rounds, int64_t iters) noexcept nogil:
    return _polish(xs, xd, n, M, thr, max_radius, rounds, iters)


cdef int final_fit(const double* xs, const double* xd, int64_t n, double* M, double thr, double max_radius,
                   int64_t rounds, int64_t iters, double keeps, int64_t slack) noexcept nogil:
    return _final_fit(xs, xd, n, M, thr, max_radius, rounds, iters, keeps, slack)


cdef void corner_covariance(const double* xs, const double* xd, const double* w, int64_t n, const double* M,
                            const double* corners, int64_t nc, double sigma2, double* out) noexcept nogil:
    _corner_covariance(xs, xd, w, n, M, corners, nc, sigma2, out)


cdef bint dlt_fit(const double* xs, const double* xd, const double* w, int64_t n, double* M) noexcept nogil:
    return _homography_fit(xs, xd, w, n, M)


cdef double refine_lm(const double* xs, const double* xd, const double* w, int64_t n, double* M, int64_t iters,
                      double tol) noexcept nogil:
    return _refine_lm(xs, xd, w, n, M, iters, tol)


cdef bint hartley(const double* p, int64_t n, double* out, double* T) noexcept nogil:
    return _hartley_into(p, n, out, T)


cdef void solve_samples(const double* xs, const double* xd, int64_t count, bint screen, double* M,
                        unsigned char* ok) noexcept nogil:
    """The minimal solver on ``count`` samples of 4 points (8 doubles each in ``xs``/``xd``), the
    screen first when ``screen``; a sample with a non-finite coordinate is not solved."""
    cdef int64_t s, k
    cdef int64_t idx[4]
    cdef bint good
    idx[0], idx[1], idx[2], idx[3] = 0, 1, 2, 3
    for s in range(count):
        good = True
        for k in range(8):
            if not (isfinite(xs[8 * s + k]) and isfinite(xd[8 * s + k])):
                good = False
        if good and screen:
            good = _homography_sample_ok(&xs[8 * s], &xd[8 * s], idx)
        if good:
            good = _homography_solve(&xs[8 * s], &xd[8 * s], idx, &M[9 * s])
        ok[s] = good


cdef void screen_samples(const double* xs, const double* xd, int64_t count, unsigned char* ok) noexcept nogil:
    cdef int64_t s
    cdef int64_t idx[4]
    idx[0], idx[1], idx[2], idx[3] = 0, 1, 2, 3
    for s in range(count):
        ok[s] = _homography_sample_ok(&xs[8 * s], &xd[8 * s], idx)


cdef void transfer_errors(const double* H, const double* src, const double* dst, int64_t n,
                          double* out) noexcept nogil:
    """One-way transfer error of each correspondence under ``H`` (inf at the horizon)."""
    cdef int64_t i
    cdef double r2
    for i in range(n):
        r2 = _residual2(H, src[2 * i], src[2 * i + 1], dst[2 * i], dst[2 * i + 1])
        out[i] = sqrt(r2) if isfinite(r2) else INFINITY


# ----------------------------------------------------------------------------- the build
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
#: kernels' sources it was built from (:mod:`homog_cli._kernels.sources`; ``homog --version``
#: prints it).
BUILD = {"cython": __PYX_ABI_VERSION.decode().replace("_", "."), "compiler": HOMOG_CC.decode(),
         "instructions": HOMOG_ISA.decode(), "source_sha256": HOMOG_SOURCE_DIGEST.decode()}


def _refuse_if_stale():
    """In a source checkout (the kernels' sources beside this module), refuse to load a build made
    from another version of them: an edited checkout must never run stale machine code (``pip
    install -e .`` rebuilds). An installed wheel has no sources beside it and is its own truth."""
    import os

    from .sources import digest

    current = digest(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if BUILD["source_sha256"] and current is not None and current != BUILD["source_sha256"]:
        raise ImportError("homog_cli._kernels was built from another version of its sources; rebuild it with: "
                          "pip install -e .")


_refuse_if_stale()
