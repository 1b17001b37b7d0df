"""Tracking under a known homography: Shi-Tomasi corners picked in the overlap, tracked at full
resolution by pyramidal Lucas-Kanade into the other image warped by H, after matching the two
views' tone curves.

References
----------
J. Shi and C. Tomasi, "Good features to track", CVPR 1994.
B. D. Lucas and T. Kanade, "An iterative image registration technique with an application to
stereo vision", IJCAI 1981; J.-Y. Bouguet, "Pyramidal implementation of the Lucas Kanade feature
tracker", Intel, 2000.
R. Gonzalez and R. Woods, *Digital Image Processing*, Sec. 3.3 (histogram specification).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import apply_homography, local_scale, translation

__all__ = ["Corners", "corner_candidates", "pick_corners", "refine_matches", "track", "resolution_blur",
           "CAMERA_BLUR", "CORNER_QUALITY", "CORNER_BLOCK"]

#: The blur (Gaussian sigma, px) that an image carries from its optics and pixels in its own
#: pixels: the figure SIFT assumes of a camera (Lowe 2004, Sec. 3.3), not one fitted here.
CAMERA_BLUR = 0.5


def resolution_blur(scale: float) -> float:
    """The Gaussian sigma (px of the finer image) that brings an image sampled ``scale`` (>= 1)
    times finer than another to the other's resolution, 0 at ``scale <= 1``.

    Both images carry :data:`CAMERA_BLUR` in their own pixels; the coarser one's is
    ``CAMERA_BLUR * scale`` in the finer one's, so the finer one needs the difference,
    ``CAMERA_BLUR * sqrt(scale**2 - 1)`` (Gaussian blurs add in quadrature). Resampled onto the
    coarser grid without it, the finer image aliases, and a patch compared with the coarser
    image's differs by more than noise: Lucas-Kanade's tracks are then biased.

    References
    ----------
    D. G. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 60(2), 2004,
    Sec. 3.3 (the assumed camera blur, 0.5 px).
    """
    return CAMERA_BLUR * float(np.sqrt(scale * scale - 1.0)) if scale > 1.0 else 0.0


def _blurred(grey: np.ndarray, sigma: float) -> np.ndarray:
    """``grey`` blurred by a Gaussian of ``sigma`` px (itself when sigma is 0)."""
    import cv2

    return cv2.GaussianBlur(grey, (0, 0), sigma) if sigma > 0 else grey


def _tone_curve(grey_a: np.ndarray, grey_b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The monotone 256-entry table that maps b's grey levels onto a's distribution (histogram
    specification over ``mask``; Gonzalez and Woods, Sec. 3.3)."""
    ha = _histogram(grey_a, mask)
    hb = _histogram(grey_b, mask)
    ca = np.cumsum(ha) / max(ha.sum(), 1.0)
    cb = np.cumsum(hb) / max(hb.sum(), 1.0)
    # Level v of b goes to the level of a at the same quantile: mid-bin quantiles, interpolated.
    qa = ca - 0.5 * ha / max(ha.sum(), 1.0)
    qb = cb - 0.5 * hb / max(hb.sum(), 1.0)
    keep = ha > 0
    lut = np.interp(qb, qa[keep], np.arange(256.0)[keep]) if keep.any() else np.arange(256.0)
    return np.clip(lut + 0.5, 0, 255).astype(np.uint8)


