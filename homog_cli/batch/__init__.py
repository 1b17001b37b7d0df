"""Many pairs: manifest rows in, one NDJSON line per pair out, on a process pool or a dask cluster.

Every pair is independent and seeded, so its ``H`` is the same whatever the executor and the
number of workers. Lines are appended as pairs finish (in completion order; ``id`` names the pair)
by the parent process only, each written whole and flushed, so an interrupted batch leaves only
complete lines; ``resume`` skips the pairs already recorded with the same inputs and config.
"""

from __future__ import annotations

import itertools
import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, wait
from pathlib import Path

from .. import SCHEMA_VERSION
from .._workers import WORKER_OPENCV_THREADS, dask_client, init_worker, new_pool, opencv_threads
from ..config import Config
from ..errors import HomogError, InvalidInputError, signal_of
from ..io import AppendLog, FolderLock, code_version, load_results, remove_file
from .records import (META_NAME, RESULTS_NAME, _stored, _why_stale, config_digest, missing_images, pair_key,
                      provenance, run_pair, sanitise_id)
from .summary import BatchSummary, _Ledger, failure_label, failure_reason

__all__ = ["sanitise_id", "pair_key", "provenance", "config_digest", "failure_reason", "failure_label", "check_inputs",
           "run_pair", "run_batch", "load_results", "BatchSummary", "RESULTS_NAME", "META_NAME"]


def check_inputs(rows: list[dict], skip_missing: bool = False) -> None:
    """Before anything runs: every image of the manifest is a file.

    With ``skip_missing`` a missing image is not an error: the pair is recorded as failed
    (:func:`run_pair`) and the rest run; a warning counts them.

    Raises
    ------
    InvalidInputError
        Naming every missing path (the first 10 and a count): paths are relative to the
        manifest's folder, and a retry cannot make a missing file appear.
    """
    missing = [f"{row['id']}: {row[k]}" for row in rows for k in ("a", "b") if not os.path.isfile(row[k])]
    if missing and skip_missing:
        import logging

        n = sum(bool(missing_images(row)) for row in rows)
        logging.getLogger("homog").warning("%d pair(s) have a missing image and are recorded as failed "
                                           "(--skip-missing): %s", n, "; ".join(missing[:5]))
    elif missing:
        shown = "; ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise InvalidInputError(f"manifest: {len(missing)} image path(s) are not files: {shown} (paths in a "
                                "manifest are relative to the manifest's folder; batch --skip-missing records those pairs as failed "
                                "and runs the rest)")


def run_batch(rows: list[dict], config: Config, out_dir, *, seed: int = 0, workers: int = 1, resume: bool = False,
              retry_failed: bool = False, overwrite: bool = False, save_overlays: bool = False,
              scheduler: str | None = None, progress=None, isolate: bool = True,
              skip_missing: bool = False) -> BatchSummary:
    """Run every manifest row and append its record to ``out_dir/results.ndjson``.

    Parameters
    ----------
    rows : list of dict
        From :func:`homog_cli.io.read_manifest` (``id``, ``a``, ``b`` resolved).
    workers : int
        Processes (spawned, two OpenCV threads each: :data:`homog_cli._workers.WORKER_OPENCV_THREADS`).
    isolate : bool
        With one worker, run the pairs in a worker process too (the default), so that a pair that
        kills its process (out of memory, a crash in native code) is retried alone and recorded as
        failed while the batch goes on; False runs them in this process (a second faster for a
        short batch, but such a pair then stops it).
    resume : bool
        Skip pairs already recorded with the same key (:func:`pair_key`); records of other keys
        for the same ids are dropped, so the file never holds an id twice.
    retry_failed : bool
        Resume, and run again the pairs whose record is failed.
    overwrite : bool
        Replace a results file that already holds records; without it (and without ``resume``)
        such a file is an error, so that a second batch never silently destroys the first's.
    scheduler : str, optional
        Address of a dask.distributed scheduler (``tcp://host:port``), or a path to a scheduler
        JSON file: run the same work there (needs ``pip install 'homog[dask]'``).
    progress : callable, optional
        Called with each record as it is written.
    skip_missing : bool
        Record a pair whose image is not a file as failed (``missing: true``) and run the rest,
        instead of refusing the manifest.

    Raises
    ------
    InvalidInputError
        ``workers < 1``, an image path of ``rows`` that is not a file (all named, nothing run:
        :func:`check_inputs`), an unwritable ``out_dir``, dask missing for ``scheduler``, or
        results already in ``out_dir`` without ``resume``, ``retry_failed`` or ``overwrite``.
    """
    from ..io import check_output_dir

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"workers: expected a positive integer, got {workers!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidInputError(f"seed: expected an integer >= 0, got {seed!r}")
    check_inputs(rows, skip_missing)
    # A scheduler is reached (or refused) before anything is written.
    client = dask_client(scheduler) if scheduler else None
    try:
        out = check_output_dir(out_dir)
        with FolderLock(out, "another homog batch"):
            return _run_with(rows, config, out, seed=seed, workers=workers, resume=resume, retry_failed=retry_failed,
                             overwrite=overwrite, save_overlays=save_overlays, client=client, progress=progress,
                             isolate=isolate)
    finally:
        if client is not None:
            client.close()


