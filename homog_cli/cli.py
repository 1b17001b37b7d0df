"""The ``homog`` command line: parse options, call one library function, write the output.

No maths here. Results go to stdout (or ``-o FILE``), logs and progress to stderr. Exit codes:
0 success, 1 an estimate could not be made (``HomogError``), 2 bad usage or unreadable input
(``InvalidInputError`` and click's usage errors). No traceback reaches the user unless ``--debug``.
Heavy modules (numpy, OpenCV) are imported inside the commands so that ``homog --help`` is fast.
"""

from __future__ import annotations

import functools
import logging
import sys

import click

from . import __version__
from .config import DETECTORS  # light: dataclasses and constants only

log = logging.getLogger("homog")

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class _Ctx:
    debug = False


def _setup_logging(verbose: int, quiet: int) -> None:
    level = logging.WARNING - 10 * verbose + 10 * quiet
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("homog: %(message)s"))
    root = logging.getLogger("homog")
    root.handlers[:] = [handler]
    root.setLevel(max(logging.DEBUG, min(level, logging.CRITICAL)))
    root.propagate = False


def _fail(message: str, code: int) -> None:
    click.echo(f"homog: error: {message}", err=True)
    sys.exit(code)


def handle_errors(func):
    """Turn library errors into one line on stderr and the documented exit code."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        from .errors import HomogError, InvalidInputError

        try:
            return func(*args, **kwargs)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except InvalidInputError as exc:
            if _Ctx.debug:
                raise
            _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, EXIT_USAGE)
        except HomogError as exc:
            if _Ctx.debug:
                raise
            _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, EXIT_FAILED)
        except KeyboardInterrupt:
            click.echo("homog: interrupted", err=True)
            sys.exit(130)
        except Exception as exc:  # an internal error: still one line unless --debug
            if _Ctx.debug:
                raise
            _fail(f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", EXIT_FAILED)

    return wrapper


class HomogGroup(click.Group):
    """A click group whose usage errors are one line on stderr (exit 2), like every other error."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.ClickException as exc:
            hint = ""
            ctx = getattr(exc, "ctx", None)
            if isinstance(exc, click.UsageError) and ctx is not None:
                hint = f" (see '{ctx.command_path} --help')"
            click.echo(f"homog: error: {exc.format_message()}{hint}", err=True)
            sys.exit(exc.exit_code)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("homog: aborted", err=True)
            sys.exit(130)
        sys.exit(0)


@click.group(cls=HomogGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="homog")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (repeatable).")
@click.option("-q", "--quiet", count=True, help="Less log output on stderr (repeatable).")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
def main(verbose: int, quiet: int, debug: bool) -> None:
    """Robust plane-homography estimation: align, warp and stitch images of a plane.

    H always maps the first image (a, source) to the second (b, destination):
    x_b ~ H @ [x_a, y_a, 1], pixel centres at integer coordinates, origin top-left.
    Exit codes: 0 success, 1 estimation failed, 2 bad usage or unreadable input.
    """
    _Ctx.debug = debug
    _setup_logging(verbose, quiet)


def _note_cold_cache() -> None:
    """Say so on stderr when numba has not compiled the estimator yet (the first run pays ~20-60 s)."""
    from pathlib import Path

    cache = Path(__file__).resolve().parent / "__pycache__"
    if not any(cache.glob("_kernels.ransac_loop-*.nbi")):
        click.echo("homog: compiling the estimator's kernels once (20-60 s); later runs load them from the cache",
                   err=True)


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
    from .errors import InvalidInputError
    from .io import check_output_dir, write_manifest, write_synthetic_pair
    from .synthetic import iter_suite, parse_presets

    if count < 1:
        raise InvalidInputError(f"--count: expected a positive integer, got {count}")
    presets = parse_presets(preset)
    out = check_output_dir(out_dir)
    if views != 2:
        from .io import write_synthetic_strip
        from .synthetic import iter_strips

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


