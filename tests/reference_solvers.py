"""Numpy references of homog's solvers, for the tests only: the 4-point solver, the weighted DLT
(by SVD), Levenberg-Marquardt and the covariance, written independently of the compiled code
that :mod:`homog_cli.solvers` and the estimator run, so that the two can be compared.

All arithmetic is float64. Conventions (direction of ``H``, pixel centres, scale of ``H``) are
those of :mod:`homog_cli.geometry`. Nothing here knows about images, files or the command line.

References
----------
R. Hartley and A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., 2004:
Alg. 4.1/4.2 (DLT, normalisation), Sec. 4.2.5 and A6 (Levenberg-Marquardt), Sec. 5.2
(covariance of the estimated transformation).

Only the arithmetic is here: inputs are taken as valid (the public solvers check them, and the
tests of bad input call those).
"""

from __future__ import annotations

import numpy as np

from homog_cli.geometry import hartley_normalization, image_corners, normalize_homography
from homog_cli.solvers import (
    _forward,
    _refine_numpy,
    _similarity_normalise,
    _tangent_basis,
)

# |sin| of the angle below which three points of a minimal sample count as collinear.
_COLLINEAR_SIN = 1e-6
# Triples of a 4-point sample whose orientations must agree between src and dst.
_TRIPLES = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])


