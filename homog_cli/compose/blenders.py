"""Blenders: how the warped images that cover one rectangle of a canvas become its colours.

Each is a small class in OpenCV's (and OpenStitching's) shape: :meth:`~Blender.prepare` a
rectangle, :meth:`~Blender.feed` it each warped image with the mask of the pixels it may give and
its place, then :meth:`~Blender.result` for any part of the rectangle. Images are 8 or 16 bits,
with one channel (grey) or three (BGR); the result has the same channels and depth.

References
----------
P. Burt and E. Adelson, "A multiresolution spline with application to image mosaics", ACM TOG
2(4), 1983 (multi-band blending).
M. Brown and D. Lowe, "Automatic panoramic image stitching using invariant features", IJCV 74,
2007, Sec. 7 (feather weights and multi-band blending in stitching).
"""

from __future__ import annotations

import numpy as np

from ..config import BLENDERS
from ..errors import InvalidInputError

__all__ = ["Blender", "FeatherBlender", "MultiBandBlender", "NoBlender", "make_blender", "border_distance"]


def border_distance(h: int, w: int) -> np.ndarray:
    """Distance of each pixel of an ``h x w`` image to its border (feather weights), float32,
    >= 1 inside."""
    import cv2

    inner = np.zeros((h + 2, w + 2), np.uint8)
    inner[1:-1, 1:-1] = 255
    return cv2.distanceTransform(inner, cv2.DIST_L2, 3)[1:-1, 1:-1].astype(np.float32)


class Blender:
    """The interface (and the ``none`` blender's bookkeeping).

    Attributes
    ----------
    margin : int
        Context (px) a tile needs around it so that its result is the whole canvas's there.
    weighted : bool
        Whether :meth:`feed` takes per-pixel weights (the feather weights, warped with the image).
    """

    margin = 0
    weighted = False

    def prepare(self, rect: tuple[int, int, int, int], channels: int, dtype=np.uint8) -> None:
        """Start on the canvas rectangle ``rect = (x, y, w, h)`` with images of ``channels`` (1 or 3)
        and ``dtype`` (uint8 or uint16)."""
        self.rect, self.channels, self.dtype = rect, channels, np.dtype(dtype)

    def feed(self, image: np.ndarray, mask: np.ndarray, rect: tuple[int, int, int, int],
             weights: np.ndarray | None = None) -> None:
        """Add ``image`` (the prepared dtype, the size of ``rect``, a part of the prepared
        rectangle), giving the pixels where ``mask`` (uint8) is non-zero."""
        raise NotImplementedError

    def result(self, rect: tuple[int, int, int, int]) -> np.ndarray:
        """The blended colours (the prepared dtype and ``channels``) of ``rect``, a part of the
        prepared rectangle; 0 where nothing was fed."""
        raise NotImplementedError

    def _shape(self, w: int, h: int) -> tuple:
        return (h, w) if self.channels == 1 else (h, w, self.channels)

    def _to_dtype(self, values: np.ndarray) -> np.ndarray:
        """Rounded and saturated to the prepared dtype (OpenCV's, not numpy's element-wise code:
        on a many-megapixel canvas that is most of the time)."""
        import cv2

        if self.dtype == np.uint8:
            return cv2.convertScaleAbs(values)
        return np.clip(np.rint(values), 0, np.iinfo(self.dtype).max).astype(self.dtype)

    def _local(self, rect) -> tuple[slice, slice]:
        x, y, w, h = rect
        return slice(y - self.rect[1], y - self.rect[1] + h), slice(x - self.rect[0], x - self.rect[0] + w)


class NoBlender(Blender):
    """Later images overwrite earlier ones."""

    def prepare(self, rect, channels, dtype=np.uint8):
        super().prepare(rect, channels, dtype)
        self.out = np.zeros(self._shape(rect[2], rect[3]), self.dtype)

    def feed(self, image, mask, rect, weights=None):
        import cv2

        # copyTo with a mask: no boolean-index copies on a many-megapixel canvas.
        cv2.copyTo(image, mask, self.out[self._local(rect)])

    def result(self, rect):
        return np.ascontiguousarray(self.out[self._local(rect)])


class FeatherBlender(Blender):
    """The weighted mean of the images, each weighted by its distance to its own border."""

    weighted = True

    def prepare(self, rect, channels, dtype=np.uint8):
        super().prepare(rect, channels, dtype)
        self.acc = np.zeros(self._shape(rect[2], rect[3]), np.float32)  # the running weighted mean so far
        self.wsum = np.zeros((rect[3], rect[2]), np.float32)

    def feed(self, image, mask, rect, weights=None):
        import cv2

        weights *= mask > 0
        part = self._local(rect)
        acc, wsum = self.acc[part], self.wsum[part]
        # (acc wsum + image w) / (wsum + w) in place, with one weight per pixel for every channel
        # (blendLinear), where a sum of products would need a weight map per channel.
        acc[...] = cv2.blendLinear(acc, image.astype(np.float32), wsum, weights)
        wsum += weights

    def result(self, rect):
        return self._to_dtype(self.acc[self._local(rect)])  # 0 where nothing was fed


class MultiBandBlender(Blender):
    """OpenCV's Laplacian-pyramid blender (:data:`BANDS` bands); grey images go through it as
    three equal channels, which it blends alike, and 16-bit ones at half their value (its pyramid
    is signed 16-bit), so that they keep 15 of their 16 bits."""

    #: Bands of the pyramid (OpenCV's default).
    BANDS = 5
    #: The pyramid's reach: 5x5 kernels at each of BANDS levels, 2^BANDS px a pixel at the coarsest
    #: (8 such pixels of context); with it a tile's result is the whole canvas's to within one grey
    #: level (docs/decisions/004-block-compositing.md).
    margin = 8 * 2 ** BANDS

    def prepare(self, rect, channels, dtype=np.uint8):
        import cv2

        super().prepare(rect, channels, dtype)
        self.blender = cv2.detail.MultiBandBlender(0, self.BANDS)
        self.blender.prepare(tuple(int(v) for v in rect))
        self.out = None

    def feed(self, image, mask, rect, weights=None):
        import cv2

        if image.ndim == 2:
            image = cv2.merge([image] * 3)
        image = (image >> 1) if image.dtype == np.uint16 else image
        self.blender.feed(image.astype(np.int16), mask, (int(rect[0]), int(rect[1])))

    def result(self, rect):
        import cv2

        if self.out is None:
            res, _ = self.blender.blend(None, None)
            res = np.maximum(res, 0)  # no abs of ringing
            self.out = cv2.convertScaleAbs(res) if self.dtype == np.uint8 else self._to_dtype(res.astype(np.float32) * 2)
            if self.channels == 1:
                self.out = np.ascontiguousarray(self.out[..., 0])
        return np.ascontiguousarray(self.out[self._local(rect)])


_BY_NAME = {"feather": FeatherBlender, "multiband": MultiBandBlender, "none": NoBlender}
assert tuple(_BY_NAME) == BLENDERS


def make_blender(name: str) -> Blender:
    """The blender called ``name`` (:data:`homog_cli.config.BLENDERS`).

    Raises
    ------
    InvalidInputError
        An unknown name.
    """
    if name not in _BY_NAME:
        raise InvalidInputError(f"blend: expected one of {', '.join(BLENDERS)}, got {name!r}")
    return _BY_NAME[name]()
