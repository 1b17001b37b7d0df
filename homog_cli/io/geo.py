"""Georeferenced rasters (the ``geo`` extra: rasterio, whose wheels bundle GDAL): what a raster
declares (size, bands, dtype, CRS, geotransform, nodata), 8-bit renderings of it or of a window of
it at a chosen scale (read decimated, so a reference bigger than memory is never decoded whole),
GeoTIFF output written block by block and finished as a Cloud-Optimized GeoTIFF, and ground
control point files.

Pixel convention: homog's pixel centres sit at integer coordinates; GDAL's geotransform maps
pixel *corners* (``x = c + a col + b row``), so homog's pixel ``(x, y)`` is GDAL's
``(x + 0.5, y + 0.5)``; :func:`crs_matrix` folds that in once.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from ..geometry import translation
from .files import default_mode

#: Extensions tried as georeferenced rasters (when the geo extra is installed).
GEO_SUFFIXES = (".tif", ".tiff", ".vrt", ".jp2", ".img")
#: Block size of the GeoTIFFs homog writes (px, tiled).
BLOCK = 512
#: GDAL's block cache while a GeoTIFF is written (MB).
GDAL_CACHE_MB = 256
#: Percentiles of the per-band stretch to 8 bits (valid pixels only).
STRETCH = (2.0, 98.0)
#: Source pixels a decimated read may go through when the raster has no overviews: GDAL reads
#: every one of them (a 10^6 x 10^6 VRT would take hours), so a larger read is refused.
READ_BUDGET_PIXELS = 2_000_000_000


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


@dataclass(frozen=True)
class RasterInfo:
    """What a raster declares.

    Attributes
    ----------
    path : str
    width, height, count : int
        Size (px) and number of bands.
    dtype : str
        Of the bands (``uint8``, ``uint16``, ``float32`` ...).
    crs : str or None
        The coordinate reference system as WKT, None when the raster has none.
    transform : tuple of 6 floats
        GDAL's geotransform coefficients ``(a, b, c, d, e, f)``: ``x = a col + b row + c``,
        ``y = d col + e row + f`` at pixel corners.
    nodata : float or None
    epsg : int or None
    n_gcps : int
        Ground control points of a raster georeferenced by them instead of a geotransform (which
        homog does not read: it is aligned as pixels, and said so).
    """

    path: str
    width: int
    height: int
    count: int
    dtype: str
    crs: str | None
    transform: tuple
    nodata: float | None
    epsg: int | None = None
    n_gcps: int = 0

    @property
    def no_crs(self) -> str:
        """How a raster without a CRS is named in homog's lines."""
        if self.n_gcps:
            return (f"is georeferenced by {self.n_gcps} ground control points, not a geotransform (gdalwarp it to "
                    "register on its CRS)")
        return "has no CRS (a plain TIFF)"

    @property
    def georeferenced(self) -> bool:
        return self.crs is not None

    @property
    def ground_per_px(self) -> float:
        """Ground units (of the CRS, usually metres) per pixel: the square root of the pixel area."""
        a, b, _, d, e, _ = self.transform
        return float(abs(a * e - b * d) ** 0.5)

    def to_dict(self) -> dict:
        return {"path": self.path, "size": [self.width, self.height], "bands": self.count, "dtype": self.dtype,
                "crs": self.crs, "epsg": self.epsg, "transform": list(self.transform), "nodata": self.nodata,
                "ground_per_px": self.ground_per_px if self.georeferenced else None}


def looks_geo(path) -> bool:
    """Whether ``path`` is a raster to read through GDAL: a GeoTIFF-like extension and the extra
    installed (without it, GeoTIFFs are read as plain pictures)."""
    return str(path) != "-" and Path(str(path)).suffix.lower() in GEO_SUFFIXES and geo_available()


def raster_info(path) -> RasterInfo:
    """What ``path`` declares, read from its header.

    Raises
    ------
    InvalidInputError
        Missing, or not a raster GDAL reads.
    """
    _rasterio(f"{path}: reading a georeferenced raster")
    from rasterio.errors import RasterioIOError

    if not Path(str(path)).is_file():
        raise InvalidInputError(f"{path}: no such file")
    try:
        with _open(path) as ds:
            crs = ds.crs
            t = ds.transform
            n_gcps = len(ds.gcps[0]) if crs is None else 0
            epsg = None
            if crs is not None:
                with contextlib.suppress(Exception):
                    epsg = crs.to_epsg()
            return RasterInfo(str(path), ds.width, ds.height, ds.count, str(ds.dtypes[0]),
                              crs.to_wkt() if crs is not None else None, (t.a, t.b, t.c, t.d, t.e, t.f),
                              ds.nodata, epsg, n_gcps)
    except RasterioIOError as exc:
        raise InvalidInputError(f"{path}: not a raster GDAL can read ({str(exc).splitlines()[0]})") from exc


def georeferenced_info(path) -> RasterInfo | None:
    """``path``'s :class:`RasterInfo` when it is a raster with a CRS read through the geo extra
    (:func:`looks_geo`), else None: what decides that a command takes its georeferenced path."""
    if not looks_geo(path):
        return None
    info = raster_info(path)
    if not info.georeferenced:
        return None
    a, b, c, d, e, f = info.transform
    if not all(np.isfinite(info.transform)) or abs(a * e - b * d) < 1e-300:
        raise InvalidInputError(f"{path}: its geotransform {info.transform} has no pixel size (a zero or "
                                "non-finite scale): fix it (gdal_edit.py -a_ullr or -tr) before registering on it")
    return info


