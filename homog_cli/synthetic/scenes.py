"""Synthetic pairs: a textured plane seen by two pinhole cameras, with a known homography.

The plane is the world plane ``Z = 0``, textured so that world point ``(X, Y, 0)`` carries the
texture pixel ``(X, Y)`` (pixel-centre convention of :mod:`homog_cli.geometry`; the texture repeats
by mirroring beyond its edges, so the plane has no end). Camera a looks at the plane nearly
frontally; camera b orbits the same plane point with a tilt, roll and distance drawn from the
preset. The truth ``H`` comes from :func:`~homog_cli.geometry.homography_from_plane` with the
plane expressed in camera a's frame, and every view is rendered straight from the plane
(:func:`~homog_cli.synthetic.render.render_view`).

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

from .. import SCHEMA_VERSION, __version__
from ..errors import InvalidInputError
from .cameras import _add_panel, _draw_rig
from .render import TEXTURES, _degrade, _draw, _paste_occluders, load_texture, plane_texture, render_view
from .violations import (MAX_RELIEF_SLOPE, Lens, Relief, TrueMapping, View, Violations, check_relief,
                         render_surface)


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
    so ``(0.5, 2.0)`` means up to a 2x zoom either way. Camera b's tilt is drawn in ``[min_tilt,
    max_tilt]``, its focal length in ``focal_b`` times the width (a telephoto sees the plane at a
    grazing angle without its horizon in view); camera a stands ``distance_a`` focal lengths from
    the plane (1: a texture pixel is about a pixel; farther, so that a zoomed-in b still sees
    detail, on a texture of ``texture_tiles`` x ``texture_tiles`` pictures). The views overlap by at
    least ``min_overlap`` of view b.
    """

    name: str
    max_tilt: float
    max_roll: float
    scale: tuple[float, float]
    min_tilt: float = 0.0
    focal_b: tuple[float, float] = (1.0, 1.4)
    distance_a: tuple[float, float] = (0.9, 1.1)
    texture_tiles: int = 3
    min_overlap: float = 0.35
    gain: tuple[float, float] = (1.0, 1.0)
    gamma: tuple[float, float] = (1.0, 1.0)
    noise_sigma: tuple[float, float] = (0.0, 0.0)
    blur_sigma: tuple[float, float] = (0.0, 0.0)
    jpeg_quality: tuple[int, int] = (0, 0)
    occluders: tuple[int, int] = (0, 0)
    second_plane: float = 0.0  # probability
    violations: "ViolationRanges | None" = None