def _kept_records(rows, results, keys, provs, *, resume, retry_failed, overwrite) -> list:
    """The records of the results file that this run keeps (same inputs, config and code; not
    failed with ``retry_failed``), after the checks that an earlier batch's file may be reused.

    Raises
    ------
    InvalidInputError
        Records there without ``resume`` (nor ``overwrite``), or records of pairs the manifest
        does not list.
    """
    existing = load_results(results) if (resume or not overwrite) else []
    if existing and not resume:
        raise InvalidInputError(f"{results}: holds {len(existing)} record(s) of an earlier batch; "
                                f"--resume goes on from them, --retry-failed also reruns the failed ones, "
                                f"--overwrite replaces them")
    foreign = sorted({rec["id"] for rec in existing} - set(keys))
    if resume and foreign:
        # Resuming drops the lines of pairs the manifest does not list: another manifest's results
        # would be lost without a word.
        raise InvalidInputError(f"{results}: holds {len(foreign)} record(s) of pairs this manifest does not list "
                                f"({', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}): the results of "
                                f"another manifest? Write to another folder, or --overwrite to replace them")
    keep = [rec for rec in existing if keys.get(rec["id"]) == rec.get("key")
            and not (retry_failed and rec.get("status") != "ok")]
    if resume:
        # Say what is rerun because its record was made by other code, config or inputs: a
        # resume after an upgrade must not mix old and new results without a word.
        done_ids = {rec["id"] for rec in keep}
        stale = {}
        for rec in existing:
            if rec["id"] in keys and rec["id"] not in done_ids and keys[rec["id"]] != rec.get("key"):
                stale.setdefault(_why_stale(rec, provs[rec["id"]]), set()).add(rec["id"])
        if stale:
            import logging

            from .. import NOTICE

            logging.getLogger("homog").log(
                NOTICE, "resume: rerunning %d pair(s) recorded by %s", sum(map(len, stale.values())),
                ", ".join(f"{why} ({len(ids)})" for why, ids in sorted(stale.items())))
    return keep


