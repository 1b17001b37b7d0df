"""A picture of correspondences: the two images side by side, inliers and outliers joined."""

from __future__ import annotations

import numpy as np

from .detection import to_bgr8

__all__ = ["draw_matches"]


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
