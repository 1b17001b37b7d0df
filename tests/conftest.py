"""Shared fixtures. Tests are seeded; tolerances are stated in pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
REAL_DATA = SHARED / "data" / "real"
OPENCV_FIXTURES = SHARED / "data" / "opencv_fixtures.npz"
SUITE = ROOT / "data" / "synthetic"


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
    if not OPENCV_FIXTURES.exists():
        pytest.skip(f"OpenCV fixtures not found at {OPENCV_FIXTURES} (the shared data folder is absent)")
    with np.load(OPENCV_FIXTURES, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}
