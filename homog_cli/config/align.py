"""The ``[align]`` section: stacks and sequences onto one frame (:mod:`homog_cli.align`)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InvalidInputError
from .checks import check_bool, check_choice, check_int

__all__ = ["AlignConfig", "MERGES", "REFERENCES", "CHAINS"]

#: ``merge``: none, the mean or median of the aligned frames (noise), OpenCV's exposure fusion
#: (Mertens), or a per-pixel sharpness choice over a Laplacian pyramid (focus stacks).
MERGES = ("none", "mean", "median", "exposure", "focus")
#: ``reference`` by name (or a frame's 0-based index as text).
REFERENCES = ("auto", "first", "middle")
#: ``chain``: register every frame to the reference (off), to its neighbours chained through the
#: global adjustment (on), or off up to ``direct_max`` frames and on above (auto).
CHAINS = ("auto", "on", "off")


@dataclass(frozen=True)
class AlignConfig:
    """Aligning a stack or a sequence onto one frame.

    Attributes
    ----------
    reference : str
        The frame every other one is warped into: ``first``, ``middle``, a 0-based index, or
        ``auto``: for a stack, the frame whose features vote for the most others
        (:func:`homog_cli.mosaic.votes.image_votes`); for a chained sequence, the middle one (the
        shortest chains).
    chain : {"auto", "on", "off"}
        Register each frame to its ``neighbours`` previous frames and chain them to the reference
        through the global adjustment (drift does not accumulate; the first and the last frame
        of a long sequence may share little), instead of each frame to the reference directly.
    direct_max : int
        ``chain = "auto"``: frames registered directly up to this many.
    neighbours : int
        Chained: each frame is registered to this many frames before it (two make triangles, the
        loops the adjustment closes).
    normalise : bool
        Register on histogram-equalised grey copies with clipped pixels (near 0 or near
        saturation) masked, instead of the frames themselves. Off by default: on the synthetic
        brackets (four scenes, +-2 and +-3 EV) the frames themselves were the more accurate
        (worst frame 0.089 px against 0.28 px, and one frame not placed), SIFT's descriptors and
        the estimator coping with exposure on their own (docs/decisions/009-stacks.md).
    clip_low, clip_high : int
        Grey levels (of 255) at or beyond which a pixel is clipped, masked with a margin of
        ``clip_margin`` px.
    clip_margin : int
    crop : bool
        Cut every output to the largest rectangle that every frame covers.
    merge : {"none", "mean", "median", "exposure", "focus"}
    smooth : int
        Video: frames each side over which the camera path is averaged (0: every frame locked to
        the reference frame).
    track_width : int
        Video: frames are tracked on copies this many px wide.
    max_features : int
        Features per frame for a stack's registrations: frames of a stack overlap nearly whole,
        and a few thousand features fix H as well as eight thousand at a third of the matching
        time.
    """

    reference: str = "auto"
    chain: str = "auto"
    direct_max: int = 16
    neighbours: int = 2
    normalise: bool = False
    clip_low: int = 4
    clip_high: int = 251
    clip_margin: int = 2
    crop: bool = False
    merge: str = "none"
    smooth: int = 0
    track_width: int = 640
    max_features: int = 3000

    def __post_init__(self):
        ref = self.reference
        if not isinstance(ref, str) or not (ref in REFERENCES or (ref.isdigit() and len(ref) < 10)):
            raise InvalidInputError(f"reference: expected {', '.join(REFERENCES)} or a frame's index, got {ref!r}")
        check_choice(self, "chain", CHAINS)
        check_int(self, "direct_max", 2, 10**6)
        check_int(self, "neighbours", 1, 8)
        check_bool(self, "normalise", "crop")
        check_int(self, "clip_low", 0, 254)
        check_int(self, "clip_high", 1, 255)
        if self.clip_low >= self.clip_high:
            raise InvalidInputError(f"clip_low: {self.clip_low} is not below clip_high ({self.clip_high})")
        check_int(self, "clip_margin", 0, 64)
        check_choice(self, "merge", MERGES)
        check_int(self, "smooth", 0, 10**4)
        check_int(self, "track_width", 64, 8192)
        check_int(self, "max_features", 100, 10**6)
