"""One image warped into another frame: into a given size, into its own bounding canvas, or over
the other image as an overlay. Every warp keeps the pixel-centre convention of
:mod:`homog_cli.geometry` (OpenCV's), and leaves out what lies behind the horizon of ``H``.
"""

from __future__ import annotations

import numpy as np

from ..config import INTERPOLATIONS, OVERLAY_MODES
from ..errors import InvalidInputError
from ..features.detection import to_bgr8
from ..geometry import check_homography, orient_homography, translation
from .canvas import Canvas, canvas_bounds, outline

__all__ = ["warp_image", "warp_to_canvas", "overlay"]

#: OpenCV's flag of each interpolation of :func:`warp_image` (names: :data:`INTERPOLATIONS`).
_INTERP = {"nearest": 0, "linear": 1, "cubic": 2, "lanczos": 4, "area": 3}
assert tuple(_INTERP) == INTERPOLATIONS


def warp_image(image: np.ndarray, H, size: tuple[int, int], *, interpolation: str = "linear",
               max_pixels: int = 100_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Warp ``image`` by ``H`` (its pixels -> output pixels) into an output of ``size = (w, h)``.

    Returns the warped image (same shape of channels and dtype) and its validity mask (uint8,
    255 where the output saw the image; an input's alpha channel, when it has one, is warped as
    the mask).

    When the horizon of ``H`` crosses the image, the part behind it (which a projective warp
    would draw mirrored) is left out of the output and its mask.

    Raises
    ------
    InvalidInputError
        For a bad ``H`` or interpolation name.
    CanvasError
        For an output above ``max_pixels`` (checked before allocating).
    """
    import cv2

    H = orient_homography(check_homography(H), image.shape[1], image.shape[0])
    if interpolation not in _INTERP:
        raise InvalidInputError(f"interpolation: expected one of {', '.join(_INTERP)}, got {interpolation!r}")
    w, h = Canvas(int(size[0]), int(size[1]), np.eye(3)).check(max_pixels, "warp").size
    out = cv2.warpPerspective(image, H, (w, h), flags=_INTERP[interpolation], borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)
    src_mask = np.full(image.shape[:2], 255, np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        src_mask = image[..., 3].copy()
    mask = cv2.warpPerspective(src_mask, H, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    front = _in_front(H, image.shape[1], image.shape[0], w, h)
    if front is not None:
        out[~front] = 0
        mask[~front] = 0
    return out, mask


def _in_front(H: np.ndarray, w_src: int, h_src: int, w: int, h: int) -> np.ndarray | None:
    """Output pixels whose source lies in front of the horizon, or None when all of the image does.

    ``warpPerspective`` maps each output pixel p back by ``G = H^-1``; with ``G p = lam [q, 1]`` the
    source q has ``w(q) = (H [q, 1])_3 = 1 / lam``, so q is behind the horizon (``w <= 0``) exactly
    where ``lam = g_3 . p <= 0``: a half-plane of the output, drawn mirrored unless masked.
    """
    pts = outline(w_src, h_src)
    if (pts @ H[2, :2] + H[2, 2] > 0).all():
        return None
    g = np.linalg.inv(H)[2]
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    return (g[0] * xs[None, :] + g[1] * ys[:, None] + g[2]) > 0


def warp_to_canvas(image: np.ndarray, H, size: tuple[int, int] | None = None, *, interpolation: str = "linear",
                   max_pixels: int = 100_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Warp ``image`` by ``H`` into an output of ``size``, or into its own bounding canvas.

    Returns ``(image, H_out)``: the warped image with an alpha channel marking valid pixels (grey +
    alpha for a grey input, BGRA for a colour one; the input's bit depth) and the homography that
    maps the input's pixels to the output's (``T @ H`` with the canvas offset ``T``: into its own
    bounding canvas the output's pixel (0, 0) is the frame's ``(-T[0, 2], -T[1, 2])``).

    Raises
    ------
    CanvasError
        The horizon of ``H`` crosses the image, or the output exceeds ``max_pixels`` (both checked
        before anything is allocated).
    """
    import cv2

    h_img, w_img = image.shape[:2]
    H = orient_homography(check_homography(H), w_img, h_img)  # -H is H: the same image
    if size is None:
        x0, y0, x1, y1 = canvas_bounds(H, w_img, h_img)
        ox, oy = np.floor(x0 + 0.5), np.floor(y0 + 0.5)
        canvas = Canvas(int(np.ceil(x1 + 0.5) - ox), int(np.ceil(y1 + 0.5) - oy), translation(-ox, -oy))
    else:
        canvas = Canvas(int(size[0]), int(size[1]), np.eye(3))
    w, h = canvas.check(max_pixels, "warp").size
    H_out = canvas.T @ H
    warped, mask = warp_image(image, H_out, (w, h), interpolation=interpolation, max_pixels=max_pixels)
    full = np.iinfo(image.dtype).max if np.issubdtype(image.dtype, np.integer) else 1.0
    alpha = ((mask > 0) * full).astype(image.dtype)
    if warped.ndim == 2 or warped.shape[2] == 1:
        return cv2.merge([warped.reshape(h, w), alpha]), H_out
    return np.dstack([warped[..., :3], alpha]), H_out


def overlay(image_a: np.ndarray, image_b: np.ndarray, H, *, mode: str = "checkerboard", tile: int = 64) -> np.ndarray:
    """B with A warped into its frame: a ``checkerboard`` of the two or a 50/50 ``blend`` (BGR uint8)."""
    if mode not in OVERLAY_MODES:
        raise InvalidInputError(f"overlay mode: expected one of {', '.join(OVERLAY_MODES)}, got {mode!r}")
    a, b = to_bgr8(image_a), to_bgr8(image_b)
    warped, mask = warp_image(a, H, (b.shape[1], b.shape[0]))
    if mode == "blend":
        valid = mask > 0
        out = b.copy()
        out[valid] = ((warped[valid].astype(np.uint16) + b[valid]) // 2).astype(np.uint8)
        return out
    import cv2

    # The cells from one row and one column index (an outer sum), not a full index grid; the copy
    # under the mask in OpenCV (which releases the GIL: the report draws pictures on threads).
    rows = (np.arange(b.shape[0]) // tile) % 2
    cols = (np.arange(b.shape[1]) // tile) % 2
    cells = np.where((rows[:, None] ^ cols[None, :]) == 0, np.uint8(255), np.uint8(0))
    out = b.copy()
    cv2.copyTo(warped, cv2.bitwise_and(cells, mask), out)
    return out
