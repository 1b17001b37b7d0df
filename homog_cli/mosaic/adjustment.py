"""Global adjustment of a mosaic: every image's transform into the reference, refined jointly over
every verified pair (bundle adjustment of homographies), so that loops close.

References
----------
M. Brown and D. Lowe, "Automatic panoramic image stitching using invariant features", IJCV 74,
2007, Sec. 4 (bundle adjustment; here with homographies in place of rotations).
B. Triggs, P. McLauchlan, R. Hartley and A. Fitzgibbon, "Bundle adjustment - a modern synthesis",
Vision Algorithms, 2000, Sec. 3.3 (robust cost by reweighting).
D. Marquardt, "An algorithm for least-squares estimation of nonlinear parameters", SIAM J. Appl.
Math. 11, 1963.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import HomogError, InvalidInputError
from .graph import still_connected
from .solver import Blocks, add_block, robust_gauss_newton

__all__ = ["Adjustment", "adjust_transforms", "correspondence_noise", "AUTO_LOSS_FACTOR", "MIN_LOSS_SCALE"]

#: ``loss_scale="auto"``: the soft-L1 scale as a multiple of :func:`correspondence_noise`: tracked
#: correspondences are heavy-tailed, and a loss quadratic out to a fixed scale gives the tail full
#: weight (docs/decisions/008-adjustment-loss.md).
AUTO_LOSS_FACTOR = 0.5
#: px: the smallest automatic loss scale (exact correspondences have no noise to scale by).
MIN_LOSS_SCALE = 1e-3

# The 8 parameters of an image are its A's entries (a, b) in row-major order, A[2, 2] = 1 excluded.
_A_ROW = np.array([0, 0, 0, 1, 1, 1, 2, 2])
_A_COL = np.array([0, 1, 2, 0, 1, 2, 0, 1])
# Rows of the Jacobian formed at once when assembling the normal equations (about 1 kB a row).
_JACOBIAN_CHUNK_ROWS = 32768


@dataclass(frozen=True)
class Adjustment:
    """Outcome of :func:`adjust_transforms`.

    Attributes
    ----------
    transforms : dict
        ``transforms[k]`` maps image k into the reference image (the reference: identity).
    residuals : dict
        ``residuals[(i, j)]``: median distance (px, in the images, see :func:`adjust_transforms`)
        between the two images' points of pair ``(i, j)`` after the adjustment.
    dropped : tuple of (i, j)
        Pairs left out because they disagree with the others (a median residual above
        ``max_residual`` that is not the only link of an image).
    rms_before, rms_after : float
        RMS residual (px) of all correspondences kept, chained and adjusted.
    noise : float or None
        px: :func:`correspondence_noise` of the correspondences (None when a fixed loss scale was
        given).
    loss_scale : float
        px: the soft-L1 scale the adjustment ran with.
    evaluations : int
    n_points : int
        Residual rows (both directions of every correspondence kept).
    """

    transforms: dict
    residuals: dict
    dropped: tuple
    rms_before: float
    rms_after: float
    evaluations: int
    n_points: int
    noise: float | None = None
    loss_scale: float = 1.0

    def to_dict(self) -> dict:
        return {"pairs": len(self.residuals), "points": self.n_points, "rms_before_px": round(self.rms_before, 4),
                "rms_after_px": round(self.rms_after, 4),
                "noise_px": None if self.noise is None else round(self.noise, 4),
                "loss_scale_px": round(self.loss_scale, 4), "evaluations": self.evaluations,
                "dropped": [list(p) for p in self.dropped]}


def _normaliser(w: int, h: int) -> np.ndarray:
    """The similarity that takes an image's centre to 0 and its half long side to 1."""
    s = max(w, h) / 2.0
    return np.array([[1 / s, 0, -(w - 1) / (2 * s)], [0, 1 / s, -(h - 1) / (2 * s)], [0, 0, 1]])


