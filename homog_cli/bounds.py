"""An error bound for a homography that covers bias as well as noise, and a test of chance support.

:func:`error_bound` bounds, at 95%, the mean corner error of an estimate against the *true
mapping* (what the pixels of a really are in b, lens and relief included) and the RMS error over
the overlap, from the inliers alone. The error of ``H`` at a point ``x`` of a is modelled as

    e(x) = J_H(x) dh  +  J_x(x) B(x) p  +  s(x),

three parts, each measured on the inliers' residuals ``r_i = x_b,i - H(x_a,i)``:

* **noise**: ``dh``, the error of the 8 degrees of freedom of H that the localisation noise of
  the inliers leaves (the fit's covariance, Hartley & Zisserman, 2nd ed., Sec. 5.2);
* **model violation**: a smooth displacement field in a (px of a, carried into b by H's local
  Jacobian ``J_x``) with quadratic and cubic terms ``B(x) p``, which holds radial lens
  distortion (a cubic in the image coordinates: Brown 1966; Fitzgibbon, CVPR 2001, fits it with
  H) and the low-frequency part of a relief. It is fitted jointly with ``dh`` under a Gaussian
  prior (sd :data:`FIELD_PRIOR_PX` px of a per coefficient, in coordinates where the corners sit
  at radius 1), so that where the inliers do not reach (corners that extrapolate) the bound grows
  to what a plausible violation could do there, and it is kept only when the Bayesian information
  criterion prefers it to H alone (Schwarz, Ann. Stat. 1978);
* **local structure**: what is left spatially correlated after the field (relief at short
  wavelengths), measured as the covariance of each residual with the mean of its neighbours' (those
  in its cell of a grid holding about eight inliers a cell; for independent noise it is zero) and
  added at each corner as an independent error.

The bound is the 95th percentile of the mean corner error (and of the RMS over the overlap) over
Monte-Carlo draws of the three parts. The fitted field is given a relative error, measured by
held-out validation: H and the field are fitted on half of the inliers (left, right, top, bottom
of their medians) and predict the other half; what they miss there, beyond the noise, over what
they predict, is how well the field extrapolates (the largest of the four splits, times
:data:`HOLDOUT_SCALE`, at least :data:`FIELD_MODEL_ERROR`). Constants calibrate it, measured on
synthetic pairs that break the model (seed 101 of ``benchmarks/bench_calibration.py``'s suites;
the benchmark checks seed 202): the noise's sd is scaled by :data:`NOISE_INFLATION` (tracked
points share windows and are not independent; the fitted covariance alone covered 62% of the
clean pairs), and :data:`HOLDOUT_SCALE`. :data:`FLOOR_PX` adds (in quadrature) the floor of localisation bias (sub-pixel
interpolation) that no residual shows. ``benchmarks/bench_calibration.py`` measures the coverage
on pairs the constants were not chosen on.

:func:`chance_support` is the a-contrario test of Moisan and Stival (IJCV 57(3), 2004; Moisan,
Moulon and Monasse, IPOL 2012): the expected number of models that random correspondences would
support as well (NFA); above 1, the support is what chance gives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InvalidInputError
from .geometry import apply_homography, image_corners

__all__ = ["ErrorBound", "error_bound", "chance_support", "CONFIDENCE", "MIN_BOUND_POINTS", "FIELD_PRIOR_PX",
           "NOISE_INFLATION", "FIELD_MODEL_ERROR", "HOLDOUT_SCALE", "FLOOR_PX"]

#: The bound's confidence: a 95% upper bound.
CONFIDENCE = 0.95
#: Fewer inliers than this leave nothing to measure the noise and the field on: the bound is None.
MIN_BOUND_POINTS = 12
#: Prior sd of each coefficient of the field (px of a, corners at radius 1): how far a violation
#: the inliers do not see may move a corner. A lens with 4% distortion at the corners of a 640 px
#: image moves them ~16 px, most of which a homography absorbs.
FIELD_PRIOR_PX = 5.0
#: Scale of the noise's sd (calibrated, see the module's text).
NOISE_INFLATION = 2.5
#: Relative error of the fitted field's prediction at least (calibrated) ...
FIELD_MODEL_ERROR = 0.3
#: ... and at least this times the error measured by holding out halves of the inliers (calibrated).
HOLDOUT_SCALE = 0.75
#: px added to the bound: localisation bias below what residuals show (interpolation, sampling).
FLOOR_PX = 0.02
#: Monte-Carlo draws; the bound's own sampling error is then ~1% of it.
SAMPLES = 2000
#: Inliers per cell of the local-structure statistic, about.
_NEIGHBOURS = 8
#: Grid of image a over which the overlap RMS is bounded (as homog_cli.evaluation.OVERLAP_GRID).
_OVERLAP_GRID = (32, 24)


@dataclass(frozen=True)
class ErrorBound:
    """A 95% bound on an estimate's error against the true mapping, and its parts.

    Attributes
    ----------
    corner_px : float or None
        ``error_bound_px``: 95% upper bound on the mean corner error of image a (px of b); None
        when it cannot be computed (``reason`` says why).
    overlap_px : float or None
        ``overlap_error_bound_px``: 95% upper bound on the RMS error over the overlap (the grid of
        a's pixels that H maps inside b).
    noise_px : float or None
        The noise part alone at the corners (95%, without the field and the structure).
    field_px : float or None
        Mean size of the fitted model violation at the corners (px of b; 0 when H alone is kept).
    structure_px : float
        RMS of the spatially correlated residual left after the field (px).
    sigma_px : float
        Localisation noise of the inliers (px, per coordinate), before the inflation.
    field : bool
        Whether the field was kept (BIC).
    n_points : int
    reason : str or None
    """

    corner_px: float | None
    overlap_px: float | None
    noise_px: float | None = None
    field_px: float | None = None
    structure_px: float = 0.0
    sigma_px: float = 0.0
    field: bool = False
    n_points: int = 0
    reason: str | None = None

    def to_dict(self) -> dict:
        r = (lambda v: None if v is None else round(float(v), 6))
        return {"error_bound_px": r(self.corner_px), "overlap_error_bound_px": r(self.overlap_px),
                "noise_px": r(self.noise_px), "field_px": r(self.field_px), "structure_px": r(self.structure_px),
                "sigma_px": r(self.sigma_px), "field": self.field, "n_points": self.n_points, "reason": self.reason}


def _h_jacobian(Hn: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 2, 9)`` derivatives of ``x' = Hn (u, 1)`` with respect to Hn's entries, and ``x'``."""
    U = np.column_stack([u, np.ones(len(u))])
    p = U @ Hn.T
    w = p[:, 2:3]
    x = p[:, :2] / w
    J = np.zeros((len(u), 2, 9))
    J[:, 0, 0:3] = U / w
    J[:, 1, 3:6] = U / w
    J[:, 0, 6:9] = -x[:, 0:1] * U / w
    J[:, 1, 6:9] = -x[:, 1:2] * U / w
    return J, x


def _point_jacobian(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``(N, 2, 2)``: d(H x)/dx at pixels ``x`` of a (px of b per px of a)."""
    p = np.column_stack([x, np.ones(len(x))]) @ H.T
    w = p[:, 2]
    xb = p[:, :2] / w[:, None]
    return (H[:2, :2][None] - xb[:, :, None] * H[2, :2][None, None, :]) / w[:, None, None]


def _field_basis(u: np.ndarray) -> np.ndarray:
    """``(N, 2, 14)``: the quadratic and cubic monomials of ``u`` for each coordinate of a
    displacement (constant and linear terms are H's own)."""
    m = np.stack([u[:, 0] ** (d - i) * u[:, 1] ** i for d in (2, 3) for i in range(d + 1)], axis=1)
    k = m.shape[1]
    B = np.zeros((len(u), 2, 2 * k))
    B[:, 0, :k] = m
    B[:, 1, k:] = m
    return B


def _solve(A: np.ndarray, r: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Least squares ``A theta = r`` with a Gaussian prior of precision ``prior`` (per column, 0 for
    none): the normal equations of the column-scaled system, solved by an eigendecomposition that
    drops the directions the data and the prior leave undetermined (H's scale). Returns ``theta``,
    the posterior covariance (times sigma^2), the residuals and the rank."""
    sc = np.sqrt(np.einsum("ij,ij->j", A, A) + prior)
    sc[sc == 0] = 1.0
    As = A / sc
    N = As.T @ As + np.diag(prior / sc**2)
    w, V = np.linalg.eigh((N + N.T) / 2)
    keep = w > w.max() * 1e-12
    Vk = V[:, keep] / w[keep]
    cov_s = Vk @ V[:, keep].T
    theta = (cov_s @ (As.T @ r)) / sc
    cov = cov_s / np.outer(sc, sc)
    return theta, cov, r - A @ theta, int(keep.sum())


def _structure(res: np.ndarray, u: np.ndarray) -> float:
    """Mean of ``r_i . mean(r_j, j != i in i's cell)``, cells of a grid over the points holding
    about :data:`_NEIGHBOURS` each: the variance (px^2, both coordinates) of the spatially
    correlated part of the residuals ``(N, 2)`` (zero in expectation for independent noise),
    clipped at 0."""
    n = len(u)
    if n < 2 * _NEIGHBOURS:
        return 0.0
    lo, hi = u.min(axis=0), u.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    cells = max(1, n // _NEIGHBOURS)
    gx = max(1, int(round(math.sqrt(cells * span[0] / span[1]))))
    gy = max(1, cells // gx)
    ix = np.minimum(((u[:, 0] - lo[0]) / span[0] * gx).astype(int), gx - 1)
    iy = np.minimum(((u[:, 1] - lo[1]) / span[1] * gy).astype(int), gy - 1)
    cell = iy * gx + ix
    count = np.bincount(cell, minlength=gx * gy)
    sx = np.bincount(cell, res[:, 0], minlength=gx * gy)
    sy = np.bincount(cell, res[:, 1], minlength=gx * gy)
    m = count[cell] > 1
    if not m.any():
        return 0.0
    c = cell[m]
    others = np.stack([sx[c] - res[m, 0], sy[c] - res[m, 1]], axis=1) / (count[c] - 1)[:, None]
    return max(0.0, float(np.mean((res[m] * others).sum(axis=1))))




def _holdout_error(Jh, Bf, r, u, prior, n) -> float:
    """Relative error of the field's extrapolation, measured by holding out halves of the inliers.

    For each of four splits (left/right and top/bottom of the inliers' medians), H and the field
    are fitted on one half and predict the other half's residuals; the RMS of what they miss
    (beyond the noise the full fit leaves) over the RMS of what they predict is the relative
    error of a prediction made outside the data. The largest of the four is returned."""
    R = r.reshape(n, 2)
    A = np.concatenate([Jh, Bf], axis=2)
    worst = 0.0
    for axis in (0, 1):
        med = np.median(u[:, axis])
        for side in (u[:, axis] <= med, u[:, axis] > med):
            fit, out = side, ~side
            if fit.sum() < 2 * MIN_BOUND_POINTS or out.sum() < MIN_BOUND_POINTS:
                continue
            th, _, res_fit, _ = _solve(A[fit].reshape(-1, A.shape[2]), R[fit].reshape(-1), prior)
            pred = np.einsum("nkp,p->nk", A[out], th)
            miss = R[out] - pred
            noise2 = float(res_fit @ res_fit) / max(len(res_fit) - A.shape[2], 1)
            mean_miss2 = max(float((miss**2).sum(axis=1).mean()) - 2 * noise2, 0.0)
            mean_pred2 = float((pred**2).sum(axis=1).mean())
            if mean_pred2 > 0:
                worst = max(worst, math.sqrt(mean_miss2 / mean_pred2))
    return min(worst, 3.0)


def error_bound(H, src, dst, size_a, size_b=None, *, rng=0) -> ErrorBound:
    """A 95% upper bound on the error of ``H`` against the true mapping, from its inliers.

    Parameters
    ----------
    H : (3, 3) array
        Maps a to b.
    src, dst : (N, 2) arrays
        The inliers H was fitted on (px of a and b).
    size_a : (width, height)
        Image a: its corners are where the mean corner error is bounded. (``homog fit`` passes
        the inliers' bounding box from the origin when it has no image.)
    size_b : (width, height), optional
        Image b: the overlap is the part of a's grid that H maps inside it; without it, inside
        the bounding box of ``dst``.
    rng : int or Generator
        For the Monte-Carlo draws.

    Returns
    -------
    ErrorBound
        ``corner_px`` None with a reason when there are fewer than :data:`MIN_BOUND_POINTS`
        inliers or H sends a corner of a through the horizon.

    Raises
    ------
    InvalidInputError
        Points of other shapes, or a size that is not positive.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 2)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 2)
    if src.shape != dst.shape:
        raise InvalidInputError(f"error_bound: src {src.shape} and dst {dst.shape} differ")
    w_a, h_a = float(size_a[0]), float(size_a[1])
    if not (w_a > 0 and h_a > 0):
        raise InvalidInputError(f"error_bound: expected a positive size, got {size_a!r}")
    n = len(src)
    if n < MIN_BOUND_POINTS:
        return ErrorBound(None, None, n_points=n, reason=f"only {n} inliers: at least {MIN_BOUND_POINTS} are needed "
                                                         "to measure the noise and the model's violation")
    gen = np.random.default_rng(rng)
    corners = image_corners(w_a, h_a)
    w_c = np.column_stack([corners, np.ones(4)]) @ H[2]
    if not (np.all(w_c > 0) or np.all(w_c < 0)):
        return ErrorBound(None, None, n_points=n, reason="H sends a corner of image a through the horizon: "
                                                         "its mean corner error is not defined")
    f = _Linearised(H, src, dst, w_a, h_a)
    # Draws of every parameter at once (the corners are correlated through them).
    evals, evecs = np.linalg.eigh((f.cov + f.cov.T) / 2)
    L = evecs * np.sqrt(np.clip(evals, 0.0, None))
    z = gen.standard_normal((SAMPLES, len(f.theta))) @ L.T
    Ac = f.design(corners)
    mu_c = np.einsum("ckp,p->ck", Ac, f.theta)
    noise_c = np.einsum("ckp,sp->sck", Ac, z)
    model_sd = f.kappa * np.linalg.norm(mu_c, axis=1)[None, :, None] if f.field else 0.0
    e_c = (mu_c[None] + noise_c + gen.standard_normal(noise_c.shape) * math.sqrt(f.structure / 2)
           + gen.standard_normal(noise_c.shape) * model_sd)
    corner = math.hypot(float(np.quantile(np.linalg.norm(e_c, axis=2).mean(axis=1), CONFIDENCE)), FLOOR_PX)
    noise = float(np.quantile(np.linalg.norm(noise_c, axis=2).mean(axis=1), CONFIDENCE))
    overlap = _overlap_bound(f, H, dst, w_a, h_a, size_b, z, gen)
    return ErrorBound(corner, overlap, noise_px=noise, field_px=float(np.linalg.norm(mu_c, axis=1).mean()),
                      structure_px=math.sqrt(f.structure), sigma_px=math.sqrt(f.sigma2), field=bool(f.field),
                      n_points=n)


class _Linearised:
    """The first-order model of the error of ``H`` at image a's points: H's 8 parameters and, when
    BIC prefers it, a smooth field of model violation (lens, relief), fitted to the inliers'
    residuals with the noise, the local structure and the parameters' covariance."""

    def __init__(self, H, src, dst, w_a: float, h_a: float):
        n = len(src)
        # Coordinates of a with the corners at radius 1 (well conditioned for the field's monomials).
        self.H, self.c0, self.s = H, np.array([(w_a - 1) / 2, (h_a - 1) / 2]), math.hypot(w_a, h_a) / 2
        c0, s = self.c0, self.s
        Ta = np.array([[1 / s, 0, -c0[0] / s], [0, 1 / s, -c0[1] / s], [0, 0, 1]])
        Hn = H @ np.linalg.inv(Ta)
        self.Hn = Hn = Hn / np.linalg.norm(Hn)
        u = (src - c0) / s
        Jh, x = _h_jacobian(Hn, u)
        r = (dst - x).reshape(-1)
        Bf = np.einsum("nij,njk->nik", _point_jacobian(H, src), _field_basis(u))
        A0 = Jh.reshape(2 * n, 9)
        A1 = np.concatenate([Jh, Bf], axis=2).reshape(2 * n, -1)
        k_f = Bf.shape[2]
        sigma0_2 = float(r @ r) / max(2 * n - 8, 1)
        prior = np.concatenate([np.zeros(9), np.full(k_f, sigma0_2 / FIELD_PRIOR_PX**2)])
        th0, cov0, res0, _ = _solve(A0, r, np.zeros(9))
        th1, cov1, res1, _ = _solve(A1, r, prior)
        rss0, rss1 = float(res0 @ res0), float(res1 @ res1)
        # BIC: 2N log(RSS0 / RSS1) against the field's parameters times log(2N).
        field = rss1 > 0 and 2 * n * math.log(max(rss0, 1e-300) / max(rss1, 1e-300)) > k_f * math.log(2 * n)
        theta, cov, res = (th1, cov1, res1) if field else (th0, cov0, res0)
        dof = max(2 * n - (8 + (k_f if field else 0)), 1)
        res2 = res.reshape(n, 2)
        self.structure = _structure(res2, u)
        total = float((res2**2).sum(axis=1).mean())
        self.sigma2 = max(total - self.structure, 1e-12) / 2 * (2 * n) / dof
        self.field, self.theta, self.cov = field, theta, cov * self.sigma2 * NOISE_INFLATION**2
        self.kappa = FIELD_MODEL_ERROR
        if field:
            self.kappa = max(self.kappa, HOLDOUT_SCALE * _holdout_error(Jh, Bf, r, u, prior, n))

    def design(self, pts):
        """The model's design at image a's points ``pts``: ``(K, 2, parameters)``."""
        uu = (pts - self.c0) / self.s
        Jc, _ = _h_jacobian(self.Hn, uu)
        if not self.field:
            return Jc
        return np.concatenate([Jc, np.einsum("nij,njk->nik", _point_jacobian(self.H, pts), _field_basis(uu))],
                              axis=2)


def _overlap_bound(f: _Linearised, H, dst, w_a, h_a, size_b, z, gen) -> float | None:
    """The bound over the overlap: a's grid points that H maps inside b (or the inliers' box in
    b), from the same parameter draws ``z`` as the corners'; None without an overlap."""
    gx, gy = np.meshgrid(np.linspace(0, w_a - 1, _OVERLAP_GRID[0]), np.linspace(0, h_a - 1, _OVERLAP_GRID[1]))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    gb = apply_homography(H, grid)
    if size_b is not None:
        lo, hi = np.array([-0.5, -0.5]), np.array([size_b[0] - 0.5, size_b[1] - 0.5])
    else:
        lo, hi = dst.min(axis=0), dst.max(axis=0)
    inside = np.isfinite(gb).all(axis=1) & np.all((gb >= lo) & (gb <= hi), axis=1)
    overlap = None
    if inside.any():
        Ag = f.design(grid[inside])
        mu_g = np.einsum("ckp,p->ck", Ag, f.theta)
        # RMS^2 of (mu + A z) over the grid is a quadratic form in z: M = mean(A^T A).
        M = np.einsum("ckp,ckq->pq", Ag, Ag) / len(Ag)
        q = mu_g.reshape(-1) @ Ag.reshape(-1, Ag.shape[2]) / len(Ag)
        ms = (mu_g**2).sum(axis=1).mean() + 2 * z @ q + np.einsum("sp,pq,sq->s", z, M, z)
        model = (f.kappa**2 * (mu_g**2).sum(axis=1).mean() * gen.chisquare(2, SAMPLES) / 2) if f.field else 0.0
        overlap = float(np.sqrt(np.quantile(np.maximum(ms, 0.0) + f.structure + model, CONFIDENCE) + FLOOR_PX**2))
    return overlap


def chance_support(n_points: int, n_inliers: int, threshold: float, area_b: float) -> float:
    """log10 of the number of false alarms of a homography with ``n_inliers`` of ``n_points``
    correspondences within ``threshold`` px in an image b of ``area_b`` px^2.

    ``NFA = (n - 4) C(n, k) C(k, 4) p^(k - 4)``, ``p = pi t^2 / area`` (Moisan, Moulon and
    Monasse, IPOL 2012, eq. 7): how many models as well supported random correspondences would
    give; below 0 (NFA < 1) the support is meaningful.
    """
    n, k = int(n_points), int(n_inliers)
    if k <= 4 or n <= 4:
        return math.inf
    p = min(1.0, math.pi * float(threshold) ** 2 / max(float(area_b), 1.0))
    if p >= 1.0:
        return math.inf
    lg = math.lgamma
    log_c = lambda a, b: (lg(a + 1) - lg(b + 1) - lg(a - b + 1)) / math.log(10)  # noqa: E731
    return math.log10(n - 4) + log_c(n, k) + log_c(k, 4) + (k - 4) * math.log10(p)