def _histogram(grey: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """256-bin histogram of a uint8 image under a mask, float64."""
    import cv2

    return cv2.calcHist([grey], [0], mask, [256], [0, 256]).ravel().astype(np.float64)


def refine_matches(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray, points_a: np.ndarray,
                   window: int = 21, max_shift: float = 3.0,
                   match_resolution: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel correspondences at full resolution: where each ``points_a`` lies in image b.

    Image b is warped into image a's frame by ``H`` (a -> b), which removes the rotation, scale
    and foreshortening between the two; the patch around each point of a is then tracked into
    that warped copy by pyramidal Lucas-Kanade (Bouguet's implementation in OpenCV), starting at
    the point itself, and the tracked position is mapped back through ``H``. Keypoints found on
    a downscaled copy, or by a detector with coarse localisation, thus get the precision of the
    full-resolution pixels. Where one image samples the overlap more finely than the other (a
    zoom: the median of ``H``'s local scale at the points, :func:`homog_cli.geometry.local_scale`,
    is not 1), the finer one is first blurred to the coarser one's resolution
    (:func:`resolution_blur`, unless ``match_resolution`` is false), so that the two patches
    compared show the same detail.

    Parameters
    ----------
    grey_a, grey_b : 2-D uint8 arrays
    H : (3, 3) array
        Maps a to b; accurate to a few px (the tracker's basin).
    points_a : (N, 2) float64 array
        Points of a, px.
    window : int
        Side of the tracked patch, px.
    max_shift : float
        Tracks that move further than this from the prediction of ``H`` (px of a) are dropped.
    match_resolution : bool
        Blur the finer image to the coarser one's resolution first.

    Returns
    -------
    points_b : (N, 2) float64 array
        The refined positions in b (NaN where the track failed).
    ok : (N,) bool array
        Tracked, within ``max_shift``, and inside image b.

    References
    ----------
    B. D. Lucas and T. Kanade, "An iterative image registration technique with an application to
    stereo vision", IJCAI 1981. J.-Y. Bouguet, "Pyramidal implementation of the Lucas Kanade
    feature tracker", Intel, 2000.
    """
    import cv2

    pts = np.asarray(points_a, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    out = np.full((n, 2), np.nan)
    if n == 0:
        return out, np.zeros(0, bool)
    shape_b = grey_b.shape[:2]
    # b pixels per a pixel: the finer of the two is blurred to the other's resolution (a on its
    # own grid; b before it is resampled onto a's, which would otherwise alias).
    scale = local_scale(H, pts)
    scale = float(np.median(scale)) if np.isfinite(scale).all() and (scale > 0).all() else 1.0
    sigma_a, sigma_b = (resolution_blur(1.0 / scale), resolution_blur(scale)) if match_resolution else (0.0, 0.0)
    # Only the region around the points is warped: a small overlap in a large image stays cheap.
    h_a, w_a = grey_a.shape[:2]
    pad = window + 4 + int(np.ceil(3 * sigma_a))
    x0 = int(max(0, np.floor(pts[:, 0].min()) - pad))
    y0 = int(max(0, np.floor(pts[:, 1].min()) - pad))
    x1 = int(min(w_a, np.ceil(pts[:, 0].max()) + pad + 1))
    y1 = int(min(h_a, np.ceil(pts[:, 1].max()) + pad + 1))
    roi_a = _blurred(np.ascontiguousarray(grey_a[y0:y1, x0:x1]), sigma_a)
    M = np.asarray(H, dtype=np.float64) @ translation(x0, y0)
    if sigma_b > 0:
        grey_b, M = _blurred_footprint(grey_b, M, (x1 - x0, y1 - y0), sigma_b)
    # dst(x) = b(M x): b resampled on a's pixel grid (WARP_INVERSE_MAP: M maps dst to src).
    warped = cv2.warpPerspective(grey_b, M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # Lucas-Kanade assumes equal brightness; a gain, offset or gamma between the views biases the
    # tracks by tenths of a pixel. Map b's grey levels onto a's first, by matching their
    # histograms over the overlap (any monotone tone curve, estimated from aligned pixels).
    valid = cv2.warpPerspective(np.full(grey_b.shape[:2], 255, np.uint8), M, (x1 - x0, y1 - y0),
                                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    if np.count_nonzero(valid) > 100:
        warped = cv2.LUT(warped, _tone_curve(roi_a, warped, valid))
    p0 = (pts - [x0, y0]).astype(np.float32).reshape(-1, 1, 2)
    p1, status, _ = cv2.calcOpticalFlowPyrLK(
        roi_a, warped, p0, p0.copy(), winSize=(window, window), maxLevel=1,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.003),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2).astype(np.float64)
    ok = status.reshape(-1).astype(bool) & np.isfinite(p1).all(axis=1)
    ok &= np.hypot(*(p1 - p0.reshape(-1, 2)).T) <= max_shift
    q = apply_homography(H, p1 + [x0, y0])
    h_b, w_b = shape_b
    ok &= np.isfinite(q).all(axis=1) & (q[:, 0] >= 0) & (q[:, 0] <= w_b - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h_b - 1)
    out[ok] = q[ok]
    return out, ok


def _blurred_footprint(grey_b: np.ndarray, M: np.ndarray, size, sigma: float):
    """``(blurred part of b, M into it)``: the part of b that ``M`` (a ``size`` grid -> b) reads,
    with a margin, blurred by ``sigma``; all of b where that part is not bounded (a horizon)."""
    w, h = size
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
    side = corners @ M[2, :2] + M[2, 2]
    if not ((side > 0).all() or (side < 0).all()):  # the horizon crosses the region
        return _blurred(grey_b, sigma), M
    c = apply_homography(M, corners)
    m = int(np.ceil(3 * sigma)) + 2
    h_b, w_b = grey_b.shape[:2]
    bx0, by0 = (max(0, int(np.floor(v)) - m) for v in c.min(axis=0))
    bx1, by1 = min(w_b, int(np.ceil(c[:, 0].max())) + m + 1), min(h_b, int(np.ceil(c[:, 1].max())) + m + 1)
    if bx1 <= bx0 or by1 <= by0:  # nothing of b is read
        return grey_b, M
    crop = _blurred(np.ascontiguousarray(grey_b[by0:by1, bx0:bx1]), sigma)
    return crop, translation(-bx0, -by0) @ M


@dataclass(frozen=True)
class Corners:
    """Corner candidates of one image: the local maxima of the Shi-Tomasi measure, strongest first.

    Attributes
    ----------
    points : (K, 2) float64 array
        Positions, px of the full-resolution image (pixel centres; on a scaled copy, mapped back).
    response : (K,) float32 array
        The smaller eigenvalue of the 7x7 structure tensor, decreasing.
    scale : float
        The copy they were picked on (1 = full resolution).
    """

    points: np.ndarray
    response: np.ndarray
    scale: float


#: Shi-Tomasi parameters of the tracked corners (as goodFeaturesToTrack's qualityLevel, blockSize).
CORNER_QUALITY = 0.01


CORNER_BLOCK = 7


def corner_candidates(grey: np.ndarray, scale: float = 1.0, window: int = 21, offset=(0, 0)) -> Corners:
    """Every local maximum (3x3) of the Shi-Tomasi corner measure of an 8-bit grey image.

    The first half of OpenCV's ``goodFeaturesToTrack`` (``cornerMinEigenVal``, block 7, then
    non-maximum suppression), kept so that one image's candidates serve all its pairs
    (:func:`pick_corners` does the rest per overlap). On boat's six images the 30 per-pair corner
    searches took 0.17-0.24 s; the six images' candidates take 0.12-0.13 s and the 30 picks 0.03 s,
    and a grid's image, in up to 16 tracks, gains more. ``scale`` in (0, 1) picks them on a copy scaled
    by it (INTER_AREA) when its short side stays at least ``2 * window``; ``offset`` is added to
    the positions (``grey`` being a crop at that position).
    """
    import cv2

    img = grey
    s = float(scale)
    sx = sy = 1.0
    if 0 < s < 1 and min(grey.shape[:2]) * s >= 2 * window:
        size = (max(1, round(grey.shape[1] * s)), max(1, round(grey.shape[0] * s)))
        sx, sy = size[0] / grey.shape[1], size[1] / grey.shape[0]
        img = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    else:
        s = 1.0
    eig = cv2.cornerMinEigenVal(img, CORNER_BLOCK, ksize=3)
    peak = cv2.dilate(eig, np.ones((3, 3), np.uint8))
    # Not on the outermost pixels (as goodFeaturesToTrack), and only strict corners (> 0).
    core = np.zeros(eig.shape, bool)
    core[1:-1, 1:-1] = True
    ys, xs = np.nonzero(core & (eig == peak) & (eig > 0))
    resp = eig[ys, xs]
    order = np.argsort(-resp, kind="stable")  # ties in raster order
    pts = np.stack([xs[order], ys[order]], axis=1).astype(np.float64)
    # Pixel centres: x_full = (x_small + 0.5) / s - 0.5 (exactly x_small at full size).
    pts = (pts + 0.5) / [sx, sy] - 0.5 + np.asarray(offset, dtype=np.float64)
    return Corners(np.ascontiguousarray(pts), resp[order], s)


def pick_corners(corners: Corners, region: np.ndarray, max_points: int, min_distance: float,
                 quality: float = CORNER_QUALITY) -> np.ndarray:
    """The corners to track inside ``region``: the second half of ``goodFeaturesToTrack``.

    Candidates inside the uint8 mask ``region`` (full-resolution px) whose response exceeds
    ``quality`` times the strongest inside it, then greedily spaced by ``min_distance`` px,
    strongest first (:func:`homog_cli.features._spacing.spaced_subset`), at most ``max_points``:
    ``(M, 2)`` float64 positions.
    """
    p = corners.points
    h, w = region.shape[:2]
    inside = region[np.clip(np.rint(p[:, 1]).astype(np.int64), 0, h - 1),
                    np.clip(np.rint(p[:, 0]).astype(np.int64), 0, w - 1)] > 0
    inside &= (p[:, 0] > -0.5) & (p[:, 0] < w - 0.5) & (p[:, 1] > -0.5) & (p[:, 1] < h - 0.5)
    if not inside.any():
        return np.zeros((0, 2))
    resp = corners.response[inside]
    cand = p[inside][resp > quality * resp[0]]  # resp is decreasing: resp[0] is the strongest inside
    from ._spacing import spaced_subset

    keep = spaced_subset(cand, float(min_distance), int(max_points))
    return cand[keep]


def track(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray, max_points: int = 2000,
          masks=(None, None), window: int = 21, max_shift: float = 3.0,
          corner_scale: float = 1.0, corners: Corners | None = None,
          match_resolution: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences by tracking corners of a into b under a known ``H`` (a -> b).

    Shi-Tomasi corners (well conditioned for Lucas-Kanade, unlike blob centres, which slide along
    edges) are picked in the part of image a that ``H`` maps inside image b, spread out over it,
    and tracked with :func:`refine_matches`.

    Parameters
    ----------
    grey_a, grey_b : 2-D uint8 arrays
    H : (3, 3) array
    max_points : int
        Most corners.
    masks : (mask_a, mask_b), optional
        uint8 masks of valid pixels (alpha), or None.
    window, max_shift, match_resolution
        As :func:`refine_matches`.
    corner_scale : float
        In (0, 1]: pick the corners on a copy of a scaled by this (a large image's registration
        scale), then track them at full resolution. A corner only says where the texture is; the
        track's precision comes from the full-resolution patches, and picking on a 12 MP image
        costs ~0.25 s against ~0.02 s on its 2 MP copy.
    corners : Corners, optional
        Image a's candidates from :func:`corner_candidates` (at ``corner_scale``), when the caller
        tracks the same image in several pairs; else they are found in the overlap's bounding box.

    Returns
    -------
    points_a, points_b : (M, 2) float64 arrays
        The successful tracks only (M may be 0).

    References
    ----------
    J. Shi and C. Tomasi, "Good features to track", CVPR 1994.
    """
    import cv2

    h_a, w_a = grey_a.shape[:2]
    valid_b = masks[1] if masks[1] is not None else np.full(grey_b.shape[:2], 255, np.uint8)
    overlap = cv2.warpPerspective(valid_b, np.asarray(H, dtype=np.float64), (w_a, h_a),
                                  flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    if masks[0] is not None:
        overlap = cv2.bitwise_and(overlap, masks[0])
    # Keep whole windows inside the overlap.
    overlap = cv2.erode(overlap, np.ones((window, window), np.uint8))
    area = int(np.count_nonzero(overlap))
    empty = np.zeros((0, 2))
    if area < window * window:
        return empty, empty
    spacing = max(3.0, 0.5 * np.sqrt(area / max_points))
    if corners is None:
        # Searched in the overlap's bounding box only (a strip's overlap is a fraction of each
        # view), with a margin so that the corner measure near its edge is exact.
        x, y, w, h = cv2.boundingRect(overlap)
        m = 4
        x0, y0, x1, y1 = max(0, x - m), max(0, y - m), min(w_a, x + w + m), min(h_a, y + h + m)
        corners = corner_candidates(np.ascontiguousarray(grey_a[y0:y1, x0:x1]), corner_scale, window, (x0, y0))
    pts = pick_corners(corners, overlap, max_points, spacing)
    if len(pts) == 0:
        return empty, empty
    q, ok = refine_matches(grey_a, grey_b, H, pts, window=window, max_shift=max_shift,
                           match_resolution=match_resolution)
    return pts[ok], q[ok]
