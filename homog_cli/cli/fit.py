"""``homog fit`` and ``homog match``: correspondences in, H out; images in, correspondences out."""

from __future__ import annotations

import click

from ._common import (_check_outputs, bound_line, format_H, log, main, raise_if_fails, report_verdict, say,
                      write_or_print_json, wrote)
from .options import FEATURES, READING, ROBUST, VERDICT, configured, fail_on_option, json_option


def _summary_fit(result, quality) -> str:
    rmse = result.to_dict(include_inliers=False)["rmse"]
    unc = result.corner_uncertainty
    return (f"{format_H(result.H)}  # maps a to b\n"
            f"inliers: {result.n_inliers} / {result.inliers.size} ({100 * result.inlier_ratio:.1f}%)"
            f" at {result.config.threshold:g} px, rmse {rmse:.3f} px\n"
            f"{bound_line(quality.metrics)}\n"
            f"corner uncertainty (noise, 1 sigma): {'n/a' if unc is None else f'{unc:.3f} px'}\n"
            f"iterations: {result.iterations}, local optimisations: {result.local_optimisations}, "
            f"time: {result.timings['total']:.1f} ms ({result.config.method})")


@main.command()
@click.argument("matches", nargs=-1, required=True, type=str)
@configured(ROBUST, VERDICT)
@json_option
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the result here: .json (all of it), .txt (H as 3x3 text), .npy (H), - (JSON on stdout).")
@fail_on_option
def fit(matches, cfg, seed, as_json, output, fail_on):
    """Fit a homography to correspondences.

    MATCHES is one file of rows x_a y_a x_b y_b [score] (CSV, TSV or whitespace-separated, header
    x_a,y_a,x_b,y_b[,score] optional; or .npy of shape (N, 4|5); - for stdin), or two files of
    points x y, one per image, row k of the first matching row k of the second.

    The verdict is the one homog estimate gives (without the photometric check: no images), on
    the inliers' region of a. Exit 0 with an ok or suspect H (1 for suspect with --fail-on
    suspect), 1 when no supported model was found, 2 for unreadable input or bad usage.
    """
    import numpy as np

    from ..errors import EstimationError, InvalidInputError
    from ..io import check_result_path, read_matches, read_points
    from ..quality import assess
    from ..robust import find_homography

    _check_outputs(output, inputs=matches)
    check_result_path(output)
    if len(matches) == 1:
        src, dst, scores = read_matches(matches[0])
    elif len(matches) == 2:
        src, dst, scores = read_points(matches[0]), read_points(matches[1]), None
        if len(src) != len(dst):
            raise InvalidInputError(f"{matches[0]} holds {len(src)} points and {matches[1]} {len(dst)}: "
                                    "expected the same number (row k of one matches row k of the other)")
    else:
        raise InvalidInputError(f"fit: expected one matches file or two point files, got {len(matches)} files")
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    result = find_homography(src, dst, scores=scores, rng=seed, config=cfg.robust)
    quality = assess(result, src, result.region, config=cfg.quality, points_b=dst, rng=seed)
    from ..io import code_version

    d = result.to_dict()
    d["config"] = cfg.to_dict()
    d["version"] = code_version()  # the code that made it (the solver layer knows only the release)
    d.update(verdict=quality.verdict, reasons=list(quality.reasons), quality=quality.metrics,
             error_bound_px=quality.metrics["error_bound_px"],
             overlap_error_bound_px=quality.metrics["overlap_error_bound_px"])
    if quality.verdict == "failed":
        # As homog estimate: the JSON says why, with no H; no .txt or .npy matrix is written.
        d["H"] = None
        json_out = output if output == "-" or (output or "").lower().endswith(".json") else None
        write_or_print_json(d, json_out, as_json)
        raise EstimationError("fit failed: " + "; ".join(quality.reasons), n_points=int(result.inliers.size),
                              n_inliers=result.n_inliers)
    report_verdict(quality, output, fail_on)
    if not write_or_print_json(d, output, as_json):
        say(_summary_fit(result, quality) + f"\nverdict: {d['verdict']}"
            + (f" ({'; '.join(d['reasons'])})" if d["reasons"] else ""),
            essential=None if output else format_H(result.H))
    raise_if_fails(quality, fail_on)


@main.command("match")
@click.argument("image_a", type=str)
@click.argument("image_b", type=str)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the matches here: .csv or .tsv (header x_a,y_a,x_b,y_b,score) or .npy (an (N, 5) "
                   "array); default or - : CSV on stdout.")
@configured(FEATURES, READING, seed=False)
def match_cmd(image_a, image_b, output, cfg):
    """Detect and match features; write putative matches as the CSV that `homog fit` reads."""
    from ..errors import InvalidInputError
    from ..features import to_grey
    from ..io import (
        MATCH_FORMATS,
        check_not_an_input,
        is_sink,
        check_output_file,
        format_matches,
        read_image,
        write_matches,
    )
    from ..pipeline import match_pair

    if output and output != "-":
        from pathlib import Path

        check_not_an_input(output, (image_a, image_b))
        if Path(output).suffix.lower() not in MATCH_FORMATS and not is_sink(output):
            raise InvalidInputError(f"{output}: unknown matches format; expected one of {', '.join(MATCH_FORMATS)}, "
                                    "or - for CSV on standard output")
        check_output_file(output)
    a = read_image(image_a, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    b = read_image(image_b, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    (ga, ma), (gb, mb) = to_grey(a), to_grey(b)
    ka, kb, m, _ = match_pair(ga, gb, cfg, cfg.features.detector, (ma, mb))
    src, dst = ka.points[m.idx_a], kb.points[m.idx_b]
    log.info("%d and %d features, %d matches", len(ka), len(kb), len(m))
    if output and output != "-":
        write_matches(output, src, dst, m.score)
        wrote(output, f"{len(m)} matches")
    else:
        click.echo(format_matches(src, dst, m.score), nl=False)
