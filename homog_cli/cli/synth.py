"""``homog synth``: render synthetic scenes with their ground truth."""

from __future__ import annotations

import sys

import click

from ._common import handle_errors, main, wrote


def parse_grid(spec: str) -> tuple[int, int]:
    """``"5x5"`` -> ``(5, 5)``; InvalidInputError otherwise."""
    from ..errors import InvalidInputError

    parts = spec.lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise InvalidInputError(f"--grid: expected ROWSxCOLS with positive integers (e.g. 5x5), got {spec!r}")
    return int(parts[0]), int(parts[1])


def parse_violations(distortion: str | None, relief: str | None):
    """``--distortion K1[,K2]`` and ``--relief HEIGHT[,WAVELENGTH]`` -> exact
    :class:`~homog_cli.synthetic.scenes.ViolationRanges` (None when neither is given)."""
    from ..errors import InvalidInputError
    from ..synthetic.scenes import ViolationRanges

    if distortion is None and relief is None:
        return None

    def numbers(spec, flag, most):
        try:
            vals = [float(v) for v in spec.split(",")]
        except ValueError:
            vals = []
        if not 1 <= len(vals) <= most:
            raise InvalidInputError(f"{flag}: expected {'one or two numbers' if most == 2 else 'a number'} "
                                    f"separated by a comma, got {spec!r}")
        return vals

    k1, k2 = (numbers(distortion, "--distortion", 2) + [0.0])[:2] if distortion is not None else (0.0, 0.0)
    height, wavelength = (numbers(relief, "--relief", 2) + [400.0])[:2] if relief is not None else (0.0, 400.0)
    return ViolationRanges(k1=(k1, k1), k2=(k2, k2), same_lens=1.0, relief=(height, height),
                           wavelength=(wavelength, wavelength))


#: Pairs (or scenes) one synth call renders at most: a suite, not a disk filled by a typo.
MAX_COUNT = 100_000


@main.command()
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(),
              help="Folder to write the pairs and manifest.csv into.")
@click.option("--count", default=1, show_default=True, type=int, help="Number of pairs.")
@click.option("--preset", default="easy", show_default=True,
              help="easy, medium, hard, extreme, photo (lens distortion and relief drawn per pair), a "
                   "comma-separated list (cycled), or 'all' (the four without violations).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Seed: same seed, same pixels.")
@click.option("--width", default=640, show_default=True, type=int)
@click.option("--height", default=480, show_default=True, type=int)
@click.option("--grey", is_flag=True, help="Single-channel images (smaller files).")
@click.option("--views", default=2, show_default=True, type=int,
              help="Views per scene; above 2, a strip of overlapping views with the truth of each to view 0.")
@click.option("--grid", default=None, metavar="RxC",
              help="A grid of R rows and C columns of overlapping views per scene (e.g. 5x5), with the truth "
                   "of each view to the centre view.")
@click.option("--overlap", default=0.5, show_default=True, type=float,
              help="Fraction of a view shared with its neighbour (strips and grids).")
@click.option("--distortion", default=None, metavar="K1[,K2]",
              help="Radial lens distortion of every view (OpenCV's k1, k2 on normalised coordinates; "
                   "-0.12 is a mild barrel): breaks the plane model; the truth records it.")
@click.option("--relief", default=None, metavar="HEIGHT[,WAVELENGTH]",
              help="Relief on the plane: sine waves up to HEIGHT px off it over WAVELENGTH px "
                   "(default 400); points off the plane move with parallax.")
@click.option("--first", default=0, show_default=True, type=int,
              help="Number (and seed) of the first pair: to add pairs to a suite.")
@click.option("--append", is_flag=True, help="Add the pairs to OUT/manifest.csv instead of writing it anew.")
@click.option("--stack", default=None, type=click.Choice(("bracket", "focus", "timelapse")),
              help="COUNT stacks of one plane with the truth of every frame: exposure brackets, focus stacks or "
                   "timelapses (OUT/ID/frameNN.png, views.json; the manifest lists each frame with the reference, "
                   "a timelapse's with the frame before), for homog align and homog eval.")
