"""``homog demo``: a synthetic pair end to end."""

from __future__ import annotations

import click

from ._common import _correspondences, handle_errors, main, say, wrote


@main.command()
@click.option("-o", "--output", "out_dir", default="homog-demo", show_default=True, type=click.Path(),
              help="Folder for the demo's outputs.")
@click.option("--preset", default="medium", show_default=True, help="Synthetic scene preset.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@handle_errors
def demo(out_dir, preset, seed):
    """Render a synthetic plane scene, estimate its H, compare with the truth, write pictures."""
    import time

    import numpy as np

    from ..config import Config
    from ..geometry import corner_error
    from ..io import check_output_dir, write_image, write_json
    from ..pipeline import align_pair
    from ..compose import compose_mosaic, overlay
    from ..synthetic import render_scene, scene_seed

    t0 = time.perf_counter()
    out = check_output_dir(out_dir)
    scene = render_scene(preset, rng=scene_seed(seed, 0), seed=seed)
    pair = align_pair(scene.image_a, scene.image_b, Config(), rng=seed)
    if pair.H is None:
        from ..errors import EstimationError

        raise EstimationError(pair.failure())
    err = corner_error(pair.H, scene.H, *scene.size)
    write_image(out / "a.png", scene.image_a)
    write_image(out / "b.png", scene.image_b)
    write_image(out / "overlay.png", overlay(scene.image_a, scene.image_b, pair.H))
    pano, _ = compose_mosaic([scene.image_b, scene.image_a], [np.eye(3), pair.H])
    write_image(out / "stitched.png", pano)
    d = pair.to_dict()
    d["truth"] = scene.to_dict()
    d["corner_error"] = err
    write_json(out / "result.json", d)
    wrote(out, "a.png and b.png (the pair), overlay.png (b with a warped into it, a checkerboard), stitched.png, "
          "result.json")
    article = "an" if preset[:1] in "aeiou" else "a"
    say(f"rendered {article} {preset} synthetic pair ({scene.texture}, seed {seed})\n"
        f"estimated H: verdict {pair.verdict}, {pair.robust.n_inliers} inliers of {pair.n_matches} "
        f"{_correspondences(pair)} ({pair.detector})\n"
        f"error against the truth: {err:.3f} px mean corner error, in {time.perf_counter() - t0:.1f} s")