def _start(out, results, keep, ledger: _Ledger, *, resume, config, seed, workers, n_pairs) -> None:
    """The results file as this run starts it (the kept records rewritten, without stale or
    duplicate lines; or none), and ``batch.json``: what made this run, for the report (the records
    carry digests, it the whole)."""
    import datetime

    from ..io import atomic_write_text, write_json

    if resume:
        lines = []
        for rec in keep:
            if rec["id"] not in ledger.status:
                ledger.add(rec)
                lines.append(json.dumps(_stored(rec, out), sort_keys=True))
        atomic_write_text(results, "".join(line + "\n" for line in lines))
    else:
        remove_file(results)
    write_json(out / META_NAME, {"config": config.to_dict(), "seed": seed, "version": code_version(),
                                 "workers": workers, "pairs": n_pairs, "schema_version": SCHEMA_VERSION,
                                 "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})


def _run_with(rows, config, out, *, seed, workers, resume, retry_failed, overwrite, save_overlays, client, progress,
              isolate) -> BatchSummary:
    """:func:`run_batch` once the folder is this process's (and the scheduler reached)."""
    results = out / RESULTS_NAME
    t0 = time.perf_counter()
    provs = {r["id"]: provenance(r, config, seed) for r in rows}
    keys = {r["id"]: pair_key(r, config, seed, provs[r["id"]]) for r in rows}
    resume = resume or retry_failed
    if save_overlays:
        from ..io import own_dir

        own_dir(out / "overlays", "overlays")  # refused before anything runs when a link is in the way
    keep = _kept_records(rows, results, keys, provs, resume=resume, retry_failed=retry_failed, overwrite=overwrite)
    done_ids = {rec["id"] for rec in keep}
    ledger = _Ledger()
    _start(out, results, keep, ledger, resume=resume, config=config, seed=seed, workers=workers, n_pairs=len(rows))
    todo = [r for r in rows if r["id"] not in done_ids]
    absent = [r for r in todo if missing_images(r)]  # --skip-missing: recorded here, nothing to run
    summary = BatchSummary(total=len(rows), done=0, skipped=len(rows) - len(todo), failed=0, seconds=0.0)
    args = [(r, config, seed, str(out), save_overlays, keys[r["id"]], provs[r["id"]]) for r in todo
            if r not in absent]
    log = AppendLog(results)
    if hasattr(progress, "already"):
        progress.already(keep)  # a resumed run's count includes what the earlier runs recorded

    def emit(rec):
        try:
            log.write(json.dumps(_stored(rec, out), sort_keys=True))
        except OSError as exc:
            raise HomogError(f"{results}: cannot write ({exc.strerror or exc}); every line before this pair is "
                             f"complete, and --resume goes on from there") from exc
        ledger.add(rec)
        summary.done += 1
        summary.failed += rec["status"] != "ok"
        if progress:
            progress(rec)

    try:
        for r in absent:
            emit(run_pair(r, config, seed, key=keys[r["id"]], prov=provs[r["id"]]))
        if client is not None:
            _run_dask(client, args, emit)
        elif workers == 1 and not isolate:
            with opencv_threads(WORKER_OPENCV_THREADS):  # as a pool worker runs (the same answers)
                for a in args:
                    emit(run_pair(*a))
        elif args:
            _run_pool(args, min(workers, len(args)), emit)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM/SIGHUP raised by the command line
        summary.signal = signal_of(exc)
    finally:
        log.close()
    summary.seconds = time.perf_counter() - t0
    return ledger.summarise(summary, rows)


def _isolated(a) -> dict:
    """Retry one pair alone in a fresh process; a second death marks it failed."""
    from concurrent.futures.process import BrokenProcessPool

    with new_pool(1) as pool:
        try:
            return pool.submit(run_pair, *a).result()
        except BrokenProcessPool:
            row, _, seed, _, _, key, prov = a
            return {"id": row["id"], "a": str(row["a"]), "b": str(row["b"]), "key": key, "seed": seed,
                    "schema_version": SCHEMA_VERSION, "H": None, **(prov or {}), "status": "failed",
                    "error": "the worker process died on this pair twice", "retryable": True, "seconds": 0.0}


def _run_pool(args: list, workers: int, emit) -> None:
    """A spawned pool that keeps at most ``workers`` pairs in flight, so that when a worker dies
    (killed, out of memory, a crash in native code) the pairs it may have held are known: each is
    retried once alone, and recorded as failed if it dies again; the batch goes on."""
    from concurrent.futures.process import BrokenProcessPool

    queue = iter(args)
    inflight = {}
    pool = new_pool(workers)
    try:
        refused = []  # pairs the pool refused because a worker had just died

        def fill():
            while len(inflight) < workers and not refused:
                a = next(queue, None)
                if a is None:
                    return
                try:
                    inflight[pool.submit(run_pair, *a)] = a
                except BrokenProcessPool:  # the death is noticed at submission, not by a future
                    refused.append(a)

        fill()
        while inflight or refused:
            done, _ = wait(inflight, return_when=FIRST_COMPLETED) if inflight else (set(), set())
            broken = []
            for f in done:
                a = inflight.pop(f)
                try:
                    emit(f.result())
                except BrokenProcessPool:
                    broken.append(a)
            if broken or refused:
                # A refused pair never ran: it goes back in the queue rather than alone.
                queue = itertools.chain(list(refused), queue)
                refused.clear()
                broken += list(inflight.values())
                inflight.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                for a in broken:
                    emit(_isolated(a))
                pool = new_pool(workers)
            fill()
    except KeyboardInterrupt:
        for f in inflight:
            f.cancel()
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _run_pair_single_threaded(*args):
    """:func:`run_pair` in a dask worker, with OpenCV's threads as in a pool worker."""
    init_worker()
    return run_pair(*args)


def _run_dask(client, args: list, emit) -> None:
    from distributed import as_completed

    # A worker may run in another folder: paths go out absolute.
    absolute = []
    for row, *rest in args:
        row = dict(row)
        for key in ("a", "b", "truth", "points"):
            if row.get(key):
                row[key] = str(Path(row[key]).absolute())
        absolute.append((row, *rest))
    futures = [client.submit(_run_pair_single_threaded, *a, pure=False) for a in absolute]
    for fut in as_completed(futures):
        emit(fut.result())
