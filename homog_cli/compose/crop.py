"""The crop: the largest axis-aligned rectangle of a canvas that the images cover, found from
their footprints on a small coverage map before any pixel is composed (the same rectangle in
memory and block by block).
"""

from __future__ import annotations

import numpy as np

from ..geometry import pixel_scale

__all__ = ["covered_rectangle", "largest_rectangle"]


def covered_rectangle(sizes: list, transforms: list, size: tuple[int, int], work_side: int = 400, *,
                      every: bool = False):
    """``(x, y, w, h)``: the largest axis-aligned rectangle of a ``size = (W, H)`` canvas that the
    images (``sizes`` of ``(width, height)``, ``transforms`` into the canvas) cover (``every``:
    that every one of them covers, a stack's common area), found on a coverage map of
    ``work_side`` px at most (nothing of canvas size is allocated) and shrunk to whole cells of it,
    so that all of it is covered; ``(0, 0, 0, 0)`` when nothing is."""
    import cv2

    W, Hc = size
    s = min(1.0, work_side / max(W, Hc))
    w, h = max(1, int(W * s)), max(1, int(Hc * s))
    # The work cell (c, r) spans canvas edges [c / s, (c + 1) / s); its centre is tested, and the
    # erosion by one cell keeps only cells whose neighbours are covered too, so all of it is.
    S = pixel_scale(s)
    small = np.full((h, w), 255 if every else 0, np.uint8)
    for (iw, ih), T in zip(sizes, transforms):
        one = cv2.warpPerspective(np.full((ih, iw), 255, np.uint8), S @ T, (w, h), flags=cv2.INTER_NEAREST,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        small = small & one if every else small | one
    small = cv2.erode(small, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    x, y, bw, bh = largest_rectangle(small > 0)
    if bw == 0:
        return 0, 0, 0, 0
    x0, y0 = int(np.ceil(x / s)), int(np.ceil(y / s))
    x1, y1 = min(W, int(np.floor((x + bw) / s))), min(Hc, int(np.floor((y + bh) / s)))
    return x0, y0, max(0, x1 - x0), max(0, y1 - y0)


def largest_rectangle(full: np.ndarray) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` of the largest rectangle of True cells of a 2-D boolean array (the largest
    rectangle under a histogram, row by row: O(h w))."""
    h, w = full.shape
    heights = np.zeros(w, np.int64)
    best = (0, 0, 0, 0, 0)
    for r in range(h):  # O(h * w) on the small copy: a few hundred rows
        heights = np.where(full[r], heights + 1, 0)
        stack = []
        for c in range(w + 1):
            cur = heights[c] if c < w else 0
            start = c
            while stack and stack[-1][1] >= cur:
                start, hgt = stack.pop()
                area = hgt * (c - start)
                if area > best[0]:
                    best = (area, start, r - hgt + 1, c - start, hgt)
            stack.append((start, cur))
    _, x, y, bw, bh = best
    return x, y, bw, bh
