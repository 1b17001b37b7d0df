"""The two builds of the estimator's kernels (homog_cli._native): ahead of time (the extension
module ``pip install`` builds) and numba's just-in-time one. They must agree bit for bit, a
stale extension must never run, and the fast path must not import numba."""

import os
import subprocess
import sys

import numpy as np
import pytest

from homog_cli import _native
from homog_cli.geometry import apply_homography

from conftest import random_homography

try:
    from homog_cli import _kernels_aot
except ImportError as exc:  # no C compiler at install time: the JIT build alone is tested
    _kernels_aot = None
    _why = str(exc)
else:
    _why = ""
    if _kernels_aot.source_digest() != _native.source_digest():
        _kernels_aot = None
        _why = "stale: built from another _kernels.py (reinstall with pip install -e .)"

needs_aot = pytest.mark.skipif(_kernels_aot is None, reason=f"no current ahead-of-time build: {_why}")


def _env(mode):
    return {**os.environ, "HOMOG_KERNELS": mode}


def test_jit_second_process_does_not_recompile():
    code = ("import numpy as np; from homog_cli import find_homography, _kernels as K; "
            "s = np.random.default_rng(0).uniform(0, 500, (50, 2)); find_homography(s, s * 2 + 1); "
            "print(len(K.ransac_loop.stats.cache_misses), len(K.ransac_loop.stats.cache_hits))")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, env=_env("jit"))  # warms the cache
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env=_env("jit")).stdout.split()
    misses, hits = int(out[0]), int(out[1])
    assert misses == 0 and hits >= 1, (misses, hits)


@needs_aot
def test_fast_path_never_imports_numba():
    code = ("import sys, numpy as np; from homog_cli import find_homography; "
            "s = np.random.default_rng(0).uniform(0, 500, (80, 2)); r = find_homography(s, s * 2 + 1); "
            "r.corner_uncertainty; from homog_cli.solvers import dlt; dlt(s, s + 1); "
            "assert 'numba' not in sys.modules and 'scipy' not in sys.modules, 'numba or scipy imported'")
    subprocess.run([sys.executable, "-c", code], check=True, env=_env("auto"))


