"""Synthetic stacks and sequences of one plane, with the truth of every frame: exposure brackets
(the same view at several exposures, a hand's tremor between them), focus stacks (a slight
magnification change and a band of focus moving down the frame) and timelapses (a tripod that
creeps: a random walk that pans far enough that the first and last frames share little).

Frames are rendered on demand (:meth:`SyntheticStack.frame`), so that a 200-frame timelapse is
written one frame at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import SCHEMA_VERSION, __version__
from ..errors import InvalidInputError
from .render import TEXTURES, plane_texture, render_view

__all__ = ["STACKS", "SyntheticStack", "render_stack"]

#: The kinds of stack, and their default number of frames.
STACKS = {"bracket": 3, "focus": 5, "timelapse": 200}


@dataclass(frozen=True)
class SyntheticStack:
    """Frames of one plane with their truth.

    Attributes
    ----------
    kind : {"bracket", "focus", "timelapse"}
    H_to_ref : list of (3, 3) arrays
        ``H_to_ref[k]`` maps frame k into the reference frame (identity for the reference).
    reference : int
        The middle frame of a bracket or a focus stack (0 EV, the middle focus), the first of a
        timelapse.
    exposures : list of float
        EV of each frame (0 but for brackets).
    focus : list of float
        Where each frame is sharp, as a fraction of the height (focus stacks; else None).
    """

    kind: str
    H_to_ref: list
    reference: int
    seed: int
    texture: str
    width: int
    height: int
    exposures: list
    focus: list
    _texture_pixels: np.ndarray = field(repr=False, default=None)
    _H_tv: list = field(repr=False, default_factory=list)
    _gains: list = field(repr=False, default_factory=list)

    def __len__(self) -> int:
        return len(self.H_to_ref)

    @property
    def names(self) -> list[str]:
        """``frame{k}.png``, zero-padded to the same width (a shell's ``*.png`` lists them in order)."""
        digits = max(2, len(str(len(self) - 1)))
        return [f"frame{k:0{digits}d}.png" for k in range(len(self))]

    def frame(self, k: int) -> np.ndarray:
        """Frame k: ``(height, width, 3)`` uint8 BGR, rendered now (deterministic in the seed)."""
        import cv2

        view = render_view(self._texture_pixels, self._H_tv[k], self.width, self.height)  # RGB float 0-255
        rng = np.random.default_rng([self.seed, k])
        if self.kind == "bracket":
            view = _exposed(view, self.exposures[k])
        if self.kind == "focus":
            view = _focused(view, self.focus[k])
        view = view * self._gains[k] + rng.normal(0.0, 1.2, view.shape).astype(np.float32)
        img = np.clip(np.rint(view), 0, 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)

    def pair_truth(self, i: int, j: int) -> dict:
        """Frame i -> frame j, as a truth file holds it."""
        H = np.linalg.inv(self.H_to_ref[j]) @ self.H_to_ref[i]
        return {"H": (H / H[2, 2]).tolist(), "convention": "x_b ~ H @ [x_a, y_a, 1]", "a": self.names[i],
                "b": self.names[j]}

    def to_dict(self) -> dict:
        """``views.json``: the reference and every frame's H into it (``homog eval`` and the
        benchmarks read it)."""
        return {"reference": self.reference, "kind": self.kind,
                "views": [{"image": n, "H": H.tolist(), "ev": ev, "focus": f}
                          for n, H, ev, f in zip(self.names, self.H_to_ref, self.exposures, self.focus)],
                "convention": "H maps frame k to the reference frame: x_ref ~ H @ [x_k, y_k, 1]",
                "texture": self.texture, "seed": int(self.seed), "schema_version": SCHEMA_VERSION,
                "version": __version__}


def _exposed(view: np.ndarray, ev: float) -> np.ndarray:
    """The view as a camera exposed ``ev`` stops from the reference would record it: to linear
    light (gamma 2.2), times 2^ev, clipped at white, back to the display's gamma."""
    linear = (np.clip(view, 0, 255) / 255.0) ** 2.2 * (2.0 ** ev)
    return (np.clip(linear, 0.0, 1.0) ** (1 / 2.2) * 255.0).astype(np.float32)


def _focused(view: np.ndarray, focus: float) -> np.ndarray:
    """Sharp in a band around ``focus`` (a fraction of the height), more blurred away from it (a
    Gaussian of up to 4 px sigma): each frame of a focus stack sharp somewhere else."""
    import cv2

    h = view.shape[0]
    levels = [view] + [cv2.GaussianBlur(view, (0, 0), s) for s in (1.0, 2.0, 4.0)]
    dist = np.abs(np.arange(h) / max(h - 1, 1) - focus)  # 0 at the band, up to 1
    t = np.clip(dist / 0.6 * 3.0, 0.0, 3.0)  # blur level per row, 0..3
    lo = np.floor(t).astype(int)
    hi = np.minimum(lo + 1, 3)
    w = (t - lo).astype(np.float32)[:, None, None]
    stack = np.stack(levels)  # (4, h, w, 3)
    rows = np.arange(h)
    return stack[lo, rows] * (1 - w) + stack[hi, rows] * w


def _motion(gen: np.random.Generator, width: int, height: int, rot_deg: float, shift: float, scale: float,
            persp_px: float) -> np.ndarray:
    """A small camera motion as a homography of the reference frame: rotation and scale about the
    centre, a shift, and each corner moved up to ``persp_px`` (a slight change of viewpoint)."""
    import cv2

    cx, cy = (width - 1) / 2, (height - 1) / 2
    a = math.radians(rot_deg)
    A = np.array([[scale * math.cos(a), -scale * math.sin(a), 0.0], [scale * math.sin(a), scale * math.cos(a), 0.0],
                  [0.0, 0.0, 1.0]])
    C = np.array([[1.0, 0, cx], [0, 1, cy], [0, 0, 1]])
    M = C @ A @ np.linalg.inv(C)
    M[:2, 2] += shift * np.array([math.cos(gen.uniform(0, 2 * math.pi)), math.sin(gen.uniform(0, 2 * math.pi))])
    src = np.float32([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]])
    dst = src + gen.uniform(-persp_px, persp_px, (4, 2)).astype(np.float32)
    P = cv2.getPerspectiveTransform(src, dst).astype(np.float64)
    D = P @ M
    return D / D[2, 2]


