"""GeoTIFF output: written block by block in a reference's grid and CRS and finished, on success
only, as a Cloud-Optimized GeoTIFF (overviews, then GDAL's COG copy); small GeoTIFFs in one go;
ground control point files."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from .files import default_mode
from .gdal import _open, _rasterio, gdal_errors, in_thread
from .geo import BLOCK, GDAL_CACHE_MB, RasterInfo

__all__ = ["GeoTiffWriter", "write_geotiff", "gcp_text"]


class GeoTiffWriter:
    """A GeoTIFF in a reference's CRS and grid, written block by block and finished, on success
    only, as a Cloud-Optimized GeoTIFF (tiled, DEFLATE, with overviews) renamed into place.

    ``with GeoTiffWriter(path, info, count, dtype, alpha=True) as w: w.write(window, data)``;
    ``data`` is ``(bands, h, w)`` (the alpha band last when ``alpha``). On an exception (a signal
    included) nothing is left at ``path`` and the temporary files are removed.
    """

    def __init__(self, path, ref: RasterInfo, count: int, dtype: str, *, alpha: bool = True,
                 nodata: float | None = None, cog: bool = True):
        self.path, self.ref, self.count, self.dtype, self.alpha, self.nodata = Path(path), ref, count, dtype, alpha, nodata
        self.cog = cog
        self._tmp = self._ds = None

    def __enter__(self):
        rasterio = _rasterio(f"{self.path}: writing a GeoTIFF")
        from rasterio.transform import Affine

        # GDAL's block cache defaults to 5% of RAM (1.2 GB here), which overviews and the COG copy
        # of a 20 000 px grid fill: bounded, so that memory is the photo and a few blocks.
        self._env = rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB)
        self._env.__enter__()

        a, b, c, d, e, f = self.ref.transform
        profile = {"driver": "GTiff", "width": self.ref.width, "height": self.ref.height,
                   "count": self.count + (1 if self.alpha else 0), "dtype": self.dtype, "tiled": True,
                   "blockxsize": BLOCK, "blockysize": BLOCK, "compress": "deflate", "BIGTIFF": "IF_SAFER",
                   "SPARSE_OK": "TRUE"}
        if self.ref.crs is not None:  # a plain mosaic has neither
            profile.update(crs=self.ref.crs, transform=Affine(a, b, c, d, e, f))
        if self.nodata is not None and not self.alpha:
            profile["nodata"] = self.nodata
        folder = self.path.parent if str(self.path.parent) else Path(".")
        try:
            fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp.tif", dir=folder)
            os.close(fd)
            self._ds = _open(self._tmp, "w", **profile)
        except BaseException:  # nothing left behind, the cache setting restored
            if self._tmp:
                with contextlib.suppress(OSError):
                    os.unlink(self._tmp)
            self._env.__exit__(None, None, None)
            raise
        if self.alpha:
            from rasterio.enums import ColorInterp

            interp = [ColorInterp.gray] * self.count if self.count != 3 else \
                [ColorInterp.red, ColorInterp.green, ColorInterp.blue]
            self._ds.colorinterp = interp + [ColorInterp.alpha]
        return self

    def write(self, window: tuple[int, int, int, int], data: np.ndarray) -> None:
        from rasterio.windows import Window

        col, row, w, h = window
        with gdal_errors(self.path, writing=True):
            self._ds.write(data, window=Window(col, row, w, h))

    def __exit__(self, exc_type, exc, tb):
        cog = None
        try:
            if exc_type is None and not self.cog:
                # A plain tiled BigTIFF (a mosaic of its own canvas): renamed as it is.
                with gdal_errors(self.path, writing=True):
                    self._ds.close()
                self._ds = None
                default_mode(self._tmp)
                os.replace(self._tmp, self.path)
                self._tmp = None
            elif exc_type is None:
                with gdal_errors(self.path, writing=True):
                    self._ds.close()
                self._ds = None
                folder = self.path.parent if str(self.path.parent) else Path(".")
                fd, cog = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".cog.tif", dir=folder)
                os.close(fd)
                # Overviews and the COG copy are long GDAL calls: on a worker thread, so that a
                # signal is acted on (and these files removed) at once.
                with gdal_errors(self.path, writing=True):
                    _build_overviews(self._tmp, self.ref.width, self.ref.height)
                    in_thread(_copy_cog, self._tmp, cog)
                default_mode(cog)
                os.replace(cog, self.path)
                cog = None
        finally:
            if self._ds is not None:
                with contextlib.suppress(Exception):  # closing after a failed write: nothing to flush
                    self._ds.close()
            for p in (self._tmp, cog):
                if p:
                    with contextlib.suppress(OSError):
                        os.unlink(p)
            self._env.__exit__(None, None, None)
        return False


#: Grids above this many pixels get their overviews built in a child process: GDAL's overview
#: builder holds Python's lock for its whole run (107 s on a sparse 60 000 px grid), which a
#: signal could not interrupt; a child is killed at once.
CHILD_OVERVIEW_PIXELS = 100_000_000

_OVERVIEW_SCRIPT = """
import json, sys
import rasterio
from rasterio.enums import Resampling
path, factors, cache = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
with rasterio.Env(GDAL_CACHEMAX=cache), rasterio.open(path, "r+") as ds:
    ds.build_overviews(factors, Resampling.average)
