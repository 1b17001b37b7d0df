"""Executors shared by :mod:`homog_cli.batch` (pairs of a manifest) and :mod:`homog_cli.mosaic`
(pairs of a mosaic): spawned process pools whose workers die with their parent and hold a context
sent once, the OpenCV thread count of a worker, and dask clients.
"""

from __future__ import annotations

import contextlib
import os
import time

from .errors import InvalidInputError

#: How often a pool worker checks that the process that started it is still alive (s).
ORPHAN_POLL_S = 0.5


#: OpenCV threads in each worker process homog starts (pool workers, dask tasks, a single-worker
#: batch's isolated worker). Two, whatever the number of workers, so that a pair gives the same
#: answer with any executor: the pipeline's serial stretches (Python, numpy) leave OpenCV's threads
#: idle, so two per worker fill the cores better than one even when the workers do
#: (docs/benchmarks.md, batch throughput).
WORKER_OPENCV_THREADS = 2


def init_worker() -> None:
    """:data:`WORKER_OPENCV_THREADS` OpenCV threads in a worker process. Only ever called in a
    process homog started (a pool worker, a dask task): a library call leaves its caller's
    threads alone."""
    import cv2

    cv2.setNumThreads(WORKER_OPENCV_THREADS)


@contextlib.contextmanager
def opencv_threads(n: int):
    """OpenCV on ``n`` threads inside, its thread count restored on the way out: for work done in
    the caller's own process the way a pool worker does it (the same answers), leaving the
    host's setting as it found it."""
    import cv2

    saved = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(saved)


#: A pool worker's context (what :func:`new_pool` was given), set once in each worker process by
#: the pool's initializer and read by :func:`call_with_context`; None in any other process.
_CONTEXT = None


def call_with_context(func, *args):
    """In a pool worker: ``func(context, *args)`` with the context the pool was made with, so that
    a large state (a mosaic's images and features) is sent once per worker, not with every task."""
    return func(_CONTEXT, *args)


def exit_when_orphaned(parent_pid: int) -> None:
    """In a pool worker: exit as soon as the process that started it is gone.

    A parent killed by ``kill -9`` or the OOM killer runs no cleanup, and its workers would stay
    alive, re-parented, holding their memory. The worker's parent id changes when that happens,
    so a daemon thread polls it (portable, and unlike ``PR_SET_PDEATHSIG`` it does not depend on
    which thread of the parent spawned the worker).
    """
    import threading

    def watch():
        while True:
            time.sleep(ORPHAN_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(75)

    threading.Thread(target=watch, name="homog-orphan-watch", daemon=True).start()


def _parent_logging():
    """The ``homog`` logger's level and format when this process shows its lines (the command
    line set a handler), else None: a pool worker shows what its parent would have shown (an
    escalation naming its pair), and a library caller's own logging is left alone."""
    import logging

    logger = logging.getLogger("homog")
    for h in logger.handlers:
        if isinstance(h, logging.StreamHandler) and h.formatter is not None:
            return logger.level, h.formatter._fmt
    return None


def _init_pool_worker(parent_pid: int, context=None, log_setup=None):
    global _CONTEXT
    init_worker()
    exit_when_orphaned(parent_pid)
    _CONTEXT = context
    if log_setup is not None:
        import logging
        import sys

        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(log_setup[1]))
        logger = logging.getLogger("homog")
        logger.handlers[:] = [handler]
        logger.setLevel(log_setup[0])


def new_pool(workers: int, context=None):
    """A spawned :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` processes, each
    with WORKER_OPENCV_THREADS OpenCV threads, exiting with its parent, and holding ``context`` (sent once per
    worker; tasks reach it through :func:`call_with_context`)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    _quiet_resource_tracker()
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_init_pool_worker, initargs=(os.getpid(), context, _parent_logging()))


def _quiet_resource_tracker() -> None:
    """Start multiprocessing's resource tracker, if it is not running, with its warning about
    leaked semaphores silenced: a worker killed mid-task (the batch retries and records it) leaves
    its pool's locks behind, and the tracker's raw warning at exit is not homog's one line. The
    option is passed to the tracker's process only; this process's warning filters are restored."""
    import sys
    from multiprocessing import resource_tracker

    saved = list(sys.warnoptions)
    sys.warnoptions.append("ignore::UserWarning:multiprocessing.resource_tracker")
    try:
        resource_tracker.ensure_running()
    finally:
        sys.warnoptions[:] = saved


def dask_client(scheduler: str):
    """A dask.distributed client for a scheduler address (``tcp://host:port``) or scheduler file.

    Raises
    ------
    InvalidInputError
        dask.distributed is not installed, the address is malformed or unreachable (within
        :data:`DASK_CONNECT_S`), or no worker joins it within :data:`DASK_WORKERS_S`.
    """
    try:
        from distributed import Client
    except ImportError as exc:
        raise InvalidInputError("--scheduler needs dask.distributed: pip install 'homog[dask]'") from exc
    try:
        if os.path.exists(scheduler):
            client = Client(scheduler_file=scheduler, timeout=DASK_CONNECT_S)
        elif "://" not in scheduler and ":" not in scheduler:
            raise InvalidInputError(f"--scheduler {scheduler!r}: neither a scheduler file nor an address "
                                    "(tcp://host:port)")
        else:
            client = Client(scheduler, timeout=DASK_CONNECT_S)
    except InvalidInputError:
        raise
    except (OSError, TimeoutError, ValueError, TypeError, KeyError) as exc:
        raise InvalidInputError(f"--scheduler {scheduler}: cannot reach a dask scheduler within {DASK_CONNECT_S} s "
                                f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from exc
    try:
        client.wait_for_workers(1, timeout=DASK_WORKERS_S)
    except (TimeoutError, OSError) as exc:
        client.close()
        raise InvalidInputError(f"--scheduler {scheduler}: the scheduler has no workers (none joined within "
                                f"{DASK_WORKERS_S} s); start some with dask-worker") from exc
    return client


#: Seconds to reach a dask scheduler, and for its first worker to be there.
DASK_CONNECT_S = 10
DASK_WORKERS_S = 30
