"""Ground truth that breaks the plane model, exactly: radial lens distortion per view and relief on
the plane, with the true mapping between two views computed from the parameters.

A view is a pinhole camera (``K``, world-to-camera ``R``, ``t``) with a radial lens (OpenCV's
convention: an undistorted normalised point ``x_u`` is seen at ``x_d = x_u (1 + k1 r^2 + k2 r^4)``,
``r = |x_u|``, about the principal point). The surface is the world plane ``Z = 0`` lifted by a
smooth height field ``Z = h(X, Y)`` (a few sine waves), textured so that the surface point above
``(X, Y)`` carries texture pixel ``(X, Y)`` (as the plane does, :mod:`homog_cli.synthetic.scenes`).

A pixel of a view sees the surface where its ray meets it: the ray of the undistorted point, cast
from the camera centre, intersected with ``Z = h(X, Y)`` by fixed-point iteration from the plane
(a contraction while the relief's slope times the ray's tangent is below 1, which the limits
enforce). The true mapping of a pixel of view a to view b is that surface point projected into b
and distorted by b's lens; the homography of the base plane (``truth["H"]``) is what the mapping
would be without the violations. Rendering samples the texture at the surface points of a
supersampled grid, so that the images agree with the true mapping to a small fraction of a pixel
(``tests/test_violations.py`` checks both against independent estimates).

References
----------
D. C. Brown, "Decentering distortion of lenses", Photogrammetric Engineering 32(3), 1966 (the
radial polynomial); OpenCV's camera model (``cv2.projectPoints``).
R. Hartley and A. Zisserman, *Multiple View Geometry*, 2nd ed., Sec. 13.1 (plane-induced
homography) and 13.2 (parallax of points off the plane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidInputError

__all__ = ["Lens", "Relief", "View", "Violations", "TrueMapping", "surface_points", "true_mapping", "render_surface",
           "MAX_DISTORTION", "MAX_CORNER_DISTORTION", "MAX_RELIEF_SLOPE"]

#: Largest |k1| and |k2| accepted: beyond, a lens of a usual field of view folds its own image.
MAX_DISTORTION = 1.0
#: Largest radial displacement at the image corners, as a fraction of the radius: beyond 25% the
#: lens is a fisheye, which a two-term polynomial does not describe.
MAX_CORNER_DISTORTION = 0.25
#: Largest product of the relief's steepest slope and the steepest ray's tangent: below 1 the
#: surface is seen without self-occlusion and the ray casting converges; 0.5 keeps a margin.
MAX_RELIEF_SLOPE = 0.5
#: Fixed-point iterations of the ray casting at most, and Newton steps of the undistortion.
_CAST_ITERS = 60
_NEWTON_ITERS = 30


@dataclass(frozen=True)
class Lens:
    """Radial distortion ``x_d = x_u (1 + k1 r^2 + k2 r^4)`` in normalised coordinates."""

    k1: float = 0.0
    k2: float = 0.0

    @property
    def identity(self) -> bool:
        return self.k1 == 0.0 and self.k2 == 0.0

    @property
    def valid_radius(self) -> float:
        """The undistorted normalised radius out to which the model means something: where the
        radial map stops increasing (``1 + 3 k1 r^2 + 5 k2 r^4 = 0.2``), at most 3 (72 degrees off
        the axis). Beyond it a polynomial lens folds; points there have no true position."""
        if self.identity:
            return 3.0
        r = np.linspace(0.0, 3.0, 3001)
        bad = 1.0 + 3.0 * self.k1 * r**2 + 5.0 * self.k2 * r**4 <= 0.2
        return float(r[np.argmax(bad)]) if bad.any() else 3.0

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised points ``(N, 2)`` -> distorted."""
        r2 = (xy**2).sum(axis=1, keepdims=True)
        return xy * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)

    def undistort(self, xy: np.ndarray) -> np.ndarray:
        """Distorted normalised points ``(N, 2)`` -> undistorted, by Newton's method on the radius
        (the map is radial and, within the limits checked by :meth:`check`, monotonic)."""
        if self.identity:
            return np.array(xy, dtype=np.float64)
        rd = np.hypot(xy[:, 0], xy[:, 1])
        r = rd.copy()
        for _ in range(_NEWTON_ITERS):
            r2 = r * r
            g = r * (1.0 + self.k1 * r2 + self.k2 * r2 * r2) - rd
            dg = 1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r2 * r2
            step = g / dg
            r = r - step
            if np.all(np.abs(step) <= 1e-15 * np.maximum(1.0, r)):
                break
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(rd > 0, r / rd, 1.0)
        return xy * scale[:, None]

    def check(self, r_max: float, name: str = "lens") -> None:
        """Refuse a lens that folds the image out to the normalised radius ``r_max`` (the image's
        corners, with a margin): the radius map must keep increasing, ``1 + 3 k1 r^2 + 5 k2 r^4 >
        0.2``.

        Raises
        ------
        InvalidInputError
            Naming the limit that is broken.
        """
        for k, v in (("k1", self.k1), ("k2", self.k2)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= MAX_DISTORTION):
                raise InvalidInputError(f"{name}: {k} = {v!r}; expected a number from {-MAX_DISTORTION:g} to "
                                        f"{MAX_DISTORTION:g}")
        r = np.linspace(0.0, r_max, 200)
        slope = 1.0 + 3.0 * self.k1 * r**2 + 5.0 * self.k2 * r**4
        if slope.min() <= 0.2:
            bad = float(r[np.argmax(slope <= 0.2)])
            raise InvalidInputError(f"{name}: k1 = {self.k1:g}, k2 = {self.k2:g} fold the image: the radial map "
                                    f"stops increasing at r = {bad:.3f} (the image reaches r = {r_max:.3f}); "
                                    f"expected 1 + 3 k1 r^2 + 5 k2 r^4 > 0.2 out to the corners")
        shift = self.k1 * r_max**2 + self.k2 * r_max**4
        if abs(shift) > MAX_CORNER_DISTORTION:
            raise InvalidInputError(f"{name}: k1 = {self.k1:g}, k2 = {self.k2:g} move the corners by {100 * shift:+.0f}% "
                                    f"of their radius (r = {r_max:.3f}); at most {100 * MAX_CORNER_DISTORTION:.0f}% "
                                    "(beyond, a fisheye that the polynomial does not describe)")