"""


def _build_overviews(tmp: str, width: int, height: int) -> None:
    """Average overviews on the tiled file ``tmp``, in this process for a small grid, in a child
    (killed on a signal, :data:`CHILD_OVERVIEW_PIXELS`) for a large one.

    Raises
    ------
    OSError
        The child failed (its last line of stderr in the message).
    """
    import json
    import subprocess
    import sys

    from rasterio.enums import Resampling

    factors = [2 ** k for k in range(1, 12) if max(width, height) / 2 ** k >= BLOCK / 2]
    if not factors:
        return
    if width * height <= CHILD_OVERVIEW_PIXELS:
        with _open(tmp, "r+") as ds:
            ds.build_overviews(factors, Resampling.average)
        return
    proc = subprocess.Popen([sys.executable, "-c", _OVERVIEW_SCRIPT, tmp, json.dumps(factors), str(GDAL_CACHE_MB)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        while True:
            try:
                proc.wait(timeout=0.1)  # short waits: a signal's exception is raised here at once
                break
            except subprocess.TimeoutExpired:
                continue
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    err = proc.stderr.read().decode("utf-8", "replace").strip().splitlines()
    proc.stderr.close()
    if proc.returncode != 0:
        import errno

        raise OSError(errno.EIO, f"building overviews failed ({err[-1] if err else proc.returncode})", tmp)


def _copy_cog(tmp: str, cog: str) -> None:
    """The tiled file ``tmp`` (with its overviews) copied to ``cog`` as a Cloud-Optimized GeoTIFF,
    block by block (no full read); run on :func:`in_thread`'s worker, GDAL releasing Python's
    lock, so a signal is acted on."""
    from rasterio.shutil import copy

    rasterio = _rasterio()
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB):  # GDAL's options are per thread here
        copy(tmp, cog, driver="COG", COMPRESS="DEFLATE", BLOCKSIZE=BLOCK, BIGTIFF="IF_SAFER",
             OVERVIEWS="FORCE_USE_EXISTING")


def write_geotiff(path, data: np.ndarray, crs: str, transform: tuple, *, nodata=None) -> Path:
    """A small GeoTIFF (``data``: ``(bands, h, w)``) in one go, atomically (synthetic references)."""
    rasterio = _rasterio(f"{path}: writing a GeoTIFF")
    from rasterio.transform import Affine

    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.tif", dir=folder)
    os.close(fd)
    try:
        a, b, c, d, e, f = transform
        with rasterio.open(tmp, "w", driver="GTiff", width=data.shape[2], height=data.shape[1], count=data.shape[0],
                           dtype=str(data.dtype), crs=crs, transform=Affine(a, b, c, d, e, f), tiled=True,
                           blockxsize=BLOCK, blockysize=BLOCK, compress="deflate", nodata=nodata) as ds:
            ds.write(data)
        default_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def gcp_text(gcps: list[tuple[float, float, float, float]], fmt: str, crs: str | None) -> str:
    """Ground control points as text: ``fmt`` ``points`` (QGIS georeferencer: ``mapX,mapY,sourceX,
    sourceY,enable,dX,dY,residual``, source pixels with y down as negative rows, QGIS's
    convention) or ``gdal`` (``-gcp pixel line X Y`` options for ``gdal_translate``).
    ``gcps`` are ``(pixel, line, X, Y)`` with GDAL's pixel-corner convention."""
    if fmt == "points":
        head = f"#CRS: {crs}\n" if crs else ""
        return head + "mapX,mapY,sourceX,sourceY,enable,dX,dY,residual\n" + "".join(
            f"{X!r},{Y!r},{p!r},{-l!r},1,0,0,0\n" for p, l, X, Y in gcps)
    return "".join(f"-gcp {p!r} {l!r} {X!r} {Y!r}\n" for p, l, X, Y in gcps)
