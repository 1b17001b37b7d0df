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


def init_worker() -> None:
    """One OpenCV thread per worker process: the pool is the parallelism. Only ever called in a
    process homog started (a pool worker, a dask task): a library call leaves its caller's
    threads alone."""
    import cv2

    cv2.setNumThreads(1)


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


def _init_pool_worker(parent_pid: int, context=None):
    global _CONTEXT
    init_worker()
    exit_when_orphaned(parent_pid)
    _CONTEXT = context


def new_pool(workers: int, context=None):
    """A spawned :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` processes, each
    with one OpenCV thread, exiting with its parent, and holding ``context`` (sent once per
    worker; tasks reach it through :func:`call_with_context`)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_init_pool_worker, initargs=(os.getpid(), context))


def dask_client(scheduler: str):
    """A dask.distributed client for a scheduler address (``tcp://host:port``) or scheduler file.

    Raises
    ------
    InvalidInputError
        dask.distributed is not installed.
    """
    try:
        from distributed import Client
    except ImportError as exc:
        raise InvalidInputError("--scheduler needs dask.distributed: pip install 'homog[dask]'") from exc
    if os.path.exists(scheduler):
        return Client(scheduler_file=scheduler)
    return Client(scheduler)
