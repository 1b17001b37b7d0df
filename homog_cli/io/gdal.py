"""GDAL through rasterio, as homog calls it: the extra imported when asked for, datasets opened
without GDAL's own warnings, GDAL's failures in homog's terms (:func:`gdal_errors`), and long
calls on a worker thread so that signals are acted on (:func:`in_thread`)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from ..errors import InvalidInputError

__all__ = ["gdal_errors", "in_thread", "geo_available", "_rasterio", "_rasterio_or_refuse", "_open"]


@contextlib.contextmanager
def _quiet_stderr():
    """File descriptor 2 to /dev/null for the length of a GDAL write: libtiff prints its own line
    there ("_tiffWriteProc: File too large.") before GDAL fails, and homog says it once, its way."""
    import sys

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no stderr to silence
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _why_write_failed(path) -> int | None:
    """The errno a failed GDAL write most likely met, from the machine's state (GDAL's message
    does not carry it): a full disk, or a file size limit (``ulimit -f``); None when neither."""
    import errno
    import resource
    import shutil

    folder = Path(path).parent if str(Path(path).parent) else Path(".")
    try:
        if shutil.disk_usage(folder).free < 16 << 20:
            return errno.ENOSPC
    except OSError:
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    if soft != resource.RLIM_INFINITY:
        return errno.EFBIG
    return None


@contextlib.contextmanager
def gdal_errors(path, *, writing: bool = False):
    """GDAL's failures in homog's terms, naming ``path``: a raster that cannot be read (truncated,
    damaged, a VRT whose source is not a raster) is bad input (InvalidInputError, exit 2); a write
    the disk refuses is the machine's (OSError with the errno: full, a quota, ``ulimit -f``;
    exit 1). Other errors pass unchanged."""
    import errno

    from rasterio.errors import RasterioError

    try:
        from rasterio._err import CPLE_BaseError
    except ImportError:  # pragma: no cover - rasterio's private module moved
        CPLE_BaseError = RasterioError
    try:
        with _quiet_stderr() if writing else contextlib.nullcontext():
            yield
    except (RasterioError, CPLE_BaseError) as exc:
        chain, e = [], exc
        while e is not None and len(chain) < 8:
            chain.append(str(e))
            e = e.__cause__ or e.__context__
        text = "; ".join(c for c in chain if c and "See previous exception" not in c) or str(exc)
        low = text.lower()
        if writing:
            for needle, code in (("no space left", errno.ENOSPC), ("file too large", errno.EFBIG),
                                 ("quota", errno.EDQUOT), ("read-only", errno.EROFS),
                                 ("permission denied", errno.EACCES)):
                if needle in low:
                    raise OSError(code, os.strerror(code), str(path)) from exc
            code = _why_write_failed(path)
            if code is not None:
                raise OSError(code, os.strerror(code), str(path)) from exc
            raise OSError(errno.EIO, f"GDAL could not write it ({text.splitlines()[0]})", str(path)) from exc
        raise InvalidInputError(f"{path}: cannot be read as a raster ({text.splitlines()[0]}): truncated, "
                                "damaged, or a VRT whose source is not a raster?") from exc


def in_thread(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` on a worker thread while this (the main) thread waits in short
    steps, so that SIGINT, SIGTERM and SIGHUP are acted on during a long GDAL call (which holds no
    Python lock but never returns to the interpreter until it ends): the signal's exception is
    raised here at once, and the abandoned call ends with the process. ``fn`` must own every
    GDAL object it uses (open and close its datasets itself). Off the main thread, a plain call.
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    box: dict = {}

    def run():
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller
            box["error"] = exc

    worker = threading.Thread(target=run, name="homog-gdal", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.1)
    if "error" in box:
        raise box["error"]
    return box["value"]


def _rasterio(what: str = "this"):
    try:
        import rasterio
    except ImportError as exc:
        raise InvalidInputError(f"{what} needs homog[geo]: pip install 'homog[geo]' (rasterio, with GDAL "
                                "bundled)") from exc
    return rasterio


def _rasterio_or_refuse(what: str) -> None:
    """InvalidInputError ``WHAT needs homog[geo]`` when the extra is missing."""
    _rasterio(what)


def _open(path, *args, **kwargs):
    """``rasterio.open`` with GDAL's "no geotransform" warning silenced: a plain TIFF is said once,
    in homog's words, by whoever needs to say it."""
    import warnings

    rasterio = _rasterio(f"{path}: reading a georeferenced raster")
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        return rasterio.open(path, *args, **kwargs)


def geo_available() -> bool:
    """Whether the geo extra (rasterio) is installed."""
    try:
        import rasterio  # noqa: F401
    except ImportError:
        return False
    return True
