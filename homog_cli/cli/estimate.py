"""``homog estimate``: the main job, H between two images."""

from __future__ import annotations

import click

from ._common import (_check_outputs, _correspondences, bound_line, format_H, main, raise_if_fails, report_verdict,
                      say, write_image_output, write_or_print_json, wrote)
from .options import (FEATURES, PIPELINE, READING, ROBUST, VERDICT, bands_option, configured, fail_on_option,
                      json_option, overlay_mode_option)


def _summary_pair(pair) -> str:
    r = pair.robust
    unc = r.corner_uncertainty
    reasons = "" if not pair.quality.reasons else "\n  - " + "\n  - ".join(pair.quality.reasons)
    photo = pair.quality.metrics.get("photometric")
    return (f"{format_H(r.H)}  # maps a to b\n"
            f"verdict: {pair.verdict}{reasons}\n"
            f"{bound_line(pair.quality.metrics)}\n"
            f"features: {pair.n_features_a} / {pair.n_features_b} ({pair.detector}), "
            f"{_correspondences(pair)}: {pair.n_matches}, "
            f"inliers: {r.n_inliers} ({100 * r.inlier_ratio:.1f}%)\n"
            f"corner uncertainty (noise, 1 sigma): {'n/a' if unc is None else f'{unc:.3f} px'}"
            + ("" if photo is None else f", photometric agreement: {photo['score']:.2f}") + "\n"
            f"time: {pair.timings['total']:.0f} ms" + (" (escalated)" if pair.escalated else ""))


@main.command()
@click.argument("image_a", type=str)
@click.argument("image_b", type=str)
@configured(FEATURES, PIPELINE, READING, ROBUST, VERDICT)
@json_option
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the result here: .json (all of it), .txt (H as 3x3 text), .npy (H), - (JSON on stdout).")
@click.option("--draw-matches", type=click.Path(dir_okay=False), default=None, help="PNG of inliers and outliers.")
@click.option("--max-draw", type=click.IntRange(1), default=300, show_default=True,
              help="Correspondences drawn at most by --draw-matches (chosen evenly).")
@click.option("--overlay", "overlay_path", type=click.Path(dir_okay=False), default=None,
              help="PNG of B with A warped into it (a georeferenced B: the reference as registered, whole when it "
                   "fits --max-pixels).")
@overlay_mode_option
@click.option("--warped", type=click.Path(dir_okay=False), default=None, help="A warped into B's frame.")
@click.option("--gcps", "gcps_path", type=click.Path(dir_okay=False), default=None,
              help="With a georeferenced IMAGE_B: ground control points of IMAGE_A, .points (QGIS's "
                   "georeferencer) or .txt (gdal_translate -gcp options). Needs the geo extra.")
@click.option("--bands", default=None, metavar="R[,G,B]", callback=bands_option,
              help="With a georeferenced IMAGE_B: the band (or three bands) registration renders, 1-based.")
@fail_on_option
def estimate(image_a, image_b, cfg, seed, as_json, output, draw_matches, max_draw, overlay_path, overlay_mode,
             warped, gcps_path, bands, fail_on):
    """Estimate the homography mapping IMAGE_A to IMAGE_B.

    Exit 0 when H was found with verdict ok or suspect (1 for suspect with --fail-on suspect),
    1 when estimation failed, 2 for unreadable input or bad usage. A suspect result writes one
    line on stderr saying why.
    """
    from pathlib import Path

    from ..errors import EstimationError, InvalidInputError
    from ..georef import read_pair
    from ..io import check_result_path, geo_available
    from ..pipeline import align_pair

    _check_outputs(output, draw_matches, overlay_path, warped, gcps_path, inputs=(image_a, image_b))
    check_result_path(output)
    if gcps_path and gcps_path != "-" and Path(gcps_path).suffix.lower() not in (".points", ".txt"):
        raise InvalidInputError(f"--gcps {gcps_path}: expected a .points file (QGIS's georeferencer) or a .txt "
                                "(gdal_translate -gcp options)")
    flag = "--gcps" if gcps_path else ("--bands" if bands else None)
    if flag and not geo_available():
        raise InvalidInputError(f"{flag} needs homog[geo]: pip install 'homog[geo]'")
    a, read_a, ref = read_pair(image_a, image_b, cfg)
    if ref.georeferenced:
        pictures = dict(draw_matches=draw_matches, max_draw=max_draw, overlay_path=overlay_path,
                        overlay_mode=overlay_mode, warped=warped)
        return _estimate_geo(a, read_a, image_a, image_b, ref.info, cfg, seed, as_json, output, gcps_path, bands,
                             fail_on, pictures)
    if flag:
        raise InvalidInputError(f"{flag}: IMAGE_B {image_b} is not a georeferenced raster (a GeoTIFF with a CRS)")
    b = ref.pixels
    try:
        pair = align_pair(a, b, cfg, rng=seed)
    except EstimationError as exc:
        if getattr(exc, "overlap", None):
            from ..pipeline import no_overlap_message

            raise EstimationError(no_overlap_message(exc.overlap, image_a, image_b)) from exc  # its counts in it
        raise
    d = pair.to_dict()
    # H is in the frames the user sees: say what reading did to each image.
    d.update(image_a=image_a, image_b=image_b, images={"a": read_a, "b": ref.read})
    if pair.verdict == "failed":
        # The JSON says why it failed ("H": null; the rejected candidates are under "attempts");
        # a .txt or .npy output would be a matrix, so none is written.
        json_out = output if output == "-" or (output or "").lower().endswith(".json") else None
        write_or_print_json(d, json_out, as_json)
        raise pair.error(image_a, image_b)
    _pictures(a, b, pair, cfg, draw_matches=draw_matches, max_draw=max_draw, overlay_path=overlay_path,
              overlay_mode=overlay_mode, warped=warped)
    report_verdict(pair.quality, output, fail_on)
    if not write_or_print_json(d, output, as_json):
        say(_summary_pair(pair), essential=None if output else format_H(pair.H))
    raise_if_fails(pair.quality, fail_on)


