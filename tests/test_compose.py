"""Warps land on the pixel-centre convention of homog_cli.geometry: an output pixel p shows the
input at H^-1 p, to hundredths of a pixel, through every path that warps pixels (into a given
size, into an image's own bounding canvas, into a mosaic). A linear ramp makes it measurable:
bilinear interpolation reproduces a linear function exactly, so the value at p says where it was
sampled."""

import numpy as np
import pytest

from homog_cli.compose import compose_mosaic, warp_image, warp_to_canvas
from homog_cli.geometry import apply_homography

SLOPE = (0.9, 0.25)  # grey levels per px in x and y
H = np.array([[0.97, 0.05, 12.0], [-0.04, 1.02, 7.5], [2e-5, -1e-5, 1.0]])


def _ramp(w: int = 240, h: int = 180, dtype=np.float32) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return (10.0 + SLOPE[0] * xs + SLOPE[1] * ys).astype(dtype)


def _position_error(out: np.ndarray, H_out: np.ndarray, valid: np.ndarray, src: np.ndarray) -> float:
    """Mean signed offset (px, along the ramp's gradient) between where each valid output pixel
    was sampled and where H_out^-1 puts it in ``src``; pixels whose source lies within 2 px of the
    border are left out (interpolation there meets the border). The expected value is ``src``
    interpolated bilinearly in floating point at H_out^-1 p: for a float ramp the ramp itself, for
    an 8-bit one what its rounded grey levels give (their rounding is not zero on average)."""
    import cv2

    h, w = out.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w]
    p = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    q = apply_homography(np.linalg.inv(H_out), p)
    inside = ((q[:, 0] > 2) & (q[:, 0] < src.shape[1] - 3) & (q[:, 1] > 2) & (q[:, 1] < src.shape[0] - 3)
              & valid.ravel())
    maps = q.astype(np.float32).reshape(h, w, 2)
    expected = cv2.remap(src.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR).reshape(-1)
    got = out.reshape(-1).astype(np.float64)
    assert inside.sum() > 10_000
    return float(np.mean(got[inside] - expected[inside]) / np.hypot(*SLOPE))


def test_warp_image_samples_at_the_inverse_map_of_each_pixel_centre():
    img = _ramp()
    out, mask = warp_image(img, H, (260, 200))
    err = _position_error(out, H, mask > 0, img)
    assert abs(err) < 0.001, err  # measured 5e-9 px (float32)


def test_warp_to_its_own_canvas_keeps_the_convention():
    img = _ramp()
    rgba, H_out = warp_to_canvas(img, H)
    assert rgba.shape[2] == 2  # grey in, grey (+ alpha) out
    err = _position_error(rgba[..., 0], H_out, rgba[..., -1] > 0, img)
    assert abs(err) < 0.001, err  # measured 5e-9 px (float32)


@pytest.mark.parametrize("blend", ["feather", "none"])
def test_a_mosaic_places_each_image_by_its_transform(blend):
    # 8-bit, as mosaics are: rounding to whole grey levels averages out over the pixels.
    img = np.clip(np.rint(_ramp(dtype=np.float64)), 0, 255).astype(np.uint8)
    pano, T = compose_mosaic([img], [H], blend=blend)
    assert pano.shape[2] == 2  # grey + alpha
    err = _position_error(pano[..., 0], T @ H, pano[..., -1] > 0, img)
    assert abs(err) < 0.005, err  # measured -0.0005 px