@click.option("--frames", default=None, type=click.IntRange(2, 10_000),
              help="Frames per stack [default: 3 for a bracket, 5 for a focus stack, 200 for a timelapse].")
@click.option("--ev", default=2.0, show_default=True, type=click.FloatRange(0.1, 6.0),
              help="A bracket's exposures run from -EV to +EV.")
@click.option("--geo", is_flag=True,
              help="A georeferenced reference (OUT/reference.tif: 16-bit, 3 bands, UTM 33N, 0.5 m) and COUNT "
                   "oblique photos of it with their truth (needs the geo extra).")
@handle_errors
def synth(out_dir: str, count: int, preset: str, seed: int, width: int, height: int, grey: bool,
          views: int, grid: str | None, overlap: float, distortion: str | None, relief: str | None,
          first: int, append: bool, stack: str | None, frames: int | None, ev: float, geo: bool) -> None:
    """Render synthetic pairs of a textured plane with their ground-truth H.

    Writes OUT/ID/a.png, OUT/ID/b.png, OUT/ID/truth.json per pair and OUT/manifest.csv
    (columns id,a,b,truth; paths relative to OUT). With --views K (K != 2) or --grid RxC:
    OUT/ID/view0..png (a grid row by row), OUT/ID/views.json (the H of each view into the
    reference view: view 0 of a strip, the centre of a grid), OUT/ID/pairI-J.json for each pair of
    neighbours and a manifest of those pairs. With --geo the files are flat: OUT/reference.tif,
    OUT/geo-NNNN.png and OUT/geo-NNNN.json (the truth of each photo onto the reference) and
    OUT/manifest.csv. With --stack: OUT/ID/frameNN.png, OUT/ID/views.json (each frame's H into the
    reference frame), OUT/ID/pairI-J.json and a manifest of those pairs.
    """
    from ..errors import InvalidInputError
    from ..io import append_manifest, check_output_dir, write_manifest
    from ..synthetic import PRESETS, iter_suite, parse_presets
    from ..synthetic.suites import write_synthetic_pair, write_synthetic_views

    if not 1 <= count <= MAX_COUNT:
        raise InvalidInputError(f"--count: expected an integer from 1 to {MAX_COUNT}, got {count}")
    if first < 0:
        raise InvalidInputError(f"--first: expected an integer >= 0, got {first}")
    presets = parse_presets(preset)
    ranges = parse_violations(distortion, relief)
    if grid is not None and views != 2:
        raise InvalidInputError("--grid and --views: give one layout, not both")
    layout_views = grid is not None or views != 2
    # Every value is checked before the folder is made: a refusal leaves nothing behind.
    for name, v in (("--width", width), ("--height", height)):
        if not 32 <= v <= 8192:
            raise InvalidInputError(f"{name}: expected an integer from 32 to 8192, got {v}")
    layout = parse_grid(grid) if grid is not None else (1, views)
    if stack:
        if layout_views or ranges is not None or geo or first:
            raise InvalidInputError("--stack: --views, --grid, --distortion, --relief, --geo and --first do not apply")
        return _synth_stack(out_dir, stack, count, frames, ev, seed, width, height, grey, append)
    if geo:
        if layout_views or ranges is not None or append or first:
            raise InvalidInputError("--geo: photos of one reference; --views, --grid, --distortion, --relief, "
                                    "--append and --first do not apply")
        return _synth_geo(out_dir, count, seed, width, height)
    if layout_views:
        from ..synthetic import MAX_GRID_VIEWS

        if not 0 < overlap < 1:
            raise InvalidInputError(f"--overlap: expected a fraction in (0, 1), got {overlap!r}")
        if grid is None and not 1 <= views <= 16:
            raise InvalidInputError(f"--views: expected an integer from 1 to 16, got {views}")
        if layout[0] * layout[1] > MAX_GRID_VIEWS:
            raise InvalidInputError(f"--grid: {layout[0]}x{layout[1]} is {layout[0] * layout[1]} views; at most "
                                    f"{MAX_GRID_VIEWS}")
    if ranges is not None:  # refused before anything is written
        for name in presets:
            ranges.check(PRESETS[name].max_tilt / (4 if layout_views else 1), width, height)
    out = check_output_dir(out_dir)
    save = append_manifest if append else write_manifest
    if append and (out / "manifest.csv").exists():
        _refuse_clashes(out / "manifest.csv", presets, first, count,
                        "" if not layout_views else ("-grid" if grid is not None else "-strip"))
    if grid is not None or views != 2:
        from ..synthetic import iter_views

        rows = []
        with click.progressbar(length=count, label="rendering", file=sys.stderr,
                               hidden=not sys.stderr.isatty()) as bar:
            for scene_id, scene in iter_views(count, presets, seed, layout=layout, width=width, height=height,
                                              grey=grey, overlap=overlap, violations=ranges, first=first):
                rows.extend(write_synthetic_views(out, scene_id, scene))
                bar.update(1)
        save(out / "manifest.csv", rows)
        what = f"grid(s) of {layout[0]}x{layout[1]}" if grid is not None else f"strip(s) of {views}"
        wrote(out, f"{count} {what}, manifest {out / 'manifest.csv'}")
        return
    rows = []
    with click.progressbar(length=count, label="rendering", file=sys.stderr,
                           hidden=not sys.stderr.isatty()) as bar:
        for pair_id, scene in iter_suite(count, presets, seed, width=width, height=height, grey=grey,
                                         violations=ranges, first=first):
            rows.append(write_synthetic_pair(out, pair_id, scene))
            bar.update(1)
    save(out / "manifest.csv", rows)
    wrote(out, f"{len(rows)} pair(s), manifest {out / 'manifest.csv'}")