def _cases(affine=False):
    rng = np.random.default_rng(5)
    H = random_homography(rng)
    if affine:
        H = H / H[2, 2]
        H[2, :2] = 0.0
    src = rng.uniform(0, 640, (400, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.5, (400, 2))
    dst[:200] = rng.uniform(0, 640, (200, 2))
    return src, dst


def _same(a, b):
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    return type(a) is type(b) and (a == b or (a != a and b != b))


@needs_aot
def test_builds_agree_bit_for_bit():
    from homog_cli import _kernels as jit

    src, dst = _cases()
    aot = _kernels_aot
    Ta, xs, Tb, xd = aot.normalise_pair(src, dst)
    assert _same((Ta, xs, Tb, xd), jit.normalise_pair(src, dst))
    for kind in (_native.MODEL_HOMOGRAPHY, _native.MODEL_AFFINE):
        Ta, xs, Tb, xd = aot.normalise_pair(*_cases(kind == _native.MODEL_AFFINE))
        for score in (_native.SCORE_MSAC, _native.SCORE_MAGSAC):
            for prosac, sprt in ((False, True), (True, False)):
                # PROSAC samples best-first: the planted inliers (the last 200) go first.
                a, b = (np.ascontiguousarray(xs[::-1]), np.ascontiguousarray(xd[::-1])) if prosac else (xs, xd)
                args = (kind, a, b, 3.0 * Tb[0, 0], 6.0 * Tb[0, 0], score, 0.999, 5000, 10, prosac, 11, 10, sprt)
                r = aot.ransac_loop(*args)
                assert _same(r, jit.ransac_loop(*args)), (kind, score, prosac)
                assert r[2] >= 150  # the 200 planted inliers found: the comparison is not of failures
    Ta, xs, Tb, xd = aot.normalise_pair(src, dst)
    M = aot.ransac_loop(0, xs, xd, 3.0 * Tb[0, 0], 6.0 * Tb[0, 0], 1, 0.999, 5000, 10, False, 11, 10, True)[0]
    thr = 3.0 * Tb[0, 0]
    assert _same(aot.polish(xs, xd, M.copy(), thr, 2 * thr, 4, 15), jit.polish(xs, xd, M.copy(), thr, 2 * thr, 4, 15))
    assert aot.support(xs, xd, M, thr) == jit.support(xs, xd, M, thr) >= 150
    w = (aot.transfer_errors(M, xs, xd) < thr).astype(np.float64)
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    assert _same(aot.corner_covariance(xs, xd, w, M, corners, -1.0), jit.corner_covariance(xs, xd, w, M, corners, -1.0))
    assert _same(aot.transfer_errors(M, src, dst), jit.transfer_errors(M, src, dst))
    Ma, Mj = np.zeros((3, 3)), np.zeros((3, 3))
    assert aot.dlt_fit(xs, xd, w, Ma) == jit.dlt_fit(xs, xd, w, Mj) is True and _same(Ma, Mj)
    Ma, Mj = M.copy(), M.copy()
    assert _same(aot.refine_transfer(xs, xd, w, Ma, 10), jit.refine_transfer(xs, xd, w, Mj, 10)) and _same(Ma, Mj)
    s4 = np.ascontiguousarray(src[:40].reshape(10, 4, 2))
    d4 = np.ascontiguousarray(dst[:40].reshape(10, 4, 2))
    oka, okj = np.zeros(10, bool), np.zeros(10, bool)
    aot.screen_4pt_batch(s4, d4, oka)
    jit.screen_4pt_batch(s4, d4, okj)
    assert _same(oka, okj)
    Ma, Mj = np.zeros((10, 3, 3)), np.zeros((10, 3, 3))
    aot.solve_4pt_batch(s4, d4, True, Ma, oka)
    jit.solve_4pt_batch(s4, d4, True, Mj, okj)
    assert _same(Ma, Mj) and _same(oka, okj)
    assert aot.adaptive_iterations(0.3, 4, 0.99, 0.0, 10**6) == jit.adaptive_iterations(0.3, 4, 0.99, 0.0, 10**6)
    assert _same(aot.spaced_subset(src, 9.0, 300), jit.spaced_subset(src, 9.0, 300))


def test_stale_or_missing_extension_is_never_used(monkeypatch):
    from homog_cli import _kernels

    monkeypatch.setattr(_native, "source_digest", lambda: -1)  # as if _kernels.py changed since the build
    assert _native._choose("auto") is _kernels
    assert _native._choose("jit") is _kernels
    with pytest.raises(ImportError, match="another version"):
        _native._choose("aot")
    with pytest.raises(ValueError, match="auto, aot or jit"):
        _native._choose("fast")


def test_every_entry_point_exists_in_the_source():
    from homog_cli import _kernels

    for name in _native.SIGNATURES:
        assert hasattr(getattr(_kernels, name), "py_func"), name


def test_install_goes_on_without_a_compiler(monkeypatch, capsys):
    # numba.pycc refuses at setup time when no C compiler is found: setup.py must then install
    # without the extension (the JIT build), saying why, instead of failing the install.
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("homog_setup", Path(__file__).parents[1] / "setup.py")
    setup_py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup_py)

    def refuse():
        raise RuntimeError("Attempted to compile AOT function without the compiler")

    monkeypatch.setattr(_native, "build_extension", refuse)
    monkeypatch.delenv("HOMOG_NO_AOT", raising=False)
    assert setup_py.ext_modules() == []
    assert "not compiling the kernels ahead of time (RuntimeError" in capsys.readouterr().err
    monkeypatch.setenv("HOMOG_NO_AOT", "1")
    assert setup_py.ext_modules() == []


def test_version_says_which_build_runs():
    from click.testing import CliRunner

    from homog_cli.cli import main

    res = CliRunner().invoke(main, ["--version"])
    assert res.exit_code == 0
    assert "homog, version" in res.output
    want = "compiled ahead of time" if _native.is_ahead_of_time() else "numba just-in-time"
    assert f"kernels: {want}" in res.output
