"""Plane-homography geometry: the conventions of homog, homogeneous helpers and error measures.

Convention
----------
Every module of homog keeps to the rules written here; other docstrings point to this block.

* **Points** are ``(N, 2)`` float64 arrays of ``(x, y)`` = (column, row). Pixel centres sit at
  integer coordinates, the origin is the centre of the top-left pixel, 0-based (OpenCV's
  convention). An image of width ``w`` covers ``[-0.5, w - 0.5]`` in x.
* **Direction.** ``H`` maps image **a** (source) to image **b** (destination):
  ``x_b ~ H @ [x_a, y_a, 1]``. Where a name carries frames, subscripts read *to-from*, the
  same way as the rotation ``R_ba`` that takes camera-a coordinates to camera-b coordinates:
  ``H_ba`` maps a to b. In JSON and on the command line the key is simply ``H``, always
  mapping the first image (a, source) to the second (b, destination).
* **Scale.** ``H`` is scaled so that ``H[2, 2] == 1`` unless ``|H[2, 2]|`` is tiny relative to
  ``||H||`` (below ``H33_TINY``), in which case it has unit Frobenius norm and the sign that makes
  its largest-magnitude entry positive (:func:`normalize_homography`). Nothing divides by
  ``H[2, 2]`` blindly.
* **Thresholds and errors** are in pixels of image b (one-way transfer error), not squared,
  unless a name says otherwise.
* **Plane model.** A point ``p`` on the plane satisfies ``n_a^T p + d_a = 0`` in camera a's frame;
  ``p_b = R_ba p_a + t_ba``; then ``H_ba = K_b R_ba (I + t_ab n_a^T / d_a) K_a^-1`` with
  ``t_ab = -R_ba^T t_ba`` (Hartley & Zisserman, 2nd ed., Sec. 13.1, written for this sign of d).
* **Randomness.** Every function that samples takes ``rng`` (``int | numpy.random.Generator |
  None``), passed through :func:`numpy.random.default_rng`.

References
----------
R. Hartley and A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., 2004.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import EstimationError, InvalidInputError

__all__ = [
    "H33_TINY",
    "MAX_COORDINATE",
    "check_points",
    "check_point_pairs",
    "check_homography",
    "to_homogeneous",
    "from_homogeneous",
    "normalize_homography",
    "orient_homography",
    "apply_homography",
    "jacobian_determinant",
    "local_scale",
    "hartley_normalization",
    "translation",
    "homography_from_plane",
    "transfer_error",
    "symmetric_transfer_error",
    "image_corners",
    "corner_error",
    "rotation_matrix",
    "pixel_scale",
    "footprint_overlap",
    "invert_similarity",
]

#: Below this ratio ``|H[2, 2]| / ||H||_F`` the homography is scaled to unit norm instead.
H33_TINY = 1e-8


# ----------------------------------------------------------------------------- validation
#: Largest |coordinate| accepted (px): 100 times the side of the largest image homog reads; a
#: point beyond is an error in the input (a unit, a column), and one far point alone would wreck
#: the normalisation (at 1e12 a fit is 4.5 px off, at 1e15 "collinear").
MAX_COORDINATE = 1e7


def check_points(points, name: str = "points", *, min_count: int = 0) -> np.ndarray:
    """Return ``points`` as a C-contiguous ``(N, 2)`` float64 array, or raise.

    Raises
    ------
    InvalidInputError
        If the array is not ``(N, 2)``, not numeric, has fewer than ``min_count`` rows, or
        holds NaN, inf or a coordinate beyond :data:`MAX_COORDINATE` (the offending rows are named).
    """
    if not (type(points) is np.ndarray and points.dtype == np.float64 and points.ndim == 2
            and points.shape[1] == 2 and points.flags.c_contiguous):  # else already what it must be
        try:
            arr = np.asarray(points)
        except Exception as exc:  # ragged lists and the like
            raise InvalidInputError(f"{name}: expected an (N, 2) array of numbers, got {type(points).__name__}") from exc
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise InvalidInputError(f"{name}: expected a numeric (N, 2) array, got dtype {arr.dtype}")
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InvalidInputError(f"{name}: expected shape (N, 2), got {arr.shape}")
        if np.iscomplexobj(arr):
            raise InvalidInputError(f"{name}: expected real coordinates, got complex dtype {arr.dtype}")
        points = np.ascontiguousarray(arr, dtype=np.float64)
    arr = points
    if arr.shape[0] < min_count:
        raise InvalidInputError(f"{name}: expected at least {min_count} points, got {arr.shape[0]}")
    # One pass in the common case: NaN fails the comparison too.
    if arr.size and not float(np.abs(arr).max()) <= MAX_COORDINATE:
        if not np.isfinite(arr).all():
            rows = np.flatnonzero(~np.isfinite(arr).all(axis=1))
            shown = ", ".join(str(r) for r in rows[:10]) + (", ..." if rows.size > 10 else "")
            raise InvalidInputError(f"{name}: {rows.size} row(s) hold NaN or inf (rows {shown})")
        rows = np.flatnonzero((np.abs(arr) > MAX_COORDINATE).any(axis=1))
        shown = ", ".join(str(r) for r in rows[:10]) + (", ..." if rows.size > 10 else "")
        raise InvalidInputError(f"{name}: {rows.size} row(s) hold a coordinate beyond +-{MAX_COORDINATE:g} px "
                                f"(rows {shown}, e.g. {arr[rows[0]].tolist()}): not a position in an image")
    return arr


def check_point_pairs(src, dst, *, min_count: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Validate two corresponding point arrays of the same length (see :func:`check_points`)."""
    src = check_points(src, "src", min_count=min_count)
    dst = check_points(dst, "dst", min_count=min_count)
    if src.shape[0] != dst.shape[0]:
        raise InvalidInputError(f"src and dst must have the same number of points, got {src.shape[0]} and {dst.shape[0]}")
    return src, dst


