"""Rendering a textured plane: the bundled and procedural textures, cameras, the supersampled
view of the plane through a homography, and the nuisances applied to a rendered view.

Rendering is supersampled (at least 2x2, more where the plane is minified) with bilinear
interpolation and then box-filtered back to the output grid; the supersampled grid's centres are
placed so that the box average of each block lands exactly on the output pixel centre, so an
independent estimate on the rendered images agrees with the truth to a small fraction of a pixel.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InvalidInputError
from ..geometry import apply_homography, normalize_homography, pixel_scale, rotation_matrix


#: Textures bundled with scikit-image that load without a download.
TEXTURES = ("astronaut", "coffee", "rocket", "chelsea", "immunohistochemistry", "hubble_deep_field",
            "brick", "camera", "grass", "gravel", "moon", "page", "text", "coins")


def load_texture(name: str, size: int = 512) -> np.ndarray:
    """A bundled scikit-image picture as ``(size, size, 3)`` uint8 RGB.

    Raises
    ------
    InvalidInputError
        For a name not in :data:`TEXTURES`.
    """
    if name not in TEXTURES:
        raise InvalidInputError(f"unknown texture {name!r}; expected one of {', '.join(TEXTURES)}")
    import cv2
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = np.ascontiguousarray(img[..., :3]).astype(np.uint8)
    interp = cv2.INTER_AREA if min(img.shape[:2]) > size else cv2.INTER_CUBIC
    return cv2.resize(img, (size, size), interpolation=interp)


def plane_texture(name: str, rng: np.random.Generator, tiles: int = 3, tile: int = 512) -> np.ndarray:
    """The plane's texture: ``name`` in the centre of a ``tiles x tiles`` mosaic of other pictures.

    Different pictures around the centre (rather than mirrored copies of one) keep the plane free
    of symmetric repeats, which would give matches consistent with a mirrored homography.
    """
    others = [t for t in TEXTURES if t != name]
    order = [others[i] for i in rng.permutation(len(others))]
    rows = []
    k = 0
    for r in range(tiles):
        row = []
        for c in range(tiles):
            if r == tiles // 2 and c == tiles // 2:
                row.append(load_texture(name, tile))
            else:
                row.append(load_texture(order[k % len(order)], tile))
                k += 1
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)


# ----------------------------------------------------------------------------- cameras
def _intrinsics(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R_cw, t_cw)`` of a camera at ``centre`` looking at ``target``.

    At zero tilt the camera's x axis is the world x axis and its y axis the world y axis (down
    the texture), so a frontal view shows the texture upright; ``roll`` (radians) turns the
    camera about its optical axis.
    """
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    R = rotation_matrix([0.0, 0.0, roll]) @ R
    return R, -R @ centre


def _plane_to_image(K: np.ndarray, R: np.ndarray, t: np.ndarray, origin, u, v) -> np.ndarray:
    """Homography from plane coordinates ``(X, Y)`` (point ``origin + X u + Y v``) to the image."""
    M = np.stack([R @ u, R @ v, R @ origin + t], axis=1)
    return normalize_homography(K @ M)


