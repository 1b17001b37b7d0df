"""Homography solvers: the minimal 4-point solver, the normalised weighted DLT, non-linear
refinement and the covariance of the estimate.

These are the documented entry points over the compiled code the estimator runs
(:mod:`homog_cli._kernels`): one implementation. Here the inputs are checked and normalised, and
the results brought back to pixels; the kernels do the arithmetic. The one exception is
``refine_homography(loss="symmetric")``, a cost the estimator never uses, written here in numpy.
All arithmetic is float64. Conventions (direction of ``H``, pixel centres, scale of ``H``) are
those of :mod:`homog_cli.geometry`. Nothing here knows about images, files or the command line.

References
----------
R. Hartley and A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., 2004:
Alg. 4.1/4.2 (DLT, normalisation), Sec. 4.2.5 and A6 (Levenberg-Marquardt), Sec. 5.2
(covariance of the estimated transformation).
"""

from __future__ import annotations

import numpy as np

from . import _kernels as K
from .errors import EstimationError, InvalidInputError
from .geometry import (
    check_homography,
    check_point_pairs,
    hartley_normalization,
    image_corners,
    normalize_homography,
)

__all__ = [
    "sample_is_valid",
    "solve_4pt",
    "dlt",
    "refine_homography",
    "corner_covariance",
    "corner_uncertainty",
]

