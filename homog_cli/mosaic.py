"""Many images of one plane: candidate pairs, pairwise verification, global adjustment, the
transforms into one canvas.

:func:`stitch_images` detects features once per image, chooses which pairs to verify
(:func:`candidate_pairs`: every pair of a few images, the pairs the features vote for among many),
verifies them with :func:`homog_cli.pipeline.align_pair` (on a process pool or a dask cluster if
asked), adds the pairs that the verified ones place over each other, chains the images to a
reference along the maximum spanning tree of verified inlier counts, adjusts every transform
jointly over every verified pair (:func:`adjust_transforms`) so that loops close, and hands the
pixels to :mod:`homog_cli.stitching` for composition.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from . import SCHEMA_VERSION, __version__
from .config import Config
from .errors import EstimationError, HomogError, InvalidInputError, StitchError
from .features import Keypoints, detect, image_votes, match, to_grey
from .pipeline import align_pair, tracking_corners

__all__ = ["Adjustment", "StitchResult", "adjust_transforms", "candidate_pairs", "stitch_images"]


@dataclass(frozen=True)
class StitchResult:
    """Outcome of :func:`stitch_images`.

    Attributes
    ----------
    pano : (h, w, 4) uint8 BGRA array
        Alpha = union of the footprints.
    transforms : list of (3, 3) arrays or None
        ``transforms[i]`` maps image i into ``pano``; None for an image left out.
    reference : int
    used, skipped : tuple of int
        Images in the mosaic, and those that connect to nothing (only with ``partial``).
    edges : tuple of dict
        Every pair tried: ``i``, ``j``, verdict, inliers, why it was tried (``candidate``:
        ``all``, ``votes`` or ``overlap``), whether the spanning tree used it, and after the
        adjustment its median residual (``residual_px``) and whether it was kept.
    timings : dict
    adjustment : dict or None
        What :func:`adjust_transforms` did (:meth:`Adjustment.to_dict`), None when it did not run.
    """

    pano: np.ndarray
    transforms: list
    reference: int
    used: tuple
    skipped: tuple
    edges: tuple
    timings: dict
    adjustment: dict | None = None

    def to_dict(self, names: list[str] | None = None) -> dict:
        names = names or [str(i) for i in range(len(self.transforms))]
        return {
            "canvas": {"width": int(self.pano.shape[1]), "height": int(self.pano.shape[0])},
            "reference": names[self.reference],
            "transforms": [{"image": names[i], "H": self.transforms[i].tolist()} for i in self.used],
            "skipped": [names[i] for i in self.skipped],
            "pairs": [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in self.edges],
            "timings": {k: round(float(v), 3) for k, v in self.timings.items()},
            "adjustment": self.adjustment,
            "schema_version": SCHEMA_VERSION, "version": __version__,
        }


def _best_pair(k: int, edges: list, names: list) -> dict | None:
    """The pair of image ``k`` that came closest to verification: best verdict, then most inliers."""
    rank = {"ok": 2, "suspect": 1, "failed": 0}
    mine = [e for e in edges if k in (e["i"], e["j"])]
    if not mine:
        return None
    e = max(mine, key=lambda e: (rank.get(e["verdict"], 0), e["n_inliers"]))
    best = {"with": names[e["j"] if e["i"] == k else e["i"]], "verdict": e["verdict"], "n_inliers": e["n_inliers"]}
    if e.get("reasons"):
        best["reasons"] = list(e["reasons"])
    if e.get("error"):
        best["error"] = e["error"]
    return best


def _describe(u: dict) -> str:
    b = u["best"]
    if b is None:
        return f"{u['image']} (no pair tried)"
    why = "; ".join(b.get("reasons") or []) or b.get("error") or ""
    return f"{u['image']} (best pair with {b['with']}: {b['verdict']}, {b['n_inliers']} inliers" + \
        (f": {why})" if why else ")")


def _spanning_tree(n: int, weights: dict, root: int):
    """Maximum spanning tree from ``root`` (Prim) over ``weights[(i, j)] > 0``: parent of each node."""
    import heapq

    parent = {root: None}
    adj = {}
    for (i, j), w in weights.items():
        adj.setdefault(i, []).append((w, j))
        adj.setdefault(j, []).append((w, i))
    # Ties broken by the node indices, so that the tree does not depend on dict order.
    heap = [(-w, root, v) for w, v in adj.get(root, [])]
    heapq.heapify(heap)
    while heap:
        _, u, v = heapq.heappop(heap)
        if v in parent:
            continue
        parent[v] = u
        for w, x in adj.get(v, []):
            if x not in parent:
                heapq.heappush(heap, (-w, v, x))
    return parent


def _chain(parent: dict, reference: int, H_pair: dict) -> dict:
    """Transforms into the reference along the tree: ``T[child] = T[parent] @ H(child -> parent)``."""
    T = {reference: np.eye(3)}
    children = {}
    for c, p in parent.items():
        if p is not None:
            children.setdefault(p, []).append(c)
    stack = [reference]
    while stack:
        p = stack.pop()
        for c in sorted(children.get(p, [])):
            T[c] = T[p] @ (np.linalg.inv(H_pair[(p, c)]) if (p, c) in H_pair else H_pair[(c, p)])
            stack.append(c)
    return T


def candidate_pairs(votes: np.ndarray, max_partners: int = 12, min_votes: int = 12, min_partners: int = 2) -> list:
    """The pairs ``(i, j)``, ``i < j``, worth verifying, from :func:`~homog_cli.features.image_votes`.

    With at most ``max_partners + 1`` images, every pair. Otherwise each image keeps the images
    its pair score (votes both ways) ranks highest: at most ``max_partners`` of them with at least
    ``min_votes``, and its best ``min_partners`` whatever their score (an image with weak votes
    still gets tried, and escalated if it connects to nothing). A pair is verified when either
    image keeps it, so the number of pairs grows with the images' neighbours, not their square.

    Raises
    ------
    InvalidInputError
        A non-square vote matrix.
    """
    votes = np.asarray(votes)
    if votes.ndim != 2 or votes.shape[0] != votes.shape[1]:
        raise InvalidInputError(f"candidate_pairs: expected a square vote matrix, got shape {votes.shape}")
    n = votes.shape[0]
    if n <= max_partners + 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    S = votes + votes.T
    np.fill_diagonal(S, -1)
    keep = set()
    for i in range(n):
        order = np.argsort(-S[i], kind="stable")
        order = order[order != i]
        strong = [j for j in order[:max_partners] if S[i, j] >= min_votes]
        for j in list(order[:min_partners]) + strong:
            keep.add((min(i, int(j)), max(i, int(j))))
    return sorted(keep)


# ----------------------------------------------------------------------------- global adjustment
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
    evaluations : int
    """

    transforms: dict
    residuals: dict
    dropped: tuple
    rms_before: float
    rms_after: float
    evaluations: int
    n_points: int

    def to_dict(self) -> dict:
        return {"pairs": len(self.residuals), "points": self.n_points, "rms_before_px": round(self.rms_before, 4),
                "rms_after_px": round(self.rms_after, 4), "evaluations": self.evaluations,
                "dropped": [list(p) for p in self.dropped]}