# ----------------------------------------------------------------------------- shared options
def robust_options(func):
    """Options of the robust estimator, shared by every command that runs it (defaults: config.py)."""
    from .config import METHODS, SCORES

    opts = [
        click.option("--threshold", type=float, default=None, help="Inlier threshold, px in image b [3.0]."),
        click.option("--confidence", type=float, default=None, help="Stopping confidence in (0, 1) [0.999]."),
        click.option("--max-iters", type=int, default=None, help="Most minimal samples drawn [10000]."),
        click.option("--method", type=click.Choice(METHODS), default=None, help="Estimator [homog]."),
        click.option("--score", type=click.Choice(SCORES), default=None, help="Hypothesis score [msac]."),
        click.option("--seed", type=int, default=0, show_default=True, help="Seed: same inputs, same output."),
        click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
                     help="TOML preset (see configs/); flags given here win over it."),
    ]
    for opt in reversed(opts):
        func = opt(func)
    return func


def resolve_config(config_file, **flags):
    """Defaults, then the TOML file, then the flags given on the command line."""
    from .config import Config
    from .io import read_config

    cfg = read_config(config_file) if config_file else Config()
    robust = {k: v for k, v in flags.items() if v is not None}
    if robust:
        from .config import config_from_dict

        cfg = config_from_dict({"robust": robust}, base=cfg, where="command line")
    return cfg


def _check_outputs(*paths) -> None:
    """Before any work: every output that was asked for can be written."""
    from .io import check_output_file

    for path in paths:
        if path:
            check_output_file(path)


def write_or_print_json(obj, output, as_json: bool) -> None:
    """JSON to ``-o FILE`` (atomically) and/or stdout; logs never go to stdout."""
    from .io import to_json_text, write_json

    if output:
        write_json(output, obj)
        log.info("wrote %s", output)
    if as_json:
        click.echo(to_json_text(obj), nl=False)


def _summary_fit(result) -> str:
    H = result.H
    rows = "\n".join("  [" + "  ".join(f"{v: .8g}" for v in row) + "]" for row in H)
    rmse = result.to_dict(include_inliers=False)["rmse"]
    unc = result.corner_uncertainty
    return (f"H (maps a to b):\n{rows}\n"
            f"inliers: {result.n_inliers} / {result.inliers.size} ({100 * result.inlier_ratio:.1f}%)"
            f" at {result.config.threshold:g} px, rmse {rmse:.3f} px\n"
            f"corner uncertainty: {'n/a' if unc is None else f'{unc:.3f} px'}\n"
            f"iterations: {result.iterations}, local optimisations: {result.local_optimisations}, "
            f"time: {result.timings['total']:.1f} ms ({result.config.method})")


@main.command()
@click.argument("matches", type=str)
@robust_options
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, help="Write the JSON result here.")
@handle_errors
def fit(matches, threshold, confidence, max_iters, method, score, seed, config_file, as_json, output):
    """Fit a homography to correspondences: MATCHES is CSV/TSV (header x_a,y_a,x_b,y_b[,score]),
    .npy of shape (N, 4|5), or - for stdin."""
    from .io import check_output_file, parse_matches, read_matches
    from .robust import find_homography

    cfg = resolve_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                         method=method, score=score)
    if output:
        check_output_file(output)
    if matches == "-":
        src, dst, scores = parse_matches(sys.stdin.read(), "stdin")
    else:
        src, dst, scores = read_matches(matches)
    result = find_homography(src, dst, scores=scores, rng=seed, config=cfg.robust)
    d = result.to_dict()
    d["config"] = cfg.to_dict()
    write_or_print_json(d, output, as_json)
    if not as_json:
        click.echo(_summary_fit(result))


def pipeline_options(func):
    """Options of the two-image pipeline on top of the estimator's."""
    from .config import DETECTORS

    opts = [
        click.option("--detector", type=click.Choice(DETECTORS), default=None, help="Feature detector [sift]."),
        click.option("--max-features", type=int, default=None, help="Keypoints kept per image [8000]."),
        click.option("--ratio", type=float, default=None, help="Lowe's ratio test [0.8]."),
        click.option("--escalate/--no-escalate", default=None, help="Retry hard pairs with ASIFT [on]."),
        click.option("--track/--no-track", default=None,
                     help="Refine the verified H by tracking corners at full resolution [on]."),
        click.option("--max-pixels", type=int, default=None, help="Refuse larger images (header) [1e8]."),
    ]
    for opt in reversed(opts):
        func = opt(func)
    return robust_options(func)