def _synth_stack(out_dir, kind, count, frames, ev, seed, width, height, grey, append) -> None:
    """``synth --stack``: stacks with the truth of every frame."""
    from ..io import append_manifest, check_output_dir, write_manifest
    from ..synthetic.stacks import render_stack
    from ..synthetic.suites import write_synthetic_stack

    out = check_output_dir(out_dir)
    rows = []
    for k in range(count):
        stack = render_stack(kind, frames, rng=seed + k, width=width, height=height, ev=ev)
        rows.extend(write_synthetic_stack(out, f"{kind}-{seed + k:04d}", stack, grey))
    (append_manifest if append else write_manifest)(out / "manifest.csv", rows)
    wrote(out, f"{count} {kind} stack(s) of {len(stack)} frames, manifest {out / 'manifest.csv'}")


def _synth_geo(out_dir, count, seed, width, height) -> None:
    """``synth --geo``: a georeferenced reference and photos of it."""
    from ..io import _rasterio_or_refuse, check_output_dir, write_manifest
    from ..synthetic.suites import write_geo_suite

    _rasterio_or_refuse("--geo")
    out = check_output_dir(out_dir)
    rows = write_geo_suite(out, count, seed, width, height)
    write_manifest(out / "manifest.csv", rows)
    wrote(out, f"reference.tif and {len(rows)} photo(s) of it, manifest {out / 'manifest.csv'}")


def _refuse_clashes(manifest, presets, first, count, kind: str) -> None:
    """Refuse, before a pair is written over, ids that ``manifest`` already holds: ids are
    ``{preset}{kind}-{i:04d}`` (strips and grids insert their layout and add the views of each
    pair)."""
    from ..errors import InvalidInputError
    from ..io import read_manifest

    planned = {f"{presets[i % len(presets)]}{kind}-{i:04d}" for i in range(first, first + count)}
    held = {row["id"] for row in read_manifest(manifest)}
    clash = sorted(p for p in planned if p in held or any(h.startswith(p + "-") for h in held))
    if clash:
        raise InvalidInputError(f"{manifest}: already holds {clash[0]!r}; start after its last pair with --first")
