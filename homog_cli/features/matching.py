"""Matching: exact or approximate nearest neighbours of descriptors, Lowe's ratio test, the
mutual check, and guided matching under a known homography.

References
----------
D. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004 (ratio test).
R. Hartley and A. Zisserman, *Multiple View Geometry*, 2nd ed., Sec. 4.8 (guided matching).
M. Muja and D. Lowe, "Scalable nearest neighbor algorithms for high dimensional data", PAMI 2014
(FLANN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import MatchConfig
from ..errors import InvalidInputError
from ..geometry import apply_homography
from .detection import Keypoints

__all__ = ["Matches", "knn_l2", "match", "radius_pairs", "guided_match", "descriptor_distance"]


@dataclass(frozen=True)
class Matches:
    """Putative correspondences ``a[idx_a[i]] <-> b[idx_b[i]]`` with a quality ``score`` (higher is better)."""

    idx_a: np.ndarray
    idx_b: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


def knn_l2(desc_a: np.ndarray, desc_b: np.ndarray, k: int, block: int = 1 << 24):
    """Exact k (1 or 2) nearest neighbours in L2 by one matrix product per block of rows.

    ``|a - b|^2 = |a|^2 - 2 a.b + |b|^2``: the ranking needs only ``2 a.b - |b|^2``, which a
    single-precision GEMM gives 4-6 times faster than ``cv2.batchDistance``'s loop. Blocks of rows
    keep the score matrix under ``block`` entries (64 MB).
    """
    a = np.ascontiguousarray(desc_a, dtype=np.float32)
    b = np.ascontiguousarray(desc_b, dtype=np.float32)
    na, nb = a.shape[0], b.shape[0]
    idx = np.full((na, k), -1, np.int64)
    dist = np.full((na, k), np.inf)
    if na == 0 or nb == 0:
        return idx, dist
    bb = np.einsum("ij,ij->i", b, b)
    aa = np.einsum("ij,ij->i", a, a).astype(np.float64)
    step = max(1, block // nb)
    for s in range(0, na, step):
        score = a[s:s + step] @ b.T
        score *= 2.0
        score -= bb
        rows = np.arange(score.shape[0])
        for j in range(k):  # k <= 2: the best, masked out, then the next
            best = score.argmax(axis=1)
            idx[s:s + step, j] = best
            dist[s:s + step, j] = np.sqrt(np.maximum(aa[s:s + step] - score[rows, best], 0.0))
            score[rows, best] = -np.inf
    return idx, dist


#: Seed of FLANN's randomised trees (see :func:`_flann_knn`).
FLANN_SEED = 0x5EED


def _flann_knn(desc_a: np.ndarray, desc_b: np.ndarray, params: dict, k: int):
    """FLANN's k nearest neighbours, built and searched on a thread of its own.

    FLANN's randomised trees draw from OpenCV's random generator, which is per thread: seeded on a
    fresh thread, the same descriptors give the same trees in any process and on any thread, and
    the caller's generator is left as it was (a library call must not change its host's state).
    A thread costs about 0.1 ms; building the index costs tens.
    """
    import threading

    import cv2

    out = {}

    def run():
        try:
            cv2.setRNGSeed(FLANN_SEED)
            index = cv2.flann_Index(desc_b, params)
            out["r"] = index.knnSearch(desc_a, k, params=dict(checks=64))
        except BaseException as exc:  # noqa: BLE001 - raised again on the caller's thread
            out["e"] = exc

    t = threading.Thread(target=run, name="homog-flann")
    t.start()
    t.join()
    if "e" in out:
        raise out["e"]
    return out["r"]


def _knn(desc_a: np.ndarray, desc_b: np.ndarray, binary: bool, matcher: str, k: int = 2):
    """k nearest neighbours of each row of ``desc_a`` in ``desc_b``: (idx (Na, k), dist (Na, k)).

    Every path returns arrays, with no per-match Python objects: brute force by a matrix product
    (float descriptors, :func:`knn_l2`) or ``cv2.batchDistance`` (binary ones, Hamming distance),
    approximate by a FLANN index (randomised kd-trees for float descriptors, LSH for binary ones).
    Missing neighbours have index -1 and distance inf.
    """
    import cv2

    k = min(k, len(desc_b))
    use_flann = matcher == "flann" or (matcher == "auto" and min(len(desc_a), len(desc_b)) > 4000)
    if use_flann:
        params = (dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1) if binary
                  else dict(algorithm=1, trees=4))
        idx, dist = _flann_knn(np.ascontiguousarray(desc_a), np.ascontiguousarray(desc_b), params, k)
        idx = idx.astype(np.int64)
        dist = dist.astype(np.float64)
        if not binary:
            dist = np.sqrt(np.maximum(dist, 0.0))  # the kd-tree reports squared L2
    elif binary:
        dist, idx = cv2.batchDistance(np.ascontiguousarray(desc_a), np.ascontiguousarray(desc_b),
                                      cv2.CV_32S, normType=cv2.NORM_HAMMING, K=k)
        idx = idx.astype(np.int64)
        dist = dist.astype(np.float64)
    else:
        idx, dist = knn_l2(desc_a, desc_b, k)
    bad = idx < 0
    dist[bad] = np.inf
    if idx.shape[1] < 2:  # a single candidate in b: no ratio test possible
        idx = np.concatenate([idx, np.full((len(idx), 1), -1, np.int64)], axis=1)
        dist = np.concatenate([dist, np.full((len(dist), 1), np.inf)], axis=1)
    return idx, dist


def match(a: Keypoints, b: Keypoints, config: MatchConfig | None = None) -> Matches:
    """Nearest-neighbour matching with Lowe's ratio test and an optional mutual check.

    ``score = 1 - d1 / d2`` (larger is more distinctive) orders PROSAC sampling.
    """
    cfg = config or MatchConfig()
    if len(a) < 2 or len(b) < 2:
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if a.binary != b.binary or a.descriptors.shape[1] != b.descriptors.shape[1]:
        raise InvalidInputError("match: the two keypoint sets come from different descriptors")
    idx, dist = _knn(a.descriptors, b.descriptors, a.binary, cfg.matcher)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(dist[:, 1] > 0, dist[:, 0] / dist[:, 1], 1.0)
    keep = (idx[:, 0] >= 0) & (ratio < cfg.ratio)
    if not keep.any():  # nothing passes the ratio test (two unrelated images, noise)
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    ia = np.flatnonzero(keep)
    ib = idx[keep, 0]
    score = 1.0 - ratio[keep]
    if cfg.mutual and ia.size:
        ub = np.unique(ib)
        back, _ = _knn(b.descriptors[ub], a.descriptors, a.binary, cfg.matcher, k=1)
        best_a = np.full(len(b), -1, np.int64)
        best_a[ub] = back[:, 0]
        ok = best_a[ib] == ia
        ia, ib, score = ia[ok], ib[ok], score[ok]
    else:
        # One a per b: keep the most distinctive when several a chose the same b.
        order = np.lexsort((-score, ib))
        first = np.r_[True, ib[order][1:] != ib[order][:-1]]
        sel = np.sort(order[first])
        ia, ib, score = ia[sel], ib[sel], score[sel]
    return Matches(ia.astype(np.int64), ib.astype(np.int64), score.astype(np.float64))


#: Rows of descriptors compared at once by :func:`descriptor_distance`.
DISTANCE_BLOCK = 8192


def descriptor_distance(a: Keypoints, b: Keypoints, idx_a: np.ndarray, idx_b: np.ndarray) -> np.ndarray:
    """Distance between the descriptors ``a[idx_a[i]]`` and ``b[idx_b[i]]``: Hamming for binary
    descriptors, L2 for float ones; ``(K,)`` float64."""
    out = np.empty(len(idx_a), np.float64)
    # In blocks of rows that stay in cache (4x faster than whole gathers on 700 000 pairs: a
    # guided step of a dense ASIFT attempt), with the same arithmetic per row.
    for s in range(0, len(idx_a), DISTANCE_BLOCK):
        da, db = a.descriptors[idx_a[s:s + DISTANCE_BLOCK]], b.descriptors[idx_b[s:s + DISTANCE_BLOCK]]
        if a.binary:
            out[s:s + DISTANCE_BLOCK] = np.unpackbits(np.bitwise_xor(da, db), axis=1).sum(axis=1)
        else:
            d = da.astype(np.float32) - db.astype(np.float32)
            np.multiply(d, d, out=d)
            out[s:s + DISTANCE_BLOCK] = np.sqrt(d.sum(axis=1))
    return out


def radius_pairs(query: np.ndarray, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``(i, j)`` with ``|query[i] - points[j]| <= radius``, sorted by ``i`` then ``j``.

    A uniform grid of ``radius``-sized cells over ``points``: each query looks in its own cell and
    the eight around it, so the cost grows with the number of pairs found, not ``N x M`` (a k-d
    tree's job, without importing ``scipy.spatial``: 0.18 s of a ``homog estimate`` process).

    Parameters
    ----------
    query : (N, 2) array
    points : (M, 2) array
    radius : float
        > 0, in the points' units (px).

    Returns
    -------
    i, j : (K,) int64 arrays
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(query) == 0 or len(points) == 0 or not radius > 0:
        return empty
    cb = np.floor(points / radius).astype(np.int64)
    lo, hi = cb.min(axis=0), cb.max(axis=0)
    width = int(hi[0] - lo[0]) + 3
    # Queries whose cell is not next to any cell of the points have no neighbours (and could be
    # anywhere: a prediction far outside the image).
    with np.errstate(invalid="ignore"):
        cq_f = np.floor(query / radius)
    near = ((cq_f >= lo - 1) & (cq_f <= hi + 1)).all(axis=1)
    qidx = np.flatnonzero(near)
    cq = cq_f[near].astype(np.int64)
    key_b = (cb[:, 1] - lo[1] + 1) * width + (cb[:, 0] - lo[0] + 1)
    order = np.argsort(key_b, kind="stable")
    keys = key_b[order]
    parts_i, parts_j = [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            kq = (cq[:, 1] - lo[1] + 1 + dy) * width + (cq[:, 0] - lo[0] + 1 + dx)
            first = np.searchsorted(keys, kq, "left")
            count = np.searchsorted(keys, kq, "right") - first
            total = int(count.sum())
            if total == 0:
                continue
            owner = np.repeat(np.arange(cq.shape[0]), count)
            offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
            parts_i.append(qidx[owner])
            parts_j.append(order[first[owner] + offset])
    if not parts_i:
        return empty
    i, j = np.concatenate(parts_i), np.concatenate(parts_j)
    d2 = ((query[i] - points[j]) ** 2).sum(axis=1)
    keep = d2 <= radius * radius
    i, j = i[keep], j[keep]
    s = np.lexsort((j, i))
    return i[s], j[s]


def guided_match(a: Keypoints, b: Keypoints, H: np.ndarray, radius: float, ratio: float = 0.9,
                 max_distance: float = np.inf) -> Matches:
    """Re-match under a known ``H`` (a -> b): for each keypoint of a, the best descriptor among the
    keypoints of b within ``radius`` px of its prediction, accepted when it beats the second-best
    candidate there by ``ratio`` (Hartley & Zisserman, Sec. 4.8) and its descriptor distance is
    at most ``max_distance`` (which guards the keypoints with a single candidate).

    Recovers correct matches that the global ratio test dropped because of repeated texture.
    """
    if len(a) == 0 or len(b) == 0:
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        pred = apply_homography(H, a.points)
    ok = np.isfinite(pred).all(axis=1)
    src_idx = np.flatnonzero(ok)
    qi, qb = radius_pairs(pred[ok], b.points, radius)
    if qi.size == 0:
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    qa = src_idx[qi]
    dist = descriptor_distance(a, b, qa, qb)
    # Per query: best and second-best candidate distance.
    order = np.lexsort((dist, qa))
    qa_s, qb_s, d_s = qa[order], qb[order], dist[order]
    start = np.r_[0, np.flatnonzero(qa_s[1:] != qa_s[:-1]) + 1]
    n_c = np.diff(np.r_[start, qa_s.size])
    best = d_s[start]
    second = np.where(n_c > 1, d_s[np.minimum(start + 1, qa_s.size - 1)], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(second > 0, best / second, 1.0)
    keep = (r < ratio) & (best <= max_distance)
    ia, ib, score = qa_s[start][keep], qb_s[start][keep], 1.0 - r[keep]
    order = np.lexsort((-score, ib))
    first = np.r_[True, ib[order][1:] != ib[order][:-1]] if ib.size else np.zeros(0, bool)
    sel = np.sort(order[first])
    return Matches(ia[sel], ib[sel], score[sel])
