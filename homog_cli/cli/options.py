"""Every option that more than one command takes, declared once (as rasterio's ``rio/options.py``).

An option that sets a config key is declared with its section and key (:data:`CONFIG_FLAGS`):
its help shows the default read from :mod:`homog_cli.config` (the one place defaults live) and
its choices come from the same module, and :func:`configured` turns the defaults, ``--config``
(a preset's name or a TOML file) and the flags given, in that order, into the ``cfg`` the command
receives. Only click and homog's light modules are imported here, so ``homog --help`` stays fast.
"""

from __future__ import annotations

import functools

import click

from ..config import (BLENDERS, DETECTORS, INTERPOLATIONS, METHODS, OVERLAY_MODES, PRESETS, SCORES, Config,
                      config_from_dict)
from ._common import handle_errors

__all__ = ["CONFIG_FLAGS", "configured", "resolve_flags", "json_option", "workers_option", "scheduler_option",
           "interpolation_option", "overlay_mode_option", "fail_on_option", "bands_option", "reference_option", "ROBUST", "FEATURES",
           "READING", "PIPELINE", "STITCH", "VERDICT", "ALIGN"]


def _default(section: str, key: str) -> str:
    """``[default: X]`` from the config dataclasses, in the form click's ``show_default`` writes,
    so that every option's help reads the same."""
    value = getattr(getattr(Config(), section), key)
    if isinstance(value, bool):
        value = "on" if value else "off"
    elif isinstance(value, int) and value >= 10**6:
        value = f"{value:.0e}".replace("e+0", "e")
    return f"[default: {value}]"


class WholeNumber(click.ParamType):
    """An integer that may be written as its help shows it: ``100000000`` or ``1e8`` (not
    ``1.5e3`` or ``2.5``)."""

    name = "integer"

    def convert(self, value, param, ctx):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        try:
            number = float(str(value).strip())
        except ValueError:
            number = None
        if number is None or not number.is_integer() or abs(number) > 2**63:
            self.fail(f"{value!r} is not a whole number (such as 100000000 or 1e8)", param, ctx)
        return int(number)


#: Options that set a config key: parameter name -> (section, key).
CONFIG_FLAGS: dict[str, tuple[str, str]] = {}


def _flag(name: str, section: str, key: str, *decls: str, help: str, **kwargs):
    """One option that sets ``[section] key``: ``(parameter name, click decorator)``; None (not
    given) leaves the config's value."""
    CONFIG_FLAGS[name] = (section, key)
    return name, click.option(*decls, name, default=None, help=f"{help} {_default(section, key)}", **kwargs)


ROBUST = [
    _flag("threshold", "robust", "threshold", "--threshold", type=float, help="Inlier threshold, px in image b."),
    _flag("confidence", "robust", "confidence", "--confidence", type=float, help="Stopping confidence in (0, 1)."),
    _flag("max_iters", "robust", "max_iters", "--max-iters", type=int, help="Most hypotheses drawn."),
    _flag("method", "robust", "method", "--method", type=click.Choice(METHODS), help="Estimator."),
    _flag("score", "robust", "score", "--score", type=click.Choice(SCORES), help="Hypothesis score."),
]
FEATURES = [
    _flag("detector", "features", "detector", "--detector", type=click.Choice(DETECTORS), help="Feature detector."),
    _flag("max_features", "features", "max_features", "--max-features", type=int, help="Keypoints kept per image."),
    _flag("work_megapixels", "features", "work_megapixels", "--work-megapixels", type=float,
          help="Detect and match on copies of at most this many megapixels; tracking restores full-resolution "
               "precision (0 = full size)."),
    _flag("ratio", "matching", "ratio", "--ratio", type=float, help="Lowe's ratio test."),
]
READING = [
    _flag("max_pixels", "pipeline", "max_pixels", "--max-pixels", type=WholeNumber(),
          help="Refuse larger images (header) and outputs."),
    _flag("ignore_orientation", "pipeline", "ignore_orientation", "--ignore-orientation", is_flag=True,
          help="Keep images in their stored frame (default: turned by their EXIF orientation, as viewers show "
               "them)."),
]
PIPELINE = [
    _flag("escalate", "pipeline", "escalate", "--escalate/--no-escalate", help="Retry hard pairs with ASIFT."),
    _flag("track", "pipeline", "track", "--track/--no-track",
          help="Refine the verified H by tracking corners at full resolution."),
]
VERDICT = [
    _flag("max_error_px", "quality", "max_error_px", "--max-error", type=float,
          help="Largest 95% error bound (px of image b) of an ok result; above, suspect."),
]
STITCH = [
    _flag("detect_scale", "stitch", "detect_scale", "--detect-scale", type=float,
          help="Detect features on copies scaled by at most this; tracking restores full precision (full size "
               "with --no-track)."),
    _flag("adjust", "stitch", "adjust", "--adjust/--no-adjust",
          help="Adjust every transform jointly over every verified pair when they form loops (grids)."),
    _flag("blend", "stitch", "blend", "--blend", type=click.Choice(BLENDERS), help="Blender."),
    _flag("gain", "stitch", "gain", "--gain/--no-gain", help="Equalise exposure first."),
    _flag("crop", "stitch", "crop", "--crop/--no-crop", help="Crop to the largest rectangle fully covered."),
    _flag("seams", "stitch", "seams", "--seams/--no-seams", help="Cut overlaps along dynamic-programming seams."),
]