def resolve_pipeline_config(config_file, *, threshold, confidence, max_iters, method, score, detector,
                            max_features, ratio, escalate, max_pixels, track=None, detect_scale=None):
    """Defaults, then the TOML file, then the command line, for every pipeline section."""
    from .config import config_from_dict

    cfg = resolve_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                         method=method, score=score)
    sections = {
        "features": {"detector": detector, "max_features": max_features},
        "matching": {"ratio": ratio},
        "pipeline": {"escalate": escalate, "max_pixels": max_pixels, "track": track,
                     "stitch_detect_scale": detect_scale},
    }
    given = {k: {kk: vv for kk, vv in v.items() if vv is not None} for k, v in sections.items()}
    given = {k: v for k, v in given.items() if v}
    return config_from_dict(given, base=cfg, where="command line") if given else cfg


def _correspondences(pair) -> str:
    """What ``pair.n_matches`` counts: tracked corners when tracking made the kept estimate."""
    return "tracked corners" if pair.detector.endswith("+track") else "matches"


def _summary_pair(pair) -> str:
    r = pair.robust
    rows = "\n".join("  [" + "  ".join(f"{v: .8g}" for v in row) + "]" for row in r.H)
    unc = r.corner_uncertainty
    reasons = "" if not pair.quality.reasons else "\n  - " + "\n  - ".join(pair.quality.reasons)
    return (f"H (maps a to b):\n{rows}\n"
            f"verdict: {pair.verdict}{reasons}\n"
            f"features: {pair.n_features_a} / {pair.n_features_b} ({pair.detector}), "
            f"{_correspondences(pair)}: {pair.n_matches}, "
            f"inliers: {r.n_inliers} ({100 * r.inlier_ratio:.1f}%)\n"
            f"corner uncertainty: {'n/a' if unc is None else f'{unc:.3f} px'}\n"
            f"time: {pair.timings['total']:.0f} ms" + (" (escalated)" if pair.escalated else ""))


@main.command("match")
@click.argument("image_a", type=str)
@click.argument("image_b", type=str)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the matches as CSV (x_a,y_a,x_b,y_b,score) here; default stdout.")
@click.option("--detector", type=click.Choice(DETECTORS), default=None, help="Feature detector [sift].")
@click.option("--max-features", type=int, default=None, help="Keypoints kept per image [8000].")
@click.option("--ratio", type=float, default=None, help="Lowe's ratio test [0.8].")
@click.option("--max-pixels", type=int, default=None, help="Refuse larger images (header) [1e8].")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None, help="TOML preset.")
@handle_errors
def match_cmd(image_a, image_b, output, detector, max_features, ratio, max_pixels, config_file):
    """Detect and match features; write putative matches as the CSV that `homog fit` reads."""
    from .features import to_grey
    from .io import atomic_write_text, check_output_file, format_matches, read_image
    from .pipeline import match_pair

    cfg = resolve_pipeline_config(config_file, threshold=None, confidence=None, max_iters=None, method=None,
                                  score=None, detector=detector, max_features=max_features, ratio=ratio,
                                  escalate=None, max_pixels=max_pixels)
    if output:
        check_output_file(output)
    a = read_image(image_a, cfg.pipeline.max_pixels)
    b = read_image(image_b, cfg.pipeline.max_pixels)
    (ga, ma), (gb, mb) = to_grey(a), to_grey(b)
    ka, kb, m, _ = match_pair(ga, gb, cfg, cfg.features.detector, (ma, mb))
    text = format_matches(ka.points[m.idx_a], kb.points[m.idx_b], m.score)
    log.info("%d and %d features, %d matches", len(ka), len(kb), len(m))
    if output:
        atomic_write_text(output, text)
    else:
        click.echo(text, nl=False)


@main.command()
@click.argument("image_a", type=str)
@click.argument("image_b", type=str)
@pipeline_options
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, help="Write the JSON result here.")
@click.option("--draw-matches", type=click.Path(dir_okay=False), default=None, help="PNG of inliers and outliers.")
@click.option("--overlay", "overlay_path", type=click.Path(dir_okay=False), default=None,
              help="PNG of B with A warped into it.")
@click.option("--overlay-mode", type=click.Choice(["checkerboard", "blend"]), default="checkerboard",
              show_default=True)
