"""The ``homog`` command line: one module per command, shared options in :mod:`.options`.

Each command parses its options, resolves the config, makes one library call and writes the
output; no maths here. Importing this package imports click and homog's light modules only, and
a command's module is imported when the command runs (``homog estimate`` does not import the
other seven).
"""

from __future__ import annotations

from ._common import main, run

__all__ = ["main", "run"]
