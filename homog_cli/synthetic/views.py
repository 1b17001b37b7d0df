"""Synthetic strips and grids: overlapping views of one textured plane, with the truth of each
view to a reference view, for stitching's ground truth."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import SCHEMA_VERSION, __version__
from ..errors import InvalidInputError
from ..geometry import footprint_overlap, homography_from_plane
from .render import (TEXTURES, _degrade, _draw, _intrinsics, _look_at, _plane_to_image, plane_texture,
                     procedural_texture, render_view)
from .scenes import PRESETS, Nuisances, ScenePreset, ViolationRanges, scene_seed
from .violations import Lens, Relief, View, Violations, check_relief, render_surface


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
    cameras : list of View
        Each view's camera (world frame, the plane is ``Z = 0``) with its lens.
    violations : Violations
        What breaks the plane model (one lens for every view: one camera took them all; one
        relief); ``H_to_ref`` is then the base plane's, and the true mapping of a pair of views
        comes from :meth:`pair_truth`.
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
    cameras: list = field(default_factory=list, repr=False)
    violations: Violations = field(default_factory=Violations)

    def pair_truth(self, i: int, j: int) -> dict:
        """The truth of the pair ``(i, j)`` as a truth file holds it: ``H`` (view i -> view j, the
        base plane's) and, when the model is broken, the violations and both cameras."""
        H = np.linalg.inv(self.H_to_ref[j]) @ self.H_to_ref[i]
        d = {"H": (H / H[2, 2]).tolist(), "convention": "x_b ~ H @ [x_a, y_a, 1]", "a": self.names[i],
             "b": self.names[j]}
        if not self.violations.none:
            d["violations"] = self.violations.to_dict()
            d["cameras"] = {"a": self.cameras[i].to_dict(), "b": self.cameras[j].to_dict()}
        return d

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
            **({"violations": self.violations.to_dict(), "cameras": [c.to_dict() for c in self.cameras]}
               if not self.violations.none else {}),
        }


def _views_of_plane(tex: np.ndarray, tex_name: str, p: ScenePreset, gen: np.random.Generator, count: int,
                    target_of, reference: int, width: int, height: int, grey: bool, seed: int,
                    layout: tuple, crop: bool = False, violations=None) -> SyntheticViews:
    """Cameras looking down at ``target_of(k)`` on the plane from about one focal length, with the
    preset's tilt and roll scaled down to a quarter and its nuisances on every view but the
    reference; each view's truth to the reference from :func:`homography_from_plane`. With
    ``violations`` (ranges or exact; default the preset's) one lens and one relief are drawn after
    the cameras and every view is rendered through them."""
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
    if violations is None:
        violations = p.violations
    if isinstance(violations, ViolationRanges):
        violations.check(p.max_tilt / 4, width, height)
        lens = Lens(_draw(gen, violations.k1), _draw(gen, violations.k2))
        amplitude = _draw(gen, violations.relief)
        relief = Relief.draw(gen, amplitude, _draw(gen, violations.wavelength)) if amplitude > 0 else Relief()
        violations = Violations(lens, lens, relief)
    if violations is None:
        violations = Violations()
    if violations.lens_a != violations.lens_b:
        raise InvalidInputError("strips and grids: expected one lens for every view (one camera)")
    cameras = [View.of_image(K, R, t, violations.lens_a, width, height) for R, t in poses]
    if not violations.none:
        violations.lens_a.check(1.05 * math.hypot(width, height) / 2 / f, "lens")
        check_relief(violations.relief, cameras, width, height)
    images = []
    for k in range(count):
        if violations.none:
            view = render_view(tex, H_plane[k], width, height, crop=crop)
        else:
            view = render_surface(tex, cameras[k], violations.relief, width, height)
        nz = Nuisances() if k == reference else Nuisances(
            gain=_draw(gen, p.gain), gamma=_draw(gen, p.gamma), noise_sigma=_draw(gen, p.noise_sigma),
            blur_sigma=_draw(gen, p.blur_sigma), jpeg_quality=_draw(gen, p.jpeg_quality, integer=True))
        img = _degrade(view, gen, nz, photometric=k != reference)[..., ::-1].copy()
        images.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if grey else img)
    return SyntheticViews(images=images, H_to_ref=H_to_ref, reference=reference, texture=tex_name,
                          preset=p.name, seed=int(seed), layout=tuple(layout), H_plane=H_plane,
                          _texture_pixels=tex, cameras=cameras, violations=violations)


