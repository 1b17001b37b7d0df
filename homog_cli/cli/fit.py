"""``homog fit`` and ``homog match``: correspondences in, H out; images in, correspondences out."""

from __future__ import annotations

import sys

import click

from ._common import (
    feature_options,
    handle_errors,
    log,
    main,
    robust_options,
    write_or_print_json,
)


def _summary_fit(result) -> str:
    H = result.H
    rows = "\n".join("  [" + "  ".join(f"{v: .8g}" for v in row) + "]" for row in H)
    rmse = result.to_dict(include_inliers=False)["rmse"]
    unc = result.corner_uncertainty
    return (f"H (maps a to b):\n{rows}\n"
            f"inliers: {result.n_inliers} / {result.inliers.size} ({100 * result.inlier_ratio:.1f}%)"
            f" at {result.config.threshold:g} px, rmse {rmse:.3f} px\n"
            f"corner uncertainty: {'n/a' if unc is None else f'{unc:.3f} px'}\n"
            f"iterations: {result.iterations}, local optimisations: {result.local_optimisations}, "
            f"time: {result.timings['total']:.1f} ms ({result.config.method})")


@main.command()
@click.argument("matches", type=str)
@robust_options
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, help="Write the JSON result here.")
@handle_errors
def fit(matches, cfg, seed, as_json, output):
    """Fit a homography to correspondences: MATCHES is CSV/TSV (header x_a,y_a,x_b,y_b[,score]),
    .npy of shape (N, 4|5), or - for stdin."""
    from ..io import check_output_file, parse_matches, read_matches
    from ..robust import find_homography

    if output:
        check_output_file(output)
    if matches == "-":
        src, dst, scores = parse_matches(sys.stdin.read(), "stdin")
    else:
        src, dst, scores = read_matches(matches)
    result = find_homography(src, dst, scores=scores, rng=seed, config=cfg.robust)
    d = result.to_dict()
    d["config"] = cfg.to_dict()
    write_or_print_json(d, output, as_json)
    if not as_json:
        click.echo(_summary_fit(result))


@main.command("match")
@click.argument("image_a", type=str)
@click.argument("image_b", type=str)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the matches as CSV (x_a,y_a,x_b,y_b,score) here; default stdout.")
@feature_options
@handle_errors
def match_cmd(image_a, image_b, output, cfg):
    """Detect and match features; write putative matches as the CSV that `homog fit` reads."""
    from ..features import to_grey
    from ..io import atomic_write_text, check_output_file, format_matches, read_image
    from ..pipeline import match_pair

    if output:
        check_output_file(output)
    a = read_image(image_a, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    b = read_image(image_b, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    (ga, ma), (gb, mb) = to_grey(a), to_grey(b)
    ka, kb, m, _ = match_pair(ga, gb, cfg, cfg.features.detector, (ma, mb))
    text = format_matches(ka.points[m.idx_a], kb.points[m.idx_b], m.score)
    log.info("%d and %d features, %d matches", len(ka), len(kb), len(m))
    if output:
        atomic_write_text(output, text)
    else:
        click.echo(text, nl=False)
