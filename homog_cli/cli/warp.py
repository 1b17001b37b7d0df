"""``homog warp``: warp an image by a homography."""

from __future__ import annotations

import click

from ._common import _check_outputs, log, main, say, write_image_output
from .options import READING, configured, interpolation_option


def _parse_size(text):
    from ..errors import InvalidInputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise InvalidInputError(f"--size: expected WIDTHxHEIGHT such as 640x480, got {text!r}") from exc
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"--size: expected positive sizes, got {text!r}")
    return w, h


@main.command()
@click.argument("image", type=str)
@click.option("--H", "h_path", required=True, type=str,
              help="Homography: JSON with an 'H' key (as homog estimate writes), a 3x3 text file or a .npy.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output image.")
@click.option("--ref", type=str, default=None, help="Warp into this image's frame (its size).")
@click.option("--size", type=str, default=None, help="Output size WIDTHxHEIGHT.")
@click.option("--inverse", is_flag=True, help="Warp by the inverse of H (b into a).")
@interpolation_option
@configured(READING, seed=False)
def warp(image, h_path, output, ref, size, inverse, interpolation, cfg):
    """Warp IMAGE by a homography into --ref's frame, a --size, or its own bounding canvas.

    The output has an alpha channel marking valid pixels when its format has one (PNG, TIFF, WebP).
    """
    import numpy as np

    from ..errors import InvalidInputError
    from ..io import read_homography, read_image
    from ..compose import warp_to_canvas

    if ref and size:
        raise InvalidInputError("--ref and --size: give one of them, not both")
    _check_outputs(output, inputs=(image, ref, h_path))
    H = read_homography(h_path)
    if inverse:
        H = np.linalg.inv(H)
    max_pixels, ignore_orientation = cfg.pipeline.max_pixels, cfg.pipeline.ignore_orientation
    img = read_image(image, max_pixels, ignore_orientation=ignore_orientation)
    out_size = _parse_size(size) if size else None
    if ref:
        r = read_image(ref, max_pixels, ignore_orientation=ignore_orientation)
        out_size = (r.shape[1], r.shape[0])
    rgba, H_out = warp_to_canvas(img, H, out_size, interpolation=interpolation, max_pixels=max_pixels)
    write_image_output(output, rgba)
    log.info("wrote %s (%dx%d); H into the output: %s", output, rgba.shape[1], rgba.shape[0], H_out.tolist())
    if output != "-":  # stdout holds the image
        say(f"wrote {output} ({rgba.shape[1]}x{rgba.shape[0]})")