class _Parameters:
    """The unknowns: for each image but the reference, its transform into the reference in
    coordinates normalised per image (:func:`_normaliser`), ``A_k = N_ref T_k N_k^-1`` with
    ``A_k[2, 2] = 1``, 8 numbers each, images in ``slot`` order (sorted ids)."""

    def __init__(self, transforms: dict, reference: int, sizes: list):
        self.reference = reference
        self.free = sorted(k for k in transforms if k != reference)
        self.norm = {k: _normaliser(*sizes[k]) for k in transforms}
        self.slot = {k: s for s, k in enumerate(sorted(transforms))}
        self.free_slots = np.array([self.slot[k] for k in self.free], np.int64)
        #: Column of each slot's first parameter (-1: the reference, which has none).
        self.first = np.full(len(self.slot), -1, np.int64)
        self.first[self.free_slots] = 8 * np.arange(len(self.free))
        #: px per normalised unit of each slot's image.
        self.px = np.array([1.0 / self.norm[k][0, 0] for k in sorted(transforms)])

    def vector(self, transforms: dict) -> np.ndarray:
        """The parameter vector of ``transforms`` (``{k: (3, 3)}`` into the reference)."""
        N_ref = self.norm[self.reference]
        rows = []
        for k in self.free:
            A = N_ref @ transforms[k] @ np.linalg.inv(self.norm[k])
            rows.append((A / A[2, 2]).ravel()[:8])
        return np.concatenate(rows) if rows else np.zeros(0)

    def matrices(self, x: np.ndarray) -> np.ndarray:
        """Every image's A as one ``(n_images, 3, 3)`` array, in ``slot`` order."""
        A = np.tile(np.eye(3), (len(self.slot), 1, 1))
        if len(self.free):
            A[self.free_slots] = np.concatenate([x.reshape(-1, 8), np.ones((len(self.free), 1))],
                                                axis=1).reshape(-1, 3, 3)
        return A

    def transforms(self, x: np.ndarray) -> dict:
        """``{k: (3, 3)}`` into the reference (pixels), scaled to ``T[2, 2] = 1``."""
        A = self.matrices(x)
        N_ref_inv = np.linalg.inv(self.norm[self.reference])
        out = {}
        for k, s in self.slot.items():
            T = N_ref_inv @ A[s] @ self.norm[k]
            out[k] = T / T[2, 2]
        out[self.reference] = np.eye(3)
        return out


