"""``homog batch``: many pairs from a manifest into NDJSON."""

from __future__ import annotations

import sys

import click

from ._common import (EXIT_FAILED, _Progress, handle_errors, main,
                      pipeline_options, resolve_pipeline_config)


@main.command()
@click.argument("manifest", type=str)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for results.ndjson (and overlays/).")
@click.option("--workers", default=1, show_default=True, type=int, help="Worker processes.")
@click.option("--resume", is_flag=True, help="Skip pairs already recorded with the same inputs and config.")
@click.option("--save-overlays", is_flag=True, help="Write OUTDIR/overlays/<id>.png for each solved pair.")
@click.option("--scheduler", default=None, help="dask.distributed scheduler address (tcp://host:port).")
@click.option("--scheduler-file", default=None, type=click.Path(dir_okay=False), help="dask scheduler JSON file.")
@pipeline_options
@handle_errors
def batch(manifest, out_dir, workers, resume, save_overlays, scheduler, scheduler_file, threshold, confidence,
          max_iters, method, score, seed, config_file, detector, max_features, ratio, escalate, track, max_pixels):
    """Align every pair of MANIFEST (CSV id,a,b[,truth]); one JSON line per pair in OUTDIR/results.ndjson.

    Exit 0 when every pair was solved, 1 when any failed (each is recorded with its error), 130 when
    interrupted (every line written is complete; --resume goes on).
    """
    from ..batch import RESULTS_NAME, run_batch
    from ..io import read_manifest

    cfg = resolve_pipeline_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                                  method=method, score=score, detector=detector, max_features=max_features,
                                  ratio=ratio, escalate=escalate, track=track, max_pixels=max_pixels)
    rows = read_manifest(manifest)
    bar = _Progress(len(rows), "batch")
    try:
        summary = run_batch(rows, cfg, out_dir, seed=seed, workers=workers, resume=resume,
                            save_overlays=save_overlays, scheduler=scheduler or scheduler_file, progress=bar)
    finally:
        bar.close()
    click.echo(f"{summary.done} pair(s) run, {summary.skipped} already recorded, {summary.failed} failed "
               f"in {summary.seconds:.1f} s -> {out_dir}/{RESULTS_NAME}")
    if summary.interrupted:
        click.echo("homog: interrupted; every line written is complete (--resume goes on)", err=True)
        sys.exit(130)
    if summary.failed:
        sys.exit(EXIT_FAILED)