@click.option("--warped", type=click.Path(dir_okay=False), default=None, help="A warped into B's frame.")
@handle_errors
def estimate(image_a, image_b, threshold, confidence, max_iters, method, score, seed, config_file, detector,
             max_features, ratio, escalate, track, max_pixels, as_json, output, draw_matches, overlay_path,
             overlay_mode, warped):
    """Estimate the homography mapping IMAGE_A to IMAGE_B.

    Exit 0 when H was found with verdict ok or suspect, 1 when estimation failed, 2 for
    unreadable input or bad usage.
    """
    from .errors import EstimationError
    from .io import read_image, write_image
    from .pipeline import align_pair

    cfg = resolve_pipeline_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                                  method=method, score=score, detector=detector, max_features=max_features,
                                  ratio=ratio, escalate=escalate, track=track, max_pixels=max_pixels)
    _check_outputs(output, draw_matches, overlay_path, warped)
    a = read_image(image_a, cfg.pipeline.max_pixels)
    b = read_image(image_b, cfg.pipeline.max_pixels)
    pair = align_pair(a, b, cfg, rng=seed)
    d = pair.to_dict()
    d.update(image_a=image_a, image_b=image_b)
    if pair.verdict == "failed":
        # The JSON still says what was found; the exit code says it must not be used.
        write_or_print_json(d, output, as_json)
        raise EstimationError("estimation failed: " + "; ".join(pair.quality.reasons),
                              n_features_a=pair.n_features_a, n_features_b=pair.n_features_b,
                              n_matches=pair.n_matches, n_inliers=pair.robust.n_inliers)
    if draw_matches:
        from .features import draw_matches as draw

        write_image(draw_matches, draw(a, b, pair.points_a, pair.points_b, pair.robust.inliers))
    if overlay_path or warped:
        from .stitching import overlay, warp_image

        if overlay_path:
            write_image(overlay_path, overlay(a, b, pair.H, mode=overlay_mode))
        if warped:
            img, mask = warp_image(a, pair.H, (b.shape[1], b.shape[0]), max_pixels=cfg.pipeline.max_pixels)
            write_image(warped, img)
    write_or_print_json(d, output, as_json)
    if not as_json:
        click.echo(_summary_pair(pair))


def _parse_size(text):
    from .errors import InvalidInputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise InvalidInputError(f"--size: expected WIDTHxHEIGHT such as 640x480, got {text!r}") from exc
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"--size: expected positive sizes, got {text!r}")
    return w, h


@main.command()
@click.argument("image", type=str)
@click.option("--H", "h_path", required=True, type=str,
              help="Homography: JSON with an 'H' key (as homog estimate writes) or a 3x3 text file.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output image.")
@click.option("--ref", type=str, default=None, help="Warp into this image's frame (its size).")
@click.option("--size", type=str, default=None, help="Output size WIDTHxHEIGHT.")
@click.option("--inverse", is_flag=True, help="Warp by the inverse of H (b into a).")
@click.option("--interpolation", type=click.Choice(["nearest", "linear", "cubic", "lanczos", "area"]),
              default="linear", show_default=True)
@click.option("--max-pixels", type=int, default=100_000_000, show_default=True,
              help="Refuse inputs and outputs with more pixels.")
@handle_errors
def warp(image, h_path, output, ref, size, inverse, interpolation, max_pixels):
    """Warp IMAGE by a homography into --ref's frame, a --size, or its own bounding canvas.

    The output has an alpha channel marking valid pixels when its format has one (PNG, TIFF, WebP).
    """
    import numpy as np

    from .errors import InvalidInputError
    from .io import check_output_file, read_homography, read_image, write_image
    from .stitching import warp_to_canvas

    if ref and size:
        raise InvalidInputError("--ref and --size: give one of them, not both")
    check_output_file(output)
    H = read_homography(h_path)
    if inverse:
        H = np.linalg.inv(H)
    img = read_image(image, max_pixels)
    out_size = _parse_size(size) if size else None
    if ref:
        r = read_image(ref, max_pixels)
        out_size = (r.shape[1], r.shape[0])
    rgba, H_out = warp_to_canvas(img, H, out_size, interpolation=interpolation, max_pixels=max_pixels)
    from pathlib import Path

    if Path(output).suffix.lower() in (".jpg", ".jpeg", ".bmp", ".ppm", ".pgm"):
        rgba = rgba[..., :3]  # no alpha in these formats
    write_image(output, rgba)
    log.info("wrote %s (%dx%d); H into the output: %s", output, rgba.shape[1], rgba.shape[0], H_out.tolist())
    click.echo(f"wrote {output} ({rgba.shape[1]}x{rgba.shape[0]})")