def _normaliser(w: int, h: int) -> np.ndarray:
    s = max(w, h) / 2.0
    return np.array([[1 / s, 0, -(w - 1) / (2 * s)], [0, 1 / s, -(h - 1) / (2 * s)], [0, 0, 1]])


def _project(A: np.ndarray, z: np.ndarray):
    """``pi(A_m z_m)`` for (M, 3, 3) matrices and (M, 2) points, with the denominators."""
    w = A[:, 2, 0] * z[:, 0] + A[:, 2, 1] * z[:, 1] + A[:, 2, 2]
    u = (A[:, 0, 0] * z[:, 0] + A[:, 0, 1] * z[:, 1] + A[:, 0, 2]) / w
    v = (A[:, 1, 0] * z[:, 0] + A[:, 1, 1] * z[:, 1] + A[:, 1, 2]) / w
    return u, v, w


def adjust_transforms(transforms: dict, reference: int, correspondences: dict, sizes: list, *,
                      f_scale: float = 1.0, max_residual: float = 3.0, max_nfev: int = 100) -> Adjustment:
    """Adjust every image's transform into the reference jointly over every verified pair.

    Minimises, over the transforms of all images but the reference (8 parameters each, in
    coordinates normalised per image), ``sum rho(|r|^2)`` over both directions of every
    correspondence ``(x_i, x_j)`` of every pair, ``r = pi(T_j^-1 T_i x_i) - x_j`` (and ``i``, ``j``
    swapped): the symmetric transfer error, in pixels of the image it lands in, of the pair's
    homography implied by the two transforms, with ``rho`` the soft-L1 loss
    ``2 f^2 (sqrt(1 + |r|^2 / f^2) - 1)``, ``f = f_scale`` px. Solved by Levenberg-Marquardt on
    iteratively reweighted normal equations (:func:`_robust_gauss_newton`) assembled from the
    analytic Jacobian pair by pair (each residual involves two images, 16 parameters), so a
    hundred images cost about a second; the gauge is fixed by the reference. This is the bundle
    adjustment of Brown and Lowe ("Automatic panoramic image stitching", IJCV 2007, Sec. 4) with
    homographies in place of rotations. A residual measured in the reference frame instead (both
    points carried there) is cheaper but ill-posed: it shrinks as images shrink about the
    reference, and even divided by the local scale it left a 7x7 grid 1.9-12 px off where the
    transfer error leaves 0.2-0.4 px.

    A pair whose median residual stays above ``max_residual`` after the adjustment disagrees with
    the others (a wrong verification, or a second plane): it is dropped and the adjustment rerun,
    unless it is the only link of an image.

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

    Returns
    -------
    Adjustment

    Raises
    ------
    InvalidInputError
        The reference not among the transforms, or a pair naming an image that is not.
    """
    if reference not in transforms:
        raise InvalidInputError(f"adjust_transforms: the reference {reference} has no transform")
    for (i, j) in correspondences:
        if i not in transforms or j not in transforms:
            raise InvalidInputError(f"adjust_transforms: pair ({i}, {j}) names an image without a transform")
    free = sorted(k for k in transforms if k != reference)
    N = {k: _normaliser(*sizes[k]) for k in transforms}
    N_ref_inv = np.linalg.inv(N[reference])

    def to_param(T, k):
        A = N[reference] @ T @ np.linalg.inv(N[k])
        return (A / A[2, 2]).ravel()[:8]

    x0 = np.concatenate([to_param(transforms[k], k) for k in free]) if free else np.zeros(0)

    # Images by slot (sorted ids); the parameters of the free ones, 8 each, in that order.
    slot = {k: s for s, k in enumerate(sorted(transforms))}
    free_slots = np.array([slot[k] for k in free], np.int64)
    first = np.full(len(slot), -1, np.int64)  # column of each slot's first parameter (-1: reference)
    first[free_slots] = 8 * np.arange(len(free))

    def matrices(x):
        """Every image's A as one (n_images, 3, 3) array, in ``slot`` order."""
        A = np.tile(np.eye(3), (len(slot), 1, 1))
        if len(free):
            A[free_slots] = np.concatenate([x.reshape(-1, 8), np.ones((len(free), 1))], axis=1).reshape(-1, 3, 3)
        return A

    pairs = sorted(correspondences)

    def build(pairs):
        ii, jj, zi, zj, pid = [], [], [], [], []
        for p, (i, j) in enumerate(pairs):
            pa, pb = correspondences[(i, j)]
            m = len(pa)
            ii.append(np.full(m, slot[i]))
            jj.append(np.full(m, slot[j]))
            zi.append(pa @ N[i][:2, :2].T + N[i][:2, 2])
            zj.append(pb @ N[j][:2, :2].T + N[j][:2, 2])
            pid.append(np.full(m, p))
        cat = np.concatenate
        return cat(ii), cat(jj), cat(zi), cat(zj), cat(pid)

    def problem(pairs):
        ii, jj, zi, zj, pid = build(pairs)
        M = len(ii)
        px = np.array([1.0 / N[k][0, 0] for k in sorted(transforms)])  # px per normalised unit
        # Both directions of every correspondence: image i's point carried into j, and back.
        src = np.concatenate([ii, jj])
        dst = np.concatenate([jj, ii])
        zs = np.concatenate([zi, zj])
        zd = np.concatenate([zj, zi])
        zs_h = np.c_[zs, np.ones(2 * M)]
        scale = px[dst]

        def forward(x):
            A = matrices(x)
            Ainv = np.linalg.inv(A)
            return Ainv, np.einsum("mab,mb->ma", Ainv[dst], np.einsum("mab,mb->ma", A[src], zs_h))

        def residual(x):
            _, y = forward(x)
            r = (y[:, :2] / y[:, 2:] - zd) * scale[:, None]
            return np.concatenate([r[:, 0], r[:, 1]])

        # Rows of one (pair, direction) are contiguous: groups for the normal equations' blocks.
        group = np.concatenate([pid, pid + len(pairs)])
        starts = np.flatnonzero(np.r_[True, np.diff(group) != 0])
        ends = np.r_[starts[1:], len(group)]

        def normal(x, w):
            """``(J^T W J, J^T W r)`` at ``x``, built block by block: every residual involves two
            images' 8 parameters, so the normal matrix is assembled from one 8x8 product per pair
            and direction instead of a sparse Jacobian (3.6 s an adjustment on a 10x10 grid).
            ``w`` weighs each correspondence's direction (both components)."""
            # y = A_dst^-1 A_src z: dy/dA_src[a, b] = A_dst^-1[:, a] z_b and
            # dy/dA_dst[a, b] = -A_dst^-1[:, a] y_b; then the projection's derivative.
            Ainv, y = forward(x)
            G = Ainv[dst]
            inv_w = 1.0 / y[:, 2]
            pu, pv = y[:, 0] * inv_w, y[:, 1] * inv_w
            r = np.stack([(pu - zd[:, 0]) * scale, (pv - zd[:, 1]) * scale], axis=1)  # (m, 2)
            s_ = scale * inv_w
            # The 8 parameters are A's entries (a, b) in row-major order, A[2, 2] = 1 excluded.
            a_idx = np.array([0, 0, 0, 1, 1, 1, 2, 2])
            b_idx = np.array([0, 1, 2, 0, 1, 2, 0, 1])
            Ga = G[:, :, a_idx]  # (m, 3, 8)
            blocks = []
            for factor in (zs_h, -y):
                dy = Ga * factor[:, None, b_idx]
                Jb = np.empty((len(y), 2, 8))
                Jb[:, 0] = s_[:, None] * (dy[:, 0] - pu[:, None] * dy[:, 2])
                Jb[:, 1] = s_[:, None] * (dy[:, 1] - pv[:, None] * dy[:, 2])
                blocks.append(Jb)
            Js, Jd = blocks
            Js_w, Jd_w = Js * w[:, None, None], Jd * w[:, None, None]
            H = np.zeros((len(x), len(x)))
            g = np.zeros(len(x))
            for s0, s1 in zip(starts, ends):  # one (pair, direction) at a time: ~2 per verified pair
                cs, cd = first[src[s0]], first[dst[s0]]
                A_s = Js_w[s0:s1].reshape(-1, 8)
                A_d = Jd_w[s0:s1].reshape(-1, 8)
                B_s, B_d = Js[s0:s1].reshape(-1, 8), Jd[s0:s1].reshape(-1, 8)
                rr = r[s0:s1].reshape(-1)
                if cs >= 0:
                    H[cs:cs + 8, cs:cs + 8] += A_s.T @ B_s
                    g[cs:cs + 8] += A_s.T @ rr
                if cd >= 0:
                    H[cd:cd + 8, cd:cd + 8] += A_d.T @ B_d
                    g[cd:cd + 8] += A_d.T @ rr
                if cs >= 0 and cd >= 0:
                    C = A_s.T @ B_d
                    H[cs:cs + 8, cd:cd + 8] += C
                    H[cd:cd + 8, cs:cs + 8] += C.T
            return H, g

        return residual, normal, np.concatenate([pid, pid])

    def solve(residual, normal, x_start):
        if len(x_start) == 0:
            return x_start, residual(x_start), 0
        return _robust_gauss_newton(residual, normal, x_start, f_scale, max_nfev)

    if not pairs:
        return Adjustment(transforms={k: np.asarray(T, float) for k, T in transforms.items()}, residuals={},
                          dropped=(), rms_before=0.0, rms_after=0.0, evaluations=0, n_points=0)
    residual, normal, pid = problem(pairs)
    x, r1, nfev = solve(residual, normal, x0)
    med = _pair_medians(r1, pid, len(pairs))
    dropped = []
    for p in np.argsort(-med, kind="stable"):  # worst first, never cutting an image off
        if med[p] <= max_residual:
            break
        rest = [q for q in pairs if q != pairs[p] and q not in dropped]
        if _still_connected(set(transforms), rest):
            dropped.append(pairs[p])
    if dropped:
        pairs = [q for q in pairs if q not in dropped]
        residual, normal, pid = problem(pairs)
        x, r1, more = solve(residual, normal, x)
        nfev += more
    r0 = residual(x0)
    A = matrices(x)
    out = {}
    for k in transforms:
        T = N_ref_inv @ A[slot[k]] @ N[k]
        out[k] = T / T[2, 2]
    out[reference] = np.eye(3)
    med = _pair_medians(r1, pid, len(pairs))

    def rms(r):  # per correspondence: sqrt(mean(rx^2 + ry^2))
        return float(np.sqrt(np.mean(r**2) * 2)) if len(r) else 0.0

    return Adjustment(transforms=out, residuals={q: float(med[p]) for p, q in enumerate(pairs)},
                      dropped=tuple(dropped), rms_before=rms(r0), rms_after=rms(r1), evaluations=nfev,
                      n_points=int(len(pid)))