@dataclass(frozen=True)
class ViolationRanges:
    """Ranges from which a scene's model violations are drawn (:mod:`homog_cli.synthetic.violations`).

    Attributes
    ----------
    k1, k2 : (float, float)
        Radial distortion coefficients of each view, uniform in the range (normalised
        coordinates, OpenCV's convention); with ``same_lens`` probability both views get the same
        lens (one camera), else each its own.
    relief : (float, float)
        Largest height of the relief, world units (about image pixels of view a), uniform.
    wavelength : (float, float)
        The relief's wavelength, world units, uniform.
    """

    k1: tuple[float, float] = (0.0, 0.0)
    k2: tuple[float, float] = (0.0, 0.0)
    same_lens: float = 0.5
    relief: tuple[float, float] = (0.0, 0.0)
    wavelength: tuple[float, float] = (200.0, 700.0)

    def check(self, max_tilt: float = 30.0, width: int = 640, height: int = 480) -> None:
        """Refuse, before anything is rendered, negative strengths, ranges out of order, a lens that
        folds the image and a relief too steep for cameras tilted up to ``max_tilt`` degrees,
        naming the limit.

        The lens is checked out to the corners of the widest camera a scene draws (focal length
        = width); the relief's steepest slope times the tangent of the steepest ray (the tilt plus
        half the diagonal field of view, at most 80 degrees) must stay below
        :data:`~homog_cli.synthetic.violations.MAX_RELIEF_SLOPE`.

        Raises
        ------
        InvalidInputError
        """
        for name, (lo, hi) in (("k1", self.k1), ("k2", self.k2), ("relief", self.relief),
                               ("wavelength", self.wavelength)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise InvalidInputError(f"{name}: expected a range (low <= high), got ({lo!r}, {hi!r})")
        if self.relief[0] < 0:
            raise InvalidInputError(f"relief: expected a height >= 0, got {self.relief[0]!r}")
        if self.wavelength[0] <= 0:
            raise InvalidInputError(f"wavelength: expected a length > 0, got {self.wavelength[0]!r}")
        r_corner = 1.05 * math.hypot(width, height) / (2.0 * width)
        for k1 in self.k1:
            for k2 in self.k2:
                Lens(k1, k2).check(r_corner, "distortion")
        steepest = math.radians(min(80.0, max_tilt + math.degrees(math.atan(r_corner))))
        slope = 2.0 * math.pi * self.relief[1] / self.wavelength[0]
        if slope * math.tan(steepest) >= MAX_RELIEF_SLOPE:
            most = MAX_RELIEF_SLOPE / math.tan(steepest) * self.wavelength[0] / (2.0 * math.pi)
            raise InvalidInputError(f"relief: a height of {self.relief[1]:g} over a wavelength of "
                                    f"{self.wavelength[0]:g} is too steep for rays up to "
                                    f"{math.degrees(steepest):.0f} degrees off the plane's normal (the views "
                                    f"would hide parts of it); at most {most:.2f} at that wavelength")


#: What a phone or action camera does to the plane model, uncorrected: up to 4% of the half
#: diagonal of radial distortion at the corners, and a surface that is flat only to a few pixels.
PHOTO_VIOLATIONS = ViolationRanges(k1=(-0.12, 0.12), k2=(-0.03, 0.03), same_lens=0.5, relief=(0.0, 4.0),
                                   wavelength=(200.0, 700.0))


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
        # Like two phone photos of a poster on a wall: medium geometry, mild photometric change,
        # sensor noise, JPEG, and the violations of PHOTO_VIOLATIONS.
        ScenePreset("photo", max_tilt=30, max_roll=30, scale=(0.75, 1.35), gain=(0.85, 1.15), gamma=(0.9, 1.1),
                    noise_sigma=(0.5, 2.0), blur_sigma=(0.0, 0.6), jpeg_quality=(80, 95), occluders=(0, 1),
                    violations=PHOTO_VIOLATIONS),
        # Extreme views, the kind MODS and ASIFT were made for: a grazing view (tilt 60-80 degrees,
        # seen through a telephoto), a 4-6x zoom (b the wide view, so that a's corners lie inside
        # it), and both at once (tilt 45-65, 2.5-4x).
        ScenePreset("oblique", min_tilt=60, max_tilt=80, max_roll=30, scale=(0.8, 1.25), focal_b=(2.0, 3.2),
                    min_overlap=0.12, gain=(0.8, 1.2), noise_sigma=(0.0, 2.0), blur_sigma=(0.0, 0.5)),
        ScenePreset("zoom", max_tilt=20, max_roll=180, scale=(4.0, 6.0), texture_tiles=7, min_overlap=0.02,
                    gain=(0.8, 1.2), noise_sigma=(0.0, 2.0), blur_sigma=(0.0, 0.5)),
        ScenePreset("wide", min_tilt=45, max_tilt=65, max_roll=90, scale=(2.5, 4.0), focal_b=(1.4, 2.2),
                    texture_tiles=7, min_overlap=0.04, gain=(0.8, 1.2), noise_sigma=(0.0, 2.0),
                    blur_sigma=(0.0, 0.5)),
    )
}
#: The presets ``--preset all`` cycles through (the committed suite's): the model holds exactly.
CLASSIC = ("easy", "medium", "hard", "extreme")
#: The extreme views (``--preset views`` cycles through them).
EXTREME_VIEWS = ("oblique", "zoom", "wide")


