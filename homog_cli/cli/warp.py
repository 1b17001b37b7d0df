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
    from pathlib import Path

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
    if ref and Path(output).suffix.lower() in (".tif", ".tiff"):
        from ..io import georeferenced_info

        info = georeferenced_info(ref)
        if info is not None:
            return _warp_geo(image, H, info, output, cfg)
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


def _warp_geo(image, H, info, output, cfg):
    """``homog warp PHOTO --H H --ref REF.tif -o OUT.tif``: a Cloud-Optimized GeoTIFF in the
    reference's CRS and grid, the photo's bands and dtype kept, written block by block."""
    import numpy as np

    from ..georef import warp_to_reference
    from ..io import georeferenced_info, load_image, read_bands

    if georeferenced_info(image) is not None:
        bands = read_bands(image)
    else:
        pixels = load_image(image, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation).pixels
        if pixels.ndim == 2:
            bands = pixels[None]
        else:  # OpenCV's BGR(A) -> the R, G, B(, A) band order of a GeoTIFF
            order = [2, 1, 0] + ([3] if pixels.shape[2] == 4 else [])
            bands = np.moveaxis(pixels[..., order], -1, 0)
    done = warp_to_reference(np.ascontiguousarray(bands), H, info, output, max_pixels=cfg.pipeline.max_pixels)
    log.info("wrote %s: %d blocks of the reference's grid (window %s)", output, done["blocks"], done["window"])
    say(f"wrote {output} ({info.width}x{info.height}, EPSG {info.epsg}, {bands.shape[0]} band(s) "
        f"{bands.dtype} + alpha; {done['blocks']} block(s) written)")