def _triple_orientation(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed doubled areas of the four triples of ``(B, 4, 2)`` samples and a collinearity flag."""
    a = p[:, _TRIPLES[:, 0]]
    b = p[:, _TRIPLES[:, 1]]
    c = p[:, _TRIPLES[:, 2]]
    e1 = b - a
    e2 = c - a
    cross = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    scale = np.sqrt((e1**2).sum(-1) * (e2**2).sum(-1))
    # A repeated point gives scale 0 and counts as collinear as well.
    collinear = np.abs(cross) <= _COLLINEAR_SIN * scale
    return cross, collinear.any(axis=1)


def sample_is_valid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The minimal-sample screen in numpy (collinear triples, orientation flips)."""
    cs, col_s = _triple_orientation(src)
    cd, col_d = _triple_orientation(dst)
    consistent = (np.sign(cs) == np.sign(cd)).all(axis=1)
    return ~col_s & ~col_d & consistent


def solve_4pt(src, dst, *, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The 4-point solver in numpy (batched 8x8 solve, per-sample similarity normalisation)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    single = src.ndim == 2
    if single:
        src, dst = src[None], dst[None]
    B = src.shape[0]
    valid = sample_is_valid(src, dst) if check else np.isfinite(src).all((1, 2)) & np.isfinite(dst).all((1, 2))
    H = np.full((B, 3, 3), np.nan)
    idx = np.flatnonzero(valid)
    if idx.size:
        # Each sample is brought to its own similarity frame (centroid at 0, mean distance
        # sqrt(2)) so that the system is well conditioned for pixel coordinates too.
        s, Ts = _similarity_normalise(src[idx])
        d, Td = _similarity_normalise(dst[idx])
        u1, v1 = s[..., 0], s[..., 1]
        u2, v2 = d[..., 0], d[..., 1]
        n = idx.size
        A = np.zeros((n, 8, 8))
        one = np.ones_like(u1)
        A[:, 0::2, 0] = u1
        A[:, 0::2, 1] = v1
        A[:, 0::2, 2] = one
        A[:, 0::2, 6] = -u1 * u2
        A[:, 0::2, 7] = -v1 * u2
        A[:, 1::2, 3] = u1
        A[:, 1::2, 4] = v1
        A[:, 1::2, 5] = one
        A[:, 1::2, 6] = -u1 * v2
        A[:, 1::2, 7] = -v1 * v2
        rhs = np.empty((n, 8))
        rhs[:, 0::2] = u2
        rhs[:, 1::2] = v2
        # A singular system (true h33 = 0 at the origin) is flagged by its determinant against
        # Hadamard's bound, so that one bad sample cannot make the batched solve raise.
        sign, logdet = np.linalg.slogdet(A)
        hadamard = 0.5 * np.log((A**2).sum(axis=2)).sum(axis=1)
        ok = (sign != 0) & (logdet - hadamard > np.log(1e-13))
        h = np.full((n, 8), np.nan)
        if ok.any():
            h[ok] = np.linalg.solve(A[ok], rhs[ok][..., None])[..., 0]
        Hn = np.concatenate([h, np.ones((n, 1))], axis=1).reshape(n, 3, 3)
        Hn = normalize_homography(np.linalg.inv(Td) @ Hn @ Ts)
        good = ok & np.isfinite(Hn).all(axis=(1, 2))
        H[idx[good]] = Hn[good]
        valid[idx[~good]] = False
    return (H[0], bool(valid[0])) if single else (H, valid)


def _dlt_normalised(xs: np.ndarray, xd: np.ndarray, sqrt_w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """DLT on already-normalised points; returns the 9-vector and the singular values."""
    n = xs.shape[0]
    A = np.zeros((2 * n, 9))
    x, y = xs[:, 0], xs[:, 1]
    u, v = xd[:, 0], xd[:, 1]
    A[0::2, 0] = -x
    A[0::2, 1] = -y
    A[0::2, 2] = -1
    A[0::2, 6] = u * x
    A[0::2, 7] = u * y
    A[0::2, 8] = u
    A[1::2, 3] = -x
    A[1::2, 4] = -y
    A[1::2, 5] = -1
    A[1::2, 6] = v * x
    A[1::2, 7] = v * y
    A[1::2, 8] = v
    if sqrt_w is not None:
        A *= np.repeat(sqrt_w, 2)[:, None]
    if A.shape[0] < 9:  # N = 4: pad so the SVD returns the whole 9-dimensional right basis
        A = np.vstack([A, np.zeros((9 - A.shape[0], 9))])
    _, s, vt = np.linalg.svd(A, full_matrices=False)
    return vt[-1], s


def dlt(src, dst, weights=None) -> np.ndarray:
    """The normalised weighted DLT in numpy, by SVD of the design matrix (H&Z Alg. 4.2)."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    sqrt_w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        keep = w > 0
        src, dst, w = src[keep], dst[keep], w[keep]
        sqrt_w = np.sqrt(w / w.max())
    Ta, xs = hartley_normalization(src)
    Tb, xd = hartley_normalization(dst)
    h, _ = _dlt_normalised(xs, xd, sqrt_w)
    Hn = h.reshape(3, 3)
    H = np.linalg.inv(Tb) @ Hn @ Ta
    return normalize_homography(H)


# ----------------------------------------------------------------------------- refinement
def refine_homography(H, src, dst, *, weights=None, loss: str = "transfer", max_iters: int = 30) -> np.ndarray:
    """Levenberg-Marquardt in numpy (homog_cli.solvers' symmetric-cost code, here for the one-way
    cost too), against which the compiled one-way refinement is compared."""
    H = np.asarray(H, dtype=np.float64)
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    sw = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        keep = w > 0
        src, dst, sw = src[keep], dst[keep], np.sqrt(w[keep])
    Ta, xs = hartley_normalization(src)
    Tb, xd = hartley_normalization(dst)
    return _refine_numpy(H, xs, xd, Ta, Tb, sw, loss, int(max_iters))


# ----------------------------------------------------------------------------- covariance
def corner_covariance(H, src, dst, width: float, height: float, *, sigma: float | None = None) -> np.ndarray:
    """First-order corner covariance in numpy (tangent-space Jacobians, H&Z Sec. 5.2), against
    which the compiled one is compared."""
    H = np.asarray(H, dtype=np.float64)
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    n = src.shape[0]
    Ta, xs = hartley_normalization(src)
    Tb, xd = hartley_normalization(dst)
    h = (Tb @ H @ np.linalg.inv(Ta)).ravel()
    h /= np.linalg.norm(h)
    Bt = _tangent_basis(h)
    r, J = _forward(h, xs, xd, True)
    Jt = J @ Bt
    s_b = Tb[0, 0]
    if sigma is None:
        sigma = float(np.sqrt((r @ r) / (2 * n - 8))) / s_b
    JtJ_inv = np.linalg.inv(Jt.T @ Jt)
    corners = image_corners(width, height)
    cn = corners @ Ta[:2, :2].T + Ta[:2, 2]
    _, Jc = _forward(h, cn, np.zeros_like(cn), True)
    Jc = (Jc @ Bt).reshape(4, 2, 8)
    # Residuals and corner positions are both in b's normalised units, so s_b cancels.
    return sigma**2 * np.einsum("cij,jk,clk->cil", Jc, JtJ_inv, Jc)

