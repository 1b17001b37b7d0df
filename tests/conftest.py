"""Shared fixtures. Tests are seeded; tolerances are stated in pixels."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
REAL_DATA = SHARED / "data" / "real"
OPENCV_FIXTURES = SHARED / "data" / "opencv_fixtures.npz"
SUITE = ROOT / "data" / "synthetic"

# The CLI tests start a few hundred processes. Where the shell sets PYTHONDONTWRITEBYTECODE (this
# machine's does), each of them compiles homog's modules again (0.2 s); a user's shell writes the
# bytecode once, and so do the tests' processes now.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)


def random_homography(rng: np.random.Generator, width: float = 640, height: float = 480,
                      jitter: float = 0.15) -> np.ndarray:
    """A well-conditioned H: the image corners moved by up to ``jitter`` of the image size."""
    import cv2

    src = np.float32([[0, 0], [width, 0], [width, height], [0, height]])
    dst = src + rng.uniform(-jitter, jitter, (4, 2)).astype(np.float32) * np.float32([width, height])
    H = cv2.getPerspectiveTransform(src, dst).astype(np.float64)
    return H / H[2, 2]


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def opencv_fixtures():
    """OpenCV's own homography test cases, committed in ``tests/opencv_cases.py`` (copied from
    ``../shared/data/opencv_fixtures.npz``, checked equal to it when that file is present)."""
    from opencv_cases import CASES

    if OPENCV_FIXTURES.exists():
        with np.load(OPENCV_FIXTURES, allow_pickle=False) as d:
            assert set(d.files) == set(CASES) and all(np.array_equal(d[k], CASES[k]) for k in d.files)
    return CASES


def two_views_and_a_stranger(folder) -> list[str]:
    """PNG files of two overlapping views of one plane and a view of another: the third connects
    to nothing."""
    import cv2

    from homog_cli.synthetic import render_strip

    strip = render_strip(2, "easy", rng=6, texture="astronaut")
    lonely = render_strip(1, "easy", rng=7, texture="coins").images[0]
    paths = []
    for k, img in enumerate([*strip.images, lonely]):
        paths.append(str(folder / f"v{k}.png"))
        cv2.imwrite(paths[-1], img)
    return paths


def plain_opencv_pipeline(a, b, threshold: float = 3.0, confidence: float = 0.999):
    """The peer pipeline: SIFT, ratio 0.8, USAC_MAGSAC; H (a -> b) or None."""
    import cv2

    sift = cv2.SIFT_create()
    ga = a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    gb = b if b.ndim == 2 else cv2.cvtColor(b, cv2.COLOR_BGR2GRAY)
    ka, da = sift.detectAndCompute(ga, None)
    kb, db = sift.detectAndCompute(gb, None)
    if da is None or db is None:
        return None
    good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.8 * n.distance]
    if len(good) < 4:
        return None
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    H, _ = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, threshold, maxIters=10000, confidence=confidence)
    return H
