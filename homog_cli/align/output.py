"""The aligned frames themselves: the output canvas (the reference frame, or the rectangle every
frame covers) and each frame warped into it, one at a time, in its own bands and depth with an
alpha channel (compose's warp)."""

from __future__ import annotations

import numpy as np

from ..errors import CanvasError
from ..geometry import translation
from .register import StackRegistration

__all__ = ["output_canvas", "warped_frames"]


def output_canvas(reg: StackRegistration, crop: bool) -> tuple[np.ndarray, tuple[int, int]]:
    """``(T, (width, height))``: the reference frame (``T`` the identity), or with ``crop`` the
    largest rectangle of it that every placed frame covers (``T`` its offset).

    Raises
    ------
    CanvasError
        ``crop`` and the frames share no area.
    """
    if not crop:
        return np.eye(3), tuple(reg.size)
    from ..compose.crop import covered_rectangle

    placed = [f for f in reg.frames if f.H is not None]
    x, y, w, h = covered_rectangle([f.size for f in placed], [f.H for f in placed], tuple(reg.size),
                                   work_side=1000, every=True)
    if w == 0 or h == 0:
        raise CanvasError("--crop: the frames share no area of the reference frame")
    return translation(-x, -y), (w, h)


def warped_frames(frames, reg: StackRegistration, T: np.ndarray, size: tuple[int, int], *,
                  interpolation: str = "linear", max_pixels: int = 100_000_000):
    """Yield ``(index, image)`` for every placed frame, in order: the frame warped by ``T @ H``
    into a ``size`` canvas, bands and depth kept, alpha last (0 where it does not cover)."""
    from ..compose import warp_to_canvas

    for f in reg.frames:
        if f.H is None:
            continue
        img, _ = warp_to_canvas(frames[f.index], T @ f.H, size, interpolation=interpolation, max_pixels=max_pixels)
        yield f.index, img