ALIGN = [
    _flag("align_reference", "align", "reference", "--ref", type=str,
          help="The frame the others are warped into: first, middle, an index, or auto (the most connected; the "
               "middle when chained)."),
    _flag("align_chain", "align", "chain", "--chain", type=click.Choice(("auto", "on", "off")),
          help="Register each frame to its neighbours and chain them through the global adjustment (auto: above "
               "16 frames)."),
    _flag("align_crop", "align", "crop", "--crop/--no-crop", help="Cut every output to the area all frames cover."),
    _flag("align_merge", "align", "merge", "--merge", type=click.Choice(("none", "mean", "median", "exposure", "focus")),
          help="Also merge the aligned frames: mean or median (noise), exposure (Mertens fusion), focus (sharpest "
               "per pixel)."),
    _flag("align_normalise", "align", "normalise", "--normalise/--no-normalise",
          help="Register on histogram-equalised copies with clipped pixels masked (default off: the frames "
               "themselves registered better on the benchmark's brackets)."),
    _flag("align_smooth", "align", "smooth", "--smooth", type=click.IntRange(min=0),
          help="Video: average the camera path over this many frames each side (0: lock to the first frame)."),
]

_CONFIG = click.option("--config", "config_file", type=str, default=None, metavar="NAME|FILE",
                       help=f"Preset: one of {', '.join(PRESETS)}, or a TOML file; flags given here win over it.")
#: More worker processes than this is a typo, not a machine (each holds a copy of the images).
MAX_WORKERS = 512

#: Seeds are integers >= 0 (a negative one is refused by click, with the option named).
SEED = click.IntRange(min=0)
_SEED = click.option("--seed", type=SEED, default=0, show_default=True, help="Seed: same inputs, same output.")


def resolve_flags(config_file, **flags) -> Config:
    """Defaults, then the preset or TOML file, then the flags given on the command line (None = not
    given).

    Raises
    ------
    InvalidInputError
        An unknown preset or unreadable file, or a value out of range (naming the flag's key).
    """
    from ..io import read_config

    cfg = read_config(config_file) if config_file else Config()
    given = {}
    for name, value in flags.items():
        if value is not None:
            section, key = CONFIG_FLAGS[name]
            given.setdefault(section, {})[key] = value
    return config_from_dict(given, base=cfg, where="command line") if given else cfg


def _add(func, opts):
    """Apply click option decorators in the order listed (the first is the first in --help)."""
    for opt in reversed(opts):
        func = opt(func)
    return func


def configured(*groups, seed: bool = True):
    """Add the options of ``groups`` (lists of :func:`_flag`), ``--config`` and ``--seed`` to a
    command, which receives them resolved as one ``cfg`` (and ``seed``)."""
    names = [name for g in groups for name, _ in g]

    def decorator(func):
        @functools.wraps(func)
        @handle_errors
        def wrapper(*args, **kwargs):
            flags = {k: kwargs.pop(k) for k in names if k in kwargs}
            cfg = resolve_flags(kwargs.pop("config_file", None), **flags)
            return func(*args, cfg=cfg, **kwargs)

        opts = [opt for g in groups for _, opt in g] + [_CONFIG] + ([_SEED] if seed else [])
        return _add(wrapper, opts)

    return decorator


fail_on_option = click.option("--fail-on", type=click.Choice(["suspect", "failed"]), default="failed",
                              show_default=True,
                              help="Exit 1 on this verdict or worse: 'suspect' exits 1 unless the result is ok.")


json_option = click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
workers_option = click.option("--workers", default=1, show_default=True, type=click.IntRange(1, MAX_WORKERS),
                              help="Worker processes. The same results for any number.")
scheduler_option = click.option("--scheduler", default=None,
                                help="Run on a dask.distributed cluster: scheduler address (tcp://host:port) or "
                                     "scheduler file.")
interpolation_option = click.option("--interpolation", type=click.Choice(INTERPOLATIONS), default="linear",
                                    show_default=True)
overlay_mode_option = click.option("--overlay-mode", type=click.Choice(OVERLAY_MODES), default="checkerboard",
                                   show_default=True)


def bands_option(ctx, param, value):
    """``--bands R[,G,B]``: one band or three, 1-based, as a tuple (a click callback)."""
    if value is None:
        return None
    try:
        out = tuple(int(v) for v in value.split(","))
    except ValueError:
        out = ()
    if len(out) not in (1, 3) or min(out) < 1:
        raise click.BadParameter(f"expected one band or three, 1-based, such as 1 or 4,3,2; got {value!r}")
    return out


def reference_option(ctx, param, value):
    """``--ref IMAGE|INDEX`` of a command whose IMAGES came first: the index of the reference
    image among them (a click callback; None when not given)."""
    if value is None:
        return None
    images = list(ctx.params.get("images") or ())
    if value in images:
        return images.index(value)
    if value.isdigit() and int(value) < len(images):
        return int(value)
    raise click.BadParameter(f"{value!r} is neither one of the images nor an index below {len(images)}")
