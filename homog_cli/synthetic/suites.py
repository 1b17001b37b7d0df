"""Suite writers: synthetic pairs, strips and grids written as image files, truth JSON and
manifest rows (through :mod:`homog_cli.io`, which does the writing)."""

from __future__ import annotations

from pathlib import Path

from ..io import SUITE_PNG_COMPRESSION, make_dir, write_image, write_json

__all__ = ["write_synthetic_pair", "write_synthetic_views", "write_geo_suite"]


def write_geo_suite(out_dir, count: int, seed: int = 0, width: int = 640, height: int = 480) -> list[dict]:
    """Write a georeferenced reference ``out_dir/reference.tif`` (:mod:`homog_cli.synthetic.geo`)
    and ``count`` photos of it, ``geo-{k:04d}.png`` with ``geo-{k:04d}.json`` (truth: H photo ->
    reference pixels, and the grid); returns the manifest rows (``a`` = the photo, ``b`` = the
    reference). Needs the geo extra.

    Raises
    ------
    InvalidInputError
        The geo extra missing, a folder or file that cannot be written.
    """
    from ..io import write_geotiff
    from .geo import GEO_EPSG, geo_transform, geo_truth, render_geo_photo, render_geo_reference

    folder = make_dir(Path(out_dir))
    reference = render_geo_reference(seed)
    write_geotiff(folder / "reference.tif", reference, f"EPSG:{GEO_EPSG}", geo_transform())
    rows = []
    for k in range(count):
        photo, H = render_geo_photo(reference, k, seed, width, height)
        name = f"geo-{k:04d}"
        write_image(folder / f"{name}.png", photo, SUITE_PNG_COMPRESSION)
        write_json(folder / f"{name}.json", geo_truth(H, "reference.tif"))
        rows.append({"id": name, "a": f"{name}.png", "b": "reference.tif", "truth": f"{name}.json"})
    return rows


def write_synthetic_pair(out_dir, pair_id: str, scene) -> dict:
    """Write one synthetic pair (:class:`~homog_cli.synthetic.SyntheticScene`) as
    ``out_dir/pair_id/{a.png, b.png, truth.json}``; returns its manifest row (paths relative to
    ``out_dir``).

    Raises
    ------
    InvalidInputError
        A folder that cannot be created or a file that cannot be written.
    """
    folder = make_dir(Path(out_dir) / pair_id)
    write_image(folder / "a.png", scene.image_a, SUITE_PNG_COMPRESSION)
    write_image(folder / "b.png", scene.image_b, SUITE_PNG_COMPRESSION)
    write_json(folder / "truth.json", scene.to_dict())
    return {"id": pair_id, "a": f"{pair_id}/a.png", "b": f"{pair_id}/b.png", "truth": f"{pair_id}/truth.json"}


def write_synthetic_views(out_dir, scene_id: str, views) -> list[dict]:
    """Write a strip or grid (:class:`~homog_cli.synthetic.SyntheticViews`) as
    ``out_dir/scene_id/view{k}.png``, ``views.json`` (``{"reference": k, "views": [{"image", "H"}]}``,
    each H mapping the view into the reference view) and one truth JSON per pair of neighbours in
    the layout, ``pair{i}-{j}.json``; returns the manifest rows of those pairs.

    Raises
    ------
    InvalidInputError
        A folder that cannot be created or a file that cannot be written.
    """
    folder = make_dir(Path(out_dir) / scene_id)
    names = views.names
    for name, img in zip(names, views.images):
        write_image(folder / name, img, SUITE_PNG_COMPRESSION)
    write_json(folder / "views.json", views.to_dict())
    return _write_pair_truths(folder, scene_id, names, views.neighbours(), views.pair_truth)


def _write_pair_truths(folder, set_id: str, names, pairs, pair_truth) -> list[dict]:
    """One ``pair{i}-{j}.json`` per pair of frames (``pair_truth(i, j)``) and its manifest row."""
    rows = []
    for i, j in pairs:
        write_json(folder / f"pair{i}-{j}.json", pair_truth(i, j))
        rows.append({"id": f"{set_id}-{i}-{j}", "a": f"{set_id}/{names[i]}", "b": f"{set_id}/{names[j]}",
                     "truth": f"{set_id}/pair{i}-{j}.json"})
    return rows


def write_synthetic_stack(out_dir, stack_id: str, stack, grey: bool = False) -> list[dict]:
    """Write a stack (:class:`~homog_cli.synthetic.stacks.SyntheticStack`) as
    ``out_dir/stack_id/frame{k}.png`` (rendered one at a time), ``views.json`` (each frame's H into
    the reference frame) and one truth JSON per pair that ``homog eval`` scores: every frame with
    the reference for a bracket or a focus stack, each frame with the one before for a timelapse;
    returns the manifest rows of those pairs.

    Raises
    ------
    InvalidInputError
        A folder that cannot be created or a file that cannot be written.
    """
    import cv2

    folder = make_dir(Path(out_dir) / stack_id)
    names = stack.names
    for k, name in enumerate(names):
        img = stack.frame(k)
        write_image(folder / name, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if grey else img, SUITE_PNG_COMPRESSION)
    write_json(folder / "views.json", stack.to_dict())
    r = stack.reference
    pairs = ([(k - 1, k) for k in range(1, len(stack))] if stack.kind == "timelapse"
             else [(k, r) for k in range(len(stack)) if k != r])
    return _write_pair_truths(folder, stack_id, names, pairs, stack.pair_truth)
