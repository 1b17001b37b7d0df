"""Executors shared by :mod:`homog_cli.batch` (pairs of a manifest) and :mod:`homog_cli.mosaic`
(pairs of a mosaic): spawned process pools whose workers die with their parent, and dask clients.
"""

from __future__ import annotations

import os
import time

from .errors import InvalidInputError

#: How often a pool worker checks that the process that started it is still alive (s).
ORPHAN_POLL_S = 0.5


def init_worker() -> None:
    """One OpenCV thread per worker: the pool is the parallelism."""
    import cv2

    cv2.setNumThreads(1)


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


def _init_pool_worker(parent_pid: int, setup=None, setup_args=()):
    init_worker()
    exit_when_orphaned(parent_pid)
    if setup is not None:
        setup(*setup_args)


def new_pool(workers: int, setup=None, setup_args=()):
    """A spawned :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` processes, each
    with one OpenCV thread, exiting with its parent, and running ``setup(*setup_args)`` once
    (state sent once per worker rather than with every task)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_init_pool_worker, initargs=(os.getpid(), setup, setup_args))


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