def check_homography(H, name: str = "H") -> np.ndarray:
    """Return ``H`` as a ``(3, 3)`` float64 array, or raise.

    Raises
    ------
    InvalidInputError
        If ``H`` is not 3x3, not finite, or singular: its smallest singular value below 1e-13 of
        its largest (a rank-deficient matrix in float64 has about 1e-16). Scale-invariant by
        design: the determinant against ``||H||^3`` refused a pure translation by 14 000 px (a
        photo placed on a 20 000 px orthophoto), whose translation dominates the norm.
    """
    try:
        arr = np.asarray(H, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name}: expected a 3x3 matrix of numbers") from exc
    if arr.shape != (3, 3):
        raise InvalidInputError(f"{name}: expected shape (3, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InvalidInputError(f"{name}: holds NaN or inf")
    # On the matrix scaled to a largest entry of 1: entries near 1e308 are a homography too (it
    # is projective), whose singular values would overflow.
    big = np.abs(arr).max()
    sv = np.linalg.svd(arr / big if big > 0 else arr, compute_uv=False)
    if sv[0] == 0 or sv[-1] <= 1e-13 * sv[0]:
        raise InvalidInputError(f"{name}: is singular (a homography must be invertible)")
    return arr


# ----------------------------------------------------------------------------- homogeneous helpers
def to_homogeneous(points: np.ndarray) -> np.ndarray:
    """``(N, 2) -> (N, 3)``: append a column of ones."""
    points = np.asarray(points, dtype=np.float64)
    return np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)


