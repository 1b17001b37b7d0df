"""Stitching many images of one plane: :func:`~homog_cli.mosaic.registration.register_views`
(or, on a georeferenced raster, each image placed on it), then composition of the pixels by
:mod:`homog_cli.compose`; the result and its report."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from .. import SCHEMA_VERSION
from ..io import code_version
from ..config import Config
from ..errors import InvalidInputError, StitchError
from .registration import Registration, _as_arrays, _check_args, best_pair, describe_best, register_views

__all__ = ["Registration", "StitchResult", "StitchReport", "best_pair", "describe_best", "register_views",
           "stitch_images"]


@dataclass(frozen=True)
class StitchResult:
    """Outcome of :func:`stitch_images`.

    Attributes
    ----------
    pano : (h, w, 4) uint8 BGRA array or None
        Alpha = union of the footprints; None when the mosaic was written block by block
        (``raster``).
    transforms : list of (3, 3) arrays or None
        ``transforms[i]`` maps image i into ``pano``; None for an image left out.
    reference : int
    used, skipped : tuple of int
        Images in the mosaic, and those that connect to nothing (only with ``partial``).
    edges : tuple of dict
        Every pair tried (see :class:`Registration`).
    timings : dict
    adjustment : dict or None
    """

    pano: np.ndarray
    transforms: list
    reference: int
    used: tuple
    skipped: tuple
    edges: tuple
    timings: dict
    adjustment: dict | None = None
    canvas: tuple | None = None  # (width, height) of a mosaic written block by block
    raster: dict | None = None  # how it was written: path, tiles, georeferenced, crs

    def to_dict(self, names: list[str] | None = None) -> dict:
        names = names or [str(i) for i in range(len(self.transforms))]
        w, h = (self.pano.shape[1], self.pano.shape[0]) if self.pano is not None else self.canvas
        return {
            "canvas": [int(w), int(h)],
            "raster": self.raster,
            "reference": names[self.reference],
            "transforms": [{"image": names[i], "H": self.transforms[i].tolist()} for i in self.used],
            "skipped": [names[i] for i in self.skipped],
            "pairs": [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in self.edges],
            "timings": {k: round(float(v), 3) for k, v in self.timings.items()},
            "adjustment": self.adjustment,
            "schema_version": SCHEMA_VERSION, "version": code_version(),
        }


@dataclass(frozen=True)
class StitchReport:
    """The report of one stitch, what ``homog stitch --report`` writes: a :class:`StitchResult`
    with what made it, or a failure with every pair's verdict (no mosaic, no transforms).

    Attributes
    ----------
    status : {"ok", "failed"}
    config : Config
    seed : int
    result : StitchResult or None
    names : list of str
        What the images are called (the paths given).
    output : str or None
        Where the mosaic went.
    images : list of dict
        What reading did to each image.
    error : str or None
    unconnected, pairs : list of dict
        Of a failure (:class:`~homog_cli.errors.StitchError`): each image left out with its best
        pair, and every pair tried.
    """

    status: str
    config: Config
    seed: object
    result: StitchResult | None = None
    names: list | None = None
    output: str | None = None
    images: list | None = None
    error: str | None = None
    unconnected: list = ()
    pairs: list = ()

    @classmethod
    def ok(cls, result: StitchResult, config: Config, seed, output, names, images=None) -> "StitchReport":
        return cls("ok", config, seed, result, names, output, images)

    @classmethod
    def failed(cls, exc: Exception, config: Config, seed) -> "StitchReport":
        """From the error that stopped the stitch (a :class:`~homog_cli.errors.StitchError` names
        the unconnected images and every pair; another error, a canvas that cannot be made, has
        neither)."""
        return cls("failed", config, seed, error=str(exc), unconnected=list(getattr(exc, "unconnected", ())),
                   pairs=list(getattr(exc, "pairs", ())))

    def to_dict(self) -> dict:
        d = self.result.to_dict(self.names) if self.result is not None else {
            "error": self.error, "unconnected": list(self.unconnected), "pairs": list(self.pairs),
            "schema_version": SCHEMA_VERSION, "version": code_version()}
        d.update(status=self.status, config=self.config.to_dict(), seed=self.seed, output=self.output)
        if self.images is not None:
            d["images"] = self.images
        return d


#: Largest canvas written block by block (px): bounded by disk and time, not memory (a BigTIFF).
STREAM_MAX_PIXELS = 50_000_000_000


@dataclass
class _OnReference:
    """Images placed on a georeferenced raster (:func:`_place_on_reference`)."""

    transforms: dict  # image index -> H onto the raster's full-resolution pixels
    reg: Registration | None  # the mosaic among the images, when two of them connect
    skipped: tuple
    how: dict
    info: object
    edges: tuple


def _place_on_reference(images, cfg, ref_raster, *, reference, partial, names, rng, progress, workers, scheduler):
    """Every image that belongs on ``ref_raster``: the images that connect to each other, placed
    through their reference image's registration onto the raster, and each of the others
    registered onto the raster alone (where a photo that overlaps no other photo still belongs).

    A photo placed alone must register with the verdict ``ok``: no neighbour checks it.

    Raises
    ------
    StitchError
        Images that neither connect to another nor register onto the raster, unless ``partial``;
        with ``partial`` too when no image is placed.
    """
    from ..georef import align_to_reference

    # Photo pairs are not escalated: a photo they leave out is registered onto the raster, which
    # escalates as it needs (one registration per photo instead of one per pair).
    among = dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, escalate=False))
    try:
        reg = register_views(images, among, reference=reference, partial=True, names=names, rng=rng,
                             progress=progress, workers=workers, scheduler=scheduler)
        edges = reg.edges
    except StitchError as exc:  # no two images connect: each is placed alone
        reg, edges = None, tuple({k: v for k, v in e.items() if k not in ("a", "b")} for e in exc.pairs)
    placed, placements, why, info, anchor = {}, {}, {}, None, None
    if reg is not None:
        k0 = reg.reference
        g = align_to_reference(images[k0], ref_raster, cfg, rng=rng, label=f"{names[k0]} -> {ref_raster}")
        info = g.ref
        if g.H is not None:
            anchor = {"reference_H": g.H.tolist(), "reference_verdict": g.pair.verdict}
            for k, T in reg.transforms.items():
                placed[k] = g.H @ T
                placements[k] = {"image": names[k], "via": "mosaic", "verdict": g.pair.verdict}
        else:
            why[k0] = g.reason or g.pair.failure(names[k0], str(ref_raster))
    for k in range(len(images)):
        if k in placed:
            continue
        g = align_to_reference(images[k], ref_raster, cfg, rng=rng, label=f"{names[k]} -> {ref_raster}")
        info = g.ref
        if g.H is not None and g.pair.verdict == "ok":
            placed[k] = g.H
            placements[k] = {"image": names[k], "via": "reference", "verdict": "ok"}
        else:
            why[k] = (g.reason or (g.pair.failure(names[k], str(ref_raster)) if g.H is None else
                                   f"{g.pair.verdict} on the reference: " + "; ".join(g.pair.quality.reasons)))
    skipped = tuple(k for k in range(len(images)) if k not in placed)
    if skipped and (not partial or not placed):
        named = [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in edges]
        unconnected = [{"image": names[k], "best": best_pair(k, named, names), "reference": why.get(k)}
                       for k in skipped]
        lines = "; ".join(f"{u['image']} ({describe_best(u['best'])}; onto {ref_raster}: {u['reference']})"
                          for u in unconnected)
        tail = " (partial=True stitches the rest)" if placed else ""
        raise StitchError(f"these images connect to no other and do not register onto the reference: {lines}{tail}",
                          unconnected=unconnected, pairs=named, n_images=len(images), n_connected=len(placed))
    how = {"georeferenced": True, "crs": info.crs, "epsg": info.epsg, **(anchor or {}),
           "placed": [placements[k] for k in sorted(placements)]}
    return _OnReference(placed, reg, skipped, how, info, edges)


def _write_tiles(images, transforms, canvas, cfg, raster, info, cog: bool) -> int:
    """Compose onto ``canvas`` block by block into the GeoTIFF ``raster`` (``info``'s grid), in
    the images' bands and depth (grey: one band; colour: R, G, B), with an alpha band: tiles
    written."""
    from ..compose import bgra, compose_tiles, composed_pixels
    from ..io import BLOCK, GeoTiffWriter

    sc = cfg.stitch
    _, channels, dtype = composed_pixels(images)
    order = [0, 1] if channels == 1 else [2, 1, 0, 3]  # BGRA -> R, G, B, alpha
    with GeoTiffWriter(raster, info, channels, str(dtype), alpha=True, cog=cog) as out:
        def sink(win, colour, covered):
            out.write(win, np.moveaxis(bgra(colour, covered)[..., order], -1, 0))

        return compose_tiles(images, [canvas.T @ T for T in transforms], canvas.size, sink, blend=sc.blend,
                             gain=sc.gain, seams=sc.seams, block=BLOCK)


def stitch_images(images: list, config: Config | None = None, *, reference: int | None = None,
                  partial: bool = False, names: list[str] | None = None, rng=0, progress=None, workers: int = 1,
                  scheduler: str | None = None, raster=None, ref_raster=None) -> StitchResult:
    """Stitch two or more images of a plane into one mosaic: :func:`register_views`, then
    :func:`homog_cli.compose.compose_tiles` with ``config.stitch``'s blender, gain, seams and crop.

    Parameters and errors as :func:`register_views`, plus:

    raster : path, optional
        A GeoTIFF to write the mosaic to block by block when its canvas is above
        ``config.pipeline.max_pixels`` or ``ref_raster`` is given: a tiled TIFF (BigTIFF when it
        may pass 4 GB), never held in memory (``pano`` is then None). Below the guard and without
        ``ref_raster`` the mosaic is composed in memory as usual. Needs the geo extra.
    ref_raster : path, optional
        A georeferenced raster: the images that connect are placed on it through their reference
        image's registration (:func:`homog_cli.georef.align_to_reference`), each of the others
        is registered onto it alone (it belongs if that verdict is ok), and the mosaic is written
        in the raster's grid and CRS, as a Cloud-Optimized GeoTIFF (``raster["placed"]`` says how
        each image was placed). Needs ``raster``; ``config.stitch.crop`` cannot apply (the
        output takes the reference's grid).

    Raises
    ------
    InvalidInputError
        ``ref_raster`` without ``raster``, or with ``config.stitch.crop``.
    CanvasError
        A horizon through an image, nothing covered to crop to, or a canvas above
        ``config.pipeline.max_pixels`` (without ``raster``; with it, above
        :data:`STREAM_MAX_PIXELS`).
    """
    from ..compose import Canvas, compose_array, plan_mosaic
    from ..io import RasterInfo

    cfg = config or Config()
    sc = cfg.stitch
    n = _check_args(images, reference, workers)
    if ref_raster is not None and raster is None:
        raise InvalidInputError("stitch: a georeferenced reference (ref_raster) writes the mosaic to a GeoTIFF: "
                                "give raster too")
    if ref_raster is not None and sc.crop:
        raise InvalidInputError("crop with a georeferenced reference: the mosaic takes the reference's grid; crop "
                                "it in your GIS (gdal_translate -projwin), or leave out the reference")
    images, names = _as_arrays(images, names, cfg)
    t0 = time.perf_counter()
    kw = dict(reference=reference, partial=partial, names=names, rng=rng, progress=progress, workers=workers,
              scheduler=scheduler)
    pano = how = None
    if ref_raster is not None:
        on = _place_on_reference(images, cfg, ref_raster, **kw)
        reg = on.reg or Registration(transforms={}, reference=min(on.transforms), skipped=on.skipped,
                                     edges=on.edges, adjustment=None, timings={})
        reg = dataclasses.replace(reg, transforms=on.transforms, skipped=on.skipped, edges=on.edges)
        canvas, info, how = Canvas(on.info.width, on.info.height, np.eye(3)), on.info, on.how
    else:
        reg = register_views(images, cfg, **kw)
    t1 = time.perf_counter()
    used = tuple(sorted(reg.transforms))
    pics = [images[k] for k in used]
    Tr = [reg.transforms[k] for k in used]
    if ref_raster is None:
        canvas = plan_mosaic([(im.shape[1], im.shape[0]) for im in pics], Tr, crop=sc.crop,
                             names=[names[k] for k in used])
        info = RasterInfo(str(raster), canvas.width, canvas.height, 3, "uint8", None,
                          (1.0, 0.0, 0.0, 0.0, 1.0, 0.0), None)
        if raster is not None and canvas.pixels > cfg.pipeline.max_pixels:
            canvas.check(STREAM_MAX_PIXELS)
            how = {"georeferenced": False}
    if how is not None:
        how.update(path=str(raster), tiles=_write_tiles(pics, Tr, canvas, cfg, raster, info, ref_raster is not None))
    else:
        pano = compose_array(pics, Tr, canvas.check(cfg.pipeline.max_pixels), blend=sc.blend, gain=sc.gain,
                             seams=sc.seams)
    transforms = [None] * n
    for k in used:
        transforms[k] = canvas.T @ reg.transforms[k]
    t2 = time.perf_counter()
    timings = dict(reg.timings, compose=(t2 - t1) * 1e3, total=(t2 - t0) * 1e3)
    return StitchResult(pano=pano, transforms=transforms, reference=reg.reference, used=used, skipped=reg.skipped,
                        edges=reg.edges, timings=timings, adjustment=reg.adjustment,
                        canvas=canvas.size if pano is None else None, raster=how)
