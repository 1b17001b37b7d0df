"""Pixels, as stages (OpenStitching's shape): ``canvas`` (the plan: a size and an offset as a
value, the pixel guard applied when it is allocated), ``warp`` (one image into another frame,
overlays), ``exposure`` (gains), ``seams``, ``blenders`` (feather, multi-band, none), ``crop`` (the
largest covered rectangle, one algorithm), and ``tiles``, the one compositor: a canvas tile by
tile into a sink (in memory, one tile and one array). This face hands on the names callers use.
"""

from __future__ import annotations

from .blenders import Blender, FeatherBlender, MultiBandBlender, NoBlender, make_blender
from .canvas import Canvas, canvas_bounds, outline, plan_canvas
from .crop import covered_rectangle
from .exposure import gain_compensation
from .seams import find_seams
from .tiles import bgra, compose_array, compose_mosaic, compose_tiles, composed_pixels, plan_mosaic
from .warp import overlay, warp_image, warp_to_canvas

__all__ = ["Blender", "FeatherBlender", "MultiBandBlender", "NoBlender", "make_blender", "Canvas", "canvas_bounds",
           "outline", "plan_canvas", "covered_rectangle", "gain_compensation", "find_seams", "bgra", "composed_pixels", "compose_array", "compose_mosaic",
           "compose_tiles", "plan_mosaic", "overlay", "warp_image", "warp_to_canvas"]