class _Problem:
    """The residuals of one set of pairs: both directions of every correspondence, image i's point
    carried into j by ``A_j^-1 A_i`` and compared with its partner there (and back), in pixels of
    the image it lands in.

    Rows are stacked pair by pair, all (i -> j) directions then all (j -> i): the rows of one
    (pair, direction) are contiguous (``starts``, ``ends``), which is what the normal equations
    are assembled from.
    """

    def __init__(self, params: _Parameters, correspondences: dict, pairs: list):
        slot, norm = params.slot, params.norm
        ii, jj, zi, zj, pid = [], [], [], [], []
        for p, (i, j) in enumerate(pairs):
            pa, pb = correspondences[(i, j)]
            m = len(pa)
            ii.append(np.full(m, slot[i]))
            jj.append(np.full(m, slot[j]))
            zi.append(pa @ norm[i][:2, :2].T + norm[i][:2, 2])
            zj.append(pb @ norm[j][:2, :2].T + norm[j][:2, 2])
            pid.append(np.full(m, p))
        ii, jj, zi, zj, pid = (np.concatenate(v) for v in (ii, jj, zi, zj, pid))
        self.params = params
        self.n_pairs = len(pairs)
        self.src = np.concatenate([ii, jj])  # slot of the image each row's point comes from
        self.dst = np.concatenate([jj, ii])  # ... and the image it is carried into
        self.z_src = np.c_[np.concatenate([zi, zj]), np.ones(2 * len(ii))]  # homogeneous, normalised
        self.z_dst = np.concatenate([zj, zi])
        self.scale = params.px[self.dst]
        self.pair = np.concatenate([pid, pid])  # the pair of each row
        group = np.concatenate([pid, pid + len(pairs)])
        self.starts = np.flatnonzero(np.r_[True, np.diff(group) != 0])
        self.ends = np.r_[self.starts[1:], len(group)]

    def _carry(self, x: np.ndarray):
        """``(A^-1 per slot, y)``: ``y = A_dst^-1 A_src z`` (homogeneous) for every row."""
        A = self.params.matrices(x)
        A_inv = np.linalg.inv(A)
        y = np.einsum("mab,mb->ma", A_inv[self.dst], np.einsum("mab,mb->ma", A[self.src], self.z_src))
        return A_inv, y

    def residual(self, x: np.ndarray) -> np.ndarray:
        """All x components (px), then all y components: ``(2 * rows,)``."""
        _, y = self._carry(x)
        r = (y[:, :2] / y[:, 2:] - self.z_dst) * self.scale[:, None]
        return np.concatenate([r[:, 0], r[:, 1]])

    def normal_equations(self, x: np.ndarray, w: np.ndarray, sparse: bool = False) -> tuple:
        """``(J^T W J, J^T W r)`` at ``x``, with ``w`` weighing each row (both components); the
        normal matrix as a dense array, or with ``sparse`` as a ``scipy.sparse`` CSC matrix.

        Every residual involves two images' 8 parameters, so the normal matrix is assembled from
        one 8x8 product per pair and direction instead of a sparse Jacobian (3.6 s an adjustment
        on a 10x10 grid). With ``y = A_dst^-1 A_src z``: ``dy/dA_src[a, b] = A_dst^-1[:, a] z_b``
        and ``dy/dA_dst[a, b] = -A_dst^-1[:, a] y_b``; then the projection's derivative.
        """
        A_inv, y = self._carry(x)
        inv_w = 1.0 / y[:, 2]
        pu, pv = y[:, 0] * inv_w, y[:, 1] * inv_w
        r = np.stack([(pu - self.z_dst[:, 0]) * self.scale, (pv - self.z_dst[:, 1]) * self.scale], axis=1)
        s = self.scale * inv_w
        normal = Blocks(len(x)) if sparse else np.zeros((len(x), len(x)))
        gradient = np.zeros(len(x))
        # The Jacobian is formed a chunk of (pair, direction) groups at a time: its rows take about
        # 1 kB each, which a long sequence's thousands of pairs would otherwise hold at once.
        g0 = 0
        while g0 < len(self.starts):
            g1 = int(np.searchsorted(self.ends, self.starts[g0] + _JACOBIAN_CHUNK_ROWS, side="right"))
            g1 = max(g1, g0 + 1)
            rows = slice(int(self.starts[g0]), int(self.ends[g1 - 1]))
            self._accumulate(normal, gradient, rows, self.starts[g0:g1], self.ends[g0:g1],
                             A_inv, y[rows], pu[rows], pv[rows], s[rows], r[rows], w[rows])
            g0 = g1
        return (normal.matrix() if sparse else normal), gradient

    def _accumulate(self, normal, gradient, rows: slice, starts, ends, A_inv, y, pu, pv, s, r, w) -> None:
        """Add the groups ``starts[k]:ends[k]`` (rows of the whole problem, all inside ``rows``) to
        the normal matrix and gradient; ``y`` .. ``w`` are those rows' values."""
        G = A_inv[self.dst[rows]][:, :, _A_ROW]  # (rows, 3, 8)
        jac = []
        for factor in (self.z_src[rows], -y):  # d/dA_src, then d/dA_dst
            dy = G * factor[:, None, _A_COL]
            J = np.empty((len(y), 2, 8))
            J[:, 0] = s[:, None] * (dy[:, 0] - pu[:, None] * dy[:, 2])
            J[:, 1] = s[:, None] * (dy[:, 1] - pv[:, None] * dy[:, 2])
            jac.append(J)
        J_src, J_dst = jac
        J_src_w, J_dst_w = J_src * w[:, None, None], J_dst * w[:, None, None]
        first = self.params.first
        for g_start, g_end in zip(starts, ends):  # one (pair, direction) at a time: ~2 per verified pair
            s0, s1 = g_start - rows.start, g_end - rows.start
            cs, cd = first[self.src[g_start]], first[self.dst[g_start]]
            Ws, Wd = J_src_w[s0:s1].reshape(-1, 8), J_dst_w[s0:s1].reshape(-1, 8)
            Js, Jd = J_src[s0:s1].reshape(-1, 8), J_dst[s0:s1].reshape(-1, 8)
            rr = r[s0:s1].reshape(-1)
            if cs >= 0:
                add_block(normal, cs, cs, Ws.T @ Js)
                gradient[cs:cs + 8] += Ws.T @ rr
            if cd >= 0:
                add_block(normal, cd, cd, Wd.T @ Jd)
                gradient[cd:cd + 8] += Wd.T @ rr
            if cs >= 0 and cd >= 0:
                C = Ws.T @ Jd
                add_block(normal, cs, cd, C)
                add_block(normal, cd, cs, C.T)

    def pair_medians(self, r: np.ndarray) -> np.ndarray:
        """Median distance (px) of each pair's rows, from a :meth:`residual` vector."""
        M = len(self.pair)
        med = np.zeros(self.n_pairs)
        if M == 0:
            return med
        d = np.hypot(r[:M], r[M:])
        order = np.argsort(self.pair, kind="stable")
        groups = np.split(d[order], np.flatnonzero(np.diff(self.pair[order])) + 1)
        for p, g in zip(np.unique(self.pair[order]), groups):
            med[p] = float(np.median(g))
        return med