def crs_matrix(info: RasterInfo) -> np.ndarray:
    """3x3 matrix from homog's pixel coordinates of the raster (centres at integers) to its CRS."""
    a, b, c, d, e, f = info.transform
    A = np.array([[a, b, c], [d, e, f], [0.0, 0.0, 1.0]])
    return A @ translation(0.5, 0.5)  # centres at integers -> GDAL's pixel-corner convention


def render(path, *, window: tuple[int, int, int, int] | None = None, scale: float = 1.0,
           bands: tuple[int, ...] | None = None, max_pixels: int = 100_000_000) -> np.ndarray:
    """An 8-bit rendering of the raster (or of ``window = (col, row, width, height)`` of it) at
    ``scale`` (<= 1: read decimated by GDAL, from overviews when there are some), for registration.

    Each band is stretched from its 2nd to its 98th percentile over valid pixels; one band gives
    grey, three colour (``bands`` are 1-based, in R, G, B order; default: the first,
    or the first three when there are three or more). Nodata and masked pixels become the alpha
    channel (0), so that no feature is detected there.

    Returns
    -------
    (h, w, 4) uint8 array: BGR (grey replicated) with alpha.

    Raises
    ------
    InvalidInputError
        A band that does not exist, a rendering above ``max_pixels``, or a window without a valid
        pixel (nodata only).
    """
    _rasterio(f"{path}: reading a georeferenced raster")
    with gdal_errors(path):
        data, (col, row, w, h) = in_thread(_read_rendering, path, window, scale, bands, max_pixels)
    # NaN and infinities are no data even where the raster declares none.
    valid = ~np.ma.getmaskarray(data).any(axis=0)
    if np.issubdtype(data.dtype, np.floating):
        valid &= np.isfinite(np.ma.getdata(data)).all(axis=0)
    if not valid.any():
        raise InvalidInputError(f"{path}: the window {col},{row} {w}x{h} holds nodata only")
    # The percentiles from about a million valid pixels (a regular subsample): the same stretch
    # to a grey level, in a fraction of a sort of 16 MP.
    step = max(1, int((valid.size / 1_000_000) ** 0.5))
    sub_valid = valid[::step, ::step]
    out = []
    for k in range(data.shape[0]):
        band = np.ma.getdata(data[k])
        lo, hi = np.percentile(band[::step, ::step][sub_valid], STRETCH)
        hi = hi if hi > lo else lo + 1.0
        x = band.astype(np.float32)
        x -= np.float32(lo)
        x *= np.float32(255.0 / (hi - lo))
        np.clip(x, 0, 255, out=x)
        x[~valid] = 0  # NaN, infinities and nodata: drawn black, under alpha 0
        out.append(x.astype(np.uint8))
    alpha = np.where(valid, np.uint8(255), np.uint8(0))
    if len(out) == 3:
        return np.dstack([out[2], out[1], out[0], alpha])  # R, G, B bands -> BGR
    return np.dstack([out[0], out[0], out[0], alpha])


def _read_rendering(path, window, scale, bands, max_pixels):
    """:func:`render`'s read (on :func:`in_thread`'s worker): the masked bands and the window."""
    from rasterio.enums import Resampling
    from rasterio.windows import Window

    with _open(path) as ds:
        if bands is None:
            bands = (1, 2, 3) if ds.count >= 3 else (1,)
        bad = [b for b in bands if not 1 <= b <= ds.count]
        if bad:
            raise InvalidInputError(f"{path}: band {bad[0]} does not exist (the raster has {ds.count})")
        col, row, w, h = window if window is not None else (0, 0, ds.width, ds.height)
        ow, oh = max(1, round(w * scale)), max(1, round(h * scale))
        if ow * oh > max_pixels:
            raise InvalidInputError(f"{path}: a rendering of {ow}x{oh} px is above the pixel limit {max_pixels} "
                                    "(--max-pixels)")
        if scale < 1 and w * h > READ_BUDGET_PIXELS and not ds.overviews(bands[0]):
            raise InvalidInputError(
                f"{path}: {ds.width}x{ds.height} px without overviews; reading {w}x{h} of it decimated means "
                f"reading every pixel ({w * h / 1e9:.3g} GP, more than {READ_BUDGET_PIXELS / 1e9:g} GP): build "
                "overviews first (gdaladdo -r average FILE) or crop it (gdal_translate -srcwin)")
        data = ds.read(list(bands), window=Window(col, row, w, h), out_shape=(len(bands), oh, ow),
                       resampling=Resampling.average if scale < 1 else Resampling.nearest, masked=True)
    return data, (col, row, w, h)


def read_bands(path) -> np.ndarray:
    """Every band of a (photo-sized) raster at full resolution, ``(bands, h, w)`` in its dtype."""
    _rasterio(f"{path}: reading a georeferenced raster")
    with gdal_errors(path), _open(path) as ds:
        return ds.read()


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
