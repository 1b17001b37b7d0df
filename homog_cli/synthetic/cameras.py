"""The cameras of a synthetic pair: two views of the textured plane drawn from a preset's ranges
(:func:`_draw_rig`), and the standing panel that gives some scenes a second plane
(:func:`_add_panel`). World frame: the texture's pixels on the plane z = 0."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..geometry import apply_homography, homography_from_plane
from .render import TEXTURES, _intrinsics, _look_at, _plane_to_image, load_texture, render_view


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


@dataclass(frozen=True)
class _Rig:
    """Two cameras looking at the textured plane z = 0 (world frame: the texture's pixels),
    camera a nearly frontal, and what follows: each camera's texture -> image homography and
    ``H`` (a -> b) from the plane in camera a's frame."""

    K_a: np.ndarray
    K_b: np.ndarray
    R_aw: np.ndarray
    t_aw: np.ndarray
    R_bw: np.ndarray
    t_bw: np.ndarray
    H_ta: np.ndarray
    H_tb: np.ndarray
    H: np.ndarray
    R_ba: np.ndarray
    t_ba: np.ndarray
    n_a: np.ndarray
    d_a: float
    target: np.ndarray


def _draw_rig(gen, preset, width: int, height: int, tex_shape) -> _Rig:
    """A pair of cameras with the tilt, roll and scale of ``preset`` (a ScenePreset), whose views see the plane in
    front of them and overlap by at least the preset's ``min_overlap``.

    Raises
    ------
    InvalidInputError
        No such pair in 100 draws.
    """
    f_a = width * gen.uniform(1.0, 1.4)
    f_b = width * gen.uniform(*preset.focal_b)
    K_a, K_b = _intrinsics(f_a, width, height), _intrinsics(f_b, width, height)
    target = np.array([tex_shape[1] / 2, tex_shape[0] / 2, 0.0])
    ex, ey, ez = np.eye(3)
    for _attempt in range(100):
        # Camera a: nearly frontal at the distance where one texture pixel is about one pixel.
        dist_a = f_a * gen.uniform(*preset.distance_a)
        tilt_a = math.radians(gen.uniform(0, preset.max_tilt / 4))
        az_a = gen.uniform(0, 2 * math.pi)
        C_a = target + dist_a * np.array([math.sin(tilt_a) * math.cos(az_a), math.sin(tilt_a) * math.sin(az_a),
                                          -math.cos(tilt_a)])
        R_aw, t_aw = _look_at(C_a, target, math.radians(gen.uniform(-5, 5)))
        # Camera b: orbit the (slightly shifted) target with the preset's tilt, roll and scale.
        shift = np.array([gen.uniform(-0.1, 0.1) * width, gen.uniform(-0.1, 0.1) * height, 0.0])
        tilt_b = math.radians(gen.uniform(preset.min_tilt, preset.max_tilt))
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
        if (_in_front(H_ta, width, height) and _in_front(H_tb, width, height)
                and _overlap(H, width, height) >= preset.min_overlap):
            break
    else:  # pragma: no cover - the presets leave ample room
        raise InvalidInputError(f"preset {preset.name!r}: could not draw a pair of cameras that overlap")
    return _Rig(K_a, K_b, R_aw, t_aw, R_bw, t_bw, H_ta, H_tb, H, R_ba, t_ba, n_a, d_a, target)


def _add_panel(gen, rig: _Rig, view_a, view_b, width: int, height: int) -> dict | None:
    """Paint a standing panel into both views: its foot on the main plane near the target, leaning
    towards the cameras (negative world Z), with a texture of its own. Returns its homography and
    plane (``{"H", "n_a", "d_a"}``), or None when no placement is in front of both cameras."""
    ez = np.eye(3)[2]
    target = rig.target
    R_aw, t_aw, R_bw, t_bw = rig.R_aw, rig.t_aw, rig.R_bw, rig.t_bw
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
        return None
    H2a = _plane_to_image(rig.K_a, R_aw, t_aw, o2, u2, v2)
    H2b = _plane_to_image(rig.K_b, R_bw, t_bw, o2, u2, v2)
    n2_a = R_aw @ np.cross(u2, v2)
    d2_a = float(-n2_a @ (R_aw @ o2 + t_aw))
    mask_tex = np.zeros(tex2.shape[:2], np.float32)
    mask_tex[: int(panel_h), : int(panel_w)] = 255.0
    for view, H2v in ((view_a, H2a), (view_b, H2b)):
        m = render_view(mask_tex, H2v, width, height, border="zero") / 255.0
        p = render_view(tex2, H2v, width, height)
        view[:] = view * (1 - m[..., None]) + p * m[..., None]
    return {"H": homography_from_plane(rig.K_a, rig.K_b, rig.R_ba, rig.t_ba, n2_a, d2_a), "n_a": n2_a, "d_a": d2_a}
