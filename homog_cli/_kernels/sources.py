"""The sources of homog's compiled kernels, and their digest: what a build embeds
(``homog_cli._kernels.BUILD["source_sha256"]``) and what a source checkout checks it against, so
that an edited checkout never runs stale machine code. Pure Python, read by ``setup.py`` before
anything is built."""

from __future__ import annotations

import hashlib
from pathlib import Path

#: The kernels' sources, relative to the ``homog_cli`` package: the core and its includes, the
#: argument boundary, and the features' spacing kernel.
SOURCES = ("_kernels/_core.pxd", "_kernels/_core.pyx", "_kernels/scores.pxi", "_kernels/models.pxi",
           "_kernels/sampling.pxi", "_kernels/loop.pxi", "_kernels/refinement.pxi", "_kernels/_boundary.pxd",
           "_kernels/_boundary.pyx", "features/_spacing.pyx")


def digest(package_dir) -> str | None:
    """SHA-256 of every source (its name and bytes, in :data:`SOURCES` order) under
    ``package_dir`` (the ``homog_cli`` folder); None when one is missing (an installed wheel,
    which ships no sources and is its own truth)."""
    root = Path(package_dir)
    h = hashlib.sha256()
    for rel in SOURCES:
        path = root / rel
        if not path.exists():
            return None
        h.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()
