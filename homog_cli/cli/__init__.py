"""The ``homog`` command line: one module per command, shared options in :mod:`._common`.

Each command parses its options, resolves the config, makes one library call and writes the
output; no maths here. Importing this package imports click and homog's light modules only.
"""

from __future__ import annotations

from . import batch, demo, estimate, evaluate, fit, stitch, synth, warp  # noqa: F401 - they register commands
from ._common import main

__all__ = ["main"]
