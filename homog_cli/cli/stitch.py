"""``homog stitch``: many images of a plane into one mosaic."""

from __future__ import annotations

import click

from ._common import _check_outputs, _Progress, log, main, say, write_image_output, write_or_print_json, wrote
from .options import (FEATURES, PIPELINE, READING, ROBUST, STITCH, VERDICT, configured, fail_on_option, json_option,
                      reference_option, scheduler_option, workers_option)


@main.command()
@click.argument("images", nargs=-1, required=True, type=str, is_eager=True)  # before --ref, which names one
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output mosaic (PNG: RGBA).")
@click.option("--ref", "reference", type=str, default=None, callback=reference_option,
              help="Reference image (a path given above, or its index); default the best connected.")
@click.option("--partial", is_flag=True, help="Stitch the connected images and skip the others.")
@click.option("--georef", "georef_path", type=str, default=None,
              help="A georeferenced raster (GeoTIFF with a CRS): the mosaic is placed on it and written in its "
                   "grid and CRS, block by block, to a .tif -o (a COG). Needs the geo extra.")
@json_option
@click.option("--report", type=click.Path(dir_okay=False), default=None, help="Write the JSON report here.")
@workers_option
@scheduler_option
@fail_on_option
@configured(STITCH, FEATURES, PIPELINE, READING, ROBUST, VERDICT)
def stitch(images, output, reference, partial, georef_path, as_json, report, workers, scheduler, fail_on, cfg, seed):
    """Stitch two or more IMAGES of a plane into one mosaic.

    Pairwise homographies from the pipeline (every pair of up to 13 images; above, the pairs the
    images' features vote for, plus those the verified pairs place over each other), the
    reference chosen (--ref, default the best connected), the others chained to it along a
    maximum spanning tree of verified inlier counts, then every transform adjusted jointly over
    every verified pair so that loops close. A pair joins the mosaic only with the verdict ok
    (its error bound under --max-error). With --partial, images left out make the result suspect:
    --fail-on suspect then exits 1 (after writing the mosaic and the report).
    """
    from ..errors import CanvasError, EstimationError, InvalidInputError, StitchError
    from ..io import load_images
    from ..mosaic import StitchReport, describe_best, stitch_images
    from ..mosaic.registration import best_pair

    if len(images) < 2:
        raise InvalidInputError(f"stitch: expected at least two images, got {len(images)}")
    if output == "-" and (as_json or report == "-"):
        raise InvalidInputError("-o - writes the mosaic to stdout: the report then needs --report FILE, not "
                                "--json or --report -")
    _check_outputs(output, report, inputs=(*images, georef_path))
    from pathlib import Path

    from ..io import geo_available

    tif = Path(output).suffix.lower() in (".tif", ".tiff")
    if georef_path and not tif:
        raise InvalidInputError(f"--georef: the mosaic goes to a GeoTIFF (-o MOSAIC.tif), not {output}")
    if georef_path and not geo_available():
        raise InvalidInputError("--georef needs homog[geo]: pip install 'homog[geo]'")
    # A .tif mosaic above the canvas guard is written block by block (with the geo extra).
    raster = output if tif and geo_available() else None
    loaded = load_images(images, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    pics = [li.pixels for li in loaded]
    bar = _Progress(0, "stitch", unit="pairs", every=50, count="verified")
    try:
        result = stitch_images(pics, cfg, reference=reference, partial=partial, names=list(images), rng=seed,
                               progress=bar, workers=workers, scheduler=scheduler, raster=raster,
                               ref_raster=georef_path)
    except (StitchError, CanvasError) as exc:
        bar.close()
        # The report is what explains a failure: write it (every pair's verdict), no mosaic.
        write_or_print_json(StitchReport.failed(exc, cfg, seed).to_dict(), report, as_json, json_only=True)
        if not isinstance(exc, StitchError):
            raise  # the registration worked, the canvas cannot be made (too large, a horizon)
        on_ref = f" and does not register onto {georef_path}" if georef_path else ""
        for u in exc.unconnected:
            why = describe_best(u["best"]) + (f"; onto the reference: {u['reference']}" if u.get("reference") else "")
            click.echo(f"homog: {u['image']} connects to no other image{on_ref} ({why})", err=True)
        every = len(exc.unconnected) == len(images)
        raise EstimationError(f"{len(exc.unconnected)} of {len(images)} images connect to no other{on_ref}: "
                              + ", ".join(u["image"] for u in exc.unconnected)
                              + (" (no two images connect: nothing to stitch)" if every and not georef_path
                                 else " (nothing to stitch)" if every else " (--partial stitches the rest)")) from exc
    bar.close()
    pano = result.pano
    if pano is not None:
        write_image_output(output, pano)
    else:
        wrote(output, f"{result.canvas[0]}x{result.canvas[1]}, block by block")
    d = StitchReport.ok(result, cfg, seed, output, list(images), [li.to_dict() for li in loaded]).to_dict()
    for name in d["skipped"]:
        best = best_pair(images.index(name), d["pairs"], list(images))
        on_ref = f" and does not register onto {georef_path}" if georef_path else ""
        log.warning("skipped %s: it connects to no other image%s (%s)", name, on_ref, describe_best(best))
    if not write_or_print_json(d, report, as_json, json_only=True) and output != "-":
        say(f"stitched {len(result.used)} of {len(images)} images ({d['canvas'][0]}x{d['canvas'][1]}), reference "
            f"{images[result.reference]}" + (f"; skipped {', '.join(d['skipped'])}" if d["skipped"] else ""))
    if fail_on == "suspect" and d["skipped"]:
        raise EstimationError(f"suspect (--fail-on suspect): {len(d['skipped'])} of {len(images)} images left out: "
                              + ", ".join(d["skipped"]))
