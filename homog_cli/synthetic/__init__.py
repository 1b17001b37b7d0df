"""Synthetic ground truth, by job: ``render`` (textures, cameras, the view of a plane through a
homography, nuisances), ``scenes`` (pairs with their truth, presets, suites), ``views`` (strips
and grids with the truth of every view) and ``suites`` (writing them as files through
:mod:`homog_cli.io`). This face hands on the names callers use."""

from __future__ import annotations

from .render import TEXTURES, load_texture, plane_texture, procedural_texture, render_view
from .scenes import (CLASSIC, EXTREME_VIEWS, PRESETS, Nuisances, ScenePreset, SyntheticScene, iter_suite,
                     parse_presets, render_scene, scene_seed)
from .views import MAX_GRID_VIEWS, SyntheticViews, iter_views, render_grid, render_strip

__all__ = ["TEXTURES", "load_texture", "plane_texture", "procedural_texture", "render_view", "CLASSIC", "EXTREME_VIEWS", "PRESETS", "Nuisances",
           "ScenePreset", "SyntheticScene", "iter_suite", "parse_presets", "render_scene", "scene_seed",
           "MAX_GRID_VIEWS", "SyntheticViews", "iter_views", "render_grid", "render_strip"]