# ----------------------------------------------------------------------------- rendering
def render_view(texture: np.ndarray, H_tv: np.ndarray, width: int, height: int, *,
                border: str = "reflect", max_supersample: int = 4, crop: bool = False) -> np.ndarray:
    """Render the plane texture into a view by the homography ``H_tv`` (texture -> view pixels).

    Supersamples by ``s`` (at least 2, enough that the plane is not minified on the fine grid, at
    most ``max_supersample``, with a Gaussian prefilter of the texture beyond that), samples
    bilinearly and averages each ``s x s`` block. The fine grid's pixel centres sit at
    ``(x + 0.5) / s - 0.5`` in view coordinates, so a block's mean centre is the view pixel centre.

    Parameters
    ----------
    texture : (Ht, Wt, C) or (Ht, Wt) uint8 or float32 array
    H_tv : (3, 3) array
    width, height : int
        Output size.
    border : {"reflect", "zero"}
        What lies beyond the texture: its mirror image (an endless plane) or zeros (for masks).
    crop : bool
        Work on the part of the texture the view sees (plus a margin wider than any filter), when
        that part lies inside it: the same picture from a large texture (a grid's plane) without
        converting all of it per view.

    Returns
    -------
    view : (height, width[, C]) float32 array
    """
    import cv2

    H_vt = np.linalg.inv(H_tv)
    # Minification = largest singular value of the view->texture Jacobian over a grid of the view.
    gx, gy = np.meshgrid(np.linspace(0, width - 1, 9), np.linspace(0, height - 1, 9))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    eps = 0.5
    p0 = apply_homography(H_vt, pts)
    jx = (apply_homography(H_vt, pts + [eps, 0]) - p0) / eps
    jy = (apply_homography(H_vt, pts + [0, eps]) - p0) / eps
    J = np.stack([jx, jy], axis=2)
    sv = np.linalg.svd(np.nan_to_num(J, nan=0.0, posinf=1e6, neginf=-1e6), compute_uv=False)[:, 0]
    minif = float(min(sv.max(), 1e6))
    s = int(min(max_supersample, max(2, math.ceil(minif))))
    if crop:
        corners = apply_homography(H_vt, np.array([[-1.0, -1], [width, -1], [width, height], [-1, height]]))
        margin = 24  # > the prefilter's radius (sigma <= 4) plus the bilinear footprint
        x0, y0 = np.floor(corners.min(axis=0)) - margin
        x1, y1 = np.ceil(corners.max(axis=0)) + margin
        if np.all(np.isfinite(corners)) and x0 >= 0 and y0 >= 0 and x1 < texture.shape[1] and y1 < texture.shape[0]:
            texture = texture[int(y0):int(y1) + 1, int(x0):int(x1) + 1]
            H_tv = H_tv @ np.array([[1.0, 0, x0], [0, 1, y0], [0, 0, 1]])
    src = texture.astype(np.float32)
    residual = minif / s
    if residual > 1.0:
        # Capped: only a plane seen nearly edge-on gets here, and a huge kernel costs minutes.
        sigma = min(4.0, 0.5 * math.sqrt(residual**2 - 1.0))
        src = cv2.GaussianBlur(src, (0, 0), sigma, borderType=cv2.BORDER_REFLECT101)
    S = pixel_scale(s)
    mode = cv2.BORDER_REFLECT101 if border == "reflect" else cv2.BORDER_CONSTANT
    fine = cv2.warpPerspective(src, S @ H_tv, (width * s, height * s), flags=cv2.INTER_LINEAR,
                               borderMode=mode, borderValue=0)
    return cv2.resize(fine, (width, height), interpolation=cv2.INTER_AREA)


def _degrade(img: np.ndarray, rng: np.random.Generator, nz, *, photometric: bool) -> np.ndarray:
    """Apply blur, gain/gamma, noise and JPEG (``nz``, a :class:`~homog_cli.synthetic.scenes.Nuisances`)
    to a float32 view; returns uint8."""
    import cv2

    out = img
    if photometric and nz.blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), nz.blur_sigma, borderType=cv2.BORDER_REFLECT101)
    if photometric and (nz.gain != 1.0 or nz.gamma != 1.0):
        out = 255.0 * nz.gain * np.power(np.clip(out, 0, 255) / 255.0, nz.gamma)
    if nz.noise_sigma > 0:
        out = out + rng.normal(0.0, nz.noise_sigma, out.shape).astype(np.float32)
    out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if photometric and nz.jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(nz.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).reshape(out.shape)
    return out


