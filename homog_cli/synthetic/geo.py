"""Georeferenced ground truth (``homog synth --geo``): an orthophoto-like reference raster with a
CRS (UTM zone 33N) and geotransform, and oblique photos of it with their known homography onto it.

The reference is the plane's texture seen from straight above: 16-bit, three bands with slightly
different gains (as a multispectral orthophoto's), 0.5 m per pixel. Each photo is a view of a
quadrilateral of it: a rectangle of 300-700 px of the reference, turned by any angle, its corners
moved by up to 12% of its size (perspective), rendered at 640x480 with sensor noise and a gain.
The truth ``H`` maps the photo's pixels to the reference's (homog's pixel conventions).
"""

from __future__ import annotations

import numpy as np

from ..geometry import outer_corners
from .render import TEXTURES, plane_texture, render_view
from .scenes import scene_seed

#: EPSG code of the synthetic references' CRS (WGS 84 / UTM zone 33N) and their grid.
GEO_EPSG = 32633
GEO_ORIGIN = (500_000.0, 5_300_000.0)  # easting, northing of the reference's top-left corner (m)
GEO_PIXEL = 0.5  # m per pixel
#: Gains of the three bands (the reference is 16-bit).
BAND_GAINS = (257.0, 240.0, 225.0)


def geo_transform(pixel: float = GEO_PIXEL, origin=GEO_ORIGIN) -> tuple:
    """GDAL's geotransform ``(a, b, c, d, e, f)`` of the synthetic grid (north up)."""
    return (pixel, 0.0, origin[0], 0.0, -pixel, origin[1])


def render_geo_reference(seed: int = 0) -> np.ndarray:
    """The reference raster, ``(3, 1536, 1536)`` uint16."""
    gen = scene_seed(seed, 0)
    name = TEXTURES[int(gen.integers(len(TEXTURES)))]
    tex = plane_texture(name, gen).astype(np.float64)
    if tex.ndim == 3:
        tex = tex.mean(axis=2)
    return np.stack([np.clip(tex * g + 400.0 * k, 0, 65535) for k, g in enumerate(BAND_GAINS)]).astype(np.uint16)


def render_geo_photo(reference: np.ndarray, index: int, seed: int = 0, width: int = 640, height: int = 480):
    """Photo ``index`` of the reference: ``(image uint8 (h, w), H photo -> reference px)``."""
    import cv2

    gen = scene_seed(seed, 1000 + index)
    _, rh, rw = reference.shape
    size = gen.uniform(300, 700)
    half = np.array([size, size * height / width]) / 2
    centre = gen.uniform([rw * 0.25, rh * 0.25], [rw * 0.75, rh * 0.75])
    angle = gen.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    box = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    quad = centre + (box + gen.uniform(-0.12, 0.12, (4, 2)) * size) @ rot.T
    corners = outer_corners(width, height)
    H_tv = cv2.getPerspectiveTransform(quad.astype(np.float32), corners.astype(np.float32)).astype(np.float64)
    grey = reference[0].astype(np.float32) / BAND_GAINS[0]
    view = render_view(grey, H_tv, width, height)
    view = view * gen.uniform(0.8, 1.2) + gen.uniform(-15, 15) + gen.normal(0, 2.0, view.shape)
    H = np.linalg.inv(H_tv)
    return np.clip(view, 0, 255).astype(np.uint8), H / H[2, 2]


def geo_truth(H: np.ndarray, reference_name: str) -> dict:
    """The truth JSON of one photo (``H`` photo -> reference pixels, and the grid it lives in)."""
    from .. import SCHEMA_VERSION, __version__

    return {"H": H.tolist(), "schema_version": SCHEMA_VERSION, "version": __version__,
            "geo": {"reference": reference_name, "epsg": GEO_EPSG, "transform": list(geo_transform()),
                    "ground_per_px": GEO_PIXEL, "unit": "m"},
            "convention": "H maps the photo's pixels to the reference's (pixel centres at integers)"}
