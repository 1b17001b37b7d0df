"""Builds the estimator's kernels ahead of time (see homog_cli/_native.py); everything else is in
pyproject.toml. Without a C compiler the install still succeeds and numba compiles the kernels on
first use instead; HOMOG_NO_AOT=1 skips the build on purpose."""

import os
import sys

from setuptools import setup

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def ext_modules():
    if os.environ.get("HOMOG_NO_AOT"):
        return []
    try:
        from homog_cli._native import build_extension

        return [build_extension()]
    except Exception as exc:  # noqa: BLE001 - e.g. numba.pycc finds no C compiler: install without it
        print(f"homog: not compiling the kernels ahead of time ({exc.__class__.__name__}: "
              f"{str(exc).splitlines()[0] if str(exc) else ''}); numba compiles them on first use instead",
              file=sys.stderr)
        return []


if __name__ == "__main__":  # as setuptools runs it; a test imports ext_modules() alone
    setup(ext_modules=ext_modules())
