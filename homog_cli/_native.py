"""Which build of the estimator's compiled kernels a process runs, and how the fast one is built.

The kernels have one source, :mod:`homog_cli._kernels` (numba). It runs in one of two builds:

- **ahead of time** (``homog_cli._kernels_aot``, an extension module): ``pip install`` compiles
  the entry points below with ``numba.pycc`` for the installing machine's CPU. Loading it costs
  about a millisecond, and the process never imports numba.
- **just in time** (numba's dispatchers, cached on disk): the fallback when no extension module
  was built (no C compiler at install time) or when it was built from another version of
  ``_kernels.py``. A process then pays about 0.6 s on its first estimate to import numba and load
  the cached machine code (20-60 s once, to compile it).

Both builds run the same code, compiled by the same LLVM, so they give bit-identical results
(``tests/test_native.py`` checks it). ``HOMOG_KERNELS=jit`` forces the fallback, ``=aot`` makes a
missing or stale extension an error; the default, ``auto``, takes the extension when it is current.

This module must not import numba: a process on the fast path never does.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

log = logging.getLogger("homog_cli")

# Constants shared by the kernels and their callers (the kernels read them as compile-time globals).
SCORE_MSAC = 0
SCORE_MAGSAC = 1
MODEL_HOMOGRAPHY = 0
MODEL_AFFINE = 1

_A1 = "f8[::1]"
_A2 = "f8[:, ::1]"
_A3 = "f8[:, :, ::1]"
_B1 = "b1[::1]"

#: The entry points of :mod:`homog_cli._kernels` and their signatures (numba's notation). The
#: extension module exports exactly these; callers pass exactly these types (C-contiguous float64
#: arrays, Python or numpy scalars).
SIGNATURES = {
    "ransac_loop": f"Tuple(({_A2}, f8, i8, i8, i8, i8, i8, {_A2}, f8))"
                   f"(i8, {_A2}, {_A2}, f8, f8, i8, f8, i8, i8, b1, i8, i8, b1)",
    "normalise_pair": f"UniTuple({_A2}, 4)({_A2}, {_A2})",
    "transfer_errors": f"{_A1}({_A2}, {_A2}, {_A2})",
    "adaptive_iterations": "i8(f8, i8, f8, f8, i8)",
    "support": f"i8({_A2}, {_A2}, {_A2}, f8)",
    "polish": f"{_A2}({_A2}, {_A2}, {_A2}, f8, f8, i8, i8)",
    "corner_covariance": f"{_A3}({_A2}, {_A2}, {_A1}, {_A2}, {_A2}, f8)",
    "solve_4pt_batch": f"none({_A3}, {_A3}, b1, {_A3}, {_B1})",
    "screen_4pt_batch": f"none({_A3}, {_A3}, {_B1})",
    "dlt_fit": f"b1({_A2}, {_A2}, {_A1}, {_A2})",
    "refine_transfer": f"f8({_A2}, {_A2}, {_A1}, {_A2}, i8)",
    "spaced_subset": f"i8[::1]({_A2}, f8, i8)",
}

_HERE = Path(__file__).resolve().parent
_SOURCES = ("_kernels.py", "_native.py")


def source_digest() -> int:
    """A 62-bit digest of the kernels' source files: an extension module built from other
    sources is stale. Reading two files and hashing them takes about 0.1 ms."""
    h = hashlib.sha256()
    for name in _SOURCES:
        h.update((_HERE / name).read_bytes())
    return int.from_bytes(h.digest()[:8], "little") >> 2


_loaded = None
_why_jit = ""


def kernels():
    """The module whose functions are the kernels: the extension module when it is current, else
    :mod:`homog_cli._kernels` (numba compiles or loads them from its cache on first call).

    Raises
    ------
    ImportError
        With ``HOMOG_KERNELS=aot`` when the extension module is missing or stale.
    """
    global _loaded
    if _loaded is None:
        _loaded = _choose(os.environ.get("HOMOG_KERNELS", "auto").lower())
    return _loaded


def describe() -> str:
    """One line on which build :func:`kernels` is and why (``homog --version`` prints it)."""
    k = kernels()
    if k.__name__.endswith("_kernels_aot"):
        return f"compiled ahead of time ({Path(k.__file__).name})"
    return f"numba just-in-time, cached on disk ({_why_jit})"


def is_ahead_of_time() -> bool:
    """Whether :func:`kernels` is the extension module (no numba in this process)."""
    return kernels().__name__.endswith("_kernels_aot")


def _choose(mode: str):
    if mode not in ("auto", "aot", "jit"):
        raise ValueError(f"HOMOG_KERNELS: expected auto, aot or jit, got {mode!r}")
    if mode != "jit":
        why = None
        try:
            from . import _kernels_aot as aot
        except ImportError as exc:
            aot, why = None, f"not built ({exc})"
        if aot is not None and aot.source_digest() != source_digest():
            aot, why = None, "built from another version of _kernels.py; reinstall (pip install -e .) to rebuild it"
        if aot is not None:
            return aot
        if mode == "aot":
            raise ImportError(f"HOMOG_KERNELS=aot: the compiled kernels are {why}")
        # A development checkout after an edit, or an install without a C compiler: correct, only slower
        # to start. Said with -v (and by homog --version), not by default: a user cannot act on it every run.
        log.info("compiled kernels %s: using numba's just-in-time build", why)
    global _why_jit
    _why_jit = why if mode != "jit" else "HOMOG_KERNELS=jit"
    from . import _kernels

    return _kernels


def build_extension():
    """The setuptools extension that compiles :data:`SIGNATURES` ahead of time (``setup.py``).

    The machine code targets the building machine's CPU (as numba's just-in-time build does),
    or ``HOMOG_AOT_CPU`` (say ``generic`` for a wheel meant for other machines).
    """
    from numba.pycc import CC

    from . import _kernels

    cc = CC("_kernels_aot", source_module="homog_cli._kernels")
    cc.target_cpu = os.environ.get("HOMOG_AOT_CPU", "host")
    for name, sig in SIGNATURES.items():
        cc.export(name, sig)(getattr(_kernels, name).py_func)
    digest = source_digest()

    def _digest():
        return digest

    cc.export("source_digest", "i8()")(_digest)
    # An install without a C compiler still works, on the just-in-time build.
    return cc.distutils_extension(optional=True)
