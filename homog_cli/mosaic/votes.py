"""Retrieval votes: which images of a mosaic share features, from one nearest-neighbour search
over every image's features split by a small vocabulary, instead of one matching per pair.

References
----------
J. Sivic and A. Zisserman, "Video Google: a text retrieval approach to object matching in
videos", ICCV 2003 (visual words).
M. Brown and D. Lowe, "Automatic panoramic image stitching using invariant features", IJCV 74,
2007 (candidate images by feature matches).
"""

from __future__ import annotations

import numpy as np

from ..features import Keypoints, knn_l2

__all__ = ["image_votes"]


def image_votes(keypoints: list[Keypoints], k: int = 16, ratio: float = 0.8, exact_below: int = 6000) -> np.ndarray:
    """How strongly each image's features find a partner in each other image: ``(n, n)`` int64.

    Each feature of image i votes once for image j when its nearest neighbour among j's features,
    within its ``k`` nearest overall, is closer than ``ratio`` times the k-th neighbour, which
    stands for a non-match (Lowe's ratio test with the k-th neighbour in place of the second,
    since a point seen in several images has several true neighbours).

    Up to ``exact_below`` features in all, the neighbours are exact. Above, the features are
    split by a small vocabulary (k-means, a few Lloyd iterations from evenly spaced seeds, about
    200 features a word; Sivic and Zisserman, "Video Google", ICCV 2003) and the neighbours are
    exact within each word: one matrix product per word instead of one matching per pair of
    images, so the cost grows with the number of features, not with the number of pairs, and
    nothing is random.

    It misses pairs whose features do not look alike (strong zoom or viewpoint change: those
    fail the pairwise matching too); the vocabulary loses the true neighbours that fall into
    another word (a fraction of the votes, alike for every pair); and when more than ``k - 1``
    images see the same point, the k-th neighbour is itself a match and the votes weaken.
    """
    n = len(keypoints)
    votes = np.zeros((n, n), np.int64)
    counts = [len(kp) for kp in keypoints]
    if n < 2 or sum(counts) < 2:
        return votes
    owner = np.repeat(np.arange(n), counts)
    D = np.concatenate([kp.descriptors for kp in keypoints])
    D = np.unpackbits(D, axis=1).astype(np.float32) if keypoints[0].binary else D.astype(np.float32)
    if len(D) <= exact_below:
        groups = [np.arange(len(D))]
    else:
        words = _vocabulary_words(D, max(16, min(1024, len(D) // 200)))
        order = np.argsort(words, kind="stable")
        cuts = np.flatnonzero(np.diff(words[order])) + 1
        groups = np.split(order, cuts)
    keys = []
    for g in groups:  # one matrix product per word (at most 1024), not per feature
        if len(g) < 2:
            continue
        kk = int(min(k + 1, len(g)))  # + 1: each feature finds itself
        idx, dist = knn_l2(D[g], D[g], kk)
        ref = dist[:, -1:]
        q = owner[g][:, None]
        other = owner[g][idx]
        good = (other != q) & (dist < ratio * ref)
        rows = np.broadcast_to(g[:, None], idx.shape)[good]
        keys.append(rows * n + other[good])
    if not keys:
        return votes
    # One vote per (feature, image): a feature close to two features of j counts once.
    key = np.unique(np.concatenate(keys))
    pair = owner[key // n] * n + key % n
    return votes + np.bincount(pair, minlength=n * n).reshape(n, n)


def _vocabulary_words(D: np.ndarray, words: int, iterations: int = 4, sample: int = 50) -> np.ndarray:
    """The nearest of ``words`` k-means centres for each row of ``D`` (centres from evenly spaced
    rows, refined by Lloyd iterations on an evenly spaced sample of ``sample`` rows a word)."""
    pick = np.linspace(0, len(D) - 1, min(len(D), sample * words)).astype(np.int64)
    S = D[pick]
    C = S[np.linspace(0, len(S) - 1, words).astype(np.int64)].copy()
    for _ in range(iterations):
        w = _nearest_centre(S, C)
        sums = np.zeros_like(C)
        np.add.at(sums, w, S)
        cnt = np.bincount(w, minlength=words)
        filled = cnt > 0  # an empty word keeps its centre
        C[filled] = sums[filled] / cnt[filled, None]
    return _nearest_centre(D, C)


def _nearest_centre(X: np.ndarray, C: np.ndarray, block: int = 1 << 22) -> np.ndarray:
    cc = np.einsum("ij,ij->i", C, C)
    out = np.empty(len(X), np.int64)
    step = max(1, block // len(C))
    for s in range(0, len(X), step):
        out[s:s + step] = (X[s:s + step] @ C.T * 2.0 - cc).argmax(axis=1)
    return out
