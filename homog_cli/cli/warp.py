"""``homog warp``: warp an image by a homography."""

from __future__ import annotations

import click

import json

from ._common import _check_outputs, log, main, write_image_output, wrote
from .options import READING, configured, interpolation_option, json_option


def _parse_size(text):
    from ..errors import InvalidInputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise InvalidInputError(f"--size: expected WIDTHxHEIGHT such as 640x480, got {text!r}") from exc
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"--size: expected positive sizes, got {text!r}")
    return w, h


#: World-file extensions by image format (ESRI's convention: the format's first and last letters
#: and "w"; .wld otherwise).
_WORLD = {".png": ".pgw", ".jpg": ".jgw", ".jpeg": ".jgw", ".tif": ".tfw", ".tiff": ".tfw", ".bmp": ".bpw",
          ".webp": ".wld"}


def canvas_offset(H, H_out) -> tuple[float, float]:
    """Where the output's pixel (0, 0) lies in the frame H maps into: ``H_out = T @ H`` with T a
    translation by minus that point."""
    import numpy as np

    T = np.asarray(H_out, float) @ np.linalg.inv(np.asarray(H, float))
    T = T / T[2, 2]
    return -float(T[0, 2]), -float(T[1, 2])


def world_file_text(offset) -> str:
    """The six lines of a world file (A, D, B, E, C, F) of an output whose upper-left pixel's
    centre lies at ``offset`` of the frame H maps into: one frame unit a pixel, y down."""
    ox, oy = offset
    return "".join(f"{v:.10g}\n" for v in (1.0, 0.0, 0.0, 1.0, ox, oy))


@main.command()
@click.argument("image", type=str)
@click.option("--H", "h_path", required=True, type=str,
              help="Homography: JSON with an 'H' key (as homog estimate writes), a 3x3 text file or a .npy.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output image.")
@click.option("--ref", type=str, default=None,
              help="Warp into this image's frame (its size); a georeferenced raster: into its grid (a GeoTIFF "
                   "for -o .tif).")
@click.option("--size", type=str, default=None, help="Output size WIDTHxHEIGHT.")
@click.option("--inverse", is_flag=True, help="Warp by the inverse of H (b into a).")
@click.option("--world-file", is_flag=True,
              help="Also write the output's offset in H's frame as a world file beside it (.pgw, .jgw, .tfw).")
@json_option
@interpolation_option
@configured(READING, seed=False)
def warp(image, h_path, output, ref, size, inverse, world_file, as_json, interpolation, cfg):
    """Warp IMAGE by a homography into --ref's frame, a --size, or its own bounding canvas.

    The output has an alpha channel marking valid pixels when its format has one (PNG, TIFF,
    WebP), and the input's bands and bit depth. Into its own bounding canvas the output's origin
    moves: --json prints the H from IMAGE's pixels into the output's and the offset, --world-file
    writes it beside the output.
    """
    from pathlib import Path

    import numpy as np

    from ..errors import InvalidInputError
    from ..io import atomic_write_text, georeferenced_info, read_homography, read_image
    from ..compose import warp_to_canvas

    if ref and size:
        raise InvalidInputError("--ref and --size: give one of them, not both")
    if world_file and output == "-":
        raise InvalidInputError("--world-file goes beside the output: give -o FILE, not -o -")
    world = Path(output).with_suffix(_WORLD.get(Path(output).suffix.lower(), ".wld")) if world_file else None
    _check_outputs(output, world, inputs=(image, ref, h_path))
    H = read_homography(h_path)
    if inverse:
        H = np.linalg.inv(H)
    max_pixels, ignore_orientation = cfg.pipeline.max_pixels, cfg.pipeline.ignore_orientation
    info = georeferenced_info(ref) if ref else None
    if info is not None and Path(output).suffix.lower() in (".tif", ".tiff"):
        return _warp_geo(image, H, info, output, cfg)
    img = read_image(image, max_pixels, ignore_orientation=ignore_orientation)
    out_size = _parse_size(size) if size else None
    if info is not None:  # a picture in the reference's pixel grid
        out_size = (info.width, info.height)
        if info.width * info.height > max_pixels:
            raise InvalidInputError(f"{ref} is {info.width}x{info.height}: a picture of its whole grid is more than "
                                    f"--max-pixels ({max_pixels:.3g}); write a GeoTIFF instead (-o OUT.tif), which "
                                    "holds the photo's footprint only")
    elif ref:
        r = read_image(ref, max_pixels, ignore_orientation=ignore_orientation)
        out_size = (r.shape[1], r.shape[0])
    out, H_out = warp_to_canvas(img, H, out_size, interpolation=interpolation, max_pixels=max_pixels)
    write_image_output(output, out)
    offset = canvas_offset(H, H_out) if out_size is None else (0.0, 0.0)
    if world is not None:
        atomic_write_text(world, world_file_text(offset))
        wrote(world, "the output's offset in H's frame")
    d = {"output": output, "size": [int(out.shape[1]), int(out.shape[0])], "H": H_out.tolist(),
         "offset": [round(offset[0], 9), round(offset[1], 9)],
         "interpolation": interpolation, "world_file": str(world) if world else None}
    if as_json and output != "-":
        click.echo(json.dumps(d, indent=2, sort_keys=True))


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
    log.info("%s: %d blocks of the reference's grid (window %s)", output, done["blocks"], done["window"])
    wrote(output, f"{info.width}x{info.height}, EPSG {info.epsg}, {bands.shape[0]} band(s) {bands.dtype} + alpha")
