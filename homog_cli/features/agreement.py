"""Photometric agreement of two images under a homography: does the overlap look alike once b is
carried onto a?

The score is the zero-mean normalised cross-correlation of the gradient magnitudes of image a and
of image b warped onto a by H, over the overlap, on copies of at most :data:`AGREEMENT_PIXELS`
pixels. Gradient magnitudes rather than intensities, so that a change of exposure, gain or gamma
(which NCC absorbs only when it is affine) and a change of colour do not lower it; edges under a
right H land on edges. 1 is perfect agreement; a wrong H (another plane, a repeated structure
that matched the wrong copy) gives about 0 (NCC as a registration measure: Brown, ACM Computing
Surveys 24(4), 1992; on gradients: Pluim, Maintz and Viergever, IEEE TMI 19(8), 2000).

A per-block score (a 4x4 grid over the overlap, blocks with enough texture) says where the
overlap disagrees: its lowest value is reported beside the score.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["photometric_agreement", "AGREEMENT_PIXELS", "MIN_OVERLAP"]

#: Copies are scaled down to at most this many pixels (the score is about structure, not detail).
AGREEMENT_PIXELS = 120_000
#: Smaller overlaps (fraction of a) give no score.
MIN_OVERLAP = 0.02
_BLOCKS = 4


def _zncc(x: np.ndarray, y: np.ndarray) -> float | None:
    x = x - x.mean()
    y = y - y.mean()
    d = math.sqrt(float((x * x).sum()) * float((y * y).sum()))
    return float((x * y).sum()) / d if d > 0 else None


def photometric_agreement(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray) -> dict | None:
    """Score how well the overlap of two grey images agrees under ``H`` (a -> b).

    Parameters
    ----------
    grey_a, grey_b : (H, W) uint8 or float arrays
    H : (3, 3) array
        Maps a to b (:mod:`homog_cli.geometry` conventions).

    Returns
    -------
    dict or None
        ``score`` (ZNCC of gradient magnitudes over the overlap, -1..1), ``worst_block`` (the
        lowest of the 4x4 blocks of the overlap with texture, None when fewer than two have),
        ``overlap`` (fraction of a's copy that b covers); None when the overlap is below
        :data:`MIN_OVERLAP` or textureless.
    """
    import cv2

    def small(img):
        h, w = img.shape[:2]
        s = min(1.0, math.sqrt(AGREEMENT_PIXELS / float(h * w)))
        if s < 1.0:
            img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        return img.astype(np.float32), s

    a, s_a = small(grey_a)
    b, s_b = small(grey_b)
    # Pixel centres: x_small = s x + (s - 1) / 2 (OpenCV's resize grid).
    S_a = np.array([[s_a, 0, (s_a - 1) / 2], [0, s_a, (s_a - 1) / 2], [0, 0, 1.0]])
    S_b = np.array([[s_b, 0, (s_b - 1) / 2], [0, s_b, (s_b - 1) / 2], [0, 0, 1.0]])
    Hs = S_b @ np.asarray(H, dtype=np.float64) @ np.linalg.inv(S_a)
    h, w = a.shape
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    with np.errstate(all="ignore"):
        warped = cv2.warpPerspective(b, Hs, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = cv2.warpPerspective(np.ones_like(b), Hs, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                                    borderValue=0)
    mask = cv2.erode((valid > 0.999).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    if mask.mean() < MIN_OVERLAP:
        return None

    def gradient(img):
        img = cv2.GaussianBlur(img, (0, 0), 1.0)
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
        return np.sqrt(gx * gx + gy * gy)

    ga, gb = gradient(a), gradient(warped)
    x, y = ga[mask].astype(np.float64), gb[mask].astype(np.float64)
    score = _zncc(x, y)
    if score is None:
        return None
    # The same statistic per block of a 4x4 grid over the overlap's bounding box, from sums.
    ys, xs = np.nonzero(mask)
    by = np.minimum((ys - ys.min()) * _BLOCKS // max(ys.max() - ys.min() + 1, 1), _BLOCKS - 1)
    bx = np.minimum((xs - xs.min()) * _BLOCKS // max(xs.max() - xs.min() + 1, 1), _BLOCKS - 1)
    blk = by * _BLOCKS + bx
    k = _BLOCKS * _BLOCKS
    n = np.bincount(blk, minlength=k).astype(np.float64)
    sx, sy = np.bincount(blk, x, k), np.bincount(blk, y, k)
    sxx, syy, sxy = np.bincount(blk, x * x, k), np.bincount(blk, y * y, k), np.bincount(blk, x * y, k)
    with np.errstate(divide="ignore", invalid="ignore"):
        vx = sxx - sx * sx / n
        vy = syy - sy * sy / n
        cxy = sxy - sx * sy / n
        z = cxy / np.sqrt(vx * vy)
    # Blocks with enough pixels and texture (a flat block says nothing).
    good = (n >= 400) & (vx / np.maximum(n, 1) >= 1.0) & np.isfinite(z)
    blocks = z[good]
    return {"score": round(score, 6), "worst_block": round(float(blocks.min()), 6) if len(blocks) >= 2 else None,
            "overlap": round(float(mask.mean()), 6)}
