"""Warping and compositing: an image into another's frame, overlays, and a mosaic canvas.

Every warp keeps the pixel-centre convention of :mod:`homog_cli.geometry` (OpenCV's). A canvas is
refused, before anything is allocated, when a homography sends part of an image through the
horizon or when it would exceed ``max_pixels``.
"""

from __future__ import annotations

import numpy as np

from .errors import CanvasError, InvalidInputError
from .geometry import apply_homography, check_homography

__all__ = ["warp_image", "warp_to_canvas", "overlay", "outline", "canvas_bounds", "mosaic"]

_INTERP = {"nearest": 0, "linear": 1, "cubic": 2, "lanczos": 4, "area": 3}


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


def _check_canvas(width: int, height: int, max_pixels: int, what: str) -> None:
    if width <= 0 or height <= 0:
        raise CanvasError(f"{what}: empty canvas ({width}x{height})")
    if width * height > max_pixels:
        raise CanvasError(f"{what}: a {width}x{height} canvas ({width * height:.3g} pixels) is more than "
                          f"max_pixels = {max_pixels:.3g}")


def warp_image(image: np.ndarray, H, size: tuple[int, int], *, interpolation: str = "linear",
               max_pixels: int = 100_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Warp ``image`` by ``H`` (its pixels -> output pixels) into an output of ``size = (w, h)``.

    Returns the warped image and its validity mask (uint8, 255 where the output saw the image).

    Raises
    ------
    InvalidInputError
        For a bad ``H`` or interpolation name.
    CanvasError
        For an output above ``max_pixels`` (checked before allocating).
    """
    import cv2

    H = check_homography(H)
    if interpolation not in _INTERP:
        raise InvalidInputError(f"interpolation: expected one of {', '.join(_INTERP)}, got {interpolation!r}")
    w, h = int(size[0]), int(size[1])
    _check_canvas(w, h, max_pixels, "warp")
    flags = _INTERP[interpolation]
    out = cv2.warpPerspective(image, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    src_mask = np.full(image.shape[:2], 255, np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        src_mask = image[..., 3].copy()
    mask = cv2.warpPerspective(src_mask, H, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    return out, mask


def warp_to_canvas(image: np.ndarray, H, size: tuple[int, int] | None = None, *, interpolation: str = "linear",
                   max_pixels: int = 100_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Warp ``image`` by ``H`` into an output of ``size``, or into its own bounding canvas.

    Returns ``(rgba, H_out)``: the warped image with an alpha channel marking valid pixels (BGRA,
    or grey + alpha as BGRA for a grey input; same bit depth as the input) and the homography that
    maps the input's pixels to the output's (``T @ H`` with the canvas offset ``T``).

    Raises
    ------
    CanvasError
        The horizon of ``H`` crosses the image, or the output exceeds ``max_pixels`` (both checked
        before anything is allocated).
    """
    import cv2

    H = check_homography(H)
    h_img, w_img = image.shape[:2]
    if size is None:
        x0, y0, x1, y1 = canvas_bounds(H, w_img, h_img)
        ox, oy = np.floor(x0 + 0.5), np.floor(y0 + 0.5)
        w, h = int(np.ceil(x1 + 0.5) - ox), int(np.ceil(y1 + 0.5) - oy)
        _check_canvas(w, h, max_pixels, "warp")
        T = np.array([[1.0, 0, -ox], [0, 1.0, -oy], [0, 0, 1]])
    else:
        w, h = int(size[0]), int(size[1])
        _check_canvas(w, h, max_pixels, "warp")
        T = np.eye(3)
    H_out = T @ H
    warped, mask = warp_image(image, H_out, (w, h), interpolation=interpolation, max_pixels=max_pixels)
    colour = cv2.cvtColor(warped, cv2.COLOR_GRAY2BGR) if warped.ndim == 2 else warped[..., :3]
    full = np.iinfo(image.dtype).max if np.issubdtype(image.dtype, np.integer) else 1.0
    alpha = ((mask > 0) * full).astype(image.dtype)
    return np.dstack([colour, alpha]), H_out


def _as_bgr8(img: np.ndarray) -> np.ndarray:
    import cv2

    from .features import to_grey

    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3:
        return img
    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 4:
        return img[..., :3].copy()
    grey, _ = to_grey(img)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def overlay(image_a: np.ndarray, image_b: np.ndarray, H, *, mode: str = "checkerboard", tile: int = 64) -> np.ndarray:
    """B with A warped into its frame: a ``checkerboard`` of the two or a 50/50 ``blend`` (BGR uint8)."""
    if mode not in ("checkerboard", "blend"):
        raise InvalidInputError(f"overlay mode: expected 'checkerboard' or 'blend', got {mode!r}")
    a, b = _as_bgr8(image_a), _as_bgr8(image_b)
    warped, mask = warp_image(a, H, (b.shape[1], b.shape[0]))
    valid = mask > 0
    out = b.copy()
    if mode == "blend":
        out[valid] = ((warped[valid].astype(np.uint16) + b[valid]) // 2).astype(np.uint8)
    else:
        yy, xx = np.mgrid[0:b.shape[0], 0:b.shape[1]]
        cells = ((yy // tile + xx // tile) % 2 == 0) & valid
        out[cells] = warped[cells]
    return out


def mosaic(images: list[np.ndarray], transforms: list[np.ndarray], *, max_pixels: int = 100_000_000,
           blend: str = "feather") -> tuple[np.ndarray, np.ndarray]:
    """Composite images into one canvas; ``transforms[i]`` maps image i into the reference frame.

    The canvas covers every warped outline; each image is warped one at a time (peak memory a
    small multiple of the canvas). ``feather`` weights each pixel by its distance to its image's
    border; ``none`` lets later images overwrite earlier ones.

    Returns
    -------
    pano : (h, w, 4) uint8 BGRA, alpha = union of the footprints
    offsets : (3, 3) array
        The translation T so that ``T @ transforms[i]`` maps image i into the canvas.

    Raises
    ------
    CanvasError
        Horizon through an image, or a canvas above ``max_pixels`` (before allocating).
    """
    import cv2

    if blend not in ("feather", "none"):
        raise InvalidInputError(f"blend: expected 'feather' or 'none', got {blend!r}")
    bounds = [canvas_bounds(T, im.shape[1], im.shape[0], name=f"image {i}") for i, (im, T) in
              enumerate(zip(images, transforms))]
    x0 = min(b[0] for b in bounds)
    y0 = min(b[1] for b in bounds)
    x1 = max(b[2] for b in bounds)
    y1 = max(b[3] for b in bounds)
    # Pixel centres of the canvas sit at integers; its first pixel covers the smallest bound.
    ox, oy = np.floor(x0 + 0.5), np.floor(y0 + 0.5)
    w = int(np.ceil(x1 + 0.5) - ox)
    h = int(np.ceil(y1 + 0.5) - oy)
    _check_canvas(w, h, max_pixels, "mosaic")
    T = np.array([[1.0, 0, -ox], [0, 1.0, -oy], [0, 0, 1]])
    acc = np.zeros((h, w, 3), np.float32)
    wsum = np.zeros((h, w), np.float32)
    for im, Hi in zip(images, transforms):
        bgr = _as_bgr8(im)
        Hc = T @ Hi
        warped = cv2.warpPerspective(bgr, Hc, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        src_w = np.ones(bgr.shape[:2], np.float32)
        if blend == "feather":
            inner = np.zeros((bgr.shape[0] + 2, bgr.shape[1] + 2), np.uint8)
            inner[1:-1, 1:-1] = 255
            src_w = cv2.distanceTransform(inner, cv2.DIST_L2, 3)[1:-1, 1:-1].astype(np.float32)
        wmap = cv2.warpPerspective(src_w, Hc, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if blend == "none":
            sel = wmap > 0
            acc[sel] = warped[sel]
            wsum[sel] = 1.0
        else:
            acc += warped.astype(np.float32) * wmap[..., None]
            wsum += wmap
    out = np.zeros((h, w, 4), np.uint8)
    valid = wsum > 0
    if blend == "none":
        out[..., :3] = np.clip(acc, 0, 255).astype(np.uint8)
    else:
        out[valid, :3] = np.clip(acc[valid] / wsum[valid, None] + 0.5, 0, 255).astype(np.uint8)
    out[..., 3] = np.where(valid, 255, 0).astype(np.uint8)
    return out, T
