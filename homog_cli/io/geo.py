"""Georeferenced rasters (the ``geo`` extra: rasterio, whose wheels bundle GDAL): what a raster
declares (size, bands, dtype, CRS, geotransform, nodata), 8-bit renderings of it or of a window of
it at a chosen scale (read decimated, so a reference bigger than memory is never decoded whole).
Writing GeoTIFFs is :mod:`homog_cli.io.geotiff`'s; calling GDAL, :mod:`homog_cli.io.gdal`'s.

Pixel convention: homog's pixel centres sit at integer coordinates; GDAL's geotransform maps
pixel *corners* (``x = c + a col + b row``), so homog's pixel ``(x, y)`` is GDAL's
``(x + 0.5, y + 0.5)``; :func:`crs_matrix` folds that in once.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from ..geometry import translation
from .gdal import _open, _rasterio, gdal_errors, geo_available, in_thread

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