def _pictures(a, b, pair, cfg, *, draw_matches, max_draw, overlay_path, overlay_mode, warped, H=None, frame="b's frame"):
    """The pictures a user checks a result with: matches drawn, an overlay, a warped into b's frame
    (``b`` is what was registered: image b, or the reference's registered window)."""
    H = pair.H if H is None else H
    if draw_matches:
        from ..features import draw_matches as draw

        picture, drawn = draw(a, b, pair.points_a, pair.points_b, pair.robust.inliers, max_lines=max_draw)
        write_image_output(draw_matches, picture, f"{drawn} of {len(pair.points_a)} correspondences (--max-draw)")
    if overlay_path:
        from ..compose import overlay

        write_image_output(overlay_path, overlay(a, b, H, mode=overlay_mode), f"{overlay_mode} of a on {frame}")
    if warped:
        # With alpha like ``homog warp``: alpha marks the pixels that A covers.
        from ..compose import warp_to_canvas

        rgba, _ = warp_to_canvas(a, H, (b.shape[1], b.shape[0]), max_pixels=cfg.pipeline.max_pixels)
        write_image_output(warped, rgba, f"a in {frame}")


def _estimate_geo(photo, images_a, image_a, image_b, info, cfg, seed, as_json, output, gcps_path, bands, fail_on,
                  pictures):
    """``homog estimate PHOTO REF.tif``: H onto the reference's pixels, and its CRS."""
    from ..errors import EstimationError
    from ..georef import align_to_reference, geo_result
    from ..io import atomic_write_text, gcp_text

    g = align_to_reference(photo, image_b, cfg, rng=seed, bands=bands)
    d = geo_result(g.pair.to_dict(), g)
    d.update(image_a=image_a, image_b=image_b, images={"a": images_a, "b": info.to_dict()})
    if d["verdict"] == "failed":
        json_out = output if output == "-" or (output or "").lower().endswith(".json") else None
        write_or_print_json(d, json_out, as_json)
        raise EstimationError(d.get("error") or g.pair.failure(image_a, image_b))
    if gcps_path:
        from pathlib import Path

        fmt = "points" if Path(gcps_path).suffix.lower() == ".points" else "gdal"
        atomic_write_text(gcps_path, gcp_text(g.gcps(), fmt, info.crs))
        wrote(gcps_path, f"{len(g.gcps())} ground control points")
    if pictures["draw_matches"] or pictures["overlay_path"] or pictures["warped"]:
        # Drawn on the reference as it was registered: the whole of one within --max-pixels,
        # else the window the photo was placed in, at the scale it was read.
        view, Hv = g.view(image_b, cfg.pipeline.max_pixels, bands)
        whole = tuple(g.window) == (0, 0, info.width, info.height) and g.scale == 1
        frame = "the reference" if whole else (f"the reference's window {tuple(g.window)} at scale {g.scale:.3g}")
        _pictures(photo, view, g.pair, cfg, H=Hv, frame=frame, **pictures)
    report_verdict(g.pair.quality, output, fail_on)
    if not write_or_print_json(d, output, as_json):
        b, ob = g.bounds_ground()
        corners = "\n".join(f"  {x:.3f}, {y:.3f}" for x, y in d["geo"]["corners_crs"])
        say(f"{format_H(g.H)}  # maps a to the reference's pixels\n"
            f"verdict: {d['verdict']}\n"
            f"reference: {info.width}x{info.height} px, {info.count} band(s) {info.dtype}, EPSG {info.epsg}, "
            f"{info.ground_per_px:g} per px; registered on {d['geo']['window']} at scale {g.scale:.3g}\n"
            f"corners of a in the CRS:\n{corners}\n"
            + (f"error bound: {b:.3f} at the corners, {ob:.3f} over the overlap (95%, ground units)"
               if b is not None else "error bound: n/a"),
            essential=None if output else format_H(g.H))
    raise_if_fails(g.pair.quality, fail_on)
