"""``homog report``: one HTML page of a batch's results, to look at."""

from __future__ import annotations

import click

from ._common import _Progress, _check_outputs, handle_errors, log, main, wrote


@main.command()
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("-o", "--output", default=None, type=click.Path(dir_okay=False),
              help="The page [default: OUT_DIR/report.html]; its pictures go to <name>_files/ beside it.")
@click.option("--manifest", default=None, type=str,
              help="The batch's manifest: with a truth column, errors against the truth; its ids must be the "
                   "results' (and the records' images its rows').")
@click.option("--workers", default=None, type=click.IntRange(min=1),
              help="Threads drawing pictures [default: the CPUs].")
@handle_errors
def report(out_dir, output, manifest, workers):
    """Write an HTML report of the batch in OUT_DIR (its results.ndjson): counts, curves, and every
    pair with a picture drawn from its recorded H, sortable and filterable, the worst first.

    Self-contained and offline (open it from the file system); re-running regenerates it. Exit 2
    for a folder without results or results of another manifest.
    """
    from pathlib import Path

    from ..batch import META_NAME, RESULTS_NAME, sanitise_id
    from ..errors import InvalidInputError
    from ..io import load_results, read_json, read_manifest
    from ..report import report_data, write_report

    out = Path(out_dir)
    results = out / RESULTS_NAME
    if not results.is_file():
        raise InvalidInputError(f"{out}: no {RESULTS_NAME} here (expected the -o folder of a homog batch)")
    output = output or str(out / "report.html")
    from ..io import FolderLock

    # The batch's own files are inputs here: the page must not replace its metadata or its lock.
    _check_outputs(output, inputs=(str(results), str(out / META_NAME), str(out / FolderLock.NAME)))
    records, unreadable = load_results(results, count_unreadable=True)
    notes = []
    if unreadable:
        notes.append(f"{unreadable} line(s) of {RESULTS_NAME} could not be read (a torn last line of an "
                     "interrupted batch?) and are left out")
    if not records:
        raise InvalidInputError(f"{results}: holds no complete record")
    seen, unique = set(), []
    for rec in reversed(records):  # the last record of an id is the one that counts
        if rec["id"] not in seen:
            seen.add(rec["id"])
            unique.append(rec)
    records = unique[::-1]
    scores = ids = None
    if manifest:
        from ..evaluation import same_inputs, score_record, some_ids

        rows = read_manifest(manifest)
        by_id = {r["id"]: r for r in records}
        known = [row for row in rows if row["id"] in by_id]
        if not known:
            raise InvalidInputError(f"{results}: no record matches a pair of {manifest} (the results of another "
                                    "manifest?)")
        wrong = [row["id"] for row in known if not same_inputs(by_id[row["id"]], row, missing_ok=True)]
        if wrong:
            raise InvalidInputError(f"{results}: {len(wrong)} record(s) were made from other images than "
                                    f"{manifest}'s rows: {some_ids(wrong)}")
        missing = [row["id"] for row in rows if row["id"] not in by_id]
        if missing:
            notes.append(f"{len(missing)} pair(s) of the manifest have no record and show as failed: "
                         f"{some_ids(missing)}")
        records = [by_id.get(row["id"], {"status": "failed", "error": "no result recorded", "a": str(row["a"]),
                                          "b": str(row["b"])}) for row in rows]
        ids = [row["id"] for row in rows]
        if all(row.get("truth") for row in rows):
            scores = [score_record(rec, row, "homog") for rec, row in zip(records, rows)]
        else:
            notes.append("the manifest gives no truth for some pairs: no errors against the truth are shown")
    overlays = {}
    for rec in records:
        p = out / "overlays" / f"{sanitise_id(str(rec.get('id')))}.png"
        if rec.get("id") and p.is_file():
            overlays[rec["id"]] = str(p)
    meta = read_json(out / META_NAME) if (out / META_NAME).is_file() else None
    import datetime

    written = datetime.datetime.fromtimestamp(results.stat().st_mtime, datetime.timezone.utc)
    data = report_data(records, title=f"homog batch {out.resolve().name}", scores=scores, ids=ids,
                       overlays=overlays, meta=meta, notes=notes)
    data.provenance["written"] = written.isoformat(timespec="seconds")
    bar = _Progress(len(records), "report", unit="pairs", count="failed")
    try:
        done = write_report(data, output, workers=workers, progress=lambda r: bar({"id": r.get("id"), "status": "failed" if r.get("verdict") == "failed" else "ok"}))
    finally:
        bar.close()
    log.info("report: %s", done)
    wrote(output, f"{done['pairs']} pair(s), {done['pictures']} with pictures"
          + (f", {done['missing']} without (images missing)" if done["missing"] else "") + f", {done['bytes'] / 1e6:.1f} MB")
