"""``homog synth``: render synthetic scenes with their ground truth."""

from __future__ import annotations

import sys

import click

from ._common import handle_errors, log, main


@main.command()
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(),
              help="Folder to write the pairs and manifest.csv into.")
@click.option("--count", default=1, show_default=True, type=int, help="Number of pairs.")
@click.option("--preset", default="easy", show_default=True,
              help="easy, medium, hard, extreme, a comma-separated list (cycled), or 'all'.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed: same seed, same pixels.")
@click.option("--width", default=640, show_default=True, type=int)
@click.option("--height", default=480, show_default=True, type=int)
@click.option("--grey", is_flag=True, help="Single-channel images (smaller files).")
@click.option("--views", default=2, show_default=True, type=int,
              help="Views per scene; above 2, a strip of overlapping views with the truth of each to view 0.")
@handle_errors
def synth(out_dir: str, count: int, preset: str, seed: int, width: int, height: int, grey: bool,
          views: int) -> None:
    """Render synthetic pairs of a textured plane with their ground-truth H.

    Writes OUT/ID/a.png, OUT/ID/b.png, OUT/ID/truth.json per pair and OUT/manifest.csv
    (columns id,a,b,truth; paths relative to OUT). With --views K (K != 2): OUT/ID/view0..K-1.png,
    OUT/ID/strip.json (the H of each view to view 0) and a manifest of consecutive pairs.
    """
    from ..errors import InvalidInputError
    from ..io import check_output_dir, write_manifest, write_synthetic_pair
    from ..synthetic import iter_suite, parse_presets

    if count < 1:
        raise InvalidInputError(f"--count: expected a positive integer, got {count}")
    presets = parse_presets(preset)
    out = check_output_dir(out_dir)
    if views != 2:
        from ..io import write_synthetic_strip
        from ..synthetic import iter_strips

        rows = []
        for strip_id, strip in iter_strips(count, presets, seed, views=views, width=width, height=height, grey=grey):
            rows.extend(write_synthetic_strip(out, strip_id, strip))
        write_manifest(out / "manifest.csv", rows)
        click.echo(f"wrote {count} strip(s) of {views} views to {out} (manifest {out / 'manifest.csv'})")
        return
    rows = []
    with click.progressbar(length=count, label="rendering", file=sys.stderr,
                           hidden=not sys.stderr.isatty()) as bar:
        for pair_id, scene in iter_suite(count, presets, seed, width=width, height=height, grey=grey):
            rows.append(write_synthetic_pair(out, pair_id, scene))
            bar.update(1)
    write_manifest(out / "manifest.csv", rows)
    log.info("wrote %d pair(s) and %s", len(rows), out / "manifest.csv")
    click.echo(f"wrote {len(rows)} pair(s) to {out} (manifest {out / 'manifest.csv'})")