@main.command()
@click.argument("images", nargs=-1, required=True, type=str)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output mosaic (PNG: RGBA).")
@click.option("--ref", type=str, default=None,
              help="Reference image (a path given above, or its index); default the best connected.")
@click.option("--blend", type=click.Choice(["feather", "multiband", "none"]), default="feather", show_default=True)
@click.option("--gain/--no-gain", default=False, show_default=True, help="Equalise exposure first.")
@click.option("--crop", is_flag=True, help="Crop to the largest rectangle fully covered.")
@click.option("--seams", is_flag=True, help="Cut overlaps along dynamic-programming seams.")
@click.option("--partial", is_flag=True, help="Stitch the connected images and skip the others.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON on stdout.")
@click.option("--report", type=click.Path(dir_okay=False), default=None, help="Write the JSON report here.")
@click.option("--detect-scale", type=float, default=None,
              help="Detect features on copies scaled by this; tracking restores full precision "
                   "(full size with --no-track) [0.5].")
@pipeline_options
@handle_errors
def stitch(images, output, ref, blend, gain, crop, seams, partial, as_json, report, detect_scale, threshold,
           confidence, max_iters, method, score, seed, config_file, detector, max_features, ratio, escalate, track,
           max_pixels):
    """Stitch two or more IMAGES of a plane into one mosaic.

    Pairwise homographies from the pipeline, the reference chosen (--ref, default the best
    connected), the others chained to it along a maximum spanning tree of verified inlier counts.
    """
    from .errors import InvalidInputError
    from .io import check_output_file, read_image, write_image
    from .pipeline import stitch_images

    cfg = resolve_pipeline_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                                  method=method, score=score, detector=detector, max_features=max_features,
                                  ratio=ratio, escalate=escalate, track=track, max_pixels=max_pixels,
                                  detect_scale=detect_scale)
    if len(images) < 2:
        raise InvalidInputError(f"stitch: expected at least two images, got {len(images)}")
    check_output_file(output)
    if report:
        check_output_file(report)
    reference = None
    if ref is not None:
        if ref in images:
            reference = images.index(ref)
        elif ref.isdigit() and int(ref) < len(images):
            reference = int(ref)
        else:
            raise InvalidInputError(f"--ref: {ref!r} is neither one of the images nor an index below {len(images)}")
    pics = [read_image(p, cfg.pipeline.max_pixels) for p in images]
    result = stitch_images(pics, cfg, reference=reference, blend=blend, gain=gain, crop=crop, seams=seams,
                           partial=partial, names=list(images), rng=seed)
    pano = result.pano
    from pathlib import Path

    if Path(output).suffix.lower() in (".jpg", ".jpeg", ".bmp", ".ppm", ".pgm"):
        pano = pano[..., :3]
    write_image(output, pano)
    d = result.to_dict(list(images))
    d.update(config=cfg.to_dict(), seed=seed, output=output)
    for name in d["skipped"]:
        log.warning("skipped %s: it connects to no other image", name)
    write_or_print_json(d, report, as_json)
    if not as_json:
        click.echo(f"stitched {len(result.used)} of {len(images)} images into {output} "
                   f"({pano.shape[1]}x{pano.shape[0]}), reference {images[result.reference]}"
                   + (f"; skipped {', '.join(d['skipped'])}" if d["skipped"] else ""))


class _Progress:
    """A one-line progress report on stderr: pairs done, pairs/s, failures so far."""

    def __init__(self, total: int, label: str):
        import time

        self.total, self.label, self.done, self.failed = total, label, 0, 0
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def __call__(self, rec) -> None:
        import time

        self.done += 1
        self.failed += rec.get("status") != "ok"
        rate = self.done / max(time.perf_counter() - self.t0, 1e-9)
        line = f"{self.label}: {self.done}/{self.total} pairs, {rate:.2f} pairs/s, {self.failed} failed"
        if self.tty:
            click.echo("\r" + line, err=True, nl=False)
        elif self.done == self.total or self.done % 25 == 0:
            log.info(line)

    def close(self) -> None:
        if self.tty and self.done:
            click.echo("", err=True)