def scene_seed(seed: int, index: int) -> np.random.Generator:
    """The generator of pair ``index`` of a suite made with ``seed``: independent of the count."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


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
    views: tuple = field(default=(), repr=False)  # (View a, View b) in the world frame
    violations: Violations = field(default_factory=Violations)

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
        if not self.violations.none:
            # With them, H is the base plane's homography and the true mapping is computed from the
            # cameras (world frame: the plane is Z = 0), their lenses and the relief.
            d["violations"] = self.violations.to_dict()
            d["cameras"] = {"a": self.views[0].to_dict(), "b": self.views[1].to_dict()}
        return d

    @property
    def mapping(self) -> TrueMapping:
        """Where each pixel of view a truly lies in view b: ``H`` when the model holds, else
        through the lenses and onto the relief (:class:`~homog_cli.synthetic.violations.TrueMapping`)."""
        if self.violations.none:
            return TrueMapping(self.H)
        return TrueMapping(self.H, self.views[0], self.views[1], self.violations.relief)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"


def render_scene(preset: str | ScenePreset = "easy", *, rng=0, width: int = 640, height: int = 480,
                 texture: str | None = None, nuisances: Nuisances | None = None, index: int = 0,
                 seed: int | None = None, grey: bool = False,
                 violations: "ViolationRanges | Violations | None" = None) -> SyntheticScene:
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
    violations : ViolationRanges or Violations, optional
        What breaks the plane model: ranges to draw from (after everything else, so that a scene
        without violations has the pixels it had before they existed), or exact lenses and relief.
        Default: the preset's (``photo`` has some, the others none). With violations the views are
        rendered through the lenses onto the relief (:func:`~homog_cli.synthetic.violations.render_surface`),
        ``H`` stays the base plane's homography, and the second plane is left out.

    Returns
    -------
    SyntheticScene

    Raises
    ------
    InvalidInputError
        For an unknown preset or texture, a size out of range, or violations out of their limits
        (a negative relief, a lens that folds the image, a relief too steep for the views).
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
    tex = plane_texture(tex_name, gen, tiles=preset.texture_tiles)

    rig = _draw_rig(gen, preset, width, height, tex.shape)
    K_a, K_b, R_aw, t_aw, R_bw, t_bw = rig.K_a, rig.K_b, rig.R_aw, rig.t_aw, rig.R_bw, rig.t_bw

    if nuisances is None:
        nuisances = Nuisances(
            gain=_draw(gen, preset.gain), gamma=_draw(gen, preset.gamma),
            noise_sigma=_draw(gen, preset.noise_sigma), blur_sigma=_draw(gen, preset.blur_sigma),
            jpeg_quality=_draw(gen, preset.jpeg_quality, integer=True),
            occluders=_draw(gen, preset.occluders, integer=True),
            second_plane=bool(gen.uniform() < preset.second_plane))

    if violations is None:
        violations = preset.violations
    if isinstance(violations, ViolationRanges):
        violations.check(preset.max_tilt, width, height)
        violations = _draw_violations(gen, violations)
    if violations is None:
        violations = Violations()
    cam_a = View.of_image(K_a, R_aw, t_aw, violations.lens_a, width, height)
    cam_b = View.of_image(K_b, R_bw, t_bw, violations.lens_b, width, height)
    if not violations.none:
        for name, lens, K in (("lens of view a", violations.lens_a, K_a), ("lens of view b", violations.lens_b, K_b)):
            lens.check(1.05 * math.hypot(width, height) / 2 / K[0, 0], name)
        check_relief(violations.relief, [cam_a, cam_b], width, height)
        nuisances = replace(nuisances, second_plane=False)
        view_a = render_surface(tex, cam_a, violations.relief, width, height)
        view_b = render_surface(tex, cam_b, violations.relief, width, height)
    else:
        view_a = render_view(tex, rig.H_ta, width, height)
        view_b = render_view(tex, rig.H_tb, width, height)

    second = None
    if nuisances.second_plane:
        second = _add_panel(gen, rig, view_a, view_b, width, height)
        if second is None:
            nuisances = replace(nuisances, second_plane=False)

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
    return SyntheticScene(image_a=image_a, image_b=image_b, H=rig.H, K_a=K_a, K_b=K_b, R_ba=rig.R_ba, t_ba=rig.t_ba,
                          n_a=rig.n_a, d_a=rig.d_a, nuisances=nuisances, preset=preset.name, texture=tex_name,
                          seed=int(seed), index=int(index), second_plane=second, views=(cam_a, cam_b),
                          violations=violations)


def _draw_violations(gen: np.random.Generator, ranges: ViolationRanges) -> Violations:
    """Lenses and a relief drawn uniformly from ``ranges``."""
    lens_a = Lens(_draw(gen, ranges.k1), _draw(gen, ranges.k2))
    lens_b = lens_a if gen.uniform() < ranges.same_lens else Lens(_draw(gen, ranges.k1), _draw(gen, ranges.k2))
    amplitude = _draw(gen, ranges.relief)
    relief = Relief.draw(gen, amplitude, _draw(gen, ranges.wavelength)) if amplitude > 0 else Relief()
    return Violations(lens_a, lens_b, relief)


def parse_presets(spec: str) -> list[str]:
    """``"easy,hard"`` -> ``["easy", "hard"]``; ``"all"`` -> the four classic presets (:data:`CLASSIC`,
    the model holds exactly), easiest first; ``"views"`` -> the extreme views
    (:data:`EXTREME_VIEWS`); ``photo`` is named on its own.

    Raises
    ------
    InvalidInputError
        For an empty list or an unknown name.
    """
    groups = {"all": CLASSIC, "views": EXTREME_VIEWS}
    names = list(groups[spec.strip()]) if spec.strip() in groups else [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise InvalidInputError(f"preset: expected a name or a comma-separated list, got {spec!r}")
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        raise InvalidInputError(f"unknown preset {unknown[0]!r}; expected one of {', '.join(PRESETS)}, 'all' or "
                                "'views'")
    return names


def iter_suite(count: int, presets: list[str], seed: int = 0, *, width: int = 640, height: int = 480,
               grey: bool = False, violations: "ViolationRanges | None" = None, first: int = 0):
    """Yield ``(pair_id, SyntheticScene)`` for a suite of ``count`` pairs cycling through ``presets``.

    Pair ``i`` uses preset ``presets[i % len(presets)]`` and the generator ``scene_seed(seed, i)``,
    so a pair does not depend on how many others are made. Ids are ``{preset}-{i:04d}``; ``first``
    starts the numbering (and the seeds) further on, so that pairs can be added to a suite.
    ``violations`` overrides every preset's (:func:`render_scene`).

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
    if not isinstance(first, (int, np.integer)) or first < 0:
        raise InvalidInputError(f"first: expected an integer >= 0, got {first!r}")
    if violations is not None:  # before anything is rendered
        for name in presets:
            violations.check(PRESETS[name].max_tilt, width, height)
    for i in range(int(first), int(first) + int(count)):
        name = presets[i % len(presets)]
        scene = render_scene(name, rng=scene_seed(seed, i), width=width, height=height, index=i, seed=seed,
                             grey=grey, violations=violations)
        yield f"{name}-{i:04d}", scene
