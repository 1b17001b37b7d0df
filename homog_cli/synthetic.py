"""Synthetic ground truth: a textured plane seen by two pinhole cameras, with a known homography.

The plane is the world plane ``Z = 0``, textured so that world point ``(X, Y, 0)`` carries the
texture pixel ``(X, Y)`` (pixel-centre convention of :mod:`homog_cli.geometry`; the texture repeats
by mirroring beyond its edges, so the plane has no end). Camera a looks at the plane nearly
frontally; camera b orbits the same plane point with a tilt, roll and distance drawn from the
preset. The truth ``H`` comes from :func:`~homog_cli.geometry.homography_from_plane` with the
plane expressed in camera a's frame, and every view is rendered straight from the plane.

Rendering is supersampled (at least 2x2, more where the plane is minified) with bilinear
interpolation and then box-filtered back to the output grid; the supersampled grid's centres are
placed so that the box average of each block lands exactly on the output pixel centre, so an
independent estimate on the rendered images agrees with the truth to a small fraction of a pixel.

Nuisances (each a parameter of :class:`Nuisances`): photometric gain and gamma, Gaussian sensor
noise, Gaussian blur, JPEG compression, occluders that do not follow the plane (the same patch
pasted at unrelated places in a and b, so they match each other and mislead the estimator), and a
second plane (a standing panel rendered with its own geometry).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from . import SCHEMA_VERSION, __version__
from .errors import InvalidInputError
from .geometry import (
    apply_homography,
    homography_from_plane,
    normalize_homography,
    pixel_scale,
    rotation_matrix,
)

__all__ = [
    "Nuisances",
    "ScenePreset",
    "PRESETS",
    "TEXTURES",
    "SyntheticScene",
    "SyntheticViews",
    "render_strip",
    "render_grid",
    "procedural_texture",
    "iter_views",
    "render_scene",
    "render_view",
    "load_texture",
    "plane_texture",
    "scene_seed",
]


@dataclass(frozen=True)
class Nuisances:
    """Image degradations of one pair. Applied to view b unless said otherwise.

    Attributes
    ----------
    gain, gamma : float
        Photometric change ``I_b = 255 * gain * (I / 255) ** gamma``.
    noise_sigma : float
        Standard deviation of additive Gaussian noise, grey levels (0-255), both views.
    blur_sigma : float
        Gaussian blur of view b, px.
    jpeg_quality : int
        JPEG quality 1-100 applied to view b; 0 means none.
    occluders : int
        Number of occluding patches pasted in each view at unrelated places.
    second_plane : bool
        Add a standing panel (a second plane) seen by both views.
    """

    gain: float = 1.0
    gamma: float = 1.0
    noise_sigma: float = 0.0
    blur_sigma: float = 0.0
    jpeg_quality: int = 0
    occluders: int = 0
    second_plane: bool = False


@dataclass(frozen=True)
class ScenePreset:
    """Ranges from which one scene's geometry and nuisances are drawn.

    Angles in degrees; ``scale`` is the ratio of camera b's distance to camera a's (log-uniform),
    so ``(0.5, 2.0)`` means up to a 2x zoom either way.
    """

    name: str
    max_tilt: float
    max_roll: float
    scale: tuple[float, float]
    gain: tuple[float, float] = (1.0, 1.0)
    gamma: tuple[float, float] = (1.0, 1.0)
    noise_sigma: tuple[float, float] = (0.0, 0.0)
    blur_sigma: tuple[float, float] = (0.0, 0.0)
    jpeg_quality: tuple[int, int] = (0, 0)
    occluders: tuple[int, int] = (0, 0)
    second_plane: float = 0.0  # probability


PRESETS: dict[str, ScenePreset] = {
    p.name: p
    for p in (
        ScenePreset("easy", max_tilt=15, max_roll=10, scale=(0.9, 1.1)),
        ScenePreset("medium", max_tilt=30, max_roll=30, scale=(0.75, 1.35), gain=(0.8, 1.2),
                    gamma=(0.9, 1.1), noise_sigma=(0.0, 2.0), blur_sigma=(0.0, 0.6), occluders=(0, 1)),
        ScenePreset("hard", max_tilt=45, max_roll=90, scale=(0.6, 1.7), gain=(0.6, 1.4), gamma=(0.8, 1.25),
                    noise_sigma=(1.0, 4.0), blur_sigma=(0.0, 1.0), jpeg_quality=(60, 90), occluders=(1, 3),
                    second_plane=0.3),
        ScenePreset("extreme", max_tilt=60, max_roll=180, scale=(0.5, 2.0), gain=(0.5, 1.6), gamma=(0.7, 1.4),
                    noise_sigma=(2.0, 6.0), blur_sigma=(0.3, 1.5), jpeg_quality=(40, 75), occluders=(2, 4),
                    second_plane=0.5),
    )
}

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


def scene_seed(seed: int, index: int) -> np.random.Generator:
    """The generator of pair ``index`` of a suite made with ``seed``: independent of the count."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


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


