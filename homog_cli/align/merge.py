"""Aligned frames into one image, each merge a small stage: ``mean`` and ``median`` (noise),
``exposure`` (Mertens, Kautz and Van Reeth's exposure fusion, OpenCV's ``MergeMertens``) and
``focus`` (the sharpest frame per pixel and per scale, over Laplacian pyramids, as in Burt and
Adelson's pyramid fusion).

Every frame comes as compose's warps give it: its bands plus an alpha channel last (0 where the
frame does not cover the reference). The merge has the frames' bands, depth and an alpha channel
(covered by any frame).
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidInputError

__all__ = ["merge_frames", "MERGERS"]


def _full(dtype) -> float:
    """The value of a fully covered alpha (and of white) in ``dtype``."""
    return float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else 1.0


def _what(frame: np.ndarray) -> str:
    """``640x480 px, 3 bands + alpha, uint8``: what a merge needs its frames to share."""
    bands = frame.shape[2] - 1 if frame.ndim == 3 else 0
    return f"{frame.shape[1]}x{frame.shape[0]} px, {'grey' if bands == 1 else f'{bands} bands'} + alpha, {frame.dtype}"


def _split(frames: list, names=None) -> tuple[np.ndarray, np.ndarray, np.dtype]:
    """``(colour (n, h, w, c) float32, weights (n, h, w) float32 in [0, 1], dtype)``."""
    if not frames:
        raise InvalidInputError("merge: no frame to merge")
    first = frames[0]
    if first.ndim != 3 or first.shape[2] not in (2, 4):
        raise InvalidInputError(f"merge: expected frames with an alpha channel last, got shape {first.shape}")
    names = list(names) if names is not None else [f"frame {k}" for k in range(len(frames))]
    for name, f in zip(names, frames):
        # One shape and one dtype: stacking 8- and 16-bit frames would merge them on one scale.
        if f.shape != first.shape or f.dtype != first.dtype:
            raise InvalidInputError(f"merge: the frames differ ({names[0]} is {_what(first)}, {name} is {_what(f)}); "
                                    "a merge takes frames of one size, bands and depth")
    dtype = first.dtype
    full = _full(dtype)
    colour = np.stack([f[..., :-1] for f in frames]).astype(np.float32)
    weight = np.stack([f[..., -1] for f in frames]).astype(np.float32) / full
    return colour, weight, dtype


def _finish(colour: np.ndarray, covered: np.ndarray, dtype) -> np.ndarray:
    """Back to the frames' depth, with alpha."""
    if np.issubdtype(dtype, np.integer):
        full = np.iinfo(dtype).max
        colour = np.clip(np.rint(colour), 0, full)
        alpha = np.where(covered, full, 0)
    else:
        alpha = covered.astype(np.float32)
    return np.dstack([colour, alpha]).astype(dtype)


def _mean(colour, weight):
    w = weight[..., None]
    total = w.sum(axis=0)
    return (colour * w).sum(axis=0) / np.maximum(total, 1e-6)


def _median(colour, weight):
    masked = np.ma.masked_array(colour, mask=np.broadcast_to((weight <= 0.5)[..., None], colour.shape))
    return np.ma.median(masked, axis=0).filled(0.0)


def _exposure(colour, weight, dtype):
    import cv2

    full = _full(dtype)
    bgr = [np.clip(c / full * 255.0, 0, 255).astype(np.uint8) for c in colour]
    if bgr[0].ndim == 2 or bgr[0].shape[2] == 1:
        bgr = [cv2.cvtColor(b.reshape(b.shape[:2]), cv2.COLOR_GRAY2BGR) for b in bgr]
    fused = cv2.createMergeMertens().process(bgr)  # float32, about [0, 1]
    if colour.shape[-1] == 1:
        fused = cv2.cvtColor(fused, cv2.COLOR_BGR2GRAY)[..., None]
    return np.clip(fused, 0.0, 1.0) * full


def _gaussian(img: np.ndarray, levels: int) -> list:
    import cv2

    gauss = [img]
    for _ in range(levels):
        gauss.append(cv2.pyrDown(gauss[-1]))
    return gauss


def _pyramid(img: np.ndarray, levels: int) -> list:
    import cv2

    gauss = _gaussian(img, levels)
    lap = []
    for k in range(levels):
        up = cv2.pyrUp(gauss[k + 1], dstsize=(gauss[k].shape[1], gauss[k].shape[0]))
        lap.append(gauss[k] - up)
    lap.append(gauss[-1])
    return lap


def _focus(colour, weight):
    """Per level of the Laplacian pyramids, each pixel from the frame with the most local energy
    there (|detail| summed over bands, box-filtered 5 x 5); the coarsest level averaged."""
    import cv2

    n, h, w, c = colour.shape
    levels = max(1, min(6, int(np.log2(max(2, min(h, w) / 16)))))
    pyrs = [_pyramid(np.ascontiguousarray(colour[k].reshape(h, w, c) if c > 1 else colour[k][..., 0]), levels)
            for k in range(n)]
    masks = [_gaussian(np.ascontiguousarray(weight[k]), levels) for k in range(n)]
    out = []
    for lev in range(levels + 1):
        layers = np.stack([p[lev] for p in pyrs])
        if layers.ndim == 3:
            layers = layers[..., None]
        cover = np.stack([m[lev] for m in masks]) > 0.5
        if lev == levels:
            wts = cover.astype(np.float32)[..., None]
            out.append((layers * wts).sum(axis=0) / np.maximum(wts.sum(axis=0), 1e-6))
            continue
        energy = np.stack([cv2.blur(np.abs(layer).sum(axis=-1), (5, 5)) for layer in layers])
        energy[~cover] = -1.0
        pick = energy.argmax(axis=0)
        out.append(np.take_along_axis(layers, pick[None, ..., None], axis=0)[0])
    img = out[-1]
    for lev in range(levels - 1, -1, -1):
        img = cv2.pyrUp(img, dstsize=(out[lev].shape[1], out[lev].shape[0]))
        if img.ndim == 2:
            img = img[..., None]
        img = img + out[lev]
    return img


#: The merges by name (``[align] merge``).
MERGERS = ("mean", "median", "exposure", "focus")


def merge_frames(frames: list, kind: str, names=None) -> np.ndarray:
    """The aligned ``frames`` (each ``(h, w, bands + 1)``, alpha last, one shape and dtype) merged
    by ``kind`` (:data:`MERGERS`): ``(h, w, bands + 1)`` of their dtype, alpha where any covers.
    ``names`` (one per frame) are what an error calls them.

    Raises
    ------
    InvalidInputError
        An unknown kind, no frames, frames without alpha, or frames of different shapes or
        dtypes (naming the first and one that differs).
    """
    if kind not in MERGERS:
        raise InvalidInputError(f"merge: expected one of {', '.join(MERGERS)}, got {kind!r}")
    colour, weight, dtype = _split(frames, names)
    covered = (weight > 0.5).any(axis=0)
    if kind == "mean":
        out = _mean(colour, weight)
    elif kind == "median":
        out = _median(colour, weight)
    elif kind == "exposure":
        out = _exposure(colour, weight, dtype)
    else:
        out = _focus(colour, weight)
    out = np.where(covered[..., None], out, 0.0)
    return _finish(out, covered, dtype)
