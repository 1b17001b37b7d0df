"""Seams: each image's part of the overlaps, cut along dynamic-programming seams on a downscaled
canvas (OpenCV's DpSeamFinder) and drawn at full size one rectangle at a time, so that nothing of
canvas size is held per image.
"""

from __future__ import annotations

import numpy as np

from ..features.detection import to_bgr8
from ..geometry import translation
from .canvas import footprint_roi, warp_roi, work_scale

__all__ = ["Seams", "find_seams"]

#: px the seam mask is drawn past a rectangle before it is dilated and cut back: its edge pixels
#: are then dilated from their neighbours outside, as on the whole canvas.
_RIM = 2


class Seams:
    """Each image's seam mask on the work canvas (``masks[k] = (uint8 array, (x, y))``, over its
    rectangle there) and ``S``, the canvas -> work-canvas scale."""

    def __init__(self, masks: list, S: np.ndarray):
        self.masks, self.S = masks, S

    def mask(self, k: int, rect: tuple[int, int, int, int]) -> np.ndarray:
        """Image ``k``'s seam mask over the canvas rectangle ``rect = (x, y, w, h)``, resampled
        (nearest) from the work canvas and dilated a little, so that the cut still blends across a
        few pixels; the same pixels whatever the rectangle."""
        import cv2

        small, (x0, y0) = self.masks[k]
        x, y, w, h = rect
        x, y, w, h = x - _RIM, y - _RIM, w + 2 * _RIM, h + 2 * _RIM
        # Canvas pixel (x + c, y + r) sits at S @ (x + c, y + r) on the work canvas, in the mask at
        # that minus its corner.
        M = (translation(-x0, -y0) @ self.S @ translation(x, y))[:2]
        big = cv2.warpAffine(small, M, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.ascontiguousarray(cv2.dilate(big, np.ones((5, 5), np.uint8))[_RIM:-_RIM, _RIM:-_RIM])


def find_seams(images: list[np.ndarray], transforms: list[np.ndarray], size: tuple[int, int],
               work_pixels: int = 400_000) -> Seams:
    """The seams of images whose ``transforms`` map them into a ``size = (W, H)`` canvas, found
    on a copy of at most ``work_pixels``. Images go to the finder as their rectangles with their
    corners."""
    import cv2

    W, Hc = size
    S, w, h = work_scale(W, Hc, work_pixels)
    imgs, masks, corners = [], [], []
    for im, T in zip(images, transforms):
        bgr = to_bgr8(im)
        ST = S @ T
        roi = footprint_roi(ST, bgr.shape[1], bgr.shape[0], w, h)
        roi = (roi[0], roi[1], max(1, roi[2]), max(1, roi[3]))
        imgs.append(warp_roi(bgr, ST, roi, cv2.INTER_LINEAR).astype(np.float32))
        masks.append(cv2.UMat(warp_roi(np.full(bgr.shape[:2], 255, np.uint8), ST, roi, cv2.INTER_NEAREST)))
        corners.append((int(roi[0]), int(roi[1])))
    out = cv2.detail.DpSeamFinder("COLOR").find(imgs, corners, masks)
    return Seams([(m.get() if isinstance(m, cv2.UMat) else m, c) for m, c in zip(out, corners)], S)