def from_homogeneous(points_h: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 2)``: divide by the last coordinate.

    Points with ``w == 0`` (at infinity) come out as ``inf`` or ``nan``, never as a warning.
    """
    points_h = np.asarray(points_h, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return points_h[..., :2] / points_h[..., 2:3]


def orient_homography(H: np.ndarray, width: float, height: float) -> np.ndarray:
    """``H`` or ``-H`` (the same mapping), whichever puts most of an image of ``width x height`` in
    front of the camera (``w = h3 . [x, y, 1] > 0`` at more of its corners and centre): a warp
    masks what lies behind the horizon, so ``-H`` would otherwise warp nothing."""
    H = np.asarray(H, dtype=np.float64)
    pts = np.array([[0, 0, 1], [width - 1, 0, 1], [width - 1, height - 1, 1], [0, height - 1, 1],
                    [(width - 1) / 2, (height - 1) / 2, 1]], dtype=np.float64)
    w = pts @ H[2]
    return -H if np.sum(w < 0) > np.sum(w > 0) else H


def normalize_homography(H: np.ndarray) -> np.ndarray:
    """Fix the scale of ``H`` (or a ``(B, 3, 3)`` stack) by the rule in the module docstring.

    ``H[2, 2] == 1`` unless ``|H[2, 2]| < H33_TINY * ||H||_F``; then ``||H||_F == 1`` with its
    largest-magnitude entry positive.
    """
    H = np.array(H, dtype=np.float64)
    if H.shape == (3, 3):  # the common case, without the stack's bookkeeping (2 us against 20)
        h33 = H[2, 2]
        norm = math.sqrt(float(np.dot(H.ravel(), H.ravel())))
        if abs(h33) >= H33_TINY * norm:
            return H / h33
        flat = H.ravel()
        biggest = flat[np.argmax(np.abs(flat))]
        return H / (math.copysign(norm, biggest) if norm > 0 else np.nan)
    single = H.ndim == 2
    Hs = H.reshape(-1, 3, 3)
    norm = np.linalg.norm(Hs.reshape(-1, 9), axis=1)
    h33 = Hs[:, 2, 2]
    tiny = np.abs(h33) < H33_TINY * norm
    flat = Hs.reshape(-1, 9)
    biggest = flat[np.arange(flat.shape[0]), np.argmax(np.abs(flat), axis=1)]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(tiny, np.sign(biggest) * norm, h33)
        out = Hs / scale[:, None, None]
    return out[0] if single else out


def apply_homography(H, points) -> np.ndarray:
    """Map ``(N, 2)`` points by ``H`` (3x3): ``x' ~ H [x, y, 1]``.

    Points sent to infinity (``w == 0``) come out as ``inf``/``nan``; callers that care test
    ``w`` themselves (:func:`jacobian_determinant` gives it).
    """
    H = np.asarray(H, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return from_homogeneous(points @ H[:, :2].T + H[:, 2])


def jacobian_determinant(H, points) -> tuple[np.ndarray, np.ndarray]:
    """The signed area scale of ``H`` at each point of a and its ``w`` there, ``(N,)`` each.

    ``det J = det(H) / w^3`` for ``w = h3 . (x, y, 1)``: negative where ``H`` mirrors, ``w <= 0``
    where it sends the point through the horizon (``det J`` infinite at ``w = 0``).
    """
    H = np.asarray(H, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    w = p @ H[2, :2] + H[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.det(H) / w**3, w


def local_scale(H, points) -> np.ndarray:
    """How much ``H`` magnifies lengths at each point of a, ``(N,)``: ``sqrt(|det J|)``
    (:func:`jacobian_determinant`), whatever the scale of ``H``; ``inf`` at the horizon. A
    displacement of 1 px at the point becomes about this many px in b (exactly, for a
    similarity)."""
    return np.sqrt(np.abs(jacobian_determinant(H, points)[0]))


def hartley_normalization(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Similarity ``T`` taking the centroid to the origin and the mean distance to sqrt(2).

    Parameters
    ----------
    points : (N, 2) array

    Returns
    -------
    T : (3, 3) array
        ``x_n ~ T x``.
    points_n : (N, 2) array
        The normalised points.

    Raises
    ------
    EstimationError
        If all points coincide (no scale can be set).

    References
    ----------
    R. Hartley, "In defense of the eight-point algorithm", PAMI 19(6), 1997; H&Z Alg. 4.2.
    """
    centroid = points.mean(axis=0)
    centred = points - centroid
    mean_dist = np.sqrt((centred**2).sum(axis=1)).mean()
    if not np.isfinite(mean_dist) or mean_dist <= 1e-12 * max(1.0, np.abs(centroid).max()):
        raise EstimationError("all points coincide", n_points=points.shape[0], n_distinct=1)
    s = np.sqrt(2.0) / mean_dist
    T = np.array([[s, 0.0, -s * centroid[0]], [0.0, s, -s * centroid[1]], [0.0, 0.0, 1.0]])
    return T, centred * s


def invert_similarity(T: np.ndarray) -> np.ndarray:
    """The inverse of a similarity ``[[s, 0, tx], [0, s, ty], [0, 0, 1]]`` (a Hartley
    normalisation, :func:`hartley_normalization`), in closed form: 1 us against numpy's 10."""
    s = T[0, 0]
    return np.array([[1.0 / s, 0.0, -T[0, 2] / s], [0.0, 1.0 / s, -T[1, 2] / s], [0.0, 0.0, 1.0]])


def pixel_scale(sx: float, sy: float | None = None) -> np.ndarray:
    """The homography of resizing an image by ``(sx, sy)`` under the pixel-centre convention.

    Pixel edges scale, so a centre at ``x`` goes to ``sx (x + 0.5) - 0.5``: the matrix
    ``[[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]]`` (what ``cv2.resize`` does).
    """
    sy = sx if sy is None else sy
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def translation(tx: float, ty: float) -> np.ndarray:
    """The homography ``x -> x + (tx, ty)``."""
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- plane model
def rotation_matrix(rvec) -> np.ndarray:
    """Rotation matrix from an axis-angle vector (radians), by Rodrigues' formula."""
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = np.linalg.norm(rvec)
    if theta < 1e-15:
        return np.eye(3)
    k = rvec / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def _check_matrix(M, shape, name):
    arr = np.asarray(M, dtype=np.float64)
    if arr.shape != shape:
        raise InvalidInputError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InvalidInputError(f"{name}: holds NaN or inf")
    return arr