@main.command()
@click.argument("manifest", type=str)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for results.ndjson (and overlays/).")
@click.option("--workers", default=1, show_default=True, type=int, help="Worker processes.")
@click.option("--resume", is_flag=True, help="Skip pairs already recorded with the same inputs and config.")
@click.option("--save-overlays", is_flag=True, help="Write OUTDIR/overlays/<id>.png for each solved pair.")
@click.option("--scheduler", default=None, help="dask.distributed scheduler address (tcp://host:port).")
@click.option("--scheduler-file", default=None, type=click.Path(dir_okay=False), help="dask scheduler JSON file.")
@pipeline_options
@handle_errors
def batch(manifest, out_dir, workers, resume, save_overlays, scheduler, scheduler_file, threshold, confidence,
          max_iters, method, score, seed, config_file, detector, max_features, ratio, escalate, track, max_pixels):
    """Align every pair of MANIFEST (CSV id,a,b[,truth]); one JSON line per pair in OUTDIR/results.ndjson.

    Exit 0 when every pair was solved, 1 when any failed (each is recorded with its error), 130 when
    interrupted (every line written is complete; --resume goes on).
    """
    from .batch import RESULTS_NAME, run_batch
    from .io import read_manifest

    cfg = resolve_pipeline_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                                  method=method, score=score, detector=detector, max_features=max_features,
                                  ratio=ratio, escalate=escalate, track=track, max_pixels=max_pixels)
    rows = read_manifest(manifest)
    bar = _Progress(len(rows), "batch")
    try:
        summary = run_batch(rows, cfg, out_dir, seed=seed, workers=workers, resume=resume,
                            save_overlays=save_overlays, scheduler=scheduler or scheduler_file, progress=bar)
    finally:
        bar.close()
    click.echo(f"{summary.done} pair(s) run, {summary.skipped} already recorded, {summary.failed} failed "
               f"in {summary.seconds:.1f} s -> {out_dir}/{RESULTS_NAME}")
    if summary.interrupted:
        click.echo("homog: interrupted; every line written is complete (--resume goes on)", err=True)
        sys.exit(130)
    if summary.failed:
        sys.exit(EXIT_FAILED)


@main.command("eval")
@click.argument("manifest", type=str)
@click.option("--results", "results_path", default=None, type=click.Path(dir_okay=False),
              help="Score a batch's results.ndjson instead of running the pipeline.")
@click.option("--estimators", default="homog", show_default=True,
              help="Comma-separated robust methods run in the same pipeline, side by side.")
@click.option("--baseline", "baseline_path", default=None, type=click.Path(dir_okay=False),
              help="Compare with this baseline; exit 1 naming every regressed pair.")
