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
            epsg = None
            if crs is not None:
                with contextlib.suppress(Exception):
                    epsg = crs.to_epsg()
            return RasterInfo(str(path), ds.width, ds.height, ds.count, str(ds.dtypes[0]),
                              crs.to_wkt() if crs is not None else None, (t.a, t.b, t.c, t.d, t.e, t.f),
                              ds.nodata, epsg)
    except RasterioIOError as exc:
        raise InvalidInputError(f"{path}: not a raster GDAL can read ({str(exc).splitlines()[0]})") from exc


def georeferenced_info(path) -> RasterInfo | None:
    """``path``'s :class:`RasterInfo` when it is a raster with a CRS read through the geo extra
    (:func:`looks_geo`), else None: what decides that a command takes its georeferenced path."""
    if not looks_geo(path):
        return None
    info = raster_info(path)
    return info if info.georeferenced else None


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
    data, (col, row, w, h) = in_thread(_read_rendering, path, window, scale, bands, max_pixels)
    valid = ~np.ma.getmaskarray(data).any(axis=0)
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
    rasterio = _rasterio(f"{path}: reading a georeferenced raster")
    with rasterio.open(path) as ds:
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
        self._ds.write(data, window=Window(col, row, w, h))

    def __exit__(self, exc_type, exc, tb):
        cog = None
        try:
            if exc_type is None and not self.cog:
                # A plain tiled BigTIFF (a mosaic of its own canvas): renamed as it is.
                self._ds.close()
                self._ds = None
                default_mode(self._tmp)
                os.replace(self._tmp, self.path)
                self._tmp = None
            elif exc_type is None:
                self._ds.close()
                self._ds = None
                folder = self.path.parent if str(self.path.parent) else Path(".")
                fd, cog = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".cog.tif", dir=folder)
                os.close(fd)
                # Overviews and the COG copy are long GDAL calls: on a worker thread, so that a
                # signal is acted on (and these files removed) at once.
                in_thread(_finish_cog, self._tmp, cog, max(self.ref.width, self.ref.height))
                default_mode(cog)
                os.replace(cog, self.path)
                cog = None
        finally:
            if self._ds is not None:
                self._ds.close()
            for p in (self._tmp, cog):
                if p:
                    with contextlib.suppress(OSError):
                        os.unlink(p)
            self._env.__exit__(None, None, None)
        return False


def _finish_cog(tmp: str, cog: str, side: int) -> None:
    """Overviews on the tiled file ``tmp``, then its copy to ``cog`` as a Cloud-Optimized GeoTIFF
    (block by block: no full read); opens and closes its own datasets (:func:`in_thread`)."""
    from rasterio.enums import Resampling
    from rasterio.shutil import copy

    rasterio = _rasterio()
    factors = [2 ** k for k in range(1, 12) if side / 2 ** k >= BLOCK / 2]
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB):  # GDAL's options are per thread here
        if factors:
            with _open(tmp, "r+") as ds:
                ds.build_overviews(factors, Resampling.average)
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