def homography_from_plane(K_a, K_b, R_ba, t_ba, n_a, d_a) -> np.ndarray:
    """Homography induced by a plane between two pinhole cameras.

    Parameters
    ----------
    K_a, K_b : (3, 3) array
        Intrinsics of cameras a and b (pixels, OpenCV convention: principal point in pixel-centre
        coordinates).
    R_ba : (3, 3) array
        Rotation taking camera-a coordinates to camera-b coordinates.
    t_ba : (3,) array
        Translation of the same transform: ``p_b = R_ba p_a + t_ba``.
    n_a : (3,) array
        Unit plane normal in camera a's frame.
    d_a : float
        Plane offset: points ``p`` of the plane satisfy ``n_a^T p + d_a = 0``; non-zero (a plane
        through a's centre is seen edge-on).

    Returns
    -------
    H : (3, 3) array
        ``H_ba = K_b R_ba (I + t_ab n_a^T / d_a) K_a^-1`` with ``t_ab = -R_ba^T t_ba``, mapping
        pixels of a to pixels of b, scaled by :func:`normalize_homography`.

    Raises
    ------
    InvalidInputError
        On wrong shapes, non-finite values, a non-unit normal, ``d_a == 0``, singular ``K`` or a
        ``R_ba`` that is not a rotation.

    References
    ----------
    Hartley & Zisserman, 2nd ed., Result 13.1 (there the plane is ``n^T X + d = 0`` too).
    """
    K_a = _check_matrix(K_a, (3, 3), "K_a")
    K_b = _check_matrix(K_b, (3, 3), "K_b")
    R_ba = _check_matrix(R_ba, (3, 3), "R_ba")
    t_ba = _check_matrix(np.ravel(t_ba), (3,), "t_ba")
    n_a = _check_matrix(np.ravel(n_a), (3,), "n_a")
    d_a = float(d_a)
    if not np.isfinite(d_a) or d_a == 0:
        raise InvalidInputError(f"d_a: expected a finite non-zero plane offset, got {d_a}")
    if abs(np.linalg.norm(n_a) - 1) > 1e-6:
        raise InvalidInputError(f"n_a: expected a unit normal, got norm {np.linalg.norm(n_a):.6g}")
    if np.abs(R_ba.T @ R_ba - np.eye(3)).max() > 1e-6 or np.linalg.det(R_ba) < 0:
        raise InvalidInputError("R_ba: expected a rotation matrix (orthonormal, det +1)")
    for name, K in (("K_a", K_a), ("K_b", K_b)):
        if abs(np.linalg.det(K)) < 1e-12:
            raise InvalidInputError(f"{name}: is singular")
    t_ab = -R_ba.T @ t_ba
    H = K_b @ R_ba @ (np.eye(3) + np.outer(t_ab, n_a) / d_a) @ np.linalg.inv(K_a)
    return normalize_homography(H)


# ----------------------------------------------------------------------------- error measures
def transfer_error(H, src, dst) -> np.ndarray:
    """One-way transfer error ``||dst - pi(H src)||`` in pixels of b, shape ``(N,)``.

    A point that ``H`` sends to infinity has error ``inf``.
    """
    err = np.linalg.norm(apply_homography(H, src) - np.asarray(dst, dtype=np.float64), axis=1)
    return np.where(np.isnan(err), np.inf, err)


def symmetric_transfer_error(H, src, dst) -> np.ndarray:
    """Root-mean-square of the forward and backward transfer errors, in pixels, shape ``(N,)``.

    ``sqrt((d(dst, H src)^2 + d(src, H^-1 dst)^2) / 2)``: comparable with a one-way threshold
    (Hartley & Zisserman eq. 4.7 without the factor 2).
    """
    H = check_homography(H)
    fwd = transfer_error(H, src, dst)
    bwd = transfer_error(np.linalg.inv(H), dst, src)
    return np.sqrt((fwd**2 + bwd**2) / 2)


def outer_corners(width: float, height: float) -> np.ndarray:
    """The image's outer corners (the pixel edges), ``(4, 2)``: (-0.5, -0.5), (w-0.5, -0.5),
    (w-0.5, h-0.5), (-0.5, h-0.5): what a footprint or a GIS pixel-corner convention uses."""
    return np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])