def _degrade(img: np.ndarray, rng: np.random.Generator, nz: Nuisances, *, photometric: bool) -> np.ndarray:
    """Apply blur, gain/gamma, noise and JPEG to a float32 view; returns uint8."""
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


@dataclass(frozen=True)
class SyntheticScene:
    """A rendered pair with its ground truth.

    Attributes
    ----------
    image_a, image_b : (height, width, 3) uint8 arrays (BGR order, as OpenCV writes them),
        or (height, width) when rendered grey
    H : (3, 3) array
        Truth, mapping a to b (:mod:`homog_cli.geometry` conventions).
    K_a, K_b, R_ba, t_ba, n_a, d_a :
        The cameras and the plane ``n_a^T p + d_a = 0`` in camera a's frame.
    nuisances : Nuisances
    preset, texture : str
    seed : int
    index : int
        The pair's index in its suite (its generator is ``scene_seed(seed, index)``).
    second_plane : dict or None
        ``{"H": ..., "n_a": ..., "d_a": ...}`` of the standing panel when there is one.
    """

    image_a: np.ndarray
    image_b: np.ndarray
    H: np.ndarray
    K_a: np.ndarray
    K_b: np.ndarray
    R_ba: np.ndarray
    t_ba: np.ndarray
    n_a: np.ndarray
    d_a: float
    nuisances: Nuisances
    preset: str
    texture: str
    seed: int
    index: int = 0
    second_plane: dict | None = field(default=None)

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` of both views."""
        return self.image_a.shape[1], self.image_a.shape[0]

    def to_dict(self) -> dict:
        """The truth as written to ``truth.json`` (everything but the pixels)."""
        w, h = self.size
        d = {
            "H": self.H.tolist(),
            "convention": "x_b ~ H @ [x_a, y_a, 1]; 0-based pixel centres",
            "width": w,
            "height": h,
            "grey": self.image_a.ndim == 2,
            "K_a": self.K_a.tolist(),
            "K_b": self.K_b.tolist(),
            "R_ba": self.R_ba.tolist(),
            "t_ba": self.t_ba.tolist(),
            "n_a": self.n_a.tolist(),
            "d_a": float(self.d_a),
            "nuisances": asdict(self.nuisances),
            "preset": self.preset,
            "texture": self.texture,
            "seed": int(self.seed),
            "index": int(self.index),
            "schema_version": SCHEMA_VERSION, "version": __version__,
        }
        if self.second_plane is not None:
            d["second_plane"] = {k: (np.asarray(v).tolist() if not isinstance(v, float) else v)
                                 for k, v in self.second_plane.items()}
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"


def _draw(rng: np.random.Generator, lo_hi, integer=False):
    lo, hi = lo_hi
    if integer:
        return int(rng.integers(lo, hi + 1))
    return float(lo if lo == hi else rng.uniform(lo, hi))


def _overlap(H: np.ndarray, width: int, height: int) -> float:
    """Fraction of a grid of image-b pixels whose preimage under H (a -> b) lies inside a."""
    gx, gy = np.meshgrid(np.linspace(0, width - 1, 24), np.linspace(0, height - 1, 18))
    pb = np.stack([gx.ravel(), gy.ravel()], axis=1)
    pa = apply_homography(np.linalg.inv(H), pb)
    inside = (pa[:, 0] >= 0) & (pa[:, 0] <= width - 1) & (pa[:, 1] >= 0) & (pa[:, 1] <= height - 1)
    return float(inside.mean())


def _in_front(H_tv: np.ndarray, width: int, height: int) -> bool:
    """True when every view pixel sees the plane in front of the camera (no horizon in view)."""
    H_vt = np.linalg.inv(H_tv)
    gx, gy = np.meshgrid(np.linspace(-0.5, width - 0.5, 16), np.linspace(-0.5, height - 0.5, 12))
    p = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1) @ H_vt.T
    # Plane coordinates of a visible point have a consistent sign of w (the homography from the
    # plane is K [r1 r2 t] up to the sign that normalisation picked); mixed signs mean a horizon.
    return bool((np.sign(p[:, 2]) == np.sign(p[0, 2])).all() and np.abs(p[:, 2]).min() > 1e-9)


def render_scene(preset: str | ScenePreset = "easy", *, rng=0, width: int = 640, height: int = 480,
                 texture: str | None = None, nuisances: Nuisances | None = None, index: int = 0,
                 seed: int | None = None, grey: bool = False) -> SyntheticScene:
    """Draw and render one synthetic pair.

    Parameters
    ----------
    preset : str or ScenePreset
        A name from :data:`PRESETS` (``easy``, ``medium``, ``hard``, ``extreme``) or a preset.
    rng : int, Generator or None
        Source of every random choice. The same generator state gives the same pixels.
    width, height : int
        View size in pixels (both views), 32 to 8192.
    texture : str, optional
        A name from :data:`TEXTURES`; drawn at random by default.
    nuisances : Nuisances, optional
        Overrides the nuisances drawn from the preset.
    index, seed : int
        Recorded in the truth (see :func:`scene_seed`).
    grey : bool
        Return single-channel views (the committed CI suite is grey to stay small).

    Returns
    -------
    SyntheticScene

    Raises
    ------
    InvalidInputError
        For an unknown preset or texture, or a size out of range.
    """
    import cv2

    if isinstance(preset, str):
        if preset not in PRESETS:
            raise InvalidInputError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or not 32 <= v <= 8192:
            raise InvalidInputError(f"{name}: expected an integer from 32 to 8192, got {v!r}")
    gen = np.random.default_rng(rng)
    if seed is None:
        seed = rng if isinstance(rng, (int, np.integer)) else 0
    tex_name = texture if texture is not None else TEXTURES[int(gen.integers(len(TEXTURES)))]
    tex = plane_texture(tex_name, gen)

    f_a = width * gen.uniform(1.0, 1.4)
    f_b = width * gen.uniform(1.0, 1.4)
    K_a, K_b = _intrinsics(f_a, width, height), _intrinsics(f_b, width, height)
    target = np.array([tex.shape[1] / 2, tex.shape[0] / 2, 0.0])
    ex, ey, ez = np.eye(3)
    for _attempt in range(100):
        # Camera a: nearly frontal at the distance where one texture pixel is about one pixel.
        dist_a = f_a * gen.uniform(0.9, 1.1)
        tilt_a = math.radians(gen.uniform(0, preset.max_tilt / 4))
        az_a = gen.uniform(0, 2 * math.pi)
        C_a = target + dist_a * np.array([math.sin(tilt_a) * math.cos(az_a), math.sin(tilt_a) * math.sin(az_a),
                                          -math.cos(tilt_a)])
        R_aw, t_aw = _look_at(C_a, target, math.radians(gen.uniform(-5, 5)))
        # Camera b: orbit the (slightly shifted) target with the preset's tilt, roll and scale.
        shift = np.array([gen.uniform(-0.1, 0.1) * width, gen.uniform(-0.1, 0.1) * height, 0.0])
        tilt_b = math.radians(gen.uniform(0, preset.max_tilt))
        az_b = gen.uniform(0, 2 * math.pi)
        lo, hi = np.log(preset.scale)
        dist_b = dist_a * (f_b / f_a) * math.exp(gen.uniform(lo, hi))
        C_b = target + shift + dist_b * np.array([math.sin(tilt_b) * math.cos(az_b),
                                                  math.sin(tilt_b) * math.sin(az_b), -math.cos(tilt_b)])
        roll_b = math.radians(gen.uniform(-preset.max_roll, preset.max_roll))
        R_bw, t_bw = _look_at(C_b, target + shift, roll_b)
        H_ta = _plane_to_image(K_a, R_aw, t_aw, np.zeros(3), ex, ey)
        H_tb = _plane_to_image(K_b, R_bw, t_bw, np.zeros(3), ex, ey)
        R_ba = R_bw @ R_aw.T
        t_ba = t_bw - R_ba @ t_aw
        n_a = R_aw @ ez
        d_a = float(-n_a @ t_aw)
        H = homography_from_plane(K_a, K_b, R_ba, t_ba, n_a, d_a)
        if _in_front(H_ta, width, height) and _in_front(H_tb, width, height) and _overlap(H, width, height) >= 0.35:
            break
    else:  # pragma: no cover - the presets leave ample room
        raise InvalidInputError(f"preset {preset.name!r}: could not draw a pair of cameras that overlap")

    if nuisances is None:
        nuisances = Nuisances(
            gain=_draw(gen, preset.gain), gamma=_draw(gen, preset.gamma),
            noise_sigma=_draw(gen, preset.noise_sigma), blur_sigma=_draw(gen, preset.blur_sigma),
            jpeg_quality=_draw(gen, preset.jpeg_quality, integer=True),
            occluders=_draw(gen, preset.occluders, integer=True),
            second_plane=bool(gen.uniform() < preset.second_plane))

    view_a = render_view(tex, H_ta, width, height)
    view_b = render_view(tex, H_tb, width, height)

    second = None
    if nuisances.second_plane:
        # A standing panel whose foot lies on the main plane near the target, leaning towards
        # the cameras (negative world Z), with a texture of its own.
        tex2 = load_texture(TEXTURES[int(gen.integers(len(TEXTURES)))])
        for _attempt in range(20):
            yaw = gen.uniform(0, 2 * math.pi)
            u2 = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            lean = math.radians(gen.uniform(20, 50))
            v2 = math.cos(lean) * -ez + math.sin(lean) * np.cross(ez, u2)
            panel_w, panel_h = width * gen.uniform(0.25, 0.4), height * gen.uniform(0.25, 0.4)
            o2 = target + np.array([gen.uniform(-0.25, 0.25) * width, gen.uniform(-0.25, 0.25) * height, 0.0])
            o2 = o2 - panel_w / 2 * u2
            corners = [o2 + a * panel_w * u2 + b * panel_h * v2 for a in (0, 1) for b in (0, 1)]
            # With all four corners in front of both cameras no ray meets the panel behind one.
            if all((R @ c + t)[2] > 0 for R, t in ((R_aw, t_aw), (R_bw, t_bw)) for c in corners):
                break
        else:
            nuisances = replace(nuisances, second_plane=False)
    if nuisances.second_plane:
        H2a = _plane_to_image(K_a, R_aw, t_aw, o2, u2, v2)
        H2b = _plane_to_image(K_b, R_bw, t_bw, o2, u2, v2)
        n2_a = R_aw @ np.cross(u2, v2)
        d2_a = float(-n2_a @ (R_aw @ o2 + t_aw))
        mask_tex = np.zeros(tex2.shape[:2], np.float32)
        mask_tex[: int(panel_h), : int(panel_w)] = 255.0
        for view, H2v in ((view_a, H2a), (view_b, H2b)):
            m = render_view(mask_tex, H2v, width, height, border="zero") / 255.0
            p = render_view(tex2, H2v, width, height)
            view[:] = view * (1 - m[..., None]) + p * m[..., None]
        second = {"H": homography_from_plane(K_a, K_b, R_ba, t_ba, n2_a, d2_a), "n_a": n2_a, "d_a": d2_a}

    if nuisances.occluders:
        patch_tex = load_texture(TEXTURES[int(gen.integers(len(TEXTURES)))])
        _paste_occluders([view_a, view_b], patch_tex, nuisances.occluders, gen)

    clean = replace(nuisances, gain=1.0, gamma=1.0, blur_sigma=0.0, jpeg_quality=0)
    image_a = _degrade(view_a, gen, clean, photometric=False)
    image_b = _degrade(view_b, gen, nuisances, photometric=True)
    # OpenCV writes BGR; the textures are RGB.
    image_a, image_b = image_a[..., ::-1].copy(), image_b[..., ::-1].copy()
    if grey:
        image_a = cv2.cvtColor(image_a, cv2.COLOR_BGR2GRAY)
        image_b = cv2.cvtColor(image_b, cv2.COLOR_BGR2GRAY)
    return SyntheticScene(image_a=image_a, image_b=image_b, H=H, K_a=K_a, K_b=K_b, R_ba=R_ba, t_ba=t_ba,
                          n_a=n_a, d_a=d_a, nuisances=nuisances, preset=preset.name, texture=tex_name,
                          seed=int(seed), index=int(index), second_plane=second)


def parse_presets(spec: str) -> list[str]:
    """``"easy,hard"`` -> ``["easy", "hard"]``; ``"all"`` -> every preset, easiest first.

    Raises
    ------
    InvalidInputError
        For an empty list or an unknown name.
    """
    names = list(PRESETS) if spec.strip() == "all" else [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise InvalidInputError(f"preset: expected a name or a comma-separated list, got {spec!r}")
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        raise InvalidInputError(f"unknown preset {unknown[0]!r}; expected one of {', '.join(PRESETS)} or 'all'")
    return names


def iter_suite(count: int, presets: list[str], seed: int = 0, *, width: int = 640, height: int = 480,
               grey: bool = False):
    """Yield ``(pair_id, SyntheticScene)`` for a suite of ``count`` pairs cycling through ``presets``.

    Pair ``i`` uses preset ``presets[i % len(presets)]`` and the generator ``scene_seed(seed, i)``,
    so a pair does not depend on how many others are made. Ids are ``{preset}-{i:04d}``.

    Raises
    ------
    InvalidInputError
        For a count below 1 or an unknown preset.
    """
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise InvalidInputError(f"count: expected a positive integer, got {count!r}")
    for name in presets:
        if name not in PRESETS:
            raise InvalidInputError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    for i in range(int(count)):
        name = presets[i % len(presets)]
        scene = render_scene(name, rng=scene_seed(seed, i), width=width, height=height, index=i, seed=seed,
                             grey=grey)
        yield f"{name}-{i:04d}", scene


@dataclass(frozen=True)
class SyntheticViews:
    """Overlapping views of one textured plane (a strip or a grid) with the truth of each view.

    Attributes
    ----------
    images : list of (height, width[, 3]) uint8 arrays
        Row by row for a grid (view ``r * cols + c``).
    H_to_ref : list of (3, 3) arrays
        ``H_to_ref[k]`` maps view k to view ``reference`` (the reference maps to itself: identity).
    reference : int
        View 0 for a strip, the centre view for a grid.
    texture, preset : str
    seed : int
    layout : (rows, cols)
        ``(1, K)`` for a strip.
    H_plane : list of (3, 3) arrays
        Plane (texture pixel) -> view k, from which a ground-truth mosaic is rendered.
    """

    images: list
    H_to_ref: list
    reference: int
    texture: str
    preset: str
    seed: int
    layout: tuple = (1, 1)
    H_plane: list = field(default_factory=list, repr=False)
    _texture_pixels: np.ndarray | None = field(default=None, repr=False)

    @property
    def names(self) -> list[str]:
        """File names of the views, as ``views.json`` lists them: ``view{k}.png``, zero-padded to
        the same width (so that a shell's ``*.png`` lists them in order)."""
        digits = len(str(len(self.images) - 1))
        return [f"view{k:0{digits}d}.png" for k in range(len(self.images))]

    def render_mosaic(self, T_canvas: np.ndarray, width: int, height: int) -> np.ndarray:
        """The ideal mosaic straight from the plane: the reference frame mapped by ``T_canvas``
        into a ``width x height`` canvas (float32, same channels as the views)."""
        import cv2

        H_tc = T_canvas @ self.H_plane[self.reference]
        view = render_view(self._texture_pixels, H_tc, width, height)
        if self.images[0].ndim == 2:
            view = cv2.cvtColor(np.clip(view, 0, 255).astype(np.float32)[..., ::-1], cv2.COLOR_BGR2GRAY)
        else:
            view = view[..., ::-1]
        return view

    def neighbours(self) -> list[tuple[int, int]]:
        """Pairs ``(i, j)``, ``i < j``, of views adjacent in the layout (8-neighbourhood for a grid)."""
        rows, cols = self.layout
        out = []
        for k in range(rows * cols):
            r, c = divmod(k, cols)
            for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < rows and 0 <= cc < cols:
                    out.append(tuple(sorted((k, rr * cols + cc))))
        return sorted(out)

    def overlapping_pairs(self, min_fraction: float = 0.1) -> list[tuple[int, int]]:
        """Pairs ``(i, j)``, ``i < j``, whose true footprints in the reference view overlap by at
        least ``min_fraction`` of the smaller view (the pairs a stitcher should verify)."""
        from .stitching import footprint_overlap

        sizes = [(im.shape[1], im.shape[0]) for im in self.images]
        ov = footprint_overlap(self.H_to_ref, sizes)
        i, j = np.nonzero(np.triu(ov >= min_fraction, 1))
        return [(int(a), int(b)) for a, b in zip(i, j)]

    def to_dict(self) -> dict:
        rows, cols = self.layout
        return {
            "reference": self.reference,
            "views": [{"image": name, "H": H.tolist(), "row": k // cols, "col": k % cols}
                      for k, (name, H) in enumerate(zip(self.names, self.H_to_ref))],
            "layout": {"rows": rows, "cols": cols},
            "convention": "H maps view k to the reference view: x_ref ~ H @ [x_k, y_k, 1]",
            "texture": self.texture, "preset": self.preset, "seed": int(self.seed), "schema_version": SCHEMA_VERSION,
            "version": __version__,
        }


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


def _views_of_plane(tex: np.ndarray, tex_name: str, p: ScenePreset, gen: np.random.Generator, count: int,
                    target_of, reference: int, width: int, height: int, grey: bool, seed: int,
                    layout: tuple, crop: bool = False) -> SyntheticViews:
    """Cameras looking down at ``target_of(k)`` on the plane from about one focal length, with the
    preset's tilt and roll scaled down to a quarter and its nuisances on every view but the
    reference; each view's truth to the reference from :func:`homography_from_plane`."""
    import cv2

    f = width * 1.2
    K = _intrinsics(f, width, height)
    ez = np.array([0.0, 0.0, 1.0])
    poses, H_plane = [], []
    for k in range(count):
        target = target_of(k)
        tilt = math.radians(gen.uniform(0, p.max_tilt / 4))
        az = gen.uniform(0, 2 * math.pi)
        dist = f * math.exp(gen.uniform(*np.log(np.sqrt(p.scale))))
        C = target + dist * np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
        R, t = _look_at(C, target, math.radians(gen.uniform(-p.max_roll / 4, p.max_roll / 4)))
        poses.append((R, t))
        H_plane.append(_plane_to_image(K, R, t, np.zeros(3), np.eye(3)[0], np.eye(3)[1]))
    R0, t0 = poses[reference]
    H_to_ref = []
    for R, t in poses:
        R_0k = R0 @ R.T
        t_0k = t0 - R_0k @ t
        n_k = R @ ez
        d_k = float(-n_k @ t)
        H_to_ref.append(homography_from_plane(K, K, R_0k, t_0k, n_k, d_k))
    images = []
    for k in range(count):
        view = render_view(tex, H_plane[k], width, height, crop=crop)
        nz = Nuisances() if k == reference else Nuisances(
            gain=_draw(gen, p.gain), gamma=_draw(gen, p.gamma), noise_sigma=_draw(gen, p.noise_sigma),
            blur_sigma=_draw(gen, p.blur_sigma), jpeg_quality=_draw(gen, p.jpeg_quality, integer=True))
        img = _degrade(view, gen, nz, photometric=k != reference)[..., ::-1].copy()
        images.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if grey else img)
    return SyntheticViews(images=images, H_to_ref=H_to_ref, reference=reference, texture=tex_name,
                          preset=p.name, seed=int(seed), layout=tuple(layout), H_plane=H_plane,
                          _texture_pixels=tex)


def _check_views_args(preset: str, overlap: float) -> ScenePreset:
    if not 0 < overlap < 1:
        raise InvalidInputError(f"overlap: expected a fraction in (0, 1), got {overlap!r}")
    if preset not in PRESETS:
        raise InvalidInputError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[preset]


def render_strip(views: int = 3, preset: str = "easy", *, rng=0, width: int = 640, height: int = 480,
                 overlap: float = 0.5, texture: str | None = None, seed: int | None = None,
                 grey: bool = False) -> SyntheticViews:
    """Render ``views`` overlapping views of one plane, side by side along the plane's x axis.

    Each camera looks down at the plane from about one focal length (one texture pixel per image
    pixel) with the preset's tilt and roll scaled down to a quarter (strips are mostly frontal,
    like scans of documents, floors or maps) and the preset's nuisances on every view but the
    reference. ``overlap`` is the fraction of a view shared with the next. The reference is
    view 0; ``H_to_ref[k]`` comes from :func:`homography_from_plane`.

    Raises
    ------
    InvalidInputError
        ``views`` outside 1..16, ``overlap`` outside (0, 1), an unknown preset or texture.
    """
    if not isinstance(views, (int, np.integer)) or not 1 <= views <= 16:
        raise InvalidInputError(f"views: expected an integer from 1 to 16, got {views!r}")
    p = _check_views_args(preset, overlap)
    gen = np.random.default_rng(rng)
    seed = seed if seed is not None else (rng if isinstance(rng, (int, np.integer)) else 0)
    tex_name = texture if texture is not None else TEXTURES[int(gen.integers(len(TEXTURES)))]
    step = (1.0 - overlap) * width
    tiles = max(3, int(np.ceil((width + step * (views - 1) + width) / 512)) + 1)
    tex = plane_texture(tex_name, gen, tiles=tiles)
    start = np.array([tex.shape[1] / 2 - step * (views - 1) / 2, tex.shape[0] / 2, 0.0])

    def target_of(k):
        return start + np.array([k * step, gen.uniform(-0.03, 0.03) * height, 0.0])

    return _views_of_plane(tex, tex_name, p, gen, views, target_of, 0, width, height, grey, seed, (1, views))


#: Largest grid :func:`render_grid` renders (rows x cols).
MAX_GRID_VIEWS = 400


def render_grid(rows: int, cols: int, preset: str = "easy", *, rng=0, width: int = 640, height: int = 480,
                overlap: float = 0.5, seed: int | None = None, grey: bool = False) -> SyntheticViews:
    """Render a ``rows x cols`` grid of overlapping views of one plane (tiles of a map, a slide,
    a survey of flat ground), views numbered row by row.

    Cameras as in :func:`render_strip` (the preset's tilt and roll at a quarter, its scale and
    nuisances), aimed at a regular grid of plane points with a jitter of 3% of a view; ``overlap``
    is the fraction of a view shared with its right and lower neighbours (diagonal neighbours
    share about its square). The plane carries :func:`procedural_texture`, which repeats nowhere,
    so that only views that overlap can match. The reference is the centre view, so chains from it
    are as short as the layout allows.

    Raises
    ------
    InvalidInputError
        ``rows`` or ``cols`` below 1, more than :data:`MAX_GRID_VIEWS` views, ``overlap`` outside
        (0, 1), an unknown preset.
    """
    for name, v in (("rows", rows), ("cols", cols)):
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise InvalidInputError(f"grid: expected a positive integer for {name}, got {v!r}")
    if rows * cols > MAX_GRID_VIEWS:
        raise InvalidInputError(f"grid: {rows}x{cols} is {rows * cols} views; at most {MAX_GRID_VIEWS}")
    p = _check_views_args(preset, overlap)
    gen = np.random.default_rng(rng)
    seed = seed if seed is not None else (rng if isinstance(rng, (int, np.integer)) else 0)
    sx, sy = (1.0 - overlap) * width, (1.0 - overlap) * height
    # Margin of a view and a half around the layout: tilted and zoomed-out views see beyond it.
    tw = int(np.ceil(sx * (cols - 1) + 4 * width))
    th = int(np.ceil(sy * (rows - 1) + 4 * height))
    tex = procedural_texture(tw, th, gen)
    start = np.array([tw / 2 - sx * (cols - 1) / 2, th / 2 - sy * (rows - 1) / 2, 0.0])

    def target_of(k):
        r, c = divmod(k, cols)
        return start + np.array([c * sx + gen.uniform(-0.03, 0.03) * width,
                                 r * sy + gen.uniform(-0.03, 0.03) * height, 0.0])

    reference = (rows // 2) * cols + cols // 2
    return _views_of_plane(tex, "procedural", p, gen, rows * cols, target_of, reference, width, height, grey,
                           seed, (rows, cols), crop=True)


def iter_views(count: int, presets: list[str], seed: int = 0, *, layout: tuple[int, int] = (1, 3),
               width: int = 640, height: int = 480, grey: bool = False, overlap: float = 0.5):
    """Yield ``(scene_id, SyntheticViews)`` like :func:`iter_suite`: strips (``layout = (1, K)``,
    ids ``{preset}-strip-{i:04d}``) or grids (ids ``{preset}-grid-{i:04d}``)."""
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise InvalidInputError(f"count: expected a positive integer, got {count!r}")
    rows, cols = layout
    for i in range(int(count)):
        name = presets[i % len(presets)]
        gen = scene_seed(seed, i)
        if rows == 1:
            yield f"{name}-strip-{i:04d}", render_strip(cols, name, rng=gen, width=width, height=height, seed=seed,
                                                          grey=grey, overlap=overlap)
        else:
            yield f"{name}-grid-{i:04d}", render_grid(rows, cols, name, rng=gen, width=width, height=height,
                                                        seed=seed, grey=grey, overlap=overlap)