def render_stack(kind: str, frames: int | None = None, *, rng=0, width: int = 640, height: int = 480,
                 ev: float = 2.0, texture: str | None = None) -> SyntheticStack:
    """A synthetic stack of ``kind`` (:data:`STACKS`) with ``frames`` frames (its default when None).

    - ``bracket``: exposures evenly from ``-ev`` to ``+ev`` EV (3 frames +-2 EV, 5 frames +-3 EV
      are the benchmark's), up to 1 degree of rotation, 12 px of shift and 3 px of perspective at
      the corners between frames (a hand between shots).
    - ``focus``: magnification from 1 to 1.05 across the stack (focus breathing), 2 px of shift,
      and the band of focus moving from the top to the bottom.
    - ``timelapse``: a creeping tripod, a random walk of 0.05 degree, 0.1% scale and 1 px per frame
      on a steady pan of 2 px per frame: after 200 frames the first and the last share little.

    Raises
    ------
    InvalidInputError
        An unknown kind, fewer than 2 frames, or more than 10 000.
    """
    if kind not in STACKS:
        raise InvalidInputError(f"stack: unknown kind {kind!r}; expected one of {', '.join(STACKS)}")
    n = STACKS[kind] if frames is None else frames
    if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 10_000:
        raise InvalidInputError(f"stack: expected 2 to 10000 frames, got {frames!r}")
    seed = int(rng) if isinstance(rng, (int, np.integer)) else 0
    gen = np.random.default_rng([seed, sum(map(ord, kind))])
    name = texture or TEXTURES[int(gen.integers(len(TEXTURES)))]
    tex = plane_texture(name, gen, tiles=3)
    # The reference view: the texture 1:1, its centre at the view's (a pan has room both ways).
    th, tw = tex.shape[:2]
    H0 = np.array([[1.0, 0, (width - tw) / 2], [0, 1.0, (height - th) / 2], [0, 0, 1.0]])
    D, exposures, focus, gains = [], [0.0] * n, [None] * n, [1.0] * n
    if kind == "bracket":
        ref = n // 2
        exposures = [float(x) for x in np.linspace(-ev, ev, n)]
        D = [np.eye(3) if k == ref else _motion(gen, width, height, gen.uniform(-1, 1), gen.uniform(4, 12),
                                                1.0 + gen.uniform(-0.003, 0.003), 3.0) for k in range(n)]
    elif kind == "focus":
        ref = n // 2
        focus = [float(x) for x in np.linspace(0.1, 0.9, n)]
        mags = np.linspace(1.0, 1.05, n)
        D = [_motion(gen, width, height, gen.uniform(-0.1, 0.1), gen.uniform(0, 2), mags[k] / mags[ref], 0.5)
             if k != ref else np.eye(3) for k in range(n)]
    else:
        ref = 0
        D = [np.eye(3)]
        for k in range(1, n):
            step = _motion(gen, width, height, gen.normal(0, 0.05), abs(gen.normal(0, 1.0)),
                           1.0 + gen.normal(0, 0.001), 0.0)
            step[0, 2] -= 2.0  # the pan: the view moves right over the plane, the scene left in it
            D.append(step @ D[-1])
        gains = [float(1.0 + 0.08 * math.sin(k / 25.0)) for k in range(n)]  # light through the day
    H_to_ref = [np.linalg.inv(d) / np.linalg.inv(d)[2, 2] for d in D]
    return SyntheticStack(kind, H_to_ref, ref, seed, name, width, height, exposures, focus, tex,
                          [d @ H0 for d in D], gains)
