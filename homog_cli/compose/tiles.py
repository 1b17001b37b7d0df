"""The one compositor: images and their transforms onto a canvas, tile by tile, each tile handed
to a sink. In memory the whole canvas is one tile and the sink one array
(:func:`compose_mosaic`); a mosaic larger than memory is many tiles and a tiled GeoTIFF
(:func:`compose_tiles` with a writer's sink).

Stages, in order: exposure (gains, :mod:`.exposure`), seams (:mod:`.seams`), then per tile each
image that reaches it warped into its part of the tile, masked by its footprint and seam, and fed
to the blender (:mod:`.blenders`). Gains and seams are found once on a downscaled canvas, so every
tile sees the same; a blender that needs context (multi-band) is prepared on the tile and its
margin.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import InvalidInputError
from ..features.detection import to_bgr8
from ..geometry import check_homography
from .blenders import border_distance, make_blender
from .canvas import Canvas, footprint_roi, plan_canvas, warp_roi
from .crop import covered_rectangle
from .exposure import apply_gain, gain_compensation
from .seams import find_seams

__all__ = ["compose_tiles", "compose_array", "compose_mosaic", "plan_mosaic", "bgra", "composed_pixels", "Sink"]

#: ``sink(tile, colour, covered)``: a composed tile ``(x, y, w, h)`` of the canvas, its colours
#: (the images' depth, ``(h, w)`` for grey images or ``(h, w, 3)`` BGR) and its coverage (uint8, 255
#: where an image lies).
Sink = Callable[[tuple, np.ndarray, np.ndarray], None]


def bgra(colour: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """A composed tile with its alpha channel (the coverage, at the colours' depth): grey + alpha
    for grey images (two channels), BGRA for colour ones."""
    import cv2

    alpha = covered if colour.dtype == np.uint8 else (covered > 0).astype(colour.dtype) * np.iinfo(colour.dtype).max
    return cv2.merge([colour, alpha] if colour.ndim == 2 else [*cv2.split(colour), alpha])


def composed_pixels(images: list[np.ndarray]) -> tuple[list, int, np.dtype]:
    """The images as the blenders take them: their own bands and depth when they share them
    (grey, or BGR with alpha dropped; 8 or 16 bits), else 8-bit BGR. ``(pixels, channels, dtype)``."""
    dtypes = {im.dtype for im in images}
    grey = all(im.ndim == 2 or (im.ndim == 3 and im.shape[2] == 1) for im in images)
    if len(dtypes) == 1 and dtypes <= {np.dtype(np.uint8), np.dtype(np.uint16)}:
        if grey:
            return [im.reshape(im.shape[:2]) for im in images], 1, dtypes.pop()
        if all(im.ndim == 3 and im.shape[2] in (3, 4) for im in images):
            return [np.ascontiguousarray(im[..., :3]) for im in images], 3, dtypes.pop()
    return [to_bgr8(im) for im in images], 3, np.dtype(np.uint8)


def _intersect(a, b):
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    return (x0, y0, x1 - x0, y1 - y0) if x1 > x0 and y1 > y0 else None


def _tiles(rois, size, block):
    """The tiles of a ``size`` canvas that may hold an image: one for the whole canvas without
    ``block``, else ``block x block`` ones from the first image's corner."""
    W, Hc = size
    if block is None:
        yield 0, 0, W, Hc
        return
    x0 = min((r[0] for r in rois if r[2] and r[3]), default=0)
    y0 = min((r[1] for r in rois if r[2] and r[3]), default=0)
    for by in range(y0 // block * block, Hc, block):
        for bx in range(x0 // block * block, W, block):
            yield bx, by, min(block, W - bx), min(block, Hc - by)


def compose_tiles(images: list[np.ndarray], transforms: list[np.ndarray], size: tuple[int, int], sink: Sink, *,
                  blend: str = "feather", gain: bool = False, seams: bool = False, block: int | None = None,
                  progress=None) -> int:
    """Compose images onto a ``size = (W, H)`` canvas, ``transforms[i]`` mapping image i onto it,
    handing each tile that an image covers to ``sink``.

    Parameters
    ----------
    images : list of arrays
        Grey, BGR or BGRA, 8 or 16 bits: images that share their bands and depth compose in
        them (grey in one channel, colour as BGR, alpha dropped), others as 8-bit BGR
        (:func:`~homog_cli.features.to_bgr8`).
    blend : {"feather", "multiband", "none"}
        :mod:`homog_cli.compose.blenders`.
    gain, seams : bool
        Equalise exposure first; cut overlaps along seams.
    block : int, optional
        Tile side (px); None composes the whole canvas as one tile. Peak memory: the images, one
        feather map and footprint per image size, and one tile with the blender's margin.
    progress : callable, optional
        Called with the number of tiles handed on so far.

    Returns
    -------
    int
        Tiles handed to ``sink``.

    Raises
    ------
    InvalidInputError
        An unknown blender, or lists of different lengths.
    """
    import cv2

    blender = make_blender(blend)
    if len(images) != len(transforms) or not images:
        raise InvalidInputError("mosaic: expected as many transforms as images (at least one)")
    W, Hc = size
    pixels, channels, dtype = composed_pixels(images)
    if gain and len(images) > 1:
        pixels = [apply_gain(p, g) for p, g in zip(pixels, gain_compensation(images, transforms, size))]
    # Seams from the images as they came (before the gains).
    cuts = find_seams(images, transforms, size) if seams and len(images) > 1 else None
    # Feather weights and footprints depend on an image's size only: one of each per size (a
    # survey's images share one), not one per image.
    by_size = {p.shape[:2] for p in pixels}
    weights = {hw: border_distance(*hw) for hw in by_size} if blender.weighted else {}
    full = {hw: np.full(hw, 255, np.uint8) for hw in by_size}
    rois = [footprint_roi(T, p.shape[1], p.shape[0], W, Hc) for T, p in zip(transforms, pixels)]
    margin = blender.margin if block is not None else 0
    n = 0
    for tile in _tiles(rois, size, block):
        bx, by, bw, bh = tile
        # The tile with its context (block-aligned, so that a pyramid's grid is the canvas's).
        px, py = max(0, bx - margin), max(0, by - margin)
        context = (px, py, min(W, bx + bw + margin) - px, min(Hc, by + bh + margin) - py)
        parts = [(k, r) for k in range(len(pixels)) if (r := _intersect(rois[k], context)) is not None]
        if not parts:
            continue
        blender.prepare(context, channels, dtype)
        covered = np.zeros((bh, bw), np.uint8)
        for k, rect in parts:
            hw = pixels[k].shape[:2]
            foot = warp_roi(full[hw], transforms[k], rect, cv2.INTER_NEAREST)
            use = foot if cuts is None else cv2.bitwise_and(foot, cuts.mask(k, rect))
            w_k = warp_roi(weights[hw], transforms[k], rect, cv2.INTER_LINEAR) if blender.weighted else None
            blender.feed(warp_roi(pixels[k], transforms[k], rect, cv2.INTER_LINEAR), use, rect, w_k)
            inside = _intersect(rect, tile)  # the footprint inside the tile proper
            if inside is not None:
                x, y, w, h = inside
                covered[y - by:y - by + h, x - bx:x - bx + w] |= foot[y - rect[1]:y - rect[1] + h,
                                                                      x - rect[0]:x - rect[0] + w]
        if not covered.any():
            continue
        colour = blender.result(tile)
        sink(tile, cv2.bitwise_and(colour, colour, mask=covered), covered)
        n += 1
        if progress:
            progress(n)
    return n


def plan_mosaic(sizes: list, transforms: list, *, crop: bool = False, names: list[str] | None = None) -> Canvas:
    """The canvas of a mosaic of images of ``sizes`` (``(width, height)``) that ``transforms``
    map into one frame: covering every outline, or with ``crop`` the largest rectangle they cover
    (:func:`~.crop.covered_rectangle`, found without allocating the canvas). Not checked against
    a pixel guard (:meth:`Canvas.check`).

    Raises
    ------
    CanvasError
        Horizon through an image, or nothing covered to crop to.
    """
    canvas = plan_canvas(sizes, transforms, names)
    if crop:
        canvas = canvas.cropped(covered_rectangle(sizes, [canvas.T @ T for T in transforms], canvas.size))
    return canvas


def compose_mosaic(images: list[np.ndarray], transforms: list[np.ndarray], *, blend: str = "feather",
                   gain: bool = False, crop: bool = False, seams: bool = False, max_pixels: int = 100_000_000,
                   names: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Compose images into one canvas in memory; ``transforms[i]`` maps image i into the
    reference frame.

    The canvas covers every warped outline (sampled along the edges, not just the corners);
    ``crop`` cuts it to the largest rectangle the images cover (:func:`~.crop.covered_rectangle`),
    and it is checked against ``max_pixels`` before anything is allocated. Blenders, gains and
    seams as :func:`compose_tiles`.

    Returns
    -------
    pano : (h, w, 4) BGRA, or (h, w, 2) grey + alpha for grey images
        At the images' depth (8 or 16 bits) when they share it; alpha = the union of the footprints.
    T : (3, 3) array
        ``T @ transforms[i]`` maps image i into ``pano`` (crop included).

    Raises
    ------
    CanvasError
        Horizon through an image, nothing covered to crop to, or a canvas above ``max_pixels``.
    InvalidInputError
        Unknown blender, or lists of different lengths.
    """
    make_blender(blend)  # refused before any work
    if len(images) != len(transforms) or not images:
        raise InvalidInputError("mosaic: expected as many transforms as images (at least one)")
    transforms = [check_homography(T, f"transform {i}") for i, T in enumerate(transforms)]
    canvas = plan_mosaic([(im.shape[1], im.shape[0]) for im in images], transforms, crop=crop, names=names)
    canvas.check(max_pixels)
    return compose_array(images, transforms, canvas, blend=blend, gain=gain, seams=seams), canvas.T


def compose_array(images: list[np.ndarray], transforms: list[np.ndarray], canvas: Canvas, *, blend: str = "feather",
                  gain: bool = False, seams: bool = False) -> np.ndarray:
    """The mosaic on ``canvas`` as one array with alpha (:func:`bgra`): :func:`compose_tiles` with
    the whole canvas as one tile. ``transforms[i]`` maps image i into the frame ``canvas.T`` maps
    onto the canvas. The caller has checked the canvas's size (:meth:`Canvas.check`)."""
    out = {}

    def keep(tile, colour, covered):
        out["pano"] = bgra(colour, covered)

    compose_tiles(images, [canvas.T @ T for T in transforms], canvas.size, keep, blend=blend, gain=gain, seams=seams)
    if "pano" not in out:  # nothing covered
        _, channels, dtype = composed_pixels(images)
        return np.zeros((canvas.height, canvas.width, 2 if channels == 1 else 4), dtype)
    return out["pano"]
