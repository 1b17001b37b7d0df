"""The copies a stack is registered on: the frames themselves, or with ``[align] normalise``
(``--normalise``) grey copies equalised to one brightness range with clipped pixels masked, so
that no feature sits on a clipped edge, which moves with the exposure. Off by default: on the
benchmark's brackets the frames themselves registered better (docs/decisions/009-stacks.md)."""

from __future__ import annotations

import numpy as np

from ..config import AlignConfig
from ..features import to_grey

__all__ = ["registration_copy", "clipped_mask"]

def clipped_mask(grey: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    """``(h, w)`` uint8, 255 where a pixel is usable: not at or beyond ``clip_low`` / ``clip_high``
    and not within ``clip_margin`` px of such a pixel."""
    import cv2

    bad = ((grey <= cfg.clip_low) | (grey >= cfg.clip_high)).astype(np.uint8)
    if cfg.clip_margin:
        k = 2 * cfg.clip_margin + 1
        bad = cv2.dilate(bad, np.ones((k, k), np.uint8))
    return np.where(bad > 0, np.uint8(0), np.uint8(255))


def registration_copy(image: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    """The frame as it is registered: ``(h, w, 2)`` grey + alpha uint8 when ``cfg.normalise``
    (grey histogram-equalised over its usable pixels; alpha 0 on clipped pixels and where the
    frame's own alpha is 0), else the frame itself.

    Raises
    ------
    InvalidInputError
        As :func:`homog_cli.features.to_grey`.
    """
    if not cfg.normalise:
        return image
    grey, alpha = to_grey(image)
    usable = clipped_mask(grey, cfg)
    if alpha is not None:
        usable &= alpha
    valid = usable > 0
    if valid.sum() < 0.02 * valid.size:  # nearly all clipped: keep what there is rather than nothing
        valid = np.ones_like(valid)
        usable[:] = 255
    # Equalised over the usable pixels: a monotone map of grey levels that takes any tone curve
    # (a gain, a gamma, a camera's response) of the same scene to nearly the same picture, which a
    # linear stretch does not (docs/decisions/009-stacks.md).
    hist = np.bincount(grey[valid].ravel(), minlength=256).astype(np.float64)
    cdf = np.cumsum(hist)
    lut = np.clip(np.rint(255.0 * (cdf - cdf[0]) / max(cdf[-1] - cdf[0], 1.0)), 0, 255).astype(np.uint8)
    return np.dstack([lut[grey], usable])
