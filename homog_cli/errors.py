"""Exception hierarchy of homog.

No module here imports click: library callers catch these as ordinary Python exceptions
(``InvalidInputError`` is also a ``ValueError``), and the CLI maps them to exit codes
(``InvalidInputError`` -> 2, any other ``HomogError`` -> 1).
"""

from __future__ import annotations

__all__ = ["HomogError", "InvalidInputError", "EstimationError", "StitchError", "CanvasError", "Terminated", "out_of_memory",
           "signal_of"]


class HomogError(Exception):
    """Base class of every error homog raises on purpose."""


class InvalidInputError(HomogError, ValueError):
    """Input that does not meet the documented contract (shape, dtype, range, file content)."""


class EstimationError(HomogError, RuntimeError):
    """An estimate could not be made from valid input.

    Parameters
    ----------
    message : str
        What failed, in one line.
    **counts : int or float
        The numbers behind the failure (for example ``n_points``, ``n_distinct``,
        ``best_support``); they are kept in ``self.counts`` and appended to the message.
    """

    def __init__(self, message: str, **counts):
        self.counts = dict(counts)
        if counts:
            detail = ", ".join(f"{k}={v}" for k, v in counts.items())
            message = f"{message} ({detail})"
        super().__init__(message)


class StitchError(EstimationError):
    """Images of a mosaic that connect to no other.

    Attributes
    ----------
    unconnected : list of dict
        One per image left out: ``image`` (its name) and ``best`` (its best pair tried: ``with``,
        ``verdict``, ``n_inliers``, ``reasons`` or ``error``; None when no pair was tried).
    pairs : list of dict
        Every pair tried, with its verdict, as in a stitch report.
    """

    def __init__(self, message: str, *, unconnected: list, pairs: list, **counts):
        super().__init__(message, **counts)
        self.unconnected = unconnected
        self.pairs = pairs


class CanvasError(HomogError):
    """A warp or mosaic that would be invalid (horizon inside an image) or too large to allocate."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the process is (by the command line's signal handler) so
    that every ``finally`` runs (temporary files are removed, results files closed on a complete
    line), as Ctrl-C does.

    Attributes
    ----------
    signum : int
        The signal's number.
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def signal_of(exc: KeyboardInterrupt) -> int:
    """The signal an interruption came from: its own for :class:`Terminated`, SIGINT (Ctrl-C)
    otherwise."""
    import signal

    return exc.signum if isinstance(exc, Terminated) else int(signal.SIGINT)


def out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an allocation that failed: Python's MemoryError, OpenCV's ``cv2.error``
    (``Insufficient memory``, ``Failed to allocate``) or GDAL's out-of-memory error. The
    machine's state, not a bug: exit 1, and a batch may retry the pair."""
    if isinstance(exc, MemoryError):
        return True
    text = str(exc)
    if type(exc).__module__.startswith("cv2") and ("Insufficient memory" in text or "Failed to allocate" in text):
        return True
    return type(exc).__name__ == "CPLE_OutOfMemoryError"
