"""``homog batch``: many pairs from a manifest into NDJSON."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ._common import EXIT_FAILED, _Progress, main, say, signal_exit, wrote
from .options import (FEATURES, PIPELINE, READING, ROBUST, VERDICT, configured, fail_on_option, scheduler_option,
                      workers_option)


@main.command()
@click.argument("manifest", type=str)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for results.ndjson (and overlays/).")
@workers_option
@click.option("--resume", is_flag=True, help="Skip pairs already recorded with the same inputs and config.")
@click.option("--retry-failed", is_flag=True, help="Resume, and rerun the pairs recorded as failed.")
@click.option("--overwrite", is_flag=True, help="Replace the results already in OUTDIR (default: refuse).")
@click.option("--save-overlays", is_flag=True, help="Write OUTDIR/overlays/<id>.png for each solved pair.")
@click.option("--skip-missing", is_flag=True,
              help="Record a pair whose image is missing as failed and run the rest (default: refuse the "
                   "manifest before anything runs).")
@scheduler_option
@click.option("--scheduler-file", default=None, type=click.Path(dir_okay=False), help="dask scheduler JSON file.")
@fail_on_option
@configured(FEATURES, PIPELINE, READING, ROBUST, VERDICT)
def batch(manifest, out_dir, workers, resume, retry_failed, overwrite, save_overlays, skip_missing, scheduler,
          scheduler_file,
          fail_on, cfg, seed):
    """Align every pair of MANIFEST (CSV id,a,b[,truth]); one JSON line per pair in OUTDIR/results.ndjson.

    Exit 0 when every pair of MANIFEST has a solved record in the results file, 1 when any is
    recorded as failed (by this run or an earlier one: the failed ids are named on stderr;
    --retry-failed reruns them), 2 when OUTDIR already holds results and neither --resume,
    --retry-failed nor --overwrite is given, 130 when interrupted (every line written is
    complete; --resume goes on). With --fail-on suspect, 1 also while any solved record is
    suspect (named on stderr).
    """
    from ..batch import RESULTS_NAME, run_batch
    from ..io import read_manifest

    rows = read_manifest(manifest)
    bar = _Progress(len(rows), "batch")
    try:
        summary = run_batch(rows, cfg, out_dir, seed=seed, workers=workers, resume=resume,
                            retry_failed=retry_failed, overwrite=overwrite, save_overlays=save_overlays,
                            scheduler=scheduler or scheduler_file, progress=bar,
                            skip_missing=skip_missing)
    finally:
        bar.close()
    results = Path(out_dir) / RESULTS_NAME
    # The state of the results file, which the exit code reports: after --resume the failures an
    # earlier run recorded count too.
    n_failed, n_missing = len(summary.failed_ids), len(summary.missing_ids)
    state = f"{summary.total - n_failed - n_missing} solved, {n_failed} failed"
    state += f", {n_missing} not run" if n_missing else ""
    say(f"{summary.total} pair(s): {state} ({summary.done} run now, {summary.skipped} recorded before) "
        f"in {summary.seconds:.1f} s")
    wrote(results, f"{summary.total - n_missing} record(s)")
    if summary.signal is not None:
        click.echo("homog: interrupted; every line written is complete (--resume goes on)", err=True)
        sys.exit(signal_exit(summary.signal))
    if summary.failed_ids:
        ids = summary.failed_ids
        # Grouped by reason, where it is read: the cause, not only the ids.
        for reason, group in summary.failure_groups.items():
            shown = ", ".join(group[:10]) + (f" and {len(group) - 10} more" if len(group) > 10 else "")
            click.echo(f"homog: {len(group)} pair(s): {reason}: {shown}", err=True)
        retry = summary.retryable_ids
        hint = (f"--retry-failed reruns the {len(retry)} that a rerun can change (the worker died, ran out of "
                "memory or met a bug in homog)" if retry else
                "a rerun with the same inputs and config gives the same answer; the reasons are in each record")
        click.echo(f"homog: error: {len(ids)} of {summary.total} pair(s) failed in {results} ({hint})", err=True)
        sys.exit(EXIT_FAILED)
    if fail_on == "suspect" and summary.suspect_ids:
        ids = summary.suspect_ids
        shown = ", ".join(ids[:20]) + (f" and {len(ids) - 20} more" if len(ids) > 20 else "")
        click.echo(f"homog: error: {len(ids)} of {summary.total} pair(s) are suspect (--fail-on suspect): {shown}; "
                   f"their reasons are in {results}", err=True)
        sys.exit(EXIT_FAILED)