def _robust_gauss_newton(residual, normal, x, f_scale: float, max_nfev: int):
    """Levenberg-Marquardt on iteratively reweighted least squares for the soft-L1 cost of
    :func:`adjust_transforms` (residuals stacked as all x components, then all y components, one
    weight per (x, y) pair):
    ``(x, residuals, evaluations)``.

    Each step solves ``(J^T W J + lambda diag(J^T W J)) dx = -J^T W r`` with the weights
    ``w = 1 / sqrt(1 + |r|^2 / f^2)`` of each correspondence (the soft-L1 loss's IRLS weights;
    Triggs et al., "Bundle adjustment - a modern synthesis", 2000, Sec. 3.3), accepts it when the
    robust cost drops and adapts lambda (Marquardt 1963). ``normal(x, w)`` gives
    ``(J^T W J, J^T W r)`` at ``x``. SciPy's ``least_squares`` with a sparse Jacobian spent hundreds of
    LSMR iterations a step (0.6 s on a 5x5 grid, where this takes 0.1 s): the normal matrix is
    small (8 rows an image), so it is formed and solved directly.
    """
    f2 = f_scale**2

    def cost(r):
        m = len(r) // 2
        return float(np.sum(2 * f2 * (np.sqrt(1 + (r[:m] ** 2 + r[m:] ** 2) / f2) - 1)))

    r = residual(x)
    c = cost(r)
    nfev, lam = 1, 1e-4
    while nfev < max_nfev:
        m = len(r) // 2
        w = 1.0 / np.sqrt(1 + (r[:m] ** 2 + r[m:] ** 2) / f2)
        A, g = normal(x, w)
        d = np.diag(A).copy()
        d[d <= 0] = 1.0
        improved = False
        while nfev < max_nfev and lam < 1e10:
            try:
                step = np.linalg.solve(A + lam * np.diag(d), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            r_new = residual(x + step)
            nfev += 1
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
    return x, r, nfev


def _pair_medians(r: np.ndarray, pid: np.ndarray, n_pairs: int) -> np.ndarray:
    M = len(pid)
    if M == 0:
        return np.zeros(n_pairs)
    d = np.hypot(r[:M], r[M:])
    order = np.argsort(pid, kind="stable")
    groups = np.split(d[order], np.flatnonzero(np.diff(pid[order])) + 1)
    med = np.zeros(n_pairs)
    for p, g in zip(np.unique(pid[order]), groups):
        med[p] = float(np.median(g))
    return med


def _still_connected(nodes: set, pairs: list) -> bool:
    adj = {k: [] for k in nodes}
    for i, j in pairs:
        adj[i].append(j)
        adj[j].append(i)
    start = next(iter(nodes))
    seen, stack = {start}, [start]
    while stack:
        for v in adj[stack.pop()]:
            if v not in seen:
                seen.add(v)
                stack.append(v)
    return len(seen) == len(nodes)


def _has_loop(nodes: set, pairs: list) -> bool:
    """Whether the verified pairs among ``nodes`` contain a cycle (more pairs than a tree has)."""
    return len([p for p in pairs if p[0] in nodes and p[1] in nodes]) > len(nodes) - 1


# ----------------------------------------------------------------------------- pairwise verification
def _evenly(n: int, most: int) -> np.ndarray:
    """At most ``most`` indices of ``range(n)``, evenly spread."""
    return np.arange(n) if n <= most else np.linspace(0, n - 1, most).astype(np.int64)


def _subsample(k: Keypoints, n: int) -> Keypoints:
    """``n`` features evenly chosen along the detector's order (its strongest first)."""
    if len(k) <= n:
        return k
    idx = _evenly(len(k), n)
    return Keypoints(k.points[idx], k.sizes[idx], k.descriptors[idx], k.binary, k.scale)


def verify_pair(state: tuple, i: int, j: int, escalate: bool):
    """Verify one pair of a mosaic: ``(edge record, H(i -> j) or None, inlier correspondences or
    None)``. ``state = (images, features, prescreen features, tracking corners, config, seed)``; a
    pure function of it, so that any worker, local or remote, gives the same answer."""
    images, feats, small, corners, cfg, rng = state
    pcfg = cfg.pipeline
    if not escalate:
        cfg = dataclasses.replace(cfg, pipeline=dataclasses.replace(pcfg, escalate=False))
        # Pre-screen (PipelineConfig.stitch_prescreen_*): pairs that share nothing are common.
        why = _prescreen(small[i], small[j], cfg, rng)
        if why:
            return {"i": i, "j": j, "verdict": "failed", "n_inliers": 0, "error": why}, None, None
    try:
        pair = align_pair(images[i], images[j], cfg, rng=rng, keypoints=(feats[i], feats[j]),
                          corners=(corners[i], corners[j]))
    except EstimationError as exc:
        return {"i": i, "j": j, "verdict": "failed", "n_inliers": 0, "error": str(exc)}, None, None
    edge = {"i": i, "j": j, "verdict": pair.verdict, "n_inliers": pair.robust.n_inliers,
            "reasons": list(pair.quality.reasons), "escalated": pair.escalated,
            "tracked": pair.detector.endswith("+track")}
    if pair.verdict != "ok":
        return edge, None, None
    inl = np.flatnonzero(pair.robust.inliers)
    keep = inl[_evenly(len(inl), pcfg.stitch_adjust_points)]
    return edge, pair.H, (pair.points_a[keep].copy(), pair.points_b[keep].copy())


def _prescreen(a: Keypoints, b: Keypoints, cfg: Config, rng) -> str | None:
    """Why a pair is not worth verifying, from a few hundred features of each image: fewer than
    ``stitch_prescreen_matches`` matches, or fewer than ``stitch_prescreen_inliers`` of them
    consistent with one homography (at twice the threshold). Matches alone let through pairs that
    share only look-alike blobs (on a 5x5 grid, 88 of 92 pairs that do not overlap reached full
    verification); their consensus is 7 at most there, against 12 or more for true neighbours."""
    from .robust import find_homography

    pcfg = cfg.pipeline
    m = match(a, b, cfg.matching)
    if len(m) < pcfg.stitch_prescreen_matches:
        return (f"no overlap (fewer than {pcfg.stitch_prescreen_matches} matches among "
                f"{pcfg.stitch_prescreen_features} features each)")
    try:
        # twice the threshold, in full-resolution px of features found at the registration scale
        thr = 2 * cfg.robust.threshold / max(1e-6, min(a.scale, b.scale))
        r = find_homography(a.points[m.idx_a], b.points[m.idx_b], threshold=thr, rng=rng)
        n_in = r.n_inliers
    except HomogError:
        n_in = 0
    if n_in < pcfg.stitch_prescreen_inliers:
        return (f"no overlap (of {len(m)} matches among {pcfg.stitch_prescreen_features} features each, "
                f"{n_in} agree on a homography; {pcfg.stitch_prescreen_inliers} needed)")
    return None


_STATE = None  # a pool worker's copy of the mosaic's state, sent once by the pool's set-up


def _set_state(state):
    global _STATE
    _STATE = state


def _pool_verify(i, j, escalate):
    return verify_pair(_STATE, i, j, escalate)


def _dask_verify(state, i, j, escalate):
    from ._workers import init_worker

    init_worker()
    return verify_pair(state, i, j, escalate)


#: Threads that verify pairs in the stitching process itself (no ``--workers``).
_LOCAL_THREADS = 2


class _Verifier:
    """Runs :func:`verify_pair` over lists of pairs: on two threads of this process (no
    ``workers``; OpenCV's tracking and detection release the GIL and leave a core idle between
    their parallel sections), on a spawned process pool (the state sent once per worker) or on a
    dask cluster (the state scattered once); results in the order of the pairs whatever order
    they finish in, so the mosaic does not depend on the executor. In threads too each pair is a
    pure function of the state: OpenCV's random generator (FLANN's trees) is per thread and
    seeded right before use."""

    def __init__(self, state, workers: int = 1, scheduler: str | None = None):
        self.state, self.workers, self.scheduler = state, workers, scheduler
        self.executor = self.client = self.remote = None

    def __enter__(self):
        from ._workers import dask_client, new_pool

        if self.scheduler:
            self.client = dask_client(self.scheduler)
            self.remote = self.client.scatter(self.state, broadcast=True)
        elif self.workers > 1:
            self.executor = new_pool(self.workers, _set_state, (self.state,))
        else:
            from concurrent.futures import ThreadPoolExecutor

            self.executor = ThreadPoolExecutor(max_workers=_LOCAL_THREADS)
        return self

    def __exit__(self, *exc):
        if self.executor is not None:
            # Threads finish the pair they are on (no stray work after return); a pool is left at once.
            self.executor.shutdown(wait=self.workers == 1, cancel_futures=True)
        if self.client is not None:
            self.client.close()

    def _submit(self, i, j, escalate):
        if self.client is not None:
            return self.client.submit(_dask_verify, self.remote, i, j, escalate, pure=False)
        if self.workers > 1:
            return self.executor.submit(_pool_verify, i, j, escalate)
        return self.executor.submit(verify_pair, self.state, i, j, escalate)

    def run(self, pairs: list, escalate: bool, progress=None) -> list:
        from concurrent.futures.process import BrokenProcessPool

        if self.client is not None:
            from distributed import as_completed
        else:
            from concurrent.futures import as_completed
        if hasattr(progress, "expect"):
            progress.expect(len(pairs))
        out = [None] * len(pairs)
        futs = {self._submit(i, j, escalate): n for n, (i, j) in enumerate(pairs)}
        try:
            for f in as_completed(futs):
                out[futs[f]] = f.result()
                if progress is not None:
                    progress(out[futs[f]][0])
        except BrokenProcessPool as exc:
            raise HomogError("stitch: a worker process died (out of memory, or killed); each worker holds "
                             "every image: try fewer --workers") from exc
        return out


def _detect_all(images: list, cfg: Config, workers: int) -> list:
    """Features and tracking corners of every image, on a few threads (OpenCV's detectors release
    the GIL: 25 views of 640x480 in 0.36 s on 2 threads against 0.58 s on one; the features do not
    depend on it)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    workers = max(workers, min(4, os.cpu_count() or 1))

    # At the registration scale (work_megapixels) capped further by stitch_detect_scale (half
    # size by default: detection is the dearest step), which relies on tracking at full
    # resolution for the precision, so it applies only with tracking.
    cap = cfg.pipeline.stitch_detect_scale if cfg.pipeline.track else 1.0

    def one(img):
        grey, mask = to_grey(img)
        k = detect(grey, cfg.features, mask, max_scale=cap)
        # Each image is tracked in several pairs: its corner candidates are found once.
        return k, (tracking_corners(grey, k) if cfg.pipeline.track else None)

    if workers <= 1 or len(images) < 2:
        return [one(img) for img in images]
    with ThreadPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(one, images))


def stitch_images(images: list, config: Config | None = None, *, reference: int | None = None,
                  blend: str = "feather", gain: bool = False, crop: bool = False, seams: bool = False,
                  partial: bool = False, names: list[str] | None = None, rng=0, progress=None, workers: int = 1,
                  scheduler: str | None = None) -> StitchResult:
    """Stitch two or more images of a plane into one mosaic.

    1. Features once per image.
    2. Candidate pairs (:func:`candidate_pairs`): every pair of up to
       ``stitch_max_partners + 1`` images, else those the features vote for
       (:func:`~homog_cli.features.image_votes`).
    3. Each verified by :func:`align_pair` without escalation, after a pre-screen on a few
       hundred features; a pair counts when its verdict is ``ok`` (a ``suspect`` pair would bend
       the whole chain).
    4. The maximum spanning tree of verified inlier counts chains every image to the reference
       (``reference``, else the image with the most verified inliers); the pairs it then places
       over each other by at least ``stitch_min_overlap`` and not yet tried are verified too
       (loop closures the votes missed), and images still unconnected get their pairs escalated.
    5. :func:`adjust_transforms` over every verified pair when they contain a loop
       (``stitch_adjust``).
    6. Composition by :func:`homog_cli.stitching.mosaic`.

    ``workers > 1`` verifies pairs on a spawned process pool (features are detected on threads);
    ``scheduler`` (a dask.distributed address or scheduler file) on a cluster. Every pair is
    verified with the same seed and the results are used in the pairs' order, so the mosaic is the
    same for any executor. ``progress``, when given, is called with each pair's edge record as it
    is verified (and, if it has one, its ``expect(k)`` method with the number of pairs of each
    stage before the stage runs).

    Raises
    ------
    InvalidInputError
        Fewer than two images, a reference out of range, ``workers < 1``.
    EstimationError
        Images that connect to nothing (named), unless ``partial``, which leaves them out.
    CanvasError
        A horizon through an image or a canvas above ``config.pipeline.max_pixels``.
    """
    from .stitching import footprint_overlap, mosaic

    cfg = config or Config()
    pcfg = cfg.pipeline
    n = len(images)
    names = names or [f"image {i}" for i in range(n)]
    if n < 2:
        raise InvalidInputError(f"stitch: expected at least two images, got {n}")
    if reference is not None and not 0 <= reference < n:
        raise InvalidInputError(f"stitch: reference {reference} is not an image index (0..{n - 1})")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"stitch: expected workers >= 1, got {workers!r}")
    t0 = time.perf_counter()
    sizes = [(im.shape[1], im.shape[0]) for im in images]
    feats, corners = (list(x) for x in zip(*_detect_all(images, cfg, workers)))
    small = [_subsample(f, pcfg.stitch_prescreen_features) for f in feats]
    t_detect = time.perf_counter()
    if n <= pcfg.stitch_max_partners + 1:
        candidates, why = candidate_pairs(np.zeros((n, n)), pcfg.stitch_max_partners), "all"
    else:
        candidates = candidate_pairs(image_votes(small), pcfg.stitch_max_partners, pcfg.stitch_prescreen_matches)
        why = "votes"
    H_pair, weights, edges, corr = {}, {}, {}, {}

    def record(pairs, results, how):
        for (i, j), (edge, H, c) in zip(pairs, results):
            edge["candidate"] = how if (i, j) not in edges else edges[(i, j)]["candidate"]
            edges[(i, j)] = edge
            if H is not None:
                H_pair[(i, j)], weights[(i, j)], corr[(i, j)] = H, edge["n_inliers"], c

    def tree():
        ref = reference
        if ref is None:
            score = [sum(w for (i, j), w in weights.items() if k in (i, j)) for k in range(n)]
            ref = int(np.argmax(score))
        return ref, _spanning_tree(n, weights, ref)

    state = (images, feats, small, corners, cfg, rng)
    with _Verifier(state, workers, scheduler) as verifier:
        record(candidates, verifier.run(candidates, False, progress), why)
        ref, parent = tree()
        # Loop closures: pairs the verified ones place over each other, not tried yet.
        T = _chain(parent, ref, H_pair)
        ov = footprint_overlap([T.get(k) for k in range(n)], sizes)
        more = [(i, j) for i in range(n) for j in range(i + 1, n)
                if ov[i, j] >= pcfg.stitch_min_overlap and (i, j) not in edges]
        if more:
            record(more, verifier.run(more, False, progress), "overlap")
            ref, parent = tree()
        if pcfg.escalate and len(parent) < n:
            retry = [(i, j) for (i, j) in sorted(edges)
                     if (i not in parent or j not in parent) and (i, j) not in H_pair]
            record(retry, verifier.run(retry, True, progress), None)
            ref, parent = tree()
    reference = ref
    edges = [edges[k] for k in sorted(edges)]
    t1 = time.perf_counter()
    skipped = tuple(k for k in range(n) if k not in parent)
    if skipped and not partial:
        named = [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in edges]
        unconnected = [{"image": names[k], "best": _best_pair(k, named, names)} for k in skipped]
        raise StitchError("these images connect to no other: " + "; ".join(_describe(u) for u in unconnected)
                          + " (partial=True stitches the rest)", unconnected=unconnected, pairs=named,
                          n_images=n, n_connected=n - len(skipped))
    T = _chain(parent, reference, H_pair)
    used = tuple(sorted(T))
    in_tree = {(min(c, p), max(c, p)) for c, p in parent.items() if p is not None}
    for e in edges:
        e["in_tree"] = (e["i"], e["j"]) in in_tree
    adjustment = None
    verified = [p for p in sorted(corr) if p[0] in T and p[1] in T]
    if pcfg.stitch_adjust and _has_loop(set(T), verified):
        adj = adjust_transforms(T, reference, {p: corr[p] for p in verified}, sizes)
        T = adj.transforms
        adjustment = adj.to_dict()
        for e in edges:
            p = (e["i"], e["j"])
            if p in adj.residuals:
                e["residual_px"] = round(adj.residuals[p], 4)
            if p in adj.dropped:
                e["adjusted"] = False
    t2 = time.perf_counter()
    pano, T0 = mosaic([images[k] for k in used], [T[k] for k in used], blend=blend, gain=gain, crop=crop,
                      seams=seams, max_pixels=pcfg.max_pixels, names=[names[k] for k in used])
    transforms = [None] * n
    for k in used:
        transforms[k] = T0 @ T[k]
    t3 = time.perf_counter()
    return StitchResult(pano=pano, transforms=transforms, reference=reference, used=used, skipped=skipped,
                        edges=tuple(edges), timings={"features": (t_detect - t0) * 1e3, "pairs": (t1 - t_detect) * 1e3,
                                                     "adjust": (t2 - t1) * 1e3, "compose": (t3 - t2) * 1e3,
                                                     "total": (t3 - t0) * 1e3},
                        adjustment=adjustment)
