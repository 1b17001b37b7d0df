"""Exposure compensation: one gain per image, found where the images overlap on a downscaled
canvas.

References
----------
M. Brown and D. Lowe, "Automatic panoramic image stitching using invariant features", IJCV 74,
2007, Sec. 6 (gain compensation).
"""

from __future__ import annotations

import numpy as np

from ..features.detection import to_bgr8
from .canvas import footprint_roi, warp_roi, work_scale

__all__ = ["gain_compensation", "apply_gain"]


def gain_compensation(images: list[np.ndarray], transforms: list[np.ndarray], size: tuple[int, int],
                      sigma_n: float = 10.0, sigma_g: float = 0.1, work_pixels: int = 500_000) -> np.ndarray:
    """One gain per image that equalises their mean intensities where they overlap.

    Minimises ``sum_ij N_ij ((g_i I_ij - g_j I_ji)^2 / sigma_n^2 + (1 - g_i)^2 / sigma_g^2)`` on a
    downscaled canvas (``transforms[i]`` maps image i into the ``size = (W, H)`` canvas). Each
    image is kept over its footprint's rectangle only, and only pairs whose rectangles meet are
    compared, so memory and time grow with the images and their overlaps, not the canvas times
    the number of images.

    Returns
    -------
    (N,) array
        The gains; 1 for an image that overlaps nothing.
    """
    import cv2

    W, Hc = size
    S, w, h = work_scale(W, Hc, work_pixels)
    n = len(images)
    rois, greys, masks = [], [], []
    for img, T in zip(images, transforms):
        ST = S @ T
        roi = footprint_roi(ST, img.shape[1], img.shape[0], w, h)
        g = cv2.cvtColor(to_bgr8(img), cv2.COLOR_BGR2GRAY).astype(np.float32)
        rois.append(roi)
        greys.append(warp_roi(g, ST, roi, cv2.INTER_LINEAR))
        masks.append(warp_roi(np.ones(g.shape, np.uint8), ST, roi, cv2.INTER_NEAREST) > 0)
    A = np.zeros((n, n))
    b = np.zeros(n)
    for i in range(n):
        xi, yi, wi, hi = rois[i]
        for j in range(n):
            xj, yj, wj, hj = rois[j]
            x0, y0, x1, y1 = max(xi, xj), max(yi, yj), min(xi + wi, xj + wj), min(yi + hi, yj + hj)
            if i == j or x1 <= x0 or y1 <= y0:
                continue
            mi = masks[i][y0 - yi:y1 - yi, x0 - xi:x1 - xi]
            mj = masks[j][y0 - yj:y1 - yj, x0 - xj:x1 - xj]
            both = mi & mj
            N = float(both.sum())
            if N == 0:
                continue
            Iij = float(greys[i][y0 - yi:y1 - yi, x0 - xi:x1 - xi][both].mean())
            Iji = float(greys[j][y0 - yj:y1 - yj, x0 - xj:x1 - xj][both].mean())
            A[i, i] += N * (Iij**2 / sigma_n**2 + 1.0 / sigma_g**2)
            A[i, j] -= N * Iij * Iji / sigma_n**2
            b[i] += N / sigma_g**2
    for i in range(n):
        if A[i, i] == 0:  # overlaps nothing: leave it alone
            A[i, i], b[i] = 1.0, 1.0
    return np.linalg.solve(A, b)


def apply_gain(image: np.ndarray, gain: float) -> np.ndarray:
    """An 8- or 16-bit image times ``gain``, saturated (the image itself for a gain of 1)."""
    if gain == 1.0:
        return image
    return np.clip(image.astype(np.float32) * gain, 0, np.iinfo(image.dtype).max).astype(image.dtype)
