"""``homog eval``: score against the ground truth, compare with a baseline."""

from __future__ import annotations

import sys

import click

from ._common import EXIT_FAILED, _check_outputs, _Progress, log, main, wrote
from .options import FEATURES, PIPELINE, READING, ROBUST, VERDICT, configured, json_option


@main.command("eval")
@click.argument("manifest", type=str)
@click.option("--results", "results_path", default=None, type=click.Path(dir_okay=False),
              help="Score a batch's results.ndjson instead of running the pipeline.")
@click.option("--estimators", default="homog", show_default=True,
              help="Comma-separated robust methods run in the same pipeline, side by side.")
@click.option("--baseline", "baseline_path", default=None, type=click.Path(dir_okay=False),
              help="Compare with this baseline; exit 1 naming every regressed pair.")
@click.option("--save-baseline", default=None, type=click.Path(dir_okay=False), help="Write a baseline here.")
@click.option("--abs-tol", default=0.1, show_default=True, type=float, help="Regression tolerance, px.")
@click.option("--rel-tol", default=0.25, show_default=True, type=float, help="Regression tolerance, relative.")
@click.option("--junit", default=None, type=click.Path(dir_okay=False), help="JUnit XML, one testcase per pair.")
@click.option("--markdown", default=None, type=click.Path(dir_okay=False), help="Markdown table of the summary.")
@click.option("--plot", default=None, type=click.Path(dir_okay=False),
              help="Cumulative error curves, .png, .svg or .pdf (needs the plot extra: matplotlib).")
@click.option("--reliability", default=None, type=click.Path(dir_okay=False),
              help="Reliability diagram of the error bound (true error against bound), .png, .svg or .pdf "
                   "(needs matplotlib).")
@click.option("--html", "html_path", default=None, type=click.Path(dir_okay=False),
              help="An HTML report of the pipeline's row (as homog report writes; pictures in <name>_files/).")
@click.option("--per-pair", is_flag=True, help="List every pair (default: those off by more than 3 px or failed).")
@json_option
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1), help="Worker processes.")
@configured(FEATURES, PIPELINE, READING, ROBUST, VERDICT)
def eval_cmd(manifest, results_path, estimators, baseline_path, save_baseline, abs_tol, rel_tol, junit, markdown,
             plot, reliability, html_path, per_pair, as_json, workers, cfg, seed):
    """Score the pipeline against the ground truth of MANIFEST (CSV id,a,b,truth[,points])."""
    import json as _json
    from pathlib import Path

    from ..errors import InvalidInputError
    from ..evaluation import calibration_table, compare, evaluate_manifest, markdown_table, per_pair_table
    from ..io import load_results, read_json, read_manifest

    _check_outputs(save_baseline, junit, markdown, plot, reliability, html_path, inputs=(manifest, results_path))
    _check_plots(plot, reliability)
    rows = read_manifest(manifest)
    names = tuple(e.strip() for e in estimators.split(",") if e.strip())
    results = None
    if results_path:
        if not Path(results_path).is_file():
            raise InvalidInputError(f"{results_path}: no such results file")
        results = load_results(Path(results_path))
    baseline = read_json(baseline_path) if baseline_path else None
    bar = _Progress(len(rows), "eval")
    try:
        ev = evaluate_manifest(rows, cfg, estimators=names, seed=seed, results=results, workers=workers,
                               progress=bar)
    finally:
        bar.close()
    if ev.missing:
        from ..evaluation import some_ids

        log.warning("%d of %d pair(s) have no record in %s and count as failed: %s", len(ev.missing), len(rows),
                    results_path, some_ids(ev.missing))
    lead = next(iter(ev.scores))  # the pipeline's row: what the baseline and JUnit judge
    regressions = compare(ev.scores[lead], baseline, abs_tol=abs_tol, rel_tol=rel_tol) if baseline is not None else None
    _write_outputs(ev, lead, manifest, regressions, baseline, cfg, seed, save_baseline=save_baseline, junit=junit,
                   markdown=markdown, plot=plot, reliability=reliability, html_path=html_path, abs_tol=abs_tol,
                   rel_tol=rel_tol)
    d = ev.to_dict()
    d.update(config=cfg.to_dict(), seed=seed, regressions=regressions)
    if as_json:
        click.echo(_json.dumps(d, indent=2, sort_keys=True, default=str))
    else:
        click.echo(markdown_table(ev), nl=False)
        click.echo("\ncalibration (95% error bound against the true error; verdicts by error):\n"
                   + calibration_table(ev), nl=False)
        table = per_pair_table(ev, threshold=3.0, all_pairs=per_pair)
        if table:
            click.echo("\n" + ("every pair:" if per_pair else "pairs off by more than 3 px or failed:") + "\n" + table,
                       nl=False)
    if regressions:
        for r in regressions:
            click.echo(f"homog: regression: {r['id']}: {r['why']}", err=True)
        click.echo(f"homog: error: {len(regressions)} pair(s) regressed against {baseline_path}", err=True)
        sys.exit(EXIT_FAILED)


