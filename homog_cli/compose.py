"""Composition (pixels): an image warped into another's frame, overlays, and a mosaic composed
on one canvas from images and their transforms (feather or multiband blending, gain
compensation, seams, crop).

Every warp keeps the pixel-centre convention of :mod:`homog_cli.geometry` (OpenCV's). A canvas is
refused, before anything is allocated, when a homography sends part of an image through the
horizon or when it would exceed ``max_pixels``.
"""

from __future__ import annotations

import numpy as np

from .config import BLENDERS, INTERPOLATIONS, OVERLAY_MODES
from .errors import CanvasError, InvalidInputError
from .features.detection import to_bgr8
from .geometry import apply_homography, check_homography, orient_homography, pixel_scale, translation

__all__ = ["warp_image", "warp_to_canvas", "overlay", "outline", "canvas_bounds", "plan_canvas", "compose_mosaic",
           "gain_compensation", "largest_covered_rectangle"]

#: OpenCV's flag of each interpolation of :func:`warp_image` (names: :data:`INTERPOLATIONS`).
_INTERP = {"nearest": 0, "linear": 1, "cubic": 2, "lanczos": 4, "area": 3}
assert tuple(_INTERP) == INTERPOLATIONS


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
    w, h = int(size[0]), int(size[1])
    _check_canvas(w, h, max_pixels, "warp")
    flags = _INTERP[interpolation]
    out = cv2.warpPerspective(image, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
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

    h_img, w_img = image.shape[:2]
    H = orient_homography(check_homography(H), w_img, h_img)  # -H is H: the same image
    if size is None:
        x0, y0, x1, y1 = canvas_bounds(H, w_img, h_img)
        ox, oy = np.floor(x0 + 0.5), np.floor(y0 + 0.5)
        w, h = int(np.ceil(x1 + 0.5) - ox), int(np.ceil(y1 + 0.5) - oy)
        _check_canvas(w, h, max_pixels, "warp")
        T = translation(-ox, -oy)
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





def plan_canvas(sizes: list[tuple[int, int]], transforms: list[np.ndarray], max_pixels: int,
                names: list[str] | None = None) -> tuple[int, int, np.ndarray]:
    """Canvas ``(width, height, T)`` covering every image's warped outline; ``T @ transforms[i]`` maps
    image i into it. Refuses, before allocating, a horizon through an image or a canvas above
    ``max_pixels`` (:class:`~homog_cli.errors.CanvasError`, naming the image)."""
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
    if w * h > max_pixels:
        big = max(range(len(bounds)), key=lambda i: (bounds[i][2] - bounds[i][0]) * (bounds[i][3] - bounds[i][1]))
        raise CanvasError(f"mosaic: a {w}x{h} canvas ({w * h:.3g} pixels) is more than max_pixels = {max_pixels:.3g}; "
                          f"{names[big]} spreads the most")
    _check_canvas(w, h, max_pixels, "mosaic")
    return w, h, translation(-ox, -oy)


def _footprint_roi(H: np.ndarray, w_img: int, h_img: int, W: int, H_c: int):
    """Integer bounding box (x, y, w, h) of an image's footprint in the canvas, clipped to it."""
    x0, y0, x1, y1 = canvas_bounds(H, w_img, h_img)
    xa, ya = max(0, int(np.floor(x0 + 0.5))), max(0, int(np.floor(y0 + 0.5)))
    xb, yb = min(W, int(np.ceil(x1 + 0.5)) + 1), min(H_c, int(np.ceil(y1 + 0.5)) + 1)
    return xa, ya, max(0, xb - xa), max(0, yb - ya)


def _warp_roi(img: np.ndarray, H: np.ndarray, roi, flags: int, border: int = 0):
    """Warp into the canvas sub-rectangle ``roi`` only (peak memory: that rectangle)."""
    import cv2

    x, y, w, h = roi
    Hs = translation(-x, -y) @ H
    return cv2.warpPerspective(img, Hs, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def _border_distance(h: int, w: int) -> np.ndarray:
    """Distance of each pixel to the image border (feather weights), float32, >= 1 inside."""
    import cv2

    inner = np.zeros((h + 2, w + 2), np.uint8)
    inner[1:-1, 1:-1] = 255
    return cv2.distanceTransform(inner, cv2.DIST_L2, 3)[1:-1, 1:-1].astype(np.float32)


def _work_canvas(W: int, H: int, work_pixels: int) -> tuple[np.ndarray, int, int]:
    """A downscaled stand-in of a ``W x H`` canvas with at most ``work_pixels``: ``(S, w, h)``."""
    s = min(1.0, float(np.sqrt(work_pixels / max(1, W * H))))
    return pixel_scale(s), max(1, int(round(W * s))), max(1, int(round(H * s)))


def gain_compensation(images: list[np.ndarray], transforms: list[np.ndarray], size: tuple[int, int],
                      sigma_n: float = 10.0, sigma_g: float = 0.1, work_pixels: int = 500_000) -> np.ndarray:
    """One gain per image that equalises their mean intensities where they overlap.

    Minimises ``sum_ij N_ij ((g_i I_ij - g_j I_ji)^2 / sigma_n^2 + (1 - g_i)^2 / sigma_g^2)`` on a
    downscaled canvas (Brown and Lowe, "Automatic panoramic image stitching", IJCV 2007, Sec. 6).
    Each image is kept over its footprint's rectangle only, and only pairs whose rectangles meet
    are compared, so memory and time grow with the images and their overlaps, not the canvas
    times the number of images.
    """
    import cv2

    W, Hc = size
    S, w, h = _work_canvas(W, Hc, work_pixels)
    n = len(images)
    rois, greys, masks = [], [], []
    for img, T in zip(images, transforms):
        ST = S @ T
        roi = _footprint_roi(ST, img.shape[1], img.shape[0], w, h)
        g = cv2.cvtColor(to_bgr8(img), cv2.COLOR_BGR2GRAY).astype(np.float32)
        rois.append(roi)
        greys.append(_warp_roi(g, ST, roi, cv2.INTER_LINEAR))
        masks.append(_warp_roi(np.ones(g.shape, np.uint8), ST, roi, cv2.INTER_NEAREST) > 0)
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


def largest_covered_rectangle(mask: np.ndarray, work_side: int = 400) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` of the largest axis-aligned rectangle inside ``mask > 0``.

    Found on a copy whose long side is ``work_side`` (largest rectangle under a histogram, row by
    row), then mapped back and shrunk by one work cell so that it stays inside the mask.
    """
    import cv2

    H, W = mask.shape
    s = min(1.0, work_side / max(H, W))
    small = mask if s == 1.0 else cv2.resize(mask, (max(1, int(W * s)), max(1, int(H * s))),
                                             interpolation=cv2.INTER_AREA)
    full = small >= (255 if small.dtype == np.uint8 else 1)
    x, y, bw, bh = _largest_rectangle(full)
    if bw == 0:
        return 0, 0, 0, 0
    inv = 1.0 / s
    x0, y0 = int(np.ceil((x + 1) * inv)) if s < 1 else x, int(np.ceil((y + 1) * inv)) if s < 1 else y
    x1, y1 = int(np.floor((x + bw - 1) * inv)) if s < 1 else x + bw, int(np.floor((y + bh - 1) * inv)) if s < 1 else y + bh
    return x0, y0, max(0, x1 - x0), max(0, y1 - y0)


def _largest_rectangle(full: np.ndarray) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` of the largest rectangle of True cells (largest rectangle under a
    histogram, row by row: O(h w))."""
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


def compose_mosaic(images: list[np.ndarray], transforms: list[np.ndarray], *, blend: str = "feather",
                   gain: bool = False, crop: bool = False, seams: bool = False, max_pixels: int = 100_000_000,
                   names: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Composite images into one canvas; ``transforms[i]`` maps image i into the reference frame.

    The canvas covers every warped outline (sampled along the edges, not just the corners) and is
    checked before anything is allocated. Images are warped one at a time into their footprint's
    rectangle, so peak memory stays a small multiple of the canvas. Blenders: ``feather`` (weights
    = distance to the image border), ``multiband`` (Laplacian pyramid, Burt and Adelson 1983, by
    OpenCV's detail blender), ``none`` (later images overwrite earlier ones). ``gain`` equalises
    exposure first (:func:`gain_compensation`); ``seams`` cuts overlaps along a dynamic-programming
    seam (OpenCV's DpSeamFinder, on a downscaled canvas); ``crop`` keeps the largest rectangle that
    every pixel of which is covered.

    Returns
    -------
    pano : (h, w, 4) uint8 BGRA
        Alpha = the union of the footprints.
    T : (3, 3) array
        ``T @ transforms[i]`` maps image i into ``pano`` (crop included).

    Raises
    ------
    CanvasError
        Horizon through an image, or a canvas above ``max_pixels``.
    InvalidInputError
        Unknown blender, or lists of different lengths.
    """
    import cv2

    if blend not in BLENDERS:
        raise InvalidInputError(f"blend: expected one of {', '.join(BLENDERS)}, got {blend!r}")
    if len(images) != len(transforms) or not images:
        raise InvalidInputError("mosaic: expected as many transforms as images (at least one)")
    transforms = [check_homography(T, f"transform {i}") for i, T in enumerate(transforms)]
    sizes = [(im.shape[1], im.shape[0]) for im in images]
    W, Hc, T0 = plan_canvas(sizes, transforms, max_pixels, names)
    Tc = [T0 @ T for T in transforms]
    gains = gain_compensation(images, Tc, (W, Hc)) if gain and len(images) > 1 else np.ones(len(images))
    seam_masks = _seam_masks(images, Tc, (W, Hc)) if seams and len(images) > 1 else None

    # All 8-bit grey (boat's PGMs): composed in one channel and copied into B, G and R at the end,
    # a third of the warping and blending for the same bytes (each channel of a grey image's BGR
    # copy is warped and blended alike). The multi-band blender takes three channels only.
    grey = blend != "multiband" and all(im.dtype == np.uint8 and im.ndim == 2 for im in images)
    shape = (Hc, W) if grey else (Hc, W, 3)
    coverage = np.zeros((Hc, W), np.uint8)
    if blend == "multiband":
        blender = cv2.detail.MultiBandBlender(0, 5)
        blender.prepare((0, 0, W, Hc))
    elif blend == "none":
        out = np.zeros(shape, np.uint8)
    else:
        acc = np.zeros(shape, np.float32)  # the running weighted mean of the colours so far
        wsum = np.zeros((Hc, W), np.float32)
    for i, (im, T) in enumerate(zip(images, Tc)):
        roi = _footprint_roi(T, im.shape[1], im.shape[0], W, Hc)
        x, y, w, h = roi
        if w == 0 or h == 0:
            continue
        bgr = im if grey else to_bgr8(im)
        if gains[i] != 1.0:
            bgr = np.clip(bgr.astype(np.float32) * gains[i], 0, 255).astype(np.uint8)
        warped = _warp_roi(bgr, T, roi, cv2.INTER_LINEAR)
        foot = _warp_roi(np.full(bgr.shape[:2], 255, np.uint8), T, roi, cv2.INTER_NEAREST)
        coverage[y:y + h, x:x + w] |= foot
        use = foot if seam_masks is None else cv2.bitwise_and(foot, _seam_roi(seam_masks[0][i], seam_masks[1], roi))
        if blend == "multiband":
            blender.feed(warped.astype(np.int16), use, (x, y))
            continue
        if blend == "none":
            # Later images overwrite earlier ones (copyto with a mask: no boolean-index copies).
            cv2.copyTo(warped, use, out[y:y + h, x:x + w])
            continue
        # Feather weights: the distance to the image's border, warped, zero outside ``use``.
        wmap = _warp_roi(_border_distance(*bgr.shape[:2]), T, roi, cv2.INTER_LINEAR)
        wmap *= use > 0
        # Weighted mean, updated in place: (acc wsum + warped wmap) / (wsum + wmap), with one
        # weight per pixel for all channels (blendLinear), where a sum of products would need
        # three-channel weight maps.
        acc_roi, wsum_roi = acc[y:y + h, x:x + w], wsum[y:y + h, x:x + w]
        acc_roi[...] = cv2.blendLinear(acc_roi, warped.astype(np.float32), wsum_roi, wmap)
        wsum_roi += wmap
    # OpenCV's element-wise routines below, not numpy indexing: on a many-megapixel canvas the
    # strided and boolean-indexed copies cost more than all the warps.
    if blend == "multiband":
        res, _ = blender.blend(None, None)
        colour = cv2.convertScaleAbs(np.maximum(res, 0))  # int16 -> uint8, saturated (no abs of ringing)
    elif blend == "none":
        colour = out
    else:
        colour = cv2.convertScaleAbs(acc)  # rounded and saturated to uint8; 0 where nothing was drawn
    colour = cv2.bitwise_and(colour, colour, mask=coverage)
    pano = cv2.merge([colour] * 3 + [coverage] if grey else [*cv2.split(colour), coverage])
    if crop:
        x, y, w, h = largest_covered_rectangle(pano[..., 3])
        if w == 0 or h == 0:
            raise CanvasError("crop: no rectangle is fully covered")
        pano = np.ascontiguousarray(pano[y:y + h, x:x + w])
        T0 = translation(-x, -y) @ T0
    return pano, T0


#: px of context around each tile for multi-band blending block by block: the support of a
#: 5-band Laplacian pyramid (5x5 kernels down and up, 2^5 px at the coarsest band). With 256 px
#: tiles match the whole-canvas blend to within 1 grey level.
MULTIBAND_MARGIN = 256


def compose_blocks(images: list[np.ndarray], transforms: list[np.ndarray], write, *, size: tuple[int, int],
                   block: int = 512, gain: bool = False, blend: str = "feather", seams: bool = False,
                   progress=None) -> int:
    """Blend images into a ``size = (W, H)`` canvas one ``block x block`` tile at a time, handing
    each tile that any image covers to ``write((x, y, w, h), bgra)``: a mosaic larger than memory
    (a tiled TIFF, BigTIFF when it may pass 4 GB, through :class:`homog_cli.io.GeoTiffWriter`). ``transforms[i]`` maps image i
    into the canvas. Peak memory: the images, one feather map and footprint per image size, and one
    tile (with multi-band blending, one tile and :data:`MULTIBAND_MARGIN` around it).

    Everything :func:`compose_mosaic` does is done here tile by tile and joins without seams:
    ``blend`` (``feather``: the feather weights warped per tile; ``multiband``: OpenCV's 5-band
    blender on the tile and its margin, which the tile's bands then see as the whole canvas's do;
    ``none``), ``gain`` and ``seams`` (both found on a downscaled canvas, as in memory, so the
    same gains and cuts).

    Returns
    -------
    int
        Tiles written.

    Raises
    ------
    InvalidInputError
        An unknown blender.
    """
    import cv2

    if blend not in BLENDERS:
        raise InvalidInputError(f"blend: expected one of {', '.join(BLENDERS)}, got {blend!r}")
    W, Hc = size
    bgr = [to_bgr8(im) for im in images]
    if gain and len(images) > 1:
        gains = gain_compensation(images, transforms, (W, Hc))
        bgr = [b if g == 1.0 else np.clip(b.astype(np.float32) * g, 0, 255).astype(np.uint8)
               for b, g in zip(bgr, gains)]
    # Seams from the images as they came, as compose_mosaic finds them (before the gains).
    seam_masks = _seam_masks(images, transforms, (W, Hc)) if seams and len(images) > 1 else None
    # Feather weights and footprints depend on an image's size only: one of each per size (a
    # survey's images share one), not one per image (4 and 1 bytes a pixel of every image).
    by_size = {b.shape[:2] for b in bgr}
    if blend == "feather":
        dist = {hw: _border_distance(*hw) for hw in by_size}
        weights = [dist[b.shape[:2]] for b in bgr]
    masks = {hw: np.full(hw, 255, np.uint8) for hw in by_size}
    full = [masks[b.shape[:2]] for b in bgr]
    rois = [_footprint_roi(T, b.shape[1], b.shape[0], W, Hc) for T, b in zip(transforms, bgr)]
    x0 = min((r[0] for r in rois if r[2] and r[3]), default=0)
    y0 = min((r[1] for r in rois if r[2] and r[3]), default=0)
    margin = MULTIBAND_MARGIN if blend == "multiband" else 0

    def use_of(k, rect):
        foot = _warp_roi(full[k], transforms[k], rect, cv2.INTER_NEAREST)
        if seam_masks is None:
            return foot, foot
        # The seam mask is dilated (_seam_roi): drawn with a rim around the rectangle, so that its
        # edge pixels are dilated from their neighbours outside it as on the whole canvas.
        x, y, w, h = rect
        cut = _seam_roi(seam_masks[0][k], seam_masks[1], (x - 2, y - 2, w + 4, h + 4))[2:-2, 2:-2]
        return foot, cv2.bitwise_and(foot, cut)

    n = 0
    for by in range(y0 // block * block, Hc, block):
        for bx in range(x0 // block * block, W, block):
            bw, bh = min(block, W - bx), min(block, Hc - by)
            # The tile with its context (block-aligned, so that a pyramid's grid is the canvas's).
            px, py = max(0, bx - margin), max(0, by - margin)
            pw, ph = min(W, bx + bw + margin) - px, min(Hc, by + bh + margin) - py
            hits = [k for k, (x, y, w, h) in enumerate(rois)
                    if w and h and x < px + pw and px < x + w and y < py + ph and py < y + h]
            if not hits:
                continue
            tile = (bx, by, bw, bh)
            covered = np.zeros((bh, bw), np.uint8)
            if blend == "multiband":
                blender = cv2.detail.MultiBandBlender(0, 5)
                blender.prepare((px, py, pw, ph))
                for k in hits:
                    x, y, w, h = rois[k]
                    xa, ya = max(x, px), max(y, py)
                    rect = (xa, ya, min(x + w, px + pw) - xa, min(y + h, py + ph) - ya)
                    foot, use = use_of(k, rect)
                    blender.feed(_warp_roi(bgr[k], transforms[k], rect, cv2.INTER_LINEAR).astype(np.int16), use,
                                 (rect[0], rect[1]))
                    # The part of the footprint inside the tile proper.
                    tx0, ty0 = max(bx, rect[0]), max(by, rect[1])
                    tx1, ty1 = min(bx + bw, rect[0] + rect[2]), min(by + bh, rect[1] + rect[3])
                    if tx1 > tx0 and ty1 > ty0:
                        covered[ty0 - by:ty1 - by, tx0 - bx:tx1 - bx] |= \
                            foot[ty0 - rect[1]:ty1 - rect[1], tx0 - rect[0]:tx1 - rect[0]]
                if not covered.any():
                    continue
                res, _ = blender.blend(None, None)
                res = res[by - py:by - py + bh, bx - px:bx - px + bw]
                colour = cv2.convertScaleAbs(np.maximum(res, 0))  # as compose_mosaic: no abs of ringing
            elif blend == "none":
                colour = np.zeros((bh, bw, 3), np.uint8)
                for k in hits:  # later images overwrite earlier ones, as in memory
                    foot, use = use_of(k, tile)
                    covered |= foot
                    cv2.copyTo(_warp_roi(bgr[k], transforms[k], tile, cv2.INTER_LINEAR), use, colour)
                if not covered.any():
                    continue
            else:
                acc = np.zeros((bh, bw, 3), np.float32)
                wsum = np.zeros((bh, bw), np.float32)
                for k in hits:
                    warped = _warp_roi(bgr[k], transforms[k], tile, cv2.INTER_LINEAR)
                    # The footprint as compose_mosaic draws it (nearest), the weights inside it only.
                    foot, use = use_of(k, tile)
                    wmap = _warp_roi(weights[k], transforms[k], tile, cv2.INTER_LINEAR)
                    wmap *= use > 0
                    covered |= foot
                    acc = cv2.blendLinear(acc, warped.astype(np.float32), wsum, wmap)
                    wsum += wmap
                if not covered.any():
                    continue
                colour = cv2.convertScaleAbs(acc)  # rounded and saturated to uint8
            colour = cv2.bitwise_and(colour, colour, mask=covered)
            write(tile, cv2.merge([*cv2.split(colour), covered]))
            n += 1
            if progress:
                progress(n)
    return n


def covered_rectangle(sizes: list, transforms: list, size: tuple[int, int], work_side: int = 400):
    """``(x, y, w, h)``: the largest axis-aligned rectangle of a ``size = (W, H)`` canvas that the
    images (``sizes`` of ``(width, height)``, ``transforms`` into the canvas) cover, found on a
    coverage map of ``work_side`` px at most (nothing of canvas size is allocated), and shrunk by
    one cell of it, as :func:`largest_covered_rectangle` does for a mask in memory."""
    import cv2

    W, Hc = size
    s = min(1.0, work_side / max(W, Hc))
    w, h = max(1, int(W * s)), max(1, int(Hc * s))
    # The work cell (c, r) spans canvas edges [c / s, (c + 1) / s); its centre is tested, and the
    # erosion by one cell keeps only cells whose neighbours are covered too, so all of it is.
    S = pixel_scale(s)
    small = np.zeros((h, w), np.uint8)
    for (iw, ih), T in zip(sizes, transforms):
        small |= cv2.warpPerspective(np.full((ih, iw), 255, np.uint8), S @ T, (w, h), flags=cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    small = cv2.erode(small, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    x, y, bw, bh = _largest_rectangle(small > 0)
    if bw == 0:
        return 0, 0, 0, 0
    x0, y0 = int(np.ceil(x / s)), int(np.ceil(y / s))
    x1, y1 = min(W, int(np.floor((x + bw) / s))), min(Hc, int(np.floor((y + bh) / s)))
    return x0, y0, max(0, x1 - x0), max(0, y1 - y0)


def _seam_masks(images, Tc, size, work_pixels: int = 400_000):
    """Per-image masks cut along dynamic-programming seams in the overlaps (OpenCV's
    DpSeamFinder), on a downscaled canvas: ``(masks, S)``, each mask ``(uint8 array, (x, y))``
    over the image's rectangle of the work canvas, ``S`` the canvas -> work-canvas scale. Images
    go to the finder as their rectangles with their corners, and :func:`_seam_roi` brings a mask
    up to the image's rectangle of the full canvas when it is drawn, so nothing of canvas size is
    held per image."""
    import cv2

    W, Hc = size
    S, w, h = _work_canvas(W, Hc, work_pixels)
    imgs, masks, corners = [], [], []
    for im, T in zip(images, Tc):
        bgr = to_bgr8(im)
        ST = S @ T
        roi = _footprint_roi(ST, bgr.shape[1], bgr.shape[0], w, h)
        roi = (roi[0], roi[1], max(1, roi[2]), max(1, roi[3]))
        imgs.append(_warp_roi(bgr, ST, roi, cv2.INTER_LINEAR).astype(np.float32))
        masks.append(cv2.UMat(_warp_roi(np.full(bgr.shape[:2], 255, np.uint8), ST, roi, cv2.INTER_NEAREST)))
        corners.append((int(roi[0]), int(roi[1])))
    finder = cv2.detail.DpSeamFinder("COLOR")
    out = finder.find(imgs, corners, masks)
    return [(m.get() if isinstance(m, cv2.UMat) else m, c) for m, c in zip(out, corners)], S


def _seam_roi(small, S: np.ndarray, roi) -> np.ndarray:
    """A work-canvas seam mask ``(mask, (x0, y0))`` resampled (nearest) into the canvas rectangle
    ``roi`` and dilated a little, so that the cut still blends across a few pixels."""
    import cv2

    mask, (x0, y0) = small
    x, y, w, h = roi
    # Canvas pixel (x + c, y + r) sits at S @ (x + c, y + r) on the work canvas, in the mask at
    # that minus its corner.
    M = (translation(-x0, -y0) @ S @ translation(x, y))[:2]
    big = cv2.warpAffine(mask, M, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.dilate(big, np.ones((5, 5), np.uint8))
