"""The canvas a warp or a mosaic is drawn on: its size and offset as a value (:class:`Canvas`),
planned from the images' outlines, checked against the pixel guard only when it is allocated.

Pixel centres of a canvas sit at integers (:mod:`homog_cli.geometry`); its first pixel covers the
smallest bound of what is drawn on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CanvasError
from ..geometry import apply_homography, pixel_scale, translation

__all__ = ["Canvas", "outline", "canvas_bounds", "plan_canvas", "footprint_roi", "warp_roi", "work_scale"]


def outline(width: int, height: int, samples: int = 16) -> np.ndarray:
    """Points along the border of a ``width x height`` image (pixel edges), ``(4 * samples, 2)``."""
    t = np.linspace(0.0, 1.0, samples, endpoint=False)
    x0, y0, x1, y1 = -0.5, -0.5, width - 0.5, height - 0.5
    top = np.stack([x0 + t * (x1 - x0), np.full_like(t, y0)], 1)
    right = np.stack([np.full_like(t, x1), y0 + t * (y1 - y0)], 1)
    bottom = np.stack([x1 - t * (x1 - x0), np.full_like(t, y1)], 1)
    left = np.stack([np.full_like(t, x0), y1 - t * (y1 - y0)], 1)
    return np.concatenate([top, right, bottom, left])


def canvas_bounds(H: np.ndarray, width: int, height: int, *, name: str = "image") -> tuple[float, float, float, float]:
    """Bounds ``(x_min, y_min, x_max, y_max)`` of an image's outline mapped by ``H``.

    Raises
    ------
    CanvasError
        If ``H`` sends part of the image through the horizon (``w <= 0`` on its outline).
    """
    pts = outline(width, height)
    w = pts @ H[2, :2] + H[2, 2]
    if not (w > 1e-12 * np.abs(H).max()).all():
        raise CanvasError(f"{name}: the homography sends part of the image through the horizon "
                          f"(w <= 0 on its border); it cannot be warped onto a flat canvas")
    m = apply_homography(H, pts)
    return float(m[:, 0].min()), float(m[:, 1].min()), float(m[:, 0].max()), float(m[:, 1].max())


@dataclass(frozen=True)
class Canvas:
    """A canvas: ``width x height`` pixels, and ``T``, which maps the frame the images' transforms
    lead to (the reference image's) into it.

    Attributes
    ----------
    width, height : int
    T : (3, 3) array
        Translation (and crop) into the canvas: ``T @ transforms[i]`` maps image i onto it.
    widest : str or None
        The image whose footprint spreads the most (named when the canvas is refused).
    """

    width: int
    height: int
    T: np.ndarray
    widest: str | None = None

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    @property
    def pixels(self) -> int:
        return self.width * self.height

    def check(self, max_pixels: int, what: str = "mosaic") -> "Canvas":
        """This canvas, when it can be allocated: not empty and at most ``max_pixels``.

        Raises
        ------
        CanvasError
            Naming the size, the guard and the image that spreads the most.
        """
        if self.width <= 0 or self.height <= 0:
            raise CanvasError(f"{what}: empty canvas ({self.width}x{self.height})")
        if self.pixels > max_pixels:
            raise CanvasError(f"{what}: a {self.width}x{self.height} canvas ({self.pixels:.3g} pixels) is more than "
                              f"max_pixels = {max_pixels:.3g}" + (f"; {self.widest} spreads the most" if self.widest else ""))
        return self

    def cropped(self, rect: tuple[int, int, int, int]) -> "Canvas":
        """The part ``(x, y, w, h)`` of this canvas.

        Raises
        ------
        CanvasError
            An empty rectangle (nothing is fully covered).
        """
        x, y, w, h = rect
        if w <= 0 or h <= 0:
            raise CanvasError("crop: no rectangle is fully covered")
        return Canvas(int(w), int(h), translation(-x, -y) @ self.T, self.widest)


def plan_canvas(sizes: list[tuple[int, int]], transforms: list[np.ndarray],
                names: list[str] | None = None) -> Canvas:
    """The :class:`Canvas` covering every image's warped outline (``sizes`` of ``(width,
    height)``). Its size is a value: :meth:`Canvas.check` applies the pixel guard when the canvas
    is to be allocated, and a caller that writes block by block may go past it.

    Raises
    ------
    CanvasError
        A horizon through an image (naming it).
    """
    names = names or [f"image {i}" for i in range(len(sizes))]
    bounds = [canvas_bounds(T, w, h, name=n) for (w, h), T, n in zip(sizes, transforms, names)]
    x0 = min(b[0] for b in bounds)
    y0 = min(b[1] for b in bounds)
    x1 = max(b[2] for b in bounds)
    y1 = max(b[3] for b in bounds)
    # Pixel centres of the canvas sit at integers; its first pixel covers the smallest bound.
    ox, oy = np.floor(x0 + 0.5), np.floor(y0 + 0.5)
    w = int(np.ceil(x1 + 0.5) - ox)
    h = int(np.ceil(y1 + 0.5) - oy)
    widest = max(range(len(bounds)), key=lambda i: (bounds[i][2] - bounds[i][0]) * (bounds[i][3] - bounds[i][1]))
    return Canvas(w, h, translation(-ox, -oy), names[widest])


def footprint_roi(H: np.ndarray, w_img: int, h_img: int, W: int, H_c: int) -> tuple[int, int, int, int]:
    """Integer bounding box ``(x, y, w, h)`` of an image's footprint in a ``W x H_c`` canvas,
    clipped to it (one pixel of slack past the far edges)."""
    x0, y0, x1, y1 = canvas_bounds(H, w_img, h_img)
    xa, ya = max(0, int(np.floor(x0 + 0.5))), max(0, int(np.floor(y0 + 0.5)))
    xb, yb = min(W, int(np.ceil(x1 + 0.5)) + 1), min(H_c, int(np.ceil(y1 + 0.5)) + 1)
    return xa, ya, max(0, xb - xa), max(0, yb - ya)


def warp_roi(img: np.ndarray, H: np.ndarray, roi, flags: int, border: int = 0) -> np.ndarray:
    """``img`` warped by ``H`` into the canvas rectangle ``roi = (x, y, w, h)`` only (peak memory:
    that rectangle)."""
    import cv2

    x, y, w, h = roi
    return cv2.warpPerspective(img, translation(-x, -y) @ H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=border)


def work_scale(W: int, H: int, work_pixels: int) -> tuple[np.ndarray, int, int]:
    """A downscaled stand-in of a ``W x H`` canvas with at most ``work_pixels`` (where gains and
    seams are found): ``(S, w, h)``, ``S`` the canvas -> work-canvas scale."""
    s = min(1.0, float(np.sqrt(work_pixels / max(1, W * H))))
    return pixel_scale(s), max(1, int(round(W * s))), max(1, int(round(H * s)))
