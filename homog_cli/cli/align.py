"""``homog align``: a stack or a sequence onto one frame (brackets, focus stacks, timelapses,
bursts, scans), or a video stabilised."""

from __future__ import annotations

import click

from ._common import _Progress, log, main, say, wrote, write_or_print_json
from .options import ALIGN, FEATURES, PIPELINE, READING, ROBUST, VERDICT, configured, json_option, MAX_WORKERS

#: The align.json of a stack, beside the frames.
RECORD_NAME = "align.json"


def _inputs(images: tuple) -> list[str]:
    """The frames named: paths, a quoted glob (``'shots/*.jpg'``, in name order), a list file
    (``.txt``: one path per line; ``.csv``: an ``image`` column; relative to it) or ``-`` (a list
    on standard input)."""
    import glob
    from pathlib import Path

    from ..errors import InvalidInputError
    from ..io import read_stdin_text, read_text

    out = []
    for spec in images:
        if spec == "-":
            out += [line.strip() for line in read_stdin_text("list of images").splitlines() if line.strip()]
        elif any(c in spec for c in "*?[") and not Path(spec).exists():
            found = sorted(glob.glob(spec))
            if not found:
                raise InvalidInputError(f"{spec}: the pattern matches no file")
            out += found
        elif spec.lower().endswith(".txt"):
            base = Path(spec).parent
            out += [str(base / line.strip()) for line in read_text(spec, "list of images").splitlines()
                    if line.strip() and not line.startswith("#")]
        elif spec.lower().endswith(".csv"):
            import csv
            import io

            rows = list(csv.DictReader(io.StringIO(read_text(spec, "manifest of images"))))
            if not rows or "image" not in rows[0]:
                raise InvalidInputError(f"{spec}: expected a CSV with an 'image' column (a path per row)")
            out += [str(Path(spec).parent / r["image"].strip()) for r in rows if (r["image"] or "").strip()]
        else:
            out.append(spec)
    return out


def _names(paths: list[str]) -> list[str]:
    """Output names: each input's stem, numbered when two inputs share one."""
    from pathlib import Path

    stems = [Path(p).stem for p in paths]
    return [s if stems.count(s) == 1 else f"{s}-{k:04d}" for k, s in enumerate(stems)]


@main.command()
@click.argument("images", nargs=-1, required=True, type=str)
@click.option("-o", "--output", required=True, type=click.Path(),
              help="Folder for the aligned frames (NAME.tif each) and align.json; for a video input, the "
                   "stabilised video (.mp4, .avi).")
@click.option("--partial", is_flag=True, help="Write the frames that align and name the others (default: exit 1).")
@click.option("--overwrite", is_flag=True, help="Replace the aligned frames already in the folder.")
@json_option
@click.option("--workers", default=2, show_default=True, type=click.IntRange(1, MAX_WORKERS),
              help="Threads registering frames to the reference (OpenCV and the kernels release the GIL). "
                   "The same results for any number.")
@configured(ALIGN, FEATURES, PIPELINE, READING, ROBUST, VERDICT)
def align(images, output, partial, overwrite, as_json, workers, cfg, seed):
    """Align IMAGES (a stack or a sequence of one plane, or a video) onto one frame.

    Every frame is registered to the reference (--ref; with --normalise on brightness-normalised
    copies with clipped pixels masked), or, above 16 frames or with --chain on, to its neighbours
    and chained through the global adjustment so that drift does not accumulate. Each aligned frame
    is written as OUTPUT/NAME.tif in its own bands and bit depth with an alpha channel (0 where it
    does not cover the reference), with OUTPUT/align.json (each frame's H into the reference,
    verdict, error bound and reasons); --merge adds OUTPUT/merged-KIND.tif. Exit 1 naming every
    frame that did not align (--partial writes the others), 2 for bad input. A video input (.mp4,
    .mov, .avi ...) is stabilised into -o VIDEO: tracked frame to frame, each frame warped onto
    the first frame's view, or onto a path smoothed over --smooth frames each side.
    """
    from ..io import is_video

    paths = _inputs(images)
    if len(paths) == 1 and is_video(paths[0]):
        return _video(paths[0], output, as_json, cfg, seed)
    return _stack(paths, output, partial, overwrite, as_json, workers, cfg, seed)


