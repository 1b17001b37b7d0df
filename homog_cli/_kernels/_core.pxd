# The compiled core's face to the argument boundary (_boundary.pyx) and to the features' kernels:
# the model and score numbers (enums Python reads too), the loop's options and statistics, and
# the entry points, each a whole loop over its points with the GIL released.

from libc.stdint cimport int64_t, uint64_t

cpdef enum Model:
    HOMOGRAPHY = 0
    AFFINE = 1

cpdef enum Score:
    MSAC = 0
    MAGSAC = 1

cdef struct RansacOptions:
    double thr                    # inlier threshold (counts, stopping rule, SPRT), normalised units
    double score_thr              # radius up to which residuals score (MAGSAC++: K sigma_max)
    int score                     # Score
    double confidence             # the stopping rule's
    int64_t max_iters             # hypotheses (samples that pass the screen and solve)
    int64_t min_iters
    bint prosac                   # points sorted best-first: PROSAC's progressive sampling
    uint64_t seed
    int64_t lo_iters              # rounds of local optimisation on each new best model
    bint sprt                     # Wald's sequential test
    int64_t rival_max_inliers     # while the best has fewer inliers, keep a distinct rival
    double rival_fraction         # of the best's score, for a rival to be scored in full

cdef struct RansacStats:
    double score
    int64_t inliers
    int64_t iterations
    int64_t n_lo
    int64_t n_degenerate
    int64_t n_rejected
    double rival_score

cdef int64_t adaptive_iterations(double inlier_ratio, int64_t sample_size, double confidence,
                                 double good_sample_reject, int64_t max_iters) noexcept nogil
cdef void ransac(int model, const double* xs, const double* xd, int64_t n, const RansacOptions* opt,
                 int64_t* order, double* wbuf, double* best, double* rival, RansacStats* st) noexcept nogil
cdef int64_t support(const double* xs, const double* xd, int64_t n, const double* M, double thr) noexcept nogil
cdef int polish(const double* xs, const double* xd, int64_t n, double* M, double thr, double max_radius,
                int64_t rounds, int64_t iters) noexcept nogil
cdef int final_fit(const double* xs, const double* xd, int64_t n, double* M, double thr, double max_radius,
                   int64_t rounds, int64_t iters, double keeps, int64_t slack) noexcept nogil
cdef void corner_covariance(const double* xs, const double* xd, const double* w, int64_t n, const double* M,
                            const double* corners, int64_t nc, double sigma2, double* out) noexcept nogil
cdef bint dlt_fit(const double* xs, const double* xd, const double* w, int64_t n, double* M) noexcept nogil
cdef double refine_lm(const double* xs, const double* xd, const double* w, int64_t n, double* M, int64_t iters,
                      double tol) noexcept nogil
cdef bint hartley(const double* p, int64_t n, double* out, double* T) noexcept nogil
cdef void solve_samples(const double* xs, const double* xd, int64_t count, bint screen, double* M,
                        unsigned char* ok) noexcept nogil
cdef void screen_samples(const double* xs, const double* xd, int64_t count, unsigned char* ok) noexcept nogil
cdef void transfer_errors(const double* H, const double* src, const double* dst, int64_t n,
                          double* out) noexcept nogil
