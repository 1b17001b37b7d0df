"""Feature detection (OpenCV): grey conversion, the detectors, and detection at the registration
scale with keypoints mapped back to full resolution.

Keypoint coordinates follow :mod:`homog_cli.geometry` (pixel centres at integers), also when
detection ran on a downscaled copy: a point found at ``p`` in a copy scaled by ``s`` is at
``(p + 0.5) / s - 0.5`` in the original.

References
----------
D. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004 (SIFT).
R. Arandjelovic and A. Zisserman, "Three things everyone should know to improve object
retrieval", CVPR 2012 (RootSIFT).
J.-M. Morel and G. Yu, "ASIFT", SIAM J. Imaging Sciences 2009 (affine view synthesis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import DETECTORS, FeatureConfig
from ..errors import InvalidInputError
from ..geometry import apply_homography, pixel_scale

__all__ = ["Keypoints", "to_grey", "to_bgr8", "registration_scale", "detection_scale", "detect", "DETECTORS"]


_BINARY = ("orb", "akaze", "brisk")


@dataclass(frozen=True)
class Keypoints:
    """Detected features of one image.

    Attributes
    ----------
    points : (N, 2) float64 array
        Positions, px of the full-resolution image.
    sizes : (N,) float64 array
        Keypoint diameters, px of the full-resolution image (a proxy for localisation noise).
    descriptors : (N, D) array
        float32 (SIFT, RootSIFT) or uint8 (binary descriptors, compared by Hamming distance).
    binary : bool
    scale : float
        The registration scale of the image (``work_megapixels``; working px per full-resolution
        px, <= 1), which the feature stage's thresholds are scaled by
        (:func:`homog_cli.pipeline.working_config`). The other caps on the detection size
        (``max_size``, ASIFT's own size, stitching's ``stitch_detect_scale``) keep the full-size
        thresholds: scaling them too made graf 1-6 and the 5-view strips less precise.
    """

    points: np.ndarray
    sizes: np.ndarray
    descriptors: np.ndarray
    binary: bool
    scale: float = 1.0

    def __len__(self) -> int:
        return int(self.points.shape[0])


def to_grey(image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """8-bit grey copy of any common image, and a validity mask from its alpha channel.

    Accepts ``(H, W)``, ``(H, W, 1)``, ``(H, W, 2)`` (grey + alpha, as homog's warps of grey images
    come), ``(H, W, 3)`` (BGR) or ``(H, W, 4)`` (BGRA) arrays of uint8,
    uint16 or float (float in [0, 1] if its maximum is at most 1). 16-bit and float images are
    stretched so that their 99.9th percentile maps to 255: the detectors want 8 bits.

    Raises
    ------
    InvalidInputError
        On another shape or dtype, or an empty image.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.size == 0 or (img.ndim == 3 and img.shape[2] not in (1, 2, 3, 4)):
        raise InvalidInputError(f"image: expected shape (H, W) or (H, W, C) with C in 1-4, got shape {img.shape}")
    mask = None
    if img.ndim == 3 and img.shape[2] in (2, 4):
        mask = (img[..., -1] > 0).astype(np.uint8) * 255
        if not mask.any():
            raise InvalidInputError("image: the alpha channel is zero everywhere")
        img = img[..., :-1]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.dtype == np.uint8:
        grey = img
    elif img.dtype == np.uint16 or np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer):
        f = img.astype(np.float32)
        if not np.isfinite(f).all():
            raise InvalidInputError("image: holds NaN or inf")
        if np.issubdtype(img.dtype, np.floating) and f.max() <= 1.0:
            f = f * 255.0
        else:
            hi = float(np.percentile(f, 99.9)) or float(f.max()) or 1.0
            f = f * (255.0 / hi)
        grey = np.clip(f, 0, 255).astype(np.uint8)
    else:
        raise InvalidInputError(f"image: unsupported dtype {img.dtype}")
    if grey.ndim == 3:
        grey = cv2.cvtColor(np.ascontiguousarray(grey), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(grey), mask


def _detector(name: str, max_features: int, max_tilt: int = 5):
    import cv2

    if name in ("sift", "rootsift"):
        return cv2.SIFT_create(nfeatures=max_features)
    if name == "orb":
        return cv2.ORB_create(nfeatures=max_features)
    if name in ("akaze", "brisk"):
        # OpenCV 5 moved AKAZE and BRISK to the contrib module; 4.x has them at the top level.
        factory = getattr(cv2, f"{name.upper()}_create", None) or getattr(cv2.xfeatures2d, f"{name.upper()}_create")
        return factory()
    if name == "asift":
        # Fewer features per simulated view: ASIFT multiplies them by the number of views.
        return cv2.AffineFeature_create(cv2.SIFT_create(nfeatures=max(500, max_features // 8)), maxTilt=max_tilt)
    raise InvalidInputError(f"detector: expected one of {', '.join(DETECTORS)}, got {name!r}")


def registration_scale(width: int, height: int, config: FeatureConfig | None = None) -> float:
    """The scale (<= 1) that brings a ``width x height`` image down to ``config.work_megapixels``
    (1 when it is no larger, or with ``work_megapixels = 0``)."""
    cfg = config or FeatureConfig()
    if cfg.work_megapixels > 0 and width * height > cfg.work_megapixels * 1e6:
        return (cfg.work_megapixels * 1e6 / (width * height)) ** 0.5
    return 1.0


def detection_scale(width: int, height: int, config: FeatureConfig | None = None, detector: str | None = None,
                    max_scale: float = 1.0) -> float:
    """The scale (<= 1) at which :func:`detect` works on a ``width x height`` image.

    The smallest of ``max_scale``, the one that brings the image down to
    ``config.work_megapixels`` (registration resolution, as cv2.Stitcher's ``registrationResol``;
    not for ASIFT, which has its own size) and the one that brings its long side down to
    ``config.max_size`` (``asift_max_size`` for ASIFT).
    """
    cfg = config or FeatureConfig()
    name = detector or cfg.detector
    scale = min(1.0, float(max_scale))
    limit = cfg.asift_max_size if name == "asift" else cfg.max_size
    if limit and max(width, height) > limit:
        scale = min(scale, limit / max(width, height))
    if name != "asift":
        scale = min(scale, registration_scale(width, height, cfg))
    return scale


#: Images narrower or lower than this (px) have no features: detectors need a border of a few
#: pixels and a patch of 16 around each keypoint.
MIN_FEATURE_SIDE = 16


def _no_keypoints(name: str, w: int, h: int, cfg) -> Keypoints:
    d = 61 if name == "akaze" else (32 if name in ("orb",) else (64 if name == "brisk" else 128))
    empty = np.zeros((0, d), np.uint8 if name in _BINARY else np.float32)
    return Keypoints(np.zeros((0, 2)), np.zeros(0), empty, name in _BINARY, registration_scale(w, h, cfg))


def detect(grey: np.ndarray, config: FeatureConfig | None = None, mask: np.ndarray | None = None,
           detector: str | None = None, max_scale: float = 1.0) -> Keypoints:
    """Detect and describe features of an 8-bit grey image (see :func:`to_grey`).

    Large images are detected on a copy scaled by :func:`detection_scale` (``work_megapixels``,
    ``max_size``, ``max_scale``), with keypoints mapped back to full resolution and the
    registration scale recorded in ``Keypoints.scale``. At most ``max_features`` are kept,
    strongest first (2.5 times as many for ASIFT, which pools about 40 simulated views).
    """
    import cv2

    cfg = config or FeatureConfig()
    name = detector or cfg.detector
    h, w = grey.shape[:2]
    if min(h, w) < MIN_FEATURE_SIDE:  # no detector finds anything there (and resizing asserts)
        return _no_keypoints(name, w, h, cfg)
    det = _detector(name, cfg.max_features, cfg.asift_max_tilt)
    scale = detection_scale(w, h, cfg, name, max_scale)
    img, m = grey, mask
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        img = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST) if mask is not None else None
        # The actual scale per axis after rounding to whole pixels.
        sx, sy = size[0] / w, size[1] / h
    else:
        sx = sy = 1.0
    kps, desc = det.detectAndCompute(img, m)
    # ASIFT pools ~40 simulated views: it keeps more than a single view would.
    cap = int(2.5 * cfg.max_features) if name == "asift" else cfg.max_features
    if desc is None or not kps:
        return _no_keypoints(name, w, h, cfg)
    # Strongest first, ties broken by position and shape: detectors that run in parallel threads
    # (ASIFT's views) return their keypoints in varying order, and the result must not depend on it.
    attrs = np.array([(k.response, k.pt[0], k.pt[1], k.size, k.angle) for k in kps])
    order = np.lexsort((attrs[:, 4], attrs[:, 3], attrs[:, 2], attrs[:, 1], -attrs[:, 0]))[:cap]
    kps = [kps[i] for i in order]
    desc = desc[order]
    pts = apply_homography(pixel_scale(1.0 / sx, 1.0 / sy), np.array([k.pt for k in kps], dtype=np.float64))
    sizes = np.array([k.size for k in kps], dtype=np.float64) / (0.5 * (sx + sy))
    if name == "rootsift":
        desc = desc.astype(np.float32)
        desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        desc = np.sqrt(desc)
    return Keypoints(pts, sizes, np.ascontiguousarray(desc), name in _BINARY, registration_scale(w, h, cfg))


def to_bgr8(img: np.ndarray) -> np.ndarray:
    """A BGR uint8 copy of any image :func:`to_grey` accepts (colour kept when it is 8-bit colour)."""
    import cv2

    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] in (3, 4):
        return np.ascontiguousarray(img[..., :3])
    grey, _ = to_grey(img)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