def _stack(paths, output, partial, overwrite, as_json, workers, cfg, seed):
    from pathlib import Path

    from ..align import merge_frames, output_canvas, register_stack, warped_frames
    from ..errors import EstimationError, InvalidInputError
    from ..io import ImageSequence, check_output_dir, is_video, write_image, write_json

    if len(paths) < 2:
        raise InvalidInputError(f"align: expected at least two images (or one video), got {len(paths)}")
    if is_video(output):
        raise InvalidInputError(f"-o {output}: a stack of images aligns into a folder, not a video")
    out = check_output_dir(output)
    names = _names(paths)
    targets = [out / f"{n}.tif" for n in names]
    there = [t for t in targets + [out / RECORD_NAME] if t.exists()]
    if there and not overwrite:
        raise InvalidInputError(f"{out}: already holds {there[0].name} (and {len(there) - 1} more): --overwrite "
                                "replaces them")
    src = [Path(p).resolve() for p in paths]
    clash = [t for t in targets if t.resolve() in src]
    if clash:
        raise InvalidInputError(f"{clash[0]}: an output would replace an input; choose another -o folder")
    frames = ImageSequence(paths, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation,
                           keep=cfg.align.neighbours + 2)
    bar = _Progress(len(paths), "align", unit="frames", count="failed")
    try:
        reg = register_stack(frames, cfg, names=names, rng=seed, progress=bar, workers=workers)
    finally:
        bar.close()
    failed = reg.failed
    for f in failed:
        click.echo(f"homog: {f.name} did not align ({'; '.join(f.reasons[:2]) or 'no reason recorded'})", err=True)
    if failed and not partial:
        raise EstimationError(f"{len(failed)} of {len(paths)} frames did not align: "
                              + ", ".join(f.name for f in failed[:10]) + (" ..." if len(failed) > 10 else "")
                              + " (--partial writes the others)")
    T, size = output_canvas(reg, cfg.align.crop)
    warped = warped_frames(frames, reg, T, size, max_pixels=cfg.pipeline.max_pixels)
    merged = None
    if cfg.align.merge != "none":
        # A merge holds the aligned frames anyway: it is made before anything is written, so that
        # frames it cannot merge leave no folder of frames without its align.json.
        warped = list(warped)
        merged = merge_frames([img for _, img in warped], cfg.align.merge, names=[names[k] for k, _ in warped])
    for k, img in warped:
        write_image(targets[k], img)
        log.info("wrote %s", targets[k])
    d = reg.to_dict()
    d.update(output={"folder": str(out), "size": list(size), "offset": [-float(T[0, 2]), -float(T[1, 2])],
                     "frames": {names[f.index]: str(targets[f.index]) for f in reg.frames if f.H is not None}},
             images=[frames.loaded.get(k, {"path": p}) for k, p in enumerate(paths)], config=cfg.to_dict(), seed=seed)
    wrote(out, f"{len(paths) - len(failed)} aligned frame(s), {size[0]}x{size[1]}")
    if merged is not None:
        path = out / f"merged-{cfg.align.merge}.tif"
        write_image(path, merged)
        wrote(path, f"{cfg.align.merge} of {len(warped)} frames")
        d["output"]["merged"] = str(path)
    write_json(out / RECORD_NAME, d)
    wrote(out / RECORD_NAME)
    if as_json:
        write_or_print_json(d, None, True)
    else:
        worst = max((f.error_bound_px for f in reg.frames if f.error_bound_px is not None), default=None)
        say(f"aligned {len(paths) - len(failed)} of {len(paths)} frames onto {names[reg.reference]} ({reg.mode}"
            + (f"; largest error bound {worst:.2f} px" if worst is not None else "") + ")")
    suspect = [f.name for f in reg.frames if f.verdict == "suspect"]
    if suspect:
        log.warning("suspect: %s (their reasons are in %s)", ", ".join(suspect[:10]), out / RECORD_NAME)


def _video(path, output, as_json, cfg, seed):
    from ..align import stabilise
    from ..errors import InvalidInputError
    from ..io import VideoReader, VideoWriter, is_video

    if not is_video(output):
        raise InvalidInputError(f"-o {output}: a video stabilises into a video file (.mp4, .avi)")
    from ._common import _check_outputs

    _check_outputs(output, inputs=(path,))
    with VideoReader(path, cfg.pipeline.max_pixels) as reader:
        bar = _Progress(reader.count, "align", unit="frames", count="failed")
        try:
            with VideoWriter(output, reader.fps, reader.size) as writer:
                res = stabilise(iter(reader), reader.size, writer.write, cfg, rng=seed, progress=bar)
        finally:
            bar.close()
    wrote(output, f"{res.frames} frames, {reader.size[0]}x{reader.size[1]} at {reader.fps:g} fps")
    d = {"input": str(path), "output": str(output), **res.to_dict(), "config": cfg.to_dict(), "seed": seed}
    if as_json:
        write_or_print_json(d, None, True)
    else:
        say(f"stabilised {res.frames} frames ({len(res.held)} held where tracking failed)")