def _check_views_args(preset: str, overlap: float) -> ScenePreset:
    if not 0 < overlap < 1:
        raise InvalidInputError(f"overlap: expected a fraction in (0, 1), got {overlap!r}")
    if preset not in PRESETS:
        raise InvalidInputError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[preset]


def render_strip(views: int = 3, preset: str = "easy", *, rng=0, width: int = 640, height: int = 480,
                 overlap: float = 0.5, texture: str | None = None, seed: int | None = None,
                 grey: bool = False, violations=None) -> SyntheticViews:
    """Render ``views`` overlapping views of one plane, side by side along the plane's x axis.

    Each camera looks down at the plane from about one focal length (one texture pixel per image
    pixel) with the preset's tilt and roll scaled down to a quarter (strips are mostly frontal,
    like scans of documents, floors or maps) and the preset's nuisances on every view but the
    reference. ``overlap`` is the fraction of a view shared with the next. The reference is
    view 0; ``H_to_ref[k]`` comes from :func:`homography_from_plane`. ``violations``
    (:class:`~homog_cli.synthetic.scenes.ViolationRanges` or
    :class:`~homog_cli.synthetic.violations.Violations`, default the preset's) break the model.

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

    return _views_of_plane(tex, tex_name, p, gen, views, target_of, 0, width, height, grey, seed, (1, views),
                           violations=violations)


#: Largest grid :func:`render_grid` renders (rows x cols).
MAX_GRID_VIEWS = 400


def render_grid(rows: int, cols: int, preset: str = "easy", *, rng=0, width: int = 640, height: int = 480,
                overlap: float = 0.5, seed: int | None = None, grey: bool = False,
                violations=None) -> SyntheticViews:
    """Render a ``rows x cols`` grid of overlapping views of one plane (tiles of a map, a slide,
    a survey of flat ground), views numbered row by row.

    Cameras as in :func:`render_strip` (the preset's tilt and roll at a quarter, its scale and
    nuisances), aimed at a regular grid of plane points with a jitter of 3% of a view; ``overlap``
    is the fraction of a view shared with its right and lower neighbours (diagonal neighbours
    share about its square). The plane carries :func:`procedural_texture`, which repeats nowhere,
    so that only views that overlap can match. The reference is the centre view, so chains from it
    are as short as the layout allows. ``violations`` as in :func:`render_strip`.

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
                           seed, (rows, cols), crop=True, violations=violations)


def iter_views(count: int, presets: list[str], seed: int = 0, *, layout: tuple[int, int] = (1, 3),
               width: int = 640, height: int = 480, grey: bool = False, overlap: float = 0.5,
               violations=None, first: int = 0):
    """Yield ``(scene_id, SyntheticViews)`` like :func:`iter_suite`: strips (``layout = (1, K)``,
    ids ``{preset}-strip-{i:04d}``) or grids (ids ``{preset}-grid-{i:04d}``), numbered from
    ``first``."""
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise InvalidInputError(f"count: expected a positive integer, got {count!r}")
    if not isinstance(first, (int, np.integer)) or first < 0:
        raise InvalidInputError(f"first: expected an integer >= 0, got {first!r}")
    rows, cols = layout
    for i in range(int(first), int(first) + int(count)):
        name = presets[i % len(presets)]
        gen = scene_seed(seed, i)
        if rows == 1:
            yield f"{name}-strip-{i:04d}", render_strip(cols, name, rng=gen, width=width, height=height, seed=seed,
                                                          grey=grey, overlap=overlap, violations=violations)
        else:
            yield f"{name}-grid-{i:04d}", render_grid(rows, cols, name, rng=gen, width=width, height=height,
                                                        seed=seed, grey=grey, overlap=overlap,
                                                        violations=violations)