@dataclass(frozen=True)
class Relief:
    """A smooth height field ``h(X, Y) = amplitude * mean_k sin(2 pi (a_k X + b_k Y) / wavelength +
    phase_k)`` over the plane (world units: texture px), ``|h| <= amplitude``.

    Attributes
    ----------
    amplitude : float
        Largest height off the plane, world units (a texture pixel is about an image pixel).
    wavelength : float
        World units; the steepest slope is at most ``2 pi amplitude / wavelength``.
    waves : tuple of (a, b, phase)
        Unit directions ``(a, b)`` and phases of the components.
    """

    amplitude: float = 0.0
    wavelength: float = 400.0
    waves: tuple = ()

    @property
    def flat(self) -> bool:
        return self.amplitude == 0.0 or not self.waves

    @property
    def max_slope(self) -> float:
        return 0.0 if self.flat else 2.0 * math.pi * abs(self.amplitude) / self.wavelength

    def height(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        if self.flat:
            return np.zeros_like(np.asarray(X, dtype=np.float64))
        h = np.zeros_like(np.asarray(X, dtype=np.float64))
        w = 2.0 * math.pi / self.wavelength
        for a, b, phase in self.waves:
            h += np.sin(w * (a * X + b * Y) + phase)
        return self.amplitude * h / len(self.waves)

    @classmethod
    def draw(cls, rng: np.random.Generator, amplitude: float, wavelength: float, components: int = 3) -> "Relief":
        waves = []
        for _ in range(components):
            ang = rng.uniform(0.0, 2.0 * math.pi)
            waves.append((math.cos(ang), math.sin(ang), rng.uniform(0.0, 2.0 * math.pi)))
        return cls(float(amplitude), float(wavelength), tuple(waves))

    def to_dict(self) -> dict:
        return {"amplitude": self.amplitude, "wavelength": self.wavelength, "waves": [list(w) for w in self.waves]}

    @classmethod
    def from_dict(cls, d: dict) -> "Relief":
        return cls(float(d.get("amplitude", 0.0)), float(d.get("wavelength", 400.0)),
                   tuple(tuple(float(v) for v in w) for w in d.get("waves", ())))


#: How far beyond its sensor's corners a lens model is taken to hold (a lens's image circle is
#: wider than the sensor it was fitted on, but a polynomial fitted there says little further out):
#: points of a that b would see beyond 1.25 times its corners' radius have no true position.
FIELD_MARGIN = 1.25


@dataclass(frozen=True)
class View:
    """A camera: intrinsics ``K``, world-to-camera ``R``, ``t`` (``p_cam = R p_world + t``), a lens,
    and the normalised radius out to which its lens model holds (``field_radius``: :data:`FIELD_MARGIN`
    times the radius of its image's corners when a scene makes it; no limit by default)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    lens: Lens = field(default_factory=Lens)
    field_radius: float = math.inf

    @classmethod
    def of_image(cls, K, R, t, lens: Lens, width: int, height: int) -> "View":
        """A camera whose lens model holds out to :data:`FIELD_MARGIN` times its image's corners."""
        r = max(math.hypot(x - K[0, 2], y - K[1, 2]) for x in (-0.5, width - 0.5) for y in (-0.5, height - 0.5))
        return cls(K, R, t, lens, FIELD_MARGIN * r / K[0, 0])

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """World directions ``(N, 3)`` of the rays through ``pixels`` ``(N, 2)`` (distorted)."""
        K = self.K
        xy = np.stack([(pixels[:, 0] - K[0, 2] - K[0, 1] * (pixels[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0],
                       (pixels[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
        xu = self.lens.undistort(xy)
        d = np.concatenate([xu, np.ones((len(xu), 1))], axis=1)
        return d @ self.R  # (R^T d^T)^T

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``(N, 3)`` -> distorted pixels ``(N, 2)`` and whether each is in front."""
        pc = P @ self.R.T + self.t
        with np.errstate(invalid="ignore", divide="ignore"):
            xu = pc[:, :2] / pc[:, 2:3]
        # Beyond the lens's valid radius the polynomial folds back: no true position there.
        front = (pc[:, 2] > 1e-9) & (np.hypot(xu[:, 0], xu[:, 1]) < min(self.lens.valid_radius, self.field_radius))
        xd = self.lens.distort(xu)
        K = self.K
        px = np.stack([K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]], axis=1)
        return px, front

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "R_cw": self.R.tolist(), "t_cw": self.t.tolist(),
                "lens": {"k1": self.lens.k1, "k2": self.lens.k2},
                "field_radius": None if math.isinf(self.field_radius) else self.field_radius}

    @classmethod
    def from_dict(cls, d: dict) -> "View":
        lens = d.get("lens") or {}
        fr = d.get("field_radius")
        return cls(np.asarray(d["K"], float), np.asarray(d["R_cw"], float), np.asarray(d["t_cw"], float),
                   Lens(float(lens.get("k1", 0.0)), float(lens.get("k2", 0.0))), math.inf if fr is None else float(fr))


@dataclass(frozen=True)
class Violations:
    """What breaks the plane model in one scene: each view's lens and the relief."""

    lens_a: Lens = field(default_factory=Lens)
    lens_b: Lens = field(default_factory=Lens)
    relief: Relief = field(default_factory=Relief)

    @property
    def none(self) -> bool:
        return self.lens_a.identity and self.lens_b.identity and self.relief.flat

    def to_dict(self) -> dict:
        return {"lens_a": {"k1": self.lens_a.k1, "k2": self.lens_a.k2},
                "lens_b": {"k1": self.lens_b.k1, "k2": self.lens_b.k2}, "relief": self.relief.to_dict()}


@dataclass(frozen=True)
class TrueMapping:
    """The true mapping of a pair, as a truth file records it: the base plane's ``H`` when the model
    holds, else the two cameras, their lenses and the relief.

    Call it on pixels of a ``(N, 2)`` to get their true positions in b ``(N, 2)`` (NaN where a's ray
    misses the surface, the point is behind b, or b would see it beyond its lens's field).
    """

    H: np.ndarray
    view_a: View | None = None
    view_b: View | None = None
    relief: Relief = field(default_factory=Relief)

    @property
    def exact_homography(self) -> bool:
        """True when the mapping is ``H`` itself (no violations recorded)."""
        return self.view_a is None

    def __call__(self, points_a) -> np.ndarray:
        pts = np.asarray(points_a, dtype=np.float64).reshape(-1, 2)
        if self.exact_homography:
            from ..geometry import apply_homography

            return apply_homography(self.H, pts)
        return true_mapping(self.view_a, self.view_b, self.relief, pts)

    @classmethod
    def from_truth(cls, truth: dict, H: np.ndarray) -> "TrueMapping":
        """From a truth file's object (``homog synth`` writes ``"violations"`` and ``"cameras"``
        beside ``"H"`` when it broke the model) and its checked ``H``.

        Raises
        ------
        InvalidInputError
            Violations recorded without both cameras, or cameras that are not 3x3/3-vectors.
        """
        if not truth.get("violations"):
            return cls(H)
        cams = truth.get("cameras") or {}
        try:
            va, vb = View.from_dict(cams["a"]), View.from_dict(cams["b"])
            if va.K.shape != (3, 3) or va.R.shape != (3, 3) or va.t.shape != (3,) or vb.K.shape != (3, 3) \
                    or vb.R.shape != (3, 3) or vb.t.shape != (3,):
                raise ValueError("shapes")
            relief = Relief.from_dict(truth["violations"].get("relief") or {})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InvalidInputError("truth: violations recorded without the cameras 'a' and 'b' (K, R_cw, t_cw, "
                                    f"lens) that define the true mapping ({exc})") from exc
        return cls(H, va, vb, relief)


def surface_points(view: View, pixels: np.ndarray, relief: Relief) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays of ``pixels`` (distorted, ``(N, 2)``) meet the surface: world points ``(N, 3)``
    and whether each ray meets it in front of the camera (NaN rows where not)."""
    C = view.centre
    d = view.rays(np.asarray(pixels, dtype=np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        lam = -C[2] / d[:, 2]  # the base plane first
        for _ in range(_CAST_ITERS if not relief.flat else 0):
            X = C[0] + lam * d[:, 0]
            Y = C[1] + lam * d[:, 1]
            new = (relief.height(X, Y) - C[2]) / d[:, 2]
            done = np.nanmax(np.abs(new - lam)) <= 1e-12 * np.nanmax(np.abs(lam)) if new.size else True
            lam = new
            if done:
                break
    P = C[None, :] + lam[:, None] * d
    ok = np.isfinite(lam) & (lam > 0)
    P[~ok] = np.nan
    return P, ok


def true_mapping(view_a: View, view_b: View, relief: Relief, points_a) -> np.ndarray:
    """The true position in view b of each pixel ``points_a`` ``(N, 2)`` of view a: the surface
    point a sees there, projected through b's camera and lens; NaN where a's ray misses the surface
    or the point is behind b."""
    P, ok = surface_points(view_a, np.asarray(points_a, dtype=np.float64).reshape(-1, 2), relief)
    px, front = view_b.project(np.nan_to_num(P))
    px[~(ok & front)] = np.nan
    return px


def check_relief(relief: Relief, views: list[View], width: int, height: int) -> None:
    """Refuse a relief too steep for the views: self-occlusion, and a ray casting that need not
    converge (:data:`MAX_RELIEF_SLOPE`).

    Raises
    ------
    InvalidInputError
        Naming the slope, the steepest ray and the limit.
    """
    if relief.amplitude < 0 or not math.isfinite(relief.amplitude):
        raise InvalidInputError(f"relief: amplitude {relief.amplitude!r}; expected a number >= 0")
    if not relief.wavelength > 0:
        raise InvalidInputError(f"relief: wavelength {relief.wavelength!r}; expected a number > 0")
    if relief.flat:
        return
    border = np.array([[x, y] for x in np.linspace(-0.5, width - 0.5, 9) for y in np.linspace(-0.5, height - 0.5, 7)])
    worst = 0.0
    for v in views:
        d = v.rays(border)
        worst = max(worst, float(np.max(np.hypot(d[:, 0], d[:, 1]) / np.abs(d[:, 2]))))
    if relief.max_slope * worst >= MAX_RELIEF_SLOPE:
        raise InvalidInputError(f"relief: amplitude {relief.amplitude:g} over a wavelength of {relief.wavelength:g} "
                                f"has slope {relief.max_slope:.3f}; with rays at up to {math.degrees(math.atan(worst)):.0f}"
                                f" degrees from the plane's normal the product must stay below {MAX_RELIEF_SLOPE}")


def render_surface(texture: np.ndarray, view: View, relief: Relief, width: int, height: int, *,
                   max_supersample: int = 4, border: str = "reflect") -> np.ndarray:
    """Render the textured surface into ``view``: ``(height, width[, C])`` float32, as
    :func:`homog_cli.synthetic.render.render_view` renders the plane (supersampled at least 2x2,
    more where the texture is minified, with a Gaussian prefilter beyond ``max_supersample``, and
    box-filtered onto the output grid), but through the view's lens and onto the relief."""
    import cv2

    # Minification: the largest singular value of the view -> texture Jacobian over a 9x9 grid.
    gx, gy = np.meshgrid(np.linspace(0, width - 1, 9), np.linspace(0, height - 1, 9))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    eps = 0.5
    p0 = surface_points(view, pts, relief)[0][:, :2]
    jx = (surface_points(view, pts + [eps, 0], relief)[0][:, :2] - p0) / eps
    jy = (surface_points(view, pts + [0, eps], relief)[0][:, :2] - p0) / eps
    J = np.nan_to_num(np.stack([jx, jy], axis=2), nan=0.0, posinf=1e6, neginf=-1e6)
    minif = float(min(np.linalg.svd(J, compute_uv=False)[:, 0].max(), 1e6))
    s = int(min(max_supersample, max(2, math.ceil(minif))))
    src = texture.astype(np.float32)
    residual = minif / s
    if residual > 1.0:
        sigma = min(4.0, 0.5 * math.sqrt(residual**2 - 1.0))
        src = cv2.GaussianBlur(src, (0, 0), sigma, borderType=cv2.BORDER_REFLECT101)
    # The fine grid's centres sit at (x + 0.5) / s - 0.5 in view coordinates, so that a block's mean
    # centre is the view pixel's centre.
    fx = (np.arange(width * s) + 0.5) / s - 0.5
    fy = (np.arange(height * s) + 0.5) / s - 0.5
    out_rows = []
    rows_per = max(1, 2_000_000 // (width * s))  # fine rows per chunk: bounded memory
    mode = cv2.BORDER_REFLECT101 if border == "reflect" else cv2.BORDER_CONSTANT
    for r0 in range(0, height * s, rows_per):
        yy, xx = np.meshgrid(fy[r0:r0 + rows_per], fx, indexing="ij")
        P, ok = surface_points(view, np.stack([xx.ravel(), yy.ravel()], axis=1), relief)
        mx = np.where(ok, P[:, 0], -1e6).reshape(xx.shape).astype(np.float32)
        my = np.where(ok, P[:, 1], -1e6).reshape(xx.shape).astype(np.float32)
        out_rows.append(cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=mode, borderValue=0))
    fine = np.concatenate(out_rows, axis=0)
    return cv2.resize(fine, (width, height), interpolation=cv2.INTER_AREA)
