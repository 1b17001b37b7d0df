"""Features and matching (OpenCV): detect, describe, match, ratio test, mutual check, guided
matching, and tracking under a known H (sub-pixel correspondences at full resolution).

Knows OpenCV, not files. Keypoint coordinates follow :mod:`homog_cli.geometry` (pixel centres at
integers), also when detection ran on a downscaled copy: a point found at ``p`` in a copy scaled
by ``s`` is at ``(p + 0.5) / s - 0.5`` in the original.

References
----------
D. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004 (SIFT, ratio test).
R. Arandjelovic and A. Zisserman, "Three things everyone should know to improve object
retrieval", CVPR 2012 (RootSIFT).
J.-M. Morel and G. Yu, "ASIFT", SIAM J. Imaging Sciences 2009 (affine view synthesis).
R. Hartley and A. Zisserman, Sec. 4.8 (guided matching).
J. Shi and C. Tomasi, "Good features to track", CVPR 1994; J.-Y. Bouguet, "Pyramidal implementation
of the Lucas Kanade feature tracker", Intel, 2000 (tracking).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._native import kernels
from .config import FeatureConfig, MatchConfig
from .errors import InvalidInputError
from .geometry import apply_homography, pixel_scale, translation

__all__ = ["Keypoints", "Matches", "Corners", "to_grey", "to_bgr8", "detect", "match", "guided_match",
           "refine_matches", "corner_candidates", "pick_corners", "track", "draw_matches", "DETECTORS"]

from .config import DETECTORS  # noqa: E402  (one list, declared in config)

_BINARY = ("orb", "akaze", "brisk")


@dataclass(frozen=True)
class Keypoints:
    """Detected features of one image.

    Attributes
    ----------
    points : (N, 2) float64 array
        Positions, px of the full-resolution image.
    sizes : (N,) float64 array
        Keypoint diameters, px of the full-resolution image (a proxy for localisation noise).
    descriptors : (N, D) array
        float32 (SIFT, RootSIFT) or uint8 (binary descriptors, compared by Hamming distance).
    binary : bool
    scale : float
        The registration scale of the image (``work_megapixels``; working px per full-resolution
        px, <= 1), which the feature stage's thresholds are scaled by
        (:func:`homog_cli.pipeline.working_config`). The other caps on the detection size
        (``max_size``, ASIFT's own size, stitching's ``stitch_detect_scale``) keep the full-size
        thresholds, as before there was a registration scale: scaling them too made graf 1-6 (ASIFT
        at 0.8) 1.31 px off against 0.82, and the 5-view strips' worst view 0.55 px against 0.32.
    """

    points: np.ndarray
    sizes: np.ndarray
    descriptors: np.ndarray
    binary: bool
    scale: float = 1.0

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class Matches:
    """Putative correspondences ``a[idx_a[i]] <-> b[idx_b[i]]`` with a quality ``score`` (higher is better)."""

    idx_a: np.ndarray
    idx_b: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


def to_grey(image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """8-bit grey copy of any common image, and a validity mask from its alpha channel.

    Accepts ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` (BGR) or ``(H, W, 4)`` (BGRA) arrays of uint8,
    uint16 or float (float in [0, 1] if its maximum is at most 1). 16-bit and float images are
    stretched so that their 99.9th percentile maps to 255: the detectors want 8 bits.

    Raises
    ------
    InvalidInputError
        On another shape or dtype, or an empty image.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.size == 0 or (img.ndim == 3 and img.shape[2] not in (1, 3, 4)):
        raise InvalidInputError(f"image: expected (H, W), (H, W, 3) or (H, W, 4), got shape {img.shape}")
    mask = None
    if img.ndim == 3 and img.shape[2] == 4:
        mask = (img[..., 3] > 0).astype(np.uint8) * 255
        if not mask.any():
            raise InvalidInputError("image: the alpha channel is zero everywhere")
        img = img[..., :3]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.dtype == np.uint8:
        grey = img
    elif img.dtype == np.uint16 or np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer):
        f = img.astype(np.float32)
        if not np.isfinite(f).all():
            raise InvalidInputError("image: holds NaN or inf")
        if np.issubdtype(img.dtype, np.floating) and f.max() <= 1.0:
            f = f * 255.0
        else:
            hi = float(np.percentile(f, 99.9)) or float(f.max()) or 1.0
            f = f * (255.0 / hi)
        grey = np.clip(f, 0, 255).astype(np.uint8)
    else:
        raise InvalidInputError(f"image: unsupported dtype {img.dtype}")
    if grey.ndim == 3:
        grey = cv2.cvtColor(np.ascontiguousarray(grey), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(grey), mask


def _detector(name: str, max_features: int):
    import cv2

    if name in ("sift", "rootsift"):
        return cv2.SIFT_create(nfeatures=max_features)
    if name == "orb":
        return cv2.ORB_create(nfeatures=max_features)
    if name in ("akaze", "brisk"):
        # OpenCV 5 moved AKAZE and BRISK to the contrib module; 4.x has them at the top level.
        factory = getattr(cv2, f"{name.upper()}_create", None) or getattr(cv2.xfeatures2d, f"{name.upper()}_create")
        return factory()
    if name == "asift":
        # Fewer features per simulated view: ASIFT multiplies them by the number of views.
        return cv2.AffineFeature_create(cv2.SIFT_create(nfeatures=max(500, max_features // 8)))
    raise InvalidInputError(f"detector: expected one of {', '.join(DETECTORS)}, got {name!r}")


def registration_scale(width: int, height: int, config: FeatureConfig | None = None) -> float:
    """The scale (<= 1) that brings a ``width x height`` image down to ``config.work_megapixels``
    (1 when it is no larger, or with ``work_megapixels = 0``)."""
    cfg = config or FeatureConfig()
    if cfg.work_megapixels > 0 and width * height > cfg.work_megapixels * 1e6:
        return (cfg.work_megapixels * 1e6 / (width * height)) ** 0.5
    return 1.0


def detection_scale(width: int, height: int, config: FeatureConfig | None = None, detector: str | None = None,
                    max_scale: float = 1.0) -> float:
    """The scale (<= 1) at which :func:`detect` works on a ``width x height`` image.

    The smallest of ``max_scale``, the one that brings the image down to
    ``config.work_megapixels`` (registration resolution, as cv2.Stitcher's ``registrationResol``;
    not for ASIFT, which has its own size) and the one that brings its long side down to
    ``config.max_size`` (``asift_max_size`` for ASIFT).
    """
    cfg = config or FeatureConfig()
    name = detector or cfg.detector
    scale = min(1.0, float(max_scale))
    limit = cfg.asift_max_size if name == "asift" else cfg.max_size
    if limit and max(width, height) > limit:
        scale = min(scale, limit / max(width, height))
    if name != "asift":
        scale = min(scale, registration_scale(width, height, cfg))
    return scale


def detect(grey: np.ndarray, config: FeatureConfig | None = None, mask: np.ndarray | None = None,
           detector: str | None = None, max_scale: float = 1.0) -> Keypoints:
    """Detect and describe features of an 8-bit grey image (see :func:`to_grey`).

    Large images are detected on a copy scaled by :func:`detection_scale` (``work_megapixels``,
    ``max_size``, ``max_scale``), with keypoints mapped back to full resolution and the
    registration scale recorded in ``Keypoints.scale``. At most ``max_features`` are kept,
    strongest first (2.5 times as many for ASIFT, which pools about 40 simulated views).
    """
    import cv2

    cfg = config or FeatureConfig()
    name = detector or cfg.detector
    det = _detector(name, cfg.max_features)
    h, w = grey.shape[:2]
    scale = detection_scale(w, h, cfg, name, max_scale)
    img, m = grey, mask
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        img = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST) if mask is not None else None
        # The actual scale per axis after rounding to whole pixels.
        sx, sy = size[0] / w, size[1] / h
    else:
        sx = sy = 1.0
    kps, desc = det.detectAndCompute(img, m)
    # ASIFT pools ~40 simulated views: it keeps more than a single view would.
    cap = int(2.5 * cfg.max_features) if name == "asift" else cfg.max_features
    if desc is None or not kps:
        d = 61 if name == "akaze" else (32 if name in ("orb",) else (64 if name == "brisk" else 128))
        empty = np.zeros((0, d), np.uint8 if name in _BINARY else np.float32)
        return Keypoints(np.zeros((0, 2)), np.zeros(0), empty, name in _BINARY, registration_scale(w, h, cfg))
    # Strongest first, ties broken by position and shape: detectors that run in parallel threads
    # (ASIFT's views) return their keypoints in varying order, and the result must not depend on it.
    attrs = np.array([(k.response, k.pt[0], k.pt[1], k.size, k.angle) for k in kps])
    order = np.lexsort((attrs[:, 4], attrs[:, 3], attrs[:, 2], attrs[:, 1], -attrs[:, 0]))[:cap]
    kps = [kps[i] for i in order]
    desc = desc[order]
    pts = apply_homography(pixel_scale(1.0 / sx, 1.0 / sy), np.array([k.pt for k in kps], dtype=np.float64))
    sizes = np.array([k.size for k in kps], dtype=np.float64) / (0.5 * (sx + sy))
    if name == "rootsift":
        desc = desc.astype(np.float32)
        desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        desc = np.sqrt(desc)
    return Keypoints(pts, sizes, np.ascontiguousarray(desc), name in _BINARY, registration_scale(w, h, cfg))


def _knn_l2(desc_a: np.ndarray, desc_b: np.ndarray, k: int, block: int = 1 << 24):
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


def _knn(desc_a: np.ndarray, desc_b: np.ndarray, binary: bool, matcher: str, k: int = 2):
    """k nearest neighbours of each row of ``desc_a`` in ``desc_b``: (idx (Na, k), dist (Na, k)).

    Every path returns arrays, with no per-match Python objects: brute force by a matrix product
    (float descriptors, :func:`_knn_l2`) or ``cv2.batchDistance`` (binary ones, Hamming distance),
    approximate by a FLANN index (randomised kd-trees for float descriptors, LSH for binary ones).
    Missing neighbours have index -1 and distance inf.
    """
    import cv2

    k = min(k, len(desc_b))
    use_flann = matcher == "flann" or (matcher == "auto" and min(len(desc_a), len(desc_b)) > 4000)
    if use_flann:
        params = (dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1) if binary
                  else dict(algorithm=1, trees=4))
        # FLANN's randomised trees draw from OpenCV's global generator: seed it so that the same
        # images give the same matches in any process, any number of times.
        cv2.setRNGSeed(0x5EED)
        index = cv2.flann_Index(np.ascontiguousarray(desc_b), params)
        idx, dist = index.knnSearch(np.ascontiguousarray(desc_a), k, params=dict(checks=64))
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
        idx, dist = _knn_l2(desc_a, desc_b, k)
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
        idx, dist = _knn_l2(D[g], D[g], kk)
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
    from .geometry import apply_homography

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
    da, db = a.descriptors[qa], b.descriptors[qb]
    if a.binary:
        dist = np.unpackbits(np.bitwise_xor(da, db), axis=1).sum(axis=1).astype(np.float64)
    else:
        dist = np.sqrt(((da.astype(np.float32) - db.astype(np.float32)) ** 2).sum(axis=1)).astype(np.float64)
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


def _tone_curve(grey_a: np.ndarray, grey_b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The monotone 256-entry table that maps b's grey levels onto a's distribution (histogram
    specification over ``mask``; Gonzalez and Woods, Sec. 3.3)."""
    ha = _histogram(grey_a, mask)
    hb = _histogram(grey_b, mask)
    ca = np.cumsum(ha) / max(ha.sum(), 1.0)
    cb = np.cumsum(hb) / max(hb.sum(), 1.0)
    # Level v of b goes to the level of a at the same quantile: mid-bin quantiles, interpolated.
    qa = ca - 0.5 * ha / max(ha.sum(), 1.0)
    qb = cb - 0.5 * hb / max(hb.sum(), 1.0)
    keep = ha > 0
    lut = np.interp(qb, qa[keep], np.arange(256.0)[keep]) if keep.any() else np.arange(256.0)
    return np.clip(lut + 0.5, 0, 255).astype(np.uint8)


def _histogram(grey: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """256-bin histogram of a uint8 image under a mask, float64."""
    import cv2

    return cv2.calcHist([grey], [0], mask, [256], [0, 256]).ravel().astype(np.float64)


def refine_matches(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray, points_a: np.ndarray,
                   window: int = 21, max_shift: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel correspondences at full resolution: where each ``points_a`` lies in image b.

    Image b is warped into image a's frame by ``H`` (a -> b), which removes the rotation, scale
    and foreshortening between the two; the patch around each point of a is then tracked into
    that warped copy by pyramidal Lucas-Kanade (Bouguet's implementation in OpenCV), starting at
    the point itself, and the tracked position is mapped back through ``H``. Keypoints found on
    a downscaled copy, or by a detector with coarse localisation, thus get the precision of the
    full-resolution pixels.

    Parameters
    ----------
    grey_a, grey_b : 2-D uint8 arrays
    H : (3, 3) array
        Maps a to b; accurate to a few px (the tracker's basin).
    points_a : (N, 2) float64 array
        Points of a, px.
    window : int
        Side of the tracked patch, px.
    max_shift : float
        Tracks that move further than this from the prediction of ``H`` (px of a) are dropped.

    Returns
    -------
    points_b : (N, 2) float64 array
        The refined positions in b (NaN where the track failed).
    ok : (N,) bool array
        Tracked, within ``max_shift``, and inside image b.

    References
    ----------
    B. D. Lucas and T. Kanade, "An iterative image registration technique with an application to
    stereo vision", IJCAI 1981. J.-Y. Bouguet, "Pyramidal implementation of the Lucas Kanade
    feature tracker", Intel, 2000.
    """
    import cv2

    pts = np.asarray(points_a, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    out = np.full((n, 2), np.nan)
    if n == 0:
        return out, np.zeros(0, bool)
    # Only the region around the points is warped: a small overlap in a large image stays cheap.
    h_a, w_a = grey_a.shape[:2]
    pad = window + 4
    x0 = int(max(0, np.floor(pts[:, 0].min()) - pad))
    y0 = int(max(0, np.floor(pts[:, 1].min()) - pad))
    x1 = int(min(w_a, np.ceil(pts[:, 0].max()) + pad + 1))
    y1 = int(min(h_a, np.ceil(pts[:, 1].max()) + pad + 1))
    roi_a = np.ascontiguousarray(grey_a[y0:y1, x0:x1])
    M = np.asarray(H, dtype=np.float64) @ translation(x0, y0)
    # dst(x) = b(M x): b resampled on a's pixel grid (WARP_INVERSE_MAP: M maps dst to src).
    warped = cv2.warpPerspective(grey_b, M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # Lucas-Kanade assumes equal brightness; a gain, offset or gamma between the views biases the
    # tracks by tenths of a pixel. Map b's grey levels onto a's first, by matching their
    # histograms over the overlap (any monotone tone curve, estimated from aligned pixels).
    valid = cv2.warpPerspective(np.full(grey_b.shape[:2], 255, np.uint8), M, (x1 - x0, y1 - y0),
                                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    if np.count_nonzero(valid) > 100:
        warped = cv2.LUT(warped, _tone_curve(roi_a, warped, valid))
    p0 = (pts - [x0, y0]).astype(np.float32).reshape(-1, 1, 2)
    p1, status, _ = cv2.calcOpticalFlowPyrLK(
        roi_a, warped, p0, p0.copy(), winSize=(window, window), maxLevel=1,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.003),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2).astype(np.float64)
    ok = status.reshape(-1).astype(bool) & np.isfinite(p1).all(axis=1)
    ok &= np.hypot(*(p1 - p0.reshape(-1, 2)).T) <= max_shift
    q = apply_homography(H, p1 + [x0, y0])
    h_b, w_b = grey_b.shape[:2]
    ok &= np.isfinite(q).all(axis=1) & (q[:, 0] >= 0) & (q[:, 0] <= w_b - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h_b - 1)
    out[ok] = q[ok]
    return out, ok


@dataclass(frozen=True)
class Corners:
    """Corner candidates of one image: the local maxima of the Shi-Tomasi measure, strongest first.

    Attributes
    ----------
    points : (K, 2) float64 array
        Positions, px of the full-resolution image (pixel centres; on a scaled copy, mapped back).
    response : (K,) float32 array
        The smaller eigenvalue of the 7x7 structure tensor, decreasing.
    scale : float
        The copy they were picked on (1 = full resolution).
    """

    points: np.ndarray
    response: np.ndarray
    scale: float


#: Shi-Tomasi parameters of the tracked corners (as goodFeaturesToTrack's qualityLevel, blockSize).
CORNER_QUALITY = 0.01
CORNER_BLOCK = 7


def corner_candidates(grey: np.ndarray, scale: float = 1.0, window: int = 21, offset=(0, 0)) -> Corners:
    """Every local maximum (3x3) of the Shi-Tomasi corner measure of an 8-bit grey image.

    The first half of OpenCV's ``goodFeaturesToTrack`` (``cornerMinEigenVal``, block 7, then
    non-maximum suppression), kept so that one image's candidates serve all its pairs
    (:func:`pick_corners` does the rest per overlap). On boat's six images the 30 per-pair corner
    searches took 0.17-0.24 s; the six images' candidates take 0.12-0.13 s and the 30 picks 0.03 s,
    and a grid's image, in up to 16 tracks, gains more. ``scale`` in (0, 1) picks them on a copy scaled
    by it (INTER_AREA) when its short side stays at least ``2 * window``; ``offset`` is added to
    the positions (``grey`` being a crop at that position).
    """
    import cv2

    img = grey
    s = float(scale)
    sx = sy = 1.0
    if 0 < s < 1 and min(grey.shape[:2]) * s >= 2 * window:
        size = (max(1, round(grey.shape[1] * s)), max(1, round(grey.shape[0] * s)))
        sx, sy = size[0] / grey.shape[1], size[1] / grey.shape[0]
        img = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    else:
        s = 1.0
    eig = cv2.cornerMinEigenVal(img, CORNER_BLOCK, ksize=3)
    peak = cv2.dilate(eig, np.ones((3, 3), np.uint8))
    # Not on the outermost pixels (as goodFeaturesToTrack), and only strict corners (> 0).
    core = np.zeros(eig.shape, bool)
    core[1:-1, 1:-1] = True
    ys, xs = np.nonzero(core & (eig == peak) & (eig > 0))
    resp = eig[ys, xs]
    order = np.argsort(-resp, kind="stable")  # ties in raster order
    pts = np.stack([xs[order], ys[order]], axis=1).astype(np.float64)
    # Pixel centres: x_full = (x_small + 0.5) / s - 0.5 (exactly x_small at full size).
    pts = (pts + 0.5) / [sx, sy] - 0.5 + np.asarray(offset, dtype=np.float64)
    return Corners(np.ascontiguousarray(pts), resp[order], s)


def pick_corners(corners: Corners, region: np.ndarray, max_points: int, min_distance: float,
                 quality: float = CORNER_QUALITY) -> np.ndarray:
    """The corners to track inside ``region``: the second half of ``goodFeaturesToTrack``.

    Candidates inside the uint8 mask ``region`` (full-resolution px) whose response exceeds
    ``quality`` times the strongest inside it, then greedily spaced by ``min_distance`` px,
    strongest first (:func:`homog_cli._kernels.spaced_subset`), at most ``max_points``:
    ``(M, 2)`` float64 positions.
    """
    p = corners.points
    h, w = region.shape[:2]
    inside = region[np.clip(np.rint(p[:, 1]).astype(np.int64), 0, h - 1),
                    np.clip(np.rint(p[:, 0]).astype(np.int64), 0, w - 1)] > 0
    inside &= (p[:, 0] > -0.5) & (p[:, 0] < w - 0.5) & (p[:, 1] > -0.5) & (p[:, 1] < h - 0.5)
    if not inside.any():
        return np.zeros((0, 2))
    resp = corners.response[inside]
    cand = p[inside][resp > quality * resp[0]]  # resp is decreasing: resp[0] is the strongest inside
    keep = kernels().spaced_subset(np.ascontiguousarray(cand), float(min_distance), int(max_points))
    return cand[keep]


def track(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray, max_points: int = 2000,
          masks=(None, None), window: int = 21, max_shift: float = 3.0,
          corner_scale: float = 1.0, corners: Corners | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences by tracking corners of a into b under a known ``H`` (a -> b).

    Shi-Tomasi corners (well conditioned for Lucas-Kanade, unlike blob centres, which slide along
    edges) are picked in the part of image a that ``H`` maps inside image b, spread out over it,
    and tracked with :func:`refine_matches`.

    Parameters
    ----------
    grey_a, grey_b : 2-D uint8 arrays
    H : (3, 3) array
    max_points : int
        Most corners.
    masks : (mask_a, mask_b), optional
        uint8 masks of valid pixels (alpha), or None.
    window, max_shift
        As :func:`refine_matches`.
    corner_scale : float
        In (0, 1]: pick the corners on a copy of a scaled by this (a large image's registration
        scale), then track them at full resolution. A corner only says where the texture is; the
        track's precision comes from the full-resolution patches, and picking on a 12 MP image
        costs ~0.25 s against ~0.02 s on its 2 MP copy.
    corners : Corners, optional
        Image a's candidates from :func:`corner_candidates` (at ``corner_scale``), when the caller
        tracks the same image in several pairs; else they are found in the overlap's bounding box.

    Returns
    -------
    points_a, points_b : (M, 2) float64 arrays
        The successful tracks only (M may be 0).

    References
    ----------
    J. Shi and C. Tomasi, "Good features to track", CVPR 1994.
    """
    import cv2

    h_a, w_a = grey_a.shape[:2]
    valid_b = masks[1] if masks[1] is not None else np.full(grey_b.shape[:2], 255, np.uint8)
    overlap = cv2.warpPerspective(valid_b, np.asarray(H, dtype=np.float64), (w_a, h_a),
                                  flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    if masks[0] is not None:
        overlap = cv2.bitwise_and(overlap, masks[0])
    # Keep whole windows inside the overlap.
    overlap = cv2.erode(overlap, np.ones((window, window), np.uint8))
    area = int(np.count_nonzero(overlap))
    empty = np.zeros((0, 2))
    if area < window * window:
        return empty, empty
    spacing = max(3.0, 0.5 * np.sqrt(area / max_points))
    if corners is None:
        # Searched in the overlap's bounding box only (a strip's overlap is a fraction of each
        # view), with a margin so that the corner measure near its edge is exact.
        x, y, w, h = cv2.boundingRect(overlap)
        m = 4
        x0, y0, x1, y1 = max(0, x - m), max(0, y - m), min(w_a, x + w + m), min(h_a, y + h + m)
        corners = corner_candidates(np.ascontiguousarray(grey_a[y0:y1, x0:x1]), corner_scale, window, (x0, y0))
    pts = pick_corners(corners, overlap, max_points, spacing)
    if len(pts) == 0:
        return empty, empty
    q, ok = refine_matches(grey_a, grey_b, H, pts, window=window, max_shift=max_shift)
    return pts[ok], q[ok]


def to_bgr8(img: np.ndarray) -> np.ndarray:
    """A BGR uint8 copy of any image :func:`to_grey` accepts (colour kept when it is 8-bit colour)."""
    import cv2

    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] in (3, 4):
        return np.ascontiguousarray(img[..., :3])
    grey, _ = to_grey(img)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def draw_matches(image_a: np.ndarray, image_b: np.ndarray, points_a: np.ndarray, points_b: np.ndarray,
                 inliers: np.ndarray, max_lines: int = 300) -> tuple[np.ndarray, int]:
    """Side-by-side picture of the two images with inliers (green) and outliers (red) joined.

    At most ``max_lines`` correspondences in all are drawn, chosen evenly along the list and
    shared between inliers and outliers in their proportion (at least one of each kind present),
    so that a thousand matches do not fill the picture. Returns ``(picture, number drawn)``.
    """
    import cv2

    a, b = to_bgr8(image_a), to_bgr8(image_b)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1]:] = b
    off = np.array([a.shape[1], 0.0])
    inliers = np.asarray(inliers, bool)
    n_in, n = int(inliers.sum()), int(inliers.size)
    budget_in = n_in if n <= max_lines else max(min(n_in, 1), round(max_lines * n_in / max(n, 1)))
    budget = {True: budget_in, False: min(n - n_in, max_lines - budget_in) if n > max_lines else n - n_in}
    drawn = 0
    for kind, colour in ((False, (0, 0, 255)), (True, (0, 200, 0))):
        idx = np.flatnonzero(inliers == kind)
        if idx.size > budget[kind]:
            idx = idx[np.linspace(0, idx.size - 1, budget[kind]).astype(int)] if budget[kind] else idx[:0]
        drawn += idx.size
        for i in idx:  # drawing is not a hot path; OpenCV draws one line per call
            p = tuple(int(round(v)) for v in points_a[i])
            q = tuple(int(round(v)) for v in points_b[i] + off)
            cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
            cv2.circle(canvas, p, 2, colour, -1, cv2.LINE_AA)
            cv2.circle(canvas, q, 2, colour, -1, cv2.LINE_AA)
    return canvas, drawn
