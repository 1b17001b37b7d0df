"""Georeferenced alignment: a photo or scan onto a reference raster that has a CRS (the ``geo``
extra), with every result also in the reference's ground coordinates, and the photo warped into
the reference's grid block by block.

A reference that fits :data:`REF_WORK_PIXELS` is registered whole. A larger one (a 20 000 x 20 000
orthophoto) never is: the photo is first registered on a decimated rendering of all of it
(:data:`COARSE_PIXELS`, read by GDAL from overviews or by decimation), which says where the photo
lies; then the window of the reference under the photo's footprint (plus a margin) is read and
registered at up to :data:`REF_WORK_PIXELS`. Memory is bounded by those two renderings and the
photo, whatever the reference's size.

Frames: ``H`` maps photo pixels to full-resolution reference pixels (homog's conventions: centres
at integers); ``to_crs = crs_matrix(ref) @ H`` maps photo pixels to the reference's CRS.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .errors import EstimationError, InvalidInputError
from .geometry import apply_homography, check_homography, outer_corners, pixel_scale, translation

#: Largest rendering of the reference registered at once (px): a reference up to this size is
#: registered whole at full resolution, a window of a larger one at most at this size.
REF_WORK_PIXELS = 16_000_000
#: Size of the decimated rendering of a large reference that locates the photo (px).
COARSE_PIXELS = 4_000_000
#: Margin around the photo's coarse footprint read for the fine registration (fraction of its size).
WINDOW_MARGIN = 0.15
#: Ground control points written by ``--gcps``: a GCP_GRID x GCP_GRID grid over the photo.
GCP_GRID = 5

log = logging.getLogger("homog.georef")


@dataclass
class Reference:
    """Image b of a registration as :func:`read_reference` found it.

    Attributes
    ----------
    path : str
    info : RasterInfo or None
        A georeferenced raster's header: registered by windows, never read whole (``pixels`` is
        then None).
    pixels : array or None
        Otherwise its pixels: decoded as a picture, or rendered through GDAL.
    read : dict
        What reading did (``LoadedImage.to_dict`` or ``RasterInfo.to_dict``), for the result's
        ``images``.
    """

    path: str
    info: object
    pixels: np.ndarray | None
    read: dict

    @property
    def georeferenced(self) -> bool:
        return self.info is not None


def read_reference(path, config: Config | None = None) -> Reference:
    """Image b of a registration: a raster with a CRS (the geo extra) as its header only, else its
    pixels, decoded as a picture or, for a raster without a CRS that the picture decoders refuse
    (16-bit multiband, a GDAL-only layout), read through GDAL and rendered to 8 bits (said in one
    warning: it is aligned as pixels).

    Raises
    ------
    InvalidInputError
        Unreadable, or over ``config.pipeline.max_pixels``.
    """
    from .io import georeferenced_info, load_image, looks_geo, raster_info, render

    cfg = config or Config()
    info = georeferenced_info(path)
    if info is not None:
        return Reference(str(path), info, None, info.to_dict())
    try:
        loaded = load_image(path, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    except InvalidInputError:
        if not looks_geo(path):
            raise
        plain = raster_info(path)
        log.warning("%s: %s: read through GDAL and aligned as pixels", path, plain.no_crs)
        return Reference(str(path), None, render(path, max_pixels=cfg.pipeline.max_pixels), plain.to_dict())
    if looks_geo(path):
        log.info("%s: %s: aligned as pixels", path, raster_info(path).no_crs)
    return Reference(str(path), None, loaded.pixels, loaded.to_dict())


def read_pair(path_a, path_b, config: Config | None = None) -> tuple[np.ndarray, dict, Reference]:
    """Both images of a registration: ``(pixels of a, what reading a did, image b)``. Image b as
    :func:`read_reference` reads it; image a by :func:`read_photo` when b is georeferenced, else
    as a picture (both pictures decoded at once, on two threads).

    Raises
    ------
    InvalidInputError
        Either unreadable or over the pixel guard; CRSs that differ.
    """
    from .io import georeferenced_info, load_images

    cfg = config or Config()
    info = georeferenced_info(path_b)
    if info is not None:
        ref = Reference(str(path_b), info, None, info.to_dict())
        return (*read_photo(path_a, info, cfg), ref)
    try:
        la, lb = load_images([path_a, path_b], cfg.pipeline.max_pixels,
                             ignore_orientation=cfg.pipeline.ignore_orientation)
    except InvalidInputError:
        ref = read_reference(path_b, cfg)  # the GDAL fallback, or the error of b's own
        la = load_images([path_a], cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)[0]
        return la.pixels, la.to_dict(), ref
    from .io import looks_geo

    if looks_geo(path_b):
        from .io import raster_info

        log.info("%s: %s: aligned as pixels", path_b, raster_info(path_b).no_crs)
    return la.pixels, la.to_dict(), Reference(str(path_b), None, lb.pixels, lb.to_dict())


def read_photo(path, reference, config: Config | None = None) -> tuple[np.ndarray, dict]:
    """Image a of a registration onto the georeferenced ``reference`` (a RasterInfo): a raster
    rendered through GDAL (its CRS must be the reference's when it has one), else a picture.
    Returns ``(pixels, what reading did)``.

    Raises
    ------
    InvalidInputError
        Unreadable, over the pixel guard, or in another CRS than the reference.
    """
    from .io import load_image, looks_geo, raster_info, render

    cfg = config or Config()
    if looks_geo(path):
        ia = raster_info(path)
        if ia.georeferenced and ia.crs != reference.crs and (ia.epsg is None or ia.epsg != reference.epsg):
            raise InvalidInputError(f"{path} and {reference.path}: different CRSs (EPSG {ia.epsg} and "
                                    f"{reference.epsg}); reproject one first (gdalwarp -t_srs)")
        return render(path, max_pixels=cfg.pipeline.max_pixels), ia.to_dict()
    la = load_image(path, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation)
    return la.pixels, la.to_dict()


@dataclass
class GeoAlignment:
    """A photo registered onto a georeferenced reference.

    Attributes
    ----------
    pair : PairResult
        The registration that made ``H`` (of the photo against the reference's window rendering).
    H : (3, 3) array or None
        Photo pixels -> full-resolution reference pixels; None when it failed.
    ref : RasterInfo
    window : (col, row, width, height)
        The part of the reference registered, in its full-resolution pixels.
    scale : float
        Of that window's rendering (1 = full resolution).
    coarse : dict or None
        The locating registration on the decimated whole (scale, verdict), for large references.
    """

    pair: object
    H: np.ndarray | None
    ref: object
    window: tuple
    scale: float
    coarse: dict | None = None
    reason: str | None = None
    photo_size: tuple = (0, 0)
    extra: dict = field(default_factory=dict)

    @property
    def to_crs(self) -> np.ndarray | None:
        from .io import crs_matrix

        return None if self.H is None else crs_matrix(self.ref) @ self.H

    def bounds_ground(self) -> tuple[float | None, float | None]:
        """The 95% error bounds in ground units (of the CRS) instead of pixels of the rendering."""
        q = self.pair.quality.metrics if self.pair is not None else {}
        per_px = self.ref.ground_per_px / self.scale
        b, ob = q.get("error_bound_px"), q.get("overlap_error_bound_px")
        return (None if b is None else b * per_px), (None if ob is None else ob * per_px)

    def view(self, ref_path, max_pixels: int = 100_000_000, bands: tuple[int, ...] | None = None):
        """The reference as it was registered (its window, at its scale: the whole of a reference
        that fits the pixel guard) and the photo's H into it: ``(pixels, H)``, for an overlay or a
        warp that a user looks at.

        Raises
        ------
        InvalidInputError
            When the registration failed (no H), or the rendering is refused (see ``io.render``).
        """
        from .io import render

        if self.H is None:
            raise InvalidInputError("the photo was not placed on the reference: nothing to draw")
        img = render(ref_path, window=self.window, scale=self.scale, bands=bands, max_pixels=max_pixels)
        sx, sy = img.shape[1] / self.window[2], img.shape[0] / self.window[3]
        Hv = pixel_scale(sx, sy) @ translation(-self.window[0], -self.window[1]) @ self.H
        if mirrored(self.ref):  # shown as it was registered: rows reversed, the photo upright
            img = np.ascontiguousarray(img[::-1])
            Hv = _flip_rows(img.shape[0]) @ Hv
        return img, Hv / Hv[2, 2]

    def gcps(self, n: int = GCP_GRID) -> list[tuple[float, float, float, float]]:
        """``(pixel, line, X, Y)`` ground control points on an ``n x n`` grid of the photo (GDAL's
        pixel-corner convention for pixel and line)."""
        w, h = self.photo_size
        xs, ys = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
        pts = np.column_stack([xs.ravel(), ys.ravel()])
        ground = apply_homography(self.to_crs, pts)
        return [(float(x + 0.5), float(y + 0.5), float(X), float(Y)) for (x, y), (X, Y) in zip(pts, ground)]

    def to_dict(self) -> dict:
        b, ob = self.bounds_ground() if self.H is not None else (None, None)
        d = {"reference": self.ref.to_dict(), "window": list(self.window), "scale": round(float(self.scale), 6),
             "coarse": self.coarse, "H_to_crs": None, "corners_crs": None,
             "error_bound_ground": b, "overlap_error_bound_ground": ob}
        if self.H is not None:
            M = self.to_crs
            d["H_to_crs"] = (M / M[2, 2]).tolist()
            d["corners_crs"] = apply_homography(M, outer_corners(*self.photo_size)).tolist()
        if self.reason:
            d["reason"] = self.reason
        return d


def geo_result(d: dict, g: GeoAlignment) -> dict:
    """A pair's result dict (``PairResult.to_dict``) for a georeferenced reference: ``H`` onto the
    reference's full-resolution pixels, sizes and bounds in those pixels, ``geo`` (CRS mapping,
    corners, bounds in ground units), and failure when the photo could not be placed."""
    d = dict(d)
    d["H"] = None if g.H is None else g.H.tolist()
    d["size_b"] = [g.ref.width, g.ref.height]
    for k in ("error_bound_px", "overlap_error_bound_px"):
        if d.get(k) is not None:
            d[k] = d[k] / g.scale  # px of the rendering -> px of the reference
    d["geo"] = g.to_dict()
    if g.H is None:
        d["verdict"] = "failed"
        if g.reason:
            d["reasons"] = [g.reason]
            d["error"] = g.reason
    return d


def _flip_rows(h: int) -> np.ndarray:
    """The map between a rendering of ``h`` rows and its rows reversed (its own inverse)."""
    return np.array([[1.0, 0.0, 0.0], [0.0, -1.0, h - 1.0], [0.0, 0.0, 1.0]])


def mirrored(info) -> bool:
    """Whether a raster's grid is a mirror image of the ground seen from above (south-up: rows run
    north, as a photo's never do): its rendering is registered with its rows reversed, or SIFT,
    which is not mirror-invariant, would find nothing."""
    a, b, _, d, e, _ = info.transform
    return a * e - b * d > 0


def _register(photo, ref_path, window, scale, cfg, rng, bands, label, flip: bool = False):
    from .io import render
    from .pipeline import align_pair

    img = render(ref_path, window=window, scale=scale, bands=bands, max_pixels=cfg.pipeline.max_pixels)
    if flip:
        img = np.ascontiguousarray(img[::-1])
    pair = align_pair(photo, img, cfg, rng=rng, label=label)
    H = None
    if pair.H is not None:
        # rendering px -> full-resolution reference px: undo the scale (per axis, as the rendering
        # was rounded to whole pixels: 0.956 asked, 0.95611 and 0.95629 got, is 0.08 px over 800),
        # then the window's offset
        sx, sy = img.shape[1] / window[2], img.shape[0] / window[3]
        Hr = _flip_rows(img.shape[0]) @ pair.H if flip else pair.H
        H = translation(window[0], window[1]) @ np.linalg.inv(pixel_scale(sx, sy)) @ Hr
        H = H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
    return pair, H


def align_to_reference(photo: np.ndarray, ref_path, config: Config | None = None, *, rng=0,
                       bands: tuple[int, ...] | None = None, label: str | None = None) -> GeoAlignment:
    """Register ``photo`` (an array as :func:`~homog_cli.pipeline.align_pair` takes) onto the
    georeferenced raster ``ref_path``; see the module's docstring for how a large one is read.

    Returns
    -------
    GeoAlignment
        ``H`` None (and ``pair.verdict`` failed, or ``reason``) when the photo could not be placed.

    Raises
    ------
    InvalidInputError
        The reference cannot be read, has no CRS, or a band that does not exist.
    EstimationError
        As :func:`~homog_cli.pipeline.align_pair` (no homography at all).
    """
    from .io import raster_info

    cfg = config or Config()
    info = raster_info(ref_path)
    if not info.georeferenced:
        raise InvalidInputError(f"{ref_path}: {info.no_crs}: align it as pixels instead")
    full = (0, 0, info.width, info.height)
    size = (photo.shape[1], photo.shape[0])
    npx = info.width * info.height
    flip = mirrored(info)
    if npx <= REF_WORK_PIXELS:
        pair, H = _register(photo, ref_path, full, 1.0, cfg, rng, bands, label, flip)
        return GeoAlignment(pair, H, info, full, 1.0, photo_size=size)
    s0 = math.sqrt(COARSE_PIXELS / npx)
    # Locating needs a rough H only: no tracked refit (the fine registration does it), and a
    # suspect verdict is enough to know where to read; ASIFT only when SIFT cannot place it at
    # all (on the 20 000 px benchmark reference, escalating a suspect locate cost 4.8 s of 11).
    import dataclasses

    locate = dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, track=False, escalate=False))
    pair0, H0 = _register(photo, ref_path, full, s0, locate, rng, bands, label, flip)
    if H0 is None and cfg.pipeline.escalate:
        pair0, H0 = _register(photo, ref_path, full, s0, dataclasses.replace(
            cfg, pipeline=dataclasses.replace(cfg.pipeline, track=False)), rng, bands, label, flip)
    coarse = {"scale": round(s0, 6), "verdict": pair0.verdict}
    if H0 is None:
        return GeoAlignment(pair0, None, info, full, s0, coarse, "the photo could not be located on the decimated "
                            "reference: " + pair0.failure("the photo", "the reference"), photo_size=size)
    corners = apply_homography(H0, outer_corners(*size))
    if not np.isfinite(corners).all():
        return GeoAlignment(pair0, None, info, full, s0, coarse, "the photo's footprint crosses its horizon",
                            photo_size=size)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    margin = WINDOW_MARGIN * (hi - lo)
    c0, r0 = np.maximum(np.floor(lo - margin), 0).astype(int)
    c1, r1 = np.minimum(np.ceil(hi + margin), [info.width, info.height]).astype(int)
    if c1 <= c0 or r1 <= r0:
        return GeoAlignment(pair0, None, info, full, s0, coarse, "the photo lies outside the reference",
                            photo_size=size)
    window = (int(c0), int(r0), int(c1 - c0), int(r1 - r0))
    s1 = min(1.0, math.sqrt(REF_WORK_PIXELS / (window[2] * window[3])))
    pair, H = _register(photo, ref_path, window, s1, cfg, rng, bands, label, flip)
    return GeoAlignment(pair, H, info, window, s1, coarse, photo_size=size)


def warp_to_reference(photo_bands: np.ndarray, H, ref, path, *, max_pixels: int = 100_000_000) -> dict:
    """Warp a photo into the reference's grid and CRS as a GeoTIFF at ``path``, block by block.

    Parameters
    ----------
    photo_bands : (bands, h, w) array
        The photo in its own dtype (uint8, uint16, float32 ...) and bands.
    H : (3, 3) array
        Photo pixels -> reference pixels.
    ref : RasterInfo
        The reference (its size, CRS and geotransform make the output's grid).

    Only the blocks that the photo's footprint touches are computed and written; the others stay
    empty (alpha 0, or nodata for float data). Peak memory: the photo and a few blocks.

    Returns
    -------
    dict
        ``blocks`` written, ``window`` (the footprint's bounding box in reference pixels).

    Raises
    ------
    EstimationError
        The photo's footprint lies outside the reference's grid.
    CanvasError
        The footprint covers more than ``max_pixels`` of the grid.
    InvalidInputError
        Bands of a type OpenCV cannot warp (int8, complex, 64-bit integers).
    """
    from .compose import warp_image
    from .io import BLOCK, GeoTiffWriter

    H = check_homography(H, "H")
    bands, h, w = photo_bands.shape
    corners = apply_homography(H, outer_corners(w, h))
    finite = np.isfinite(corners).all()
    lo = np.floor(corners.min(axis=0)) if finite else np.array([0.0, 0.0])
    hi = np.ceil(corners.max(axis=0)) if finite else np.array([ref.width, ref.height], float)
    c0, r0 = (max(0, int(v)) for v in lo)
    c1, r1 = min(ref.width, int(hi[0]) + 1), min(ref.height, int(hi[1]) + 1)
    if c1 <= c0 or r1 <= r0:
        raise EstimationError("the photo's footprint lies outside the reference's grid: nothing to write")
    if (c1 - c0) * (r1 - r0) > max_pixels:
        from .errors import CanvasError

        raise CanvasError(f"the photo's footprint covers {c1 - c0}x{r1 - r0} px of the reference, more than "
                          f"--max-pixels ({max_pixels:.3g}): check H, or raise --max-pixels")
    dtype = photo_bands.dtype
    if dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):  # what OpenCV warps
        raise InvalidInputError(f"a photo of {dtype} pixels: expected uint8, uint16, int16, float32 or float64 "
                                "bands (convert it first: gdal_translate -ot UInt16 or -ot Float32)")
    floating = np.issubdtype(dtype, np.floating)
    alpha_value = None if floating else np.iinfo(dtype).max
    hwc = np.moveaxis(photo_bands, 0, -1)
    n = 0
    with GeoTiffWriter(path, ref, bands, str(dtype), alpha=not floating,
                       nodata=float("nan") if floating else None) as out:
        for row in range(r0 // BLOCK * BLOCK, r1, BLOCK):
            for col in range(c0 // BLOCK * BLOCK, c1, BLOCK):
                bw, bh = min(BLOCK, ref.width - col), min(BLOCK, ref.height - row)
                Hb = translation(-col, -row) @ H
                parts, mask = [], None
                for k in range(0, bands, 3):  # 3 at a time: a 4th channel would be taken for alpha
                    chunk = np.ascontiguousarray(hwc[..., k:k + 3])
                    warped, m = warp_image(chunk if chunk.shape[2] > 1 else chunk[..., 0], Hb, (bw, bh),
                                           max_pixels=max_pixels)
                    parts.append(warped.reshape(bh, bw, -1))
                    mask = m
                if not (mask > 0).any():
                    continue
                data = np.moveaxis(np.concatenate(parts, axis=2), -1, 0).astype(dtype, copy=False)
                if floating:
                    data = np.where(mask[None] > 0, data, np.nan).astype(dtype)
                else:
                    data = np.concatenate([data, np.where(mask > 0, alpha_value, 0).astype(dtype)[None]])
                out.write((col, row, bw, bh), data)
                n += 1
    return {"blocks": n, "window": [c0, r0, c1 - c0, r1 - r0]}
