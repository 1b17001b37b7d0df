"""Levenberg-Marquardt for the global adjustment (:mod:`homog_cli.mosaic.adjustment`): its normal
equations collected dense or as sparse 8x8 blocks, and the damped solve.

References
----------
D. Marquardt, "An algorithm for least-squares estimation of nonlinear parameters", SIAM J. Appl.
Math. 11, 1963. X. S. Li, "An overview of SuperLU", ACM TOMS 31(3), 2005.
"""

from __future__ import annotations

import numpy as np

# Above this many parameters (8 an image) the normal matrix is solved sparse: a dense one of a
# 400-frame sequence holds 82 MB, three times over while damped and factored, where its nonzero
# blocks (one per image and per verified pair) hold a few MB. Below it, numpy's dense solve is
# quicker than importing scipy (0.35 s).
SPARSE_ABOVE_PARAMETERS = 1024


class Blocks:
    """A symmetric normal matrix collected as 8x8 blocks, summed into a sparse matrix at the end."""

    _ROWS = np.repeat(np.arange(8), 8)
    _COLS = np.tile(np.arange(8), 8)

    def __init__(self, n: int):
        self.n, self.rows, self.cols, self.values = n, [], [], []

    def add(self, r0: int, c0: int, block: np.ndarray) -> None:
        self.rows.append(self._ROWS + r0)
        self.cols.append(self._COLS + c0)
        self.values.append(block.ravel())

    def matrix(self):
        from scipy.sparse import coo_matrix

        if not self.values:
            return coo_matrix((self.n, self.n)).tocsc()
        return coo_matrix((np.concatenate(self.values), (np.concatenate(self.rows), np.concatenate(self.cols))),
                          shape=(self.n, self.n)).tocsc()  # duplicates (a block's terms) are summed


def add_block(normal, r0: int, c0: int, block: np.ndarray) -> None:
    """Add an 8x8 ``block`` at row ``r0``, column ``c0`` of a dense array or of :class:`Blocks`."""
    if isinstance(normal, Blocks):
        normal.add(r0, c0, block)
    else:
        normal[r0:r0 + 8, c0:c0 + 8] += block


def _damped_step(normal, d: np.ndarray, lam: float, gradient: np.ndarray, damped) -> np.ndarray | None:
    """``(normal + lam diag(d))^-1 (-gradient)``, or None when that matrix is singular; ``damped``
    is the dense matrix to form it in (None for a sparse ``normal``: SuperLU, column-reordered)."""
    if damped is None:
        from scipy.sparse import diags
        from scipy.sparse.linalg import splu

        try:
            return splu((normal + diags(lam * d)).tocsc()).solve(-gradient)
        except RuntimeError:  # "Factor is exactly singular"
            return None
    np.copyto(damped, normal)
    damped[np.diag_indices_from(damped)] += lam * d
    try:
        return np.linalg.solve(damped, -gradient)
    except np.linalg.LinAlgError:
        return None


def robust_gauss_newton(problem, x: np.ndarray, loss_scale: float, max_evaluations: int):
    """Levenberg-Marquardt on iteratively reweighted least squares for the soft-L1 cost of
    :func:`~homog_cli.mosaic.adjust_transforms` (one weight per row's (x, y) pair): ``(x, residuals,
    evaluations)``. ``problem`` has ``residual(x)`` (all x components, then all y) and
    ``normal_equations(x, w, sparse)``.

    Each step solves ``(J^T W J + lambda diag(J^T W J)) dx = -J^T W r`` with the weights
    ``w = 1 / sqrt(1 + |r|^2 / f^2)`` of each correspondence (the soft-L1 loss's IRLS weights;
    Triggs et al. 2000, Sec. 3.3), accepts it when the robust cost drops and adapts lambda
    (Marquardt 1963). SciPy's ``least_squares`` with a sparse Jacobian spent hundreds of LSMR
    iterations a step (0.6 s on a 5x5 grid, where this takes 0.1 s): the normal matrix is small (8
    rows an image), so it is formed and solved directly: dense up to
    :data:`SPARSE_ABOVE_PARAMETERS`, above as a sparse matrix factored by SuperLU (X. S. Li,
    "An overview of SuperLU", ACM TOMS 31(3), 2005), whose nonzero blocks grow with the images and
    pairs, not with their square.
    """
    f2 = loss_scale**2

    def cost(r):
        m = len(r) // 2
        return float(np.sum(2 * f2 * (np.sqrt(1 + (r[:m] ** 2 + r[m:] ** 2) / f2) - 1)))

    r = problem.residual(x)
    c = cost(r)
    evaluations, lam = 1, 1e-4
    sparse = len(x) > SPARSE_ABOVE_PARAMETERS
    damped = None if sparse else np.empty((len(x), len(x)))  # one matrix for every try
    while evaluations < max_evaluations:
        m = len(r) // 2
        w = 1.0 / np.sqrt(1 + (r[:m] ** 2 + r[m:] ** 2) / f2)
        normal = None  # the last step's matrix goes before the next is formed
        normal, gradient = problem.normal_equations(x, w, sparse=sparse)
        d = normal.diagonal().copy()
        d[d <= 0] = 1.0
        improved = done = False
        while evaluations < max_evaluations and lam < 1e10:
            step = _damped_step(normal, d, lam, gradient, damped)
            if step is None:
                lam *= 10
                continue
            r_new = problem.residual(x + step)
            evaluations += 1
            c_new = cost(r_new)
            if np.isfinite(c_new) and c_new < c:
                improved = True
                done = c - c_new <= 1e-10 * c or np.linalg.norm(step) <= 1e-10 * (1 + np.linalg.norm(x))
                x, r, c = x + step, r_new, c_new
                lam = max(lam / 10, 1e-12)
                break
            lam *= 10
        if not improved or done:
            break
    return x, r, evaluations
