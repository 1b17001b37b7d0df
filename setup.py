"""Builds the estimator's compiled kernels (``homog_cli/_kernels/``: the core and its includes, the
argument boundary; ``homog_cli/features/_spacing.pyx``; Cython); everything else is in
pyproject.toml.

Portable by default: the compiler's baseline for the target (x86-64 without AVX), so that a wheel
or pip's cache reused on another machine runs there. ``HOMOG_NATIVE=1`` tunes the build for the
building machine (``-march=native``; measured gain in README "Compiled kernels"). Without a C
compiler the build stops at once with one line saying what to install.
"""

import os
import runpy
import shlex
import shutil
import sys
import sysconfig
from pathlib import Path

from setuptools import Extension, setup

HERE = Path(__file__).resolve().parent
#: The compiled modules and their sources (the core's includes are in its digest, not its sources).
MODULES = {"homog_cli._kernels._core": "homog_cli/_kernels/_core.pyx",
           "homog_cli._kernels._boundary": "homog_cli/_kernels/_boundary.pyx",
           "homog_cli.features._spacing": "homog_cli/features/_spacing.pyx"}


def _compiler() -> str:
    """The C compiler the build will call (``$CC``, else Python's own), or exit naming what to
    install."""
    cc = os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"
    exe = shlex.split(cc)[0] if cc.strip() else "cc"
    if shutil.which(exe) is None:
        sys.exit(f"homog: building the compiled kernels needs a C compiler, and {exe!r} was not found: install one "
                 "(Debian/Ubuntu: apt-get install gcc; Fedora: dnf install gcc; macOS: xcode-select --install), "
                 "or set CC to one")
    return exe


def extensions() -> list:
    from Cython.Build import cythonize

    # Every module embeds the digest of all the kernels' sources (homog_cli/_kernels/sources.py).
    digest = runpy.run_path(str(HERE / "homog_cli" / "_kernels" / "sources.py"))["digest"](HERE / "homog_cli")
    flags = ["-O3"]
    if os.environ.get("HOMOG_NATIVE") == "1":
        flags.append("-march=native")
    exts = [Extension(name, [src], define_macros=[("HOMOG_SOURCE_DIGEST", f'"{digest}"'),
                                                  ("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
                      extra_compile_args=flags) for name, src in MODULES.items()]
    return cythonize(exts, language_level=3, quiet=True)


if __name__ == "__main__":  # as setuptools runs it
    _compiler()
    setup(ext_modules=extensions())
