"""homog: robust plane-homography estimation, alignment and stitching.

Conventions (direction of ``H``, pixel centres, scale) are written once in
:mod:`homog_cli.geometry`. The public names below are imported lazily so that
``import homog_cli`` (and ``homog --help``) stay fast.
"""

from __future__ import annotations

__version__ = "0.2.0"

#: Version of the JSON and NDJSON that homog writes (``schema_version`` in each), whose JSON
#: Schemas ship in ``homog_cli/schemas/``; raised when a key changes meaning or goes away.
SCHEMA_VERSION = 2

#: Log level of the lines a user sees by default (between INFO and WARNING): an escalation and its
#: cost, periodic progress when stderr is not a terminal. ``-q`` hides them, ``-v`` adds INFO.
NOTICE = 25

_LAZY = {
    "find_homography": "homog_cli.robust",
    "RobustResult": "homog_cli.robust",
    "render_scene": "homog_cli.synthetic",
    "SyntheticScene": "homog_cli.synthetic",
    "homography_from_plane": "homog_cli.geometry",
    "corner_error": "homog_cli.geometry",
    "HomogError": "homog_cli.errors",
    "InvalidInputError": "homog_cli.errors",
    "EstimationError": "homog_cli.errors",
}

__all__ = ["__version__", "SCHEMA_VERSION", "NOTICE", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'homog_cli' has no attribute {name!r}")