@click.option("--save-baseline", default=None, type=click.Path(dir_okay=False), help="Write a baseline here.")
@click.option("--abs-tol", default=0.1, show_default=True, type=float, help="Regression tolerance, px.")
@click.option("--rel-tol", default=0.25, show_default=True, type=float, help="Regression tolerance, relative.")
@click.option("--junit", default=None, type=click.Path(dir_okay=False), help="JUnit XML, one testcase per pair.")
@click.option("--markdown", default=None, type=click.Path(dir_okay=False), help="Markdown table of the summary.")
@click.option("--plot", default=None, type=click.Path(dir_okay=False), help="PNG of the cumulative error curves.")
@click.option("--json", "as_json", is_flag=True, help="Print the full evaluation as JSON on stdout.")
@click.option("--workers", default=1, show_default=True, type=int)
@pipeline_options
@handle_errors
def eval_cmd(manifest, results_path, estimators, baseline_path, save_baseline, abs_tol, rel_tol, junit, markdown,
             plot, as_json, workers, threshold, confidence, max_iters, method, score, seed, config_file, detector,
             max_features, ratio, escalate, track, max_pixels):
    """Score the pipeline against the ground truth of MANIFEST (CSV id,a,b,truth[,points])."""
    import json as _json

    from .batch import _load_existing, evaluate_manifest
    from .evaluation import compare, junit_xml, markdown_table, plot_curves
    from .io import atomic_write_text, read_json, read_manifest, write_image, write_json

    cfg = resolve_pipeline_config(config_file, threshold=threshold, confidence=confidence, max_iters=max_iters,
                                  method=method, score=score, detector=detector, max_features=max_features,
                                  ratio=ratio, escalate=escalate, track=track, max_pixels=max_pixels)
    _check_outputs(save_baseline, junit, markdown, plot)
    rows = read_manifest(manifest)
    names = tuple(e.strip() for e in estimators.split(",") if e.strip())
    results = None
    if results_path:
        from pathlib import Path

        from .errors import InvalidInputError

        if not Path(results_path).is_file():
            raise InvalidInputError(f"{results_path}: no such results file")
        results = _load_existing(Path(results_path))
    baseline = read_json(baseline_path) if baseline_path else None
    bar = _Progress(len(rows) * len(names), "eval")
    try:
        ev = evaluate_manifest(rows, cfg, estimators=names, seed=seed, results=results, workers=workers,
                               progress=bar)
    finally:
        bar.close()
    first = ev.scores[names[0]]
    regressions = compare(first, baseline, abs_tol=abs_tol, rel_tol=rel_tol) if baseline is not None else None
    if save_baseline:
        write_json(save_baseline, ev.baseline(names[0]))
    if junit:
        atomic_write_text(junit, junit_xml(first, regressions))
    if markdown:
        atomic_write_text(markdown, markdown_table(ev))
    if plot:
        write_image(plot, plot_curves(ev))
    d = ev.to_dict()
    d.update(config=cfg.to_dict(), seed=seed, regressions=regressions)
    if as_json:
        click.echo(_json.dumps(d, indent=2, sort_keys=True, default=str))
    else:
        click.echo(markdown_table(ev), nl=False)
    if regressions:
        for r in regressions:
            click.echo(f"homog: regression: {r['id']}: {r['why']}", err=True)
        click.echo(f"homog: error: {len(regressions)} pair(s) regressed against {baseline_path}", err=True)
        sys.exit(EXIT_FAILED)


@main.command()
@click.option("-o", "--output", "out_dir", default="homog-demo", show_default=True, type=click.Path(),
              help="Folder for the demo's outputs.")
@click.option("--preset", default="medium", show_default=True, help="Synthetic scene preset.")
@click.option("--seed", default=0, show_default=True, type=int)
@handle_errors
def demo(out_dir, preset, seed):
    """Render a synthetic plane scene, estimate its H, compare with the truth, write pictures."""
    import time

    import numpy as np

    from .config import Config
    from .geometry import corner_error
    from .io import check_output_dir, write_image, write_json
    from .pipeline import align_pair
    from .stitching import mosaic, overlay
    from .synthetic import render_scene, scene_seed

    t0 = time.perf_counter()
    out = check_output_dir(out_dir)
    _note_cold_cache()
    scene = render_scene(preset, rng=scene_seed(seed, 0), seed=seed)
    pair = align_pair(scene.image_a, scene.image_b, Config(), rng=seed)
    err = corner_error(pair.H, scene.H, *scene.size)
    write_image(out / "a.png", scene.image_a)
    write_image(out / "b.png", scene.image_b)
    write_image(out / "overlay.png", overlay(scene.image_a, scene.image_b, pair.H))
    pano, _ = mosaic([scene.image_b, scene.image_a], [np.eye(3), pair.H])
    write_image(out / "stitched.png", pano)
    d = pair.to_dict()
    d["truth"] = scene.to_dict()
    d["corner_error"] = err
    write_json(out / "result.json", d)
    click.echo(f"rendered a {preset} synthetic pair ({scene.texture}, seed {seed}) into {out}/a.png, b.png\n"
               f"estimated H: verdict {pair.verdict}, {pair.robust.n_inliers} inliers of {pair.n_matches} "
               f"{_correspondences(pair)} ({pair.detector})\n"
               f"error against the truth: {err:.3f} px mean corner error\n"
               f"wrote {out}/overlay.png (checkerboard of b and a warped into it), {out}/stitched.png, "
               f"{out}/result.json in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    main()