def _paste_occluders(views: list[np.ndarray], patch_tex: np.ndarray, count: int, rng: np.random.Generator) -> None:
    """Paste ``count`` textured ellipses into each view at unrelated places (in place)."""
    import cv2

    for _ in range(count):
        size = int(rng.integers(60, 140))
        y0 = int(rng.integers(0, patch_tex.shape[0] - size))
        x0 = int(rng.integers(0, patch_tex.shape[1] - size))
        patch = patch_tex[y0:y0 + size, x0:x0 + size].astype(np.float32)
        mask = np.zeros((size, size), np.float32)
        cv2.ellipse(mask, (size // 2, size // 2), (size // 2 - 1, int(size * rng.uniform(0.3, 0.5))),
                    float(rng.uniform(0, 180)), 0, 360, 1.0, -1, lineType=cv2.LINE_AA)
        for view in views:
            h, w = view.shape[:2]
            ang = float(rng.uniform(-180, 180))
            M = cv2.getRotationMatrix2D((size / 2, size / 2), ang, float(rng.uniform(0.8, 1.25)))
            M[:, 2] += [rng.uniform(0, w - size), rng.uniform(0, h - size)]
            wp = cv2.warpAffine(patch, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            wm = cv2.warpAffine(mask, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            view[:] = view * (1 - wm[..., None]) + wp * wm[..., None]


def _draw(rng: np.random.Generator, lo_hi, integer=False):
    lo, hi = lo_hi
    if integer:
        return int(rng.integers(lo, hi + 1))
    return float(lo if lo == hi else rng.uniform(lo, hi))


def procedural_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A ``(height, width, 3)`` uint8 texture that repeats nowhere: coloured noise at three scales
    under thousands of random shapes (discs, boxes, strokes), like a map or a crowded whiteboard.

    Grids need it: their plane is larger than a few tiles of the bundled pictures, and a picture
    seen twice in different places gives matches that verify between views that do not overlap.
    """
    import cv2

    img = np.zeros((height, width, 3), np.float32)
    for cell, amp in ((160, 70.0), (40, 45.0), (10, 25.0)):
        small = rng.uniform(-1, 1, (height // cell + 2, width // cell + 2, 3)).astype(np.float32)
        img += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img + 128.0, 0, 255).astype(np.uint8)
    count = width * height // 900
    kinds = rng.integers(0, 3, count)
    cx, cy = rng.uniform(0, width, count), rng.uniform(0, height, count)
    size = np.exp(rng.uniform(np.log(3), np.log(28), count))
    colour = rng.integers(0, 256, (count, 3))
    angle = rng.uniform(0, 180, count)
    aspect = rng.uniform(0.25, 1.0, count)
    for k in range(count):  # texture generation, once per grid: not a hot path
        c = tuple(int(v) for v in colour[k])
        centre = (int(cx[k] * 16), int(cy[k] * 16))  # 4 fractional bits: sub-pixel positions
        s = int(size[k] * 16)
        if kinds[k] == 0:
            cv2.ellipse(img, centre, (s, max(16, int(s * aspect[k]))), float(angle[k]), 0, 360, c, -1,
                        cv2.LINE_AA, 4)
        elif kinds[k] == 1:
            box = cv2.boxPoints(((cx[k], cy[k]), (size[k] * 2, size[k] * 2 * aspect[k]), angle[k]))
            cv2.fillPoly(img, [np.int32(np.round(box * 16))], c, cv2.LINE_AA, 4)
        else:
            a = np.radians(angle[k])
            d = np.array([np.cos(a), np.sin(a)]) * size[k] * 2
            p0 = (int((cx[k] - d[0]) * 16), int((cy[k] - d[1]) * 16))
            p1 = (int((cx[k] + d[0]) * 16), int((cy[k] + d[1]) * 16))
            cv2.line(img, p0, p1, c, max(1, int(size[k] * aspect[k] / 3)), cv2.LINE_AA, 4)
    return cv2.GaussianBlur(img, (0, 0), 0.6)