def correspondence_noise(correspondences: dict) -> float:
    """Robust noise scale (px) of a mosaic's correspondences: ``1.4826`` times the median absolute
    residual component of every correspondence under its own pair's homography (a normalised DLT
    of the pair's points), pooled over the pairs; the standard deviation of each coordinate if
    the bulk were Gaussian, whatever the tail. Pairs with fewer than 8 points, or degenerate ones,
    are left out; 0.0 when none is left.

    Parameters
    ----------
    correspondences : dict
        ``{(i, j): ((M, 2) points of image i, (M, 2) points of image j)}``.

    References
    ----------
    F. Hampel, "The influence curve and its role in robust estimation", JASA 69, 1974 (the MAD).
    """
    from ..geometry import apply_homography
    from ..solvers import dlt

    parts = []
    for pa, pb in correspondences.values():  # one small fit per pair, not per point
        if len(pa) < 8:
            continue
        try:
            H = dlt(pa, pb)
        except HomogError:
            continue
        parts.append(np.abs(apply_homography(H, pa) - pb).ravel())
    if not parts:
        return 0.0
    r = np.concatenate(parts)
    r = r[np.isfinite(r)]
    return float(1.4826 * np.median(r)) if len(r) else 0.0


def adjust_transforms(transforms: dict, reference: int, correspondences: dict, sizes: list, *,
                      loss_scale: float | str = "auto", max_residual: float = 3.0,
                      max_evaluations: int = 100) -> Adjustment:
    """Adjust every image's transform into the reference jointly over every verified pair.

    Minimises, over the transforms of all images but the reference (8 parameters each, in
    coordinates normalised per image), ``sum rho(|r|^2)`` over both directions of every
    correspondence ``(x_i, x_j)`` of every pair, ``r = pi(T_j^-1 T_i x_i) - x_j`` (and ``i``, ``j``
    swapped): the symmetric transfer error, in pixels of the image it lands in, of the pair's
    homography implied by the two transforms, with ``rho`` the soft-L1 loss
    ``2 f^2 (sqrt(1 + |r|^2 / f^2) - 1)``, ``f = loss_scale`` px. Solved by Levenberg-Marquardt on
    iteratively reweighted normal equations (:func:`~homog_cli.mosaic.solver.robust_gauss_newton`) assembled from the
    analytic Jacobian pair by pair (each residual involves two images, 16 parameters), so a
    hundred images cost about a second; the gauge is fixed by the reference. This is the bundle
    adjustment of Brown and Lowe with homographies in place of rotations. A residual measured in
    the reference frame instead (both points carried there) is cheaper but ill-posed: it shrinks
    as images shrink about the reference, and even divided by the local scale it left a 7x7 grid
    1.9-12 px off where the transfer error leaves 0.2-0.4 px.

    A pair whose median residual stays above ``max_residual`` after the adjustment disagrees with
    the others (a wrong verification, or a second plane): it is dropped and the adjustment rerun,
    unless it is the only link of an image.

    ``loss_scale="auto"`` scales the loss to the data: ``f = AUTO_LOSS_FACTOR`` times
    :func:`correspondence_noise` (at least :data:`MIN_LOSS_SCALE`), which makes the cost nearly
    the sum of distances (an L1 cost) for tracked correspondences, whose errors are heavy-tailed
    (see :data:`AUTO_LOSS_FACTOR` for what that bought on the 10x10 grids).

    Parameters
    ----------
    transforms : dict
        Starting transforms ``{k: (3, 3)}`` of the connected images into the reference (the
        spanning tree's chain).
    reference : int
    correspondences : dict
        ``{(i, j): ((M, 2) points of image i, (M, 2) points of image j)}`` for verified pairs of
        images in ``transforms``.
    sizes : list of (width, height)
    loss_scale : float or "auto"
        px, or scaled to the correspondences' noise (``StitchConfig.adjust_loss_scale``).
    max_residual : float
        px (``StitchConfig.adjust_max_residual``).
    max_evaluations : int
        Residual evaluations at most, per solve.

    Returns
    -------
    Adjustment

    Raises
    ------
    InvalidInputError
        The reference not among the transforms, a pair naming an image that is not, or a
        ``loss_scale`` that is neither a positive number nor ``"auto"``.
    """
    number = isinstance(loss_scale, (int, float)) and not isinstance(loss_scale, bool)
    if not (loss_scale == "auto" if isinstance(loss_scale, str) else number and np.isfinite(loss_scale) and loss_scale > 0):
        raise InvalidInputError(f"adjust_transforms: loss_scale: expected a positive number or 'auto', got {loss_scale!r}")
    if reference not in transforms:
        raise InvalidInputError(f"adjust_transforms: the reference {reference} has no transform")
    for (i, j) in correspondences:
        if i not in transforms or j not in transforms:
            raise InvalidInputError(f"adjust_transforms: pair ({i}, {j}) names an image without a transform")
    pairs = sorted(correspondences)
    if not pairs:
        return Adjustment(transforms={k: np.asarray(T, float) for k, T in transforms.items()}, residuals={},
                          dropped=(), rms_before=0.0, rms_after=0.0, evaluations=0, n_points=0,
                          loss_scale=0.0 if isinstance(loss_scale, str) else float(loss_scale))
    params = _Parameters(transforms, reference, sizes)
    x0 = params.vector(transforms)
    noise = None
    if loss_scale == "auto":
        noise = correspondence_noise({q: correspondences[q] for q in pairs})
        loss_scale = max(MIN_LOSS_SCALE, AUTO_LOSS_FACTOR * noise)
    loss_scale = float(loss_scale)

    def solve(problem, x_start):
        if len(x_start) == 0:
            return x_start, problem.residual(x_start), 0
        return robust_gauss_newton(problem, x_start, loss_scale, max_evaluations)

    problem = _Problem(params, correspondences, pairs)
    x, r1, evaluations = solve(problem, x0)
    med = problem.pair_medians(r1)
    dropped = []
    for p in np.argsort(-med, kind="stable"):  # worst first, never cutting an image off
        if med[p] <= max_residual:
            break
        rest = [q for q in pairs if q != pairs[p] and q not in dropped]
        if still_connected(set(transforms), rest):
            dropped.append(pairs[p])
    if dropped:
        pairs = [q for q in pairs if q not in dropped]
        problem = _Problem(params, correspondences, pairs)
        x, r1, more = solve(problem, x)
        evaluations += more
    r0 = problem.residual(x0)
    med = problem.pair_medians(r1)

    def rms(r):  # per correspondence: sqrt(mean(rx^2 + ry^2))
        return float(np.sqrt(np.mean(r**2) * 2)) if len(r) else 0.0

    return Adjustment(transforms=params.transforms(x), residuals={q: float(med[p]) for p, q in enumerate(pairs)},
                      dropped=tuple(dropped), rms_before=rms(r0), rms_after=rms(r1), evaluations=evaluations,
                      n_points=int(len(problem.pair)), noise=noise, loss_scale=loss_scale)