def _check_plots(plot, reliability) -> None:
    """Refuse a plot of another format, or without matplotlib, before the evaluation runs."""
    from pathlib import Path

    from ..errors import InvalidInputError
    from ..evaluation import PLOT_FORMATS

    for flag, path in (("--plot", plot), ("--reliability", reliability)):
        if not path:
            continue
        if Path(path).suffix.lower() not in PLOT_FORMATS:
            raise InvalidInputError(f"{flag} {path}: expected one of {', '.join(PLOT_FORMATS)}")
        try:
            import matplotlib  # noqa: F401 - checked before the evaluation runs
        except ImportError as exc:
            raise InvalidInputError(f"{flag} needs matplotlib: pip install 'homog[plot]'") from exc


def _write_outputs(ev, lead, manifest, regressions, baseline, cfg, seed, *, save_baseline, junit, markdown, plot,
                   reliability, html_path, abs_tol, rel_tol) -> None:
    """Every file eval was asked to write: the baseline, JUnit XML, Markdown, plots, the page."""
    from pathlib import Path

    from ..evaluation import junit_xml, markdown_table, plot_curves, plot_reliability
    from ..io import atomic_write_bytes, atomic_write_text, write_json

    first = ev.scores[lead]
    if save_baseline:
        write_json(save_baseline, ev.baseline(lead))
        wrote(save_baseline, "baseline")
    if junit:
        atomic_write_text(junit, junit_xml(first, regressions, baseline=baseline, abs_tol=abs_tol, rel_tol=rel_tol))
        wrote(junit, "JUnit XML")
    if markdown:
        atomic_write_text(markdown, markdown_table(ev))
        wrote(markdown)
    if plot:
        atomic_write_bytes(plot, plot_curves(ev, Path(plot).suffix.lower().lstrip("."),
                                             title=f"homog eval {Path(manifest).name}"))
        wrote(plot, "error curves")
    if reliability:
        atomic_write_bytes(reliability, plot_reliability(ev, Path(reliability).suffix.lower().lstrip("."),
                                                         title=f"homog eval {Path(manifest).name}"))
        wrote(reliability, "error against the bound")
    if html_path:
        import datetime

        from ..io import code_version
        from ..report import report_data, write_report

        data = report_data(ev.records[lead], title=f"homog eval {Path(manifest).name}", scores=first,
                           ids=[s.id for s in first],
                           meta={"config": cfg.to_dict(), "seed": seed, "version": code_version(),
                                 "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
                           notes=[f"{len(ev.missing)} pair(s) have no record and count as failed"] if ev.missing else [])
        done = write_report(data, html_path, max_pixels=cfg.pipeline.max_pixels)
        wrote(html_path, f"{done['pairs']} pairs, {done['bytes'] / 1e6:.1f} MB")