def image_corners(width: float, height: float) -> np.ndarray:
    """The centres of the four corner pixels, ``(4, 2)``: (0, 0), (w-1, 0), (w-1, h-1), (0, h-1)."""
    return np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])


def corner_error(H_est, H_true, width: float, height: float) -> float:
    """Mean distance, in pixels of b, between the 4 corners of image a mapped by both homographies.

    The HPatches homography metric (Balntas et al., CVPR 2017; DeTone et al., 2018). Returns
    ``inf`` when ``H_est`` sends a corner to infinity.

    Raises
    ------
    InvalidInputError
        If either matrix is not a finite 3x3 (``H_true`` must also be invertible), or the size
        is not positive.
    """
    H_est = _check_matrix(H_est, (3, 3), "H_est")  # a singular estimate is a failure, not an error
    H_true = check_homography(H_true, "H_true")
    if not (width > 0 and height > 0):
        raise InvalidInputError(f"width and height must be positive, got {width} x {height}")
    c = image_corners(width, height)
    d = np.linalg.norm(apply_homography(H_est, c) - apply_homography(H_true, c), axis=1)
    d = np.where(np.isnan(d), np.inf, d)
    return float(d.mean())


# ----------------------------------------------------------------------------- footprints
def _polygon_area(p: np.ndarray) -> float:
    """Signed area of a polygon ``(K, 2)`` (positive when its vertices turn counter-clockwise in a
    y-up frame), by the shoelace formula."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """The part of the polygon ``subject`` inside the convex polygon ``clip`` (both with positive
    signed area), by Sutherland and Hodgman's re-entrant clipping (CACM 17(1), 1974)."""
    out = subject
    for k in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[k], clip[(k + 1) % len(clip)]
        e = b - a
        side = e[0] * (out[:, 1] - a[1]) - e[1] * (out[:, 0] - a[0])  # >= 0: inside (left of a->b)
        nxt = np.roll(out, -1, axis=0)
        side_n = np.roll(side, -1)
        pts = []
        for p, q, sp, sq in zip(out, nxt, side, side_n):
            if sp >= 0:
                pts.append(p)
            if (sp >= 0) != (sq >= 0):
                pts.append(p + (q - p) * (sp / (sp - sq)))
        out = np.array(pts).reshape(-1, 2)
    return out


def footprint_overlap(transforms: list, sizes: list) -> np.ndarray:
    """``(n, n)`` overlap of the images' footprints placed by ``transforms`` (each ``(3, 3)`` maps
    an image of ``sizes[k] = (width, height)`` into one common frame; None for an image not
    placed): the area of the intersection over the smaller footprint's area. 0 where an image is
    not placed, or where its footprint is not a convex quadrilateral in front of the camera (a
    horizon through it)."""
    n = len(transforms)
    quads, areas = [None] * n, np.zeros(n)
    for k, (T, (w, h)) in enumerate(zip(transforms, sizes)):
        if T is None:
            continue
        hom = np.c_[outer_corners(w, h), np.ones(4)] @ np.asarray(T, np.float64).T
        if np.any(hom[:, 2] <= 0):
            continue
        q = hom[:, :2] / hom[:, 2:]
        e = np.roll(q, -1, axis=0) - q
        turn = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        if not (np.all(turn > 0) or np.all(turn < 0)):
            continue  # not convex (or degenerate)
        area = _polygon_area(q)
        quads[k], areas[k] = (q if area > 0 else q[::-1]), abs(area)
    box = np.array([[q[:, 0].min(), q[:, 1].min(), q[:, 0].max(), q[:, 1].max()] if q is not None
                    else [np.inf, np.inf, -np.inf, -np.inf] for q in quads]) if n else np.zeros((0, 4))
    out = np.zeros((n, n))
    for i in range(n):  # pairs whose bounding boxes meet only: a few per image in a grid
        if quads[i] is None:
            continue
        meet = np.flatnonzero((box[:, 0] < box[i, 2]) & (box[:, 2] > box[i, 0]) & (box[:, 1] < box[i, 3])
                              & (box[:, 3] > box[i, 1]))
        for j in meet[meet > i]:
            if quads[j] is None:
                continue
            inter = _clip_convex(quads[i], quads[j])
            area = abs(_polygon_area(inter)) if len(inter) >= 3 else 0.0
            out[i, j] = out[j, i] = area / max(1e-9, min(areas[i], areas[j]))
    return out