def sample_is_valid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Screen minimal samples before solving: ``(B, 4, 2), (B, 4, 2) -> (B,)`` bool.

    A sample is rejected when any three of its points are collinear (or repeated) in either
    image, or when the orientation of a triple differs between the images. A homography between
    two views of the same side of a plane keeps the orientation of every triple (the points are
    all in front of the camera and the map does not mirror), so a flip means the sample holds an
    outlier or straddles the horizon (Chum and Matas; the same test as OpenCV's USAC sample check).
    Three points are collinear when the sine of their angle is at most 1e-6.
    """
    src = np.asarray(src)
    dst = np.asarray(dst)
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 2):
        raise InvalidInputError(f"sample_is_valid: expected src and dst of shape (B, 4, 2), got {src.shape} and "
                                f"{dst.shape}")
    return K.screen_4pt_batch(src, dst)


def _similarity_normalise(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample Hartley normalisation of ``(B, 4, 2)`` points: the points and ``(B, 3, 3)`` T."""
    c = p.mean(axis=1, keepdims=True)
    q = p - c
    scale = np.sqrt(2.0) / np.sqrt((q**2).sum(-1)).mean(axis=1)
    T = np.zeros((p.shape[0], 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = scale
    T[:, :2, 2] = -scale[:, None] * c[:, 0, :]
    T[:, 2, 2] = 1.0
    return q * scale[:, None, None], T


def solve_4pt(src, dst, *, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Minimal 4-point homography, vectorised over a batch of samples.

    Solved through the projective bases the four points define, as the estimator's loop does:
    with ``P = [p1 p2 p3]`` (homogeneous source points as columns), ``c = adj(P) p4`` and the
    same ``Q``, ``d`` for the destination points, ``H ~ Q diag(d_i / c_i) adj(P)`` (Hartley &
    Zisserman, Sec. 2.3 and Exercise 2.4): no elimination and no ``h33 = 1`` assumption, so a true
    homography with ``h33 = 0`` is solved too. Each sample is first brought to its own similarity
    frame (centroid at 0, mean distance sqrt(2)) for conditioning.

    Parameters
    ----------
    src, dst : (B, 4, 2) or (4, 2) array
        Sample points in a and b, px or any units.
    check : bool
        Screen samples with :func:`sample_is_valid` first (collinear triples, repeated points,
        inconsistent orientation).

    Returns
    -------
    H : (B, 3, 3) or (3, 3) array
        ``H[i]`` maps ``src[i]`` to ``dst[i]``; entries of invalid samples are NaN.
    valid : (B,) bool array or bool
        False for a screened-out sample or a singular system. Degenerate samples are flagged,
        never raised.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    single = src.ndim == 2
    if single:
        src, dst = src[None], dst[None]
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 2):
        raise InvalidInputError(f"solve_4pt: expected src and dst of shape (B, 4, 2), got {src.shape} and {dst.shape}")
    B = src.shape[0]
    finite = np.isfinite(src).all((1, 2)) & np.isfinite(dst).all((1, 2))
    # Each sample is brought to its own similarity frame (centroid at 0, mean distance sqrt(2))
    # so that the system is well conditioned for pixel coordinates too; a similarity keeps
    # collinearity and orientation, so the screen gives the same answer there.
    with np.errstate(all="ignore"):
        s, Ts = _similarity_normalise(np.where(finite[:, None, None], src, 0.0))
        d, Td = _similarity_normalise(np.where(finite[:, None, None], dst, 0.0))
    usable = finite & np.isfinite(s).all((1, 2)) & np.isfinite(d).all((1, 2))
    s[~usable] = 0.0
    d[~usable] = 0.0
    M, ok = K.solve_4pt_batch(s, d, bool(check))
    valid = ok & usable
    H = np.full((B, 3, 3), np.nan)
    idx = np.flatnonzero(valid)
    if idx.size:
        with np.errstate(all="ignore"):
            Hn = normalize_homography(np.linalg.inv(Td[idx]) @ M[idx] @ Ts[idx])
        good = np.isfinite(Hn).all(axis=(1, 2))
        H[idx[good]] = Hn[good]
        valid[idx[~good]] = False
    return (H[0], bool(valid[0])) if single else (H, valid)


def dlt(src, dst, weights=None) -> np.ndarray:
    """Normalised (weighted) direct linear transform for N >= 4 correspondences.

    Minimises the algebraic error ``sum_i w_i ||x'_i x (H x_i)||^2`` over ``||h|| = 1`` (the
    smallest eigenvector of the 9x9 normal matrix, the estimator's local optimisation), in
    Hartley-normalised coordinates, so a true ``H`` with ``h33 = 0`` is found as well.

    Parameters
    ----------
    src, dst : (N, 2) array
        Corresponding points in a and b.
    weights : (N,) array, optional
        Non-negative weights (IRLS, MAGSAC++ weights); zero drops a point.

    Returns
    -------
    H : (3, 3) array
        Maps src to dst, scaled by :func:`~homog_cli.geometry.normalize_homography`.

    Raises
    ------
    InvalidInputError
        On bad shapes, non-finite values or negative weights.
    EstimationError
        If fewer than 4 points carry weight, or the points are degenerate (coincident or
        collinear, so that the solution is not unique).

    References
    ----------
    Hartley & Zisserman, 2nd ed., Alg. 4.2.
    """
    src, dst = check_point_pairs(src, dst, min_count=4)
    w = np.ones(src.shape[0])
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (src.shape[0],) or not np.isfinite(w).all() or (w < 0).any():
            raise InvalidInputError(f"weights: expected {src.shape[0]} finite non-negative values, got shape {w.shape}")
        keep = w > 0
        if keep.sum() < 4:
            raise EstimationError("fewer than 4 points carry weight", n_points=src.shape[0], n_weighted=int(keep.sum()))
        src, dst, w = src[keep], dst[keep], w[keep] / w.max()
    Ta, xs = hartley_normalization(src)
    Tb, xd = hartley_normalization(dst)
    # With a unique solution the null space is one-dimensional: the second-smallest eigenvalue of
    # the normal matrix stays well above zero. Collinear or coincident data leave it near zero.
    Hn = K.dlt_fit(xs, xd, w)
    if Hn is None:
        raise EstimationError("degenerate points: the homography is not unique (collinear or coincident)",
                              n_points=src.shape[0])
    H = np.linalg.inv(Tb) @ Hn @ Ta
    return normalize_homography(H)


# ----------------------------------------------------------------------------- refinement
def _tangent_basis(h: np.ndarray) -> np.ndarray:
    """(9, 8) orthonormal basis of the plane orthogonal to the unit 9-vector ``h``."""
    _, _, vt = np.linalg.svd(h[None, :])
    return vt[1:].T


def _forward(h9: np.ndarray, xs: np.ndarray, xd: np.ndarray, need_jac: bool):
    """One-way residuals in b (2N,) and their Jacobian w.r.t. the 9 entries of H (2N, 9)."""
    H = h9.reshape(3, 3)
    n = xs.shape[0]
    xh = np.concatenate([xs, np.ones((n, 1))], axis=1)
    p = xh @ H.T
    w = p[:, 2]
    u = p[:, 0] / w
    v = p[:, 1] / w
    r = np.empty(2 * n)
    r[0::2] = u - xd[:, 0]
    r[1::2] = v - xd[:, 1]
    if not need_jac:
        return r, None
    J = np.zeros((2 * n, 9))
    xw = xh / w[:, None]
    J[0::2, 0:3] = xw
    J[0::2, 6:9] = -u[:, None] * xw
    J[1::2, 3:6] = xw
    J[1::2, 6:9] = -v[:, None] * xw
    return r, J


def _backward(h9: np.ndarray, xs: np.ndarray, xd: np.ndarray, need_jac: bool):
    """Residuals of ``H^-1`` mapping dst back to src (2N,) and the Jacobian w.r.t. H (2N, 9)."""
    H = h9.reshape(3, 3)
    G = np.linalg.inv(H)
    n = xd.shape[0]
    xh = np.concatenate([xd, np.ones((n, 1))], axis=1)
    q = xh @ G.T
    w = q[:, 2]
    y = q[:, :2] / w[:, None]
    r = (y - xs).reshape(-1)
    if not need_jac:
        return r, None
    # d(H^-1) = -H^-1 dH H^-1, so dq/dH_ij = -G[:, i] q_j.
    dq = -np.einsum("ai,nj->naij", G, q).reshape(n, 3, 9)
    dy = (dq[:, :2, :] - y[:, :, None] * dq[:, 2:3, :]) / w[:, None, None]
    return r, dy.reshape(2 * n, 9)


def _residuals(h9, xs, xd, loss, need_jac):
    r, J = _forward(h9, xs, xd, need_jac)
    if loss == "symmetric":
        rb, Jb = _backward(h9, xs, xd, need_jac)
        r = np.concatenate([r, rb])
        J = np.concatenate([J, Jb]) if need_jac else None
    return r, J


def refine_homography(H, src, dst, *, weights=None, loss: str = "transfer", max_iters: int = 30) -> np.ndarray:
    """Levenberg-Marquardt refinement of ``H`` on (inlier) correspondences.

    Minimises ``sum_i w_i ||pi(H x_i) - x'_i||^2`` (``loss="transfer"``, the one-way reprojection
    error in b) or that plus the backward term ``||pi(H^-1 x'_i) - x_i||^2``
    (``loss="symmetric"``). The 9 entries of ``H`` (in Hartley-normalised coordinates) are updated
    on the tangent plane of the unit sphere, so the minimal 8-parameter update also works for a
    true ``h33 = 0``.

    Parameters
    ----------
    H : (3, 3) array
        Initial estimate, mapping src to dst.
    src, dst : (N, 2) array, N >= 4
    weights : (N,) array, optional
        Non-negative per-point weights.
    loss : {"transfer", "symmetric"}
    max_iters : int
        Levenberg-Marquardt iterations at most.

    Returns
    -------
    H : (3, 3) array
        The refined homography; never worse in the cost than the input (a step that does not
        lower the cost is rejected).

    Raises
    ------
    InvalidInputError
        On bad shapes, values or options.
    EstimationError
        On degenerate points (see :func:`~homog_cli.geometry.hartley_normalization`).

    References
    ----------
    Hartley & Zisserman, 2nd ed., Sec. 4.2.5 and Appendix 6.
    """
    H = check_homography(H)
    src, dst = check_point_pairs(src, dst, min_count=4)
    if loss not in ("transfer", "symmetric"):
        raise InvalidInputError(f"loss: expected 'transfer' or 'symmetric', got {loss!r}")
    if int(max_iters) < 1:
        raise InvalidInputError(f"max_iters: expected >= 1, got {max_iters}")
    sw = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (src.shape[0],) or not np.isfinite(w).all() or (w < 0).any():
            raise InvalidInputError(f"weights: expected {src.shape[0]} finite non-negative values")
        keep = w > 0
        src, dst, w = src[keep], dst[keep], w[keep]
        if src.shape[0] < 4:
            raise EstimationError("fewer than 4 points carry weight", n_weighted=int(src.shape[0]))
        sw = np.sqrt(w)
    Ta, xs = hartley_normalization(src)
    Tb, xd = hartley_normalization(dst)
    if loss == "transfer":
        M = Tb @ H @ np.linalg.inv(Ta)
        M /= np.linalg.norm(M)
        w = np.ones(src.shape[0]) if sw is None else sw**2
        M, _ = K.refine_transfer(xs, xd, w, M, int(max_iters))
        return normalize_homography(np.linalg.inv(Tb) @ M @ Ta)
    # The symmetric cost, in numpy: the estimator never uses it, so there is no compiled twin.
    return _refine_numpy(H, xs, xd, Ta, Tb, sw, loss, int(max_iters))


def _refine_numpy(H, xs, xd, Ta, Tb, sw, loss: str, max_iters: int) -> np.ndarray:
    """Levenberg-Marquardt on the tangent plane of ``||h|| = 1``, in numpy, on Hartley-normalised
    points (``sw``: square roots of the weights, or None); the result in pixels."""
    h = (Tb @ H @ np.linalg.inv(Ta)).ravel()
    h /= np.linalg.norm(h)
    reps = 2 if loss == "symmetric" else 1
    wv = None if sw is None else np.tile(np.repeat(sw, 2), reps)

    def cost_and_jac(hv, need_jac):
        with np.errstate(all="ignore"):
            r, J = _residuals(hv, xs, xd, loss, need_jac)
        if wv is not None:
            r = r * wv
            if J is not None:
                J = J * wv[:, None]
        c = float(r @ r)
        return (c if np.isfinite(c) else np.inf), r, J

    cost, r, J = cost_and_jac(h, True)
    lam = None
    for _ in range(max_iters):
        Bt = _tangent_basis(h)
        Jt = J @ Bt
        JtJ = Jt.T @ Jt
        g = Jt.T @ r
        if lam is None:
            lam = 1e-3 * max(float(np.diag(JtJ).max()), 1e-12)
        improved = False
        for _ in range(10):
            A = JtJ + lam * np.diag(np.maximum(np.diag(JtJ), 1e-12))
            try:
                delta = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            h_new = h + Bt @ delta
            h_new /= np.linalg.norm(h_new)
            new_cost, r_new, J_new = cost_and_jac(h_new, True)
            if new_cost < cost:
                rel = (cost - new_cost) / max(cost, 1e-300)
                h, cost, r, J = h_new, new_cost, r_new, J_new
                lam = max(lam / 10, 1e-15)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-12:
            break
    Hn = h.reshape(3, 3)
    return normalize_homography(np.linalg.inv(Tb) @ Hn @ Ta)


# ----------------------------------------------------------------------------- covariance
def corner_covariance(H, src, dst, width: float, height: float, *, sigma: float | None = None) -> np.ndarray:
    """Covariance of the image-a corners mapped by ``H`` into b, from first-order propagation.

    Models isotropic Gaussian noise of standard deviation ``sigma`` (px) on the dst points, with
    ``H`` the least-squares (transfer-error) estimate on these correspondences:
    ``Sigma_h = sigma^2 (J^T J)^-1`` on the 8-dimensional tangent space of ``h``, then
    ``Sigma_corner = J_c Sigma_h J_c^T`` (Hartley & Zisserman, 2nd ed., Sec. 5.2).

    Parameters
    ----------
    H : (3, 3) array
    src, dst : (N, 2) array, N >= 5
        The inlier correspondences ``H`` was fitted on.
    width, height : float
        Size of image a; the corners are those of :func:`~homog_cli.geometry.image_corners`.
    sigma : float, optional
        Noise level in px. By default it is estimated from the residuals,
        ``sqrt(RSS / (2N - 8))``.

    Returns
    -------
    cov : (4, 2, 2) array
        Per-corner covariance in px^2.

    Raises
    ------
    InvalidInputError
        On bad shapes or values.
    EstimationError
        If ``N < 5`` (no redundancy to estimate the noise) or the points are degenerate.
    """
    H = check_homography(H)
    src, dst = check_point_pairs(src, dst, min_count=4)
    n = src.shape[0]
    if sigma is None and n < 5:
        raise EstimationError("covariance needs at least 5 points to estimate the noise", n_points=n)
    Ta, xs = hartley_normalization(src)
    Tb, xd = hartley_normalization(dst)
    cov = normalised_corner_covariance(H, Ta, xs, Tb, xd, width, height, sigma=sigma)
    if not np.isfinite(cov).all():
        raise EstimationError("degenerate points: the covariance is singular", n_points=n)
    return cov


def normalised_corner_covariance(H, Ta, xs, Tb, xd, width: float, height: float, *,
                                 sigma: float | None = None) -> np.ndarray:
    """:func:`corner_covariance` (px^2, NaN when singular) from points already normalised by the
    similarities ``Ta`` and ``Tb`` (any: first-order propagation does not depend on which), as the
    estimator has them; no checks."""
    M = Tb @ H @ np.linalg.inv(Ta)
    cn = image_corners(width, height) @ Ta[:2, :2].T + Ta[:2, 2]
    s_b = Tb[0, 0]
    sigma2 = -1.0 if sigma is None else float(sigma * s_b) ** 2
    cov = K.corner_covariance(xs, xd, np.ones(xs.shape[0]), M, cn, sigma2)
    # Residuals and corner positions are both in b's normalised units.
    return cov / s_b**2


def corner_uncertainty(cov: np.ndarray) -> float:
    """One number from :func:`corner_covariance`: the largest 1-sigma semi-axis over the corners (px)."""
    return float(np.sqrt(np.linalg.eigvalsh(cov).max()))
