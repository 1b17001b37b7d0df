"""The choices of homog's options, named once: the config checks values against them and the
command line offers them (``click.Choice``)."""

from __future__ import annotations

__all__ = ["METHODS", "SCORES", "DETECTORS", "MATCHERS", "BLENDERS", "INTERPOLATIONS", "OVERLAY_MODES", "PRESETS",
           "MAX_ITERS"]

#: Estimators behind ``find_homography(method=...)``: ours and OpenCV's, like for like.
METHODS = ("homog", "opencv-ransac", "opencv-lmeds", "opencv-rho", "opencv-magsac", "opencv-accurate",
           "opencv-prosac", "opencv-default", "opencv-fast")
SCORES = ("msac", "magsac")
DETECTORS = ("sift", "rootsift", "orb", "akaze", "brisk", "asift")
MATCHERS = ("auto", "bf", "flann")
#: Blenders of :func:`homog_cli.compose.compose_mosaic`.
BLENDERS = ("feather", "multiband", "none")
#: Interpolations of :func:`homog_cli.compose.warp_image`.
INTERPOLATIONS = ("nearest", "linear", "cubic", "lanczos", "area")
#: Modes of :func:`homog_cli.compose.overlay`.
OVERLAY_MODES = ("checkerboard", "blend")
#: The presets that ship as package data, by name (``--config fast``).
PRESETS = ("default", "fast", "accurate")
#: Most hypotheses ``max_iters`` may ask for: at 1-10 us a hypothesis, 10^8 is already minutes.
MAX_ITERS = 10**8
