"""The compiled kernels (homog_cli/_kernels/, Cython): every entry point converts its arguments
or refuses them with InvalidInputError (no input crashes the interpreter), the GIL is released
while they run, a stale build is refused, the install stops at once without a C compiler, and no
process imports numba."""

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from homog_cli import _kernels as K
from homog_cli._kernels import _boundary, _core
from homog_cli.errors import InvalidInputError
from homog_cli.features._spacing import spaced_subset
from homog_cli.geometry import apply_homography

from conftest import random_homography

ROOT = Path(__file__).resolve().parents[1]


def _problem(n=200, outliers=0.3, seed=5):
    rng = np.random.default_rng(seed)
    H = random_homography(rng)
    src = rng.uniform(0, 640, (n, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.5, (n, 2))
    k = int(outliers * n)
    dst[:k] = rng.uniform(0, 640, (k, 2))
    return H, src, dst


def _options(**kw):
    """The loop's options (the fields of _core.pxd's RansacOptions), with ``kw`` changed."""
    o = dict(thr=0.02, score_thr=0.05, score=K.Score.MSAC, confidence=0.99, max_iters=200, min_iters=5, prosac=False,
             seed=3, lo_iters=2, sprt=True, rival_max_inliers=50, rival_fraction=0.7)
    o.update(kw)
    return o


def _calls(src, dst):
    """One call of every entry point on ``src``/``dst`` (any array-like); each returns its output."""
    M = np.eye(3)
    return {
        "normalise_pair": lambda s=src, d=dst: K.normalise_pair(s, d),
        "transfer_errors": lambda s=src, d=dst: K.transfer_errors(M, s, d),
        "ransac_loop": lambda s=src, d=dst: K.ransac_loop(K.Model.HOMOGRAPHY, s, d, _options()),
        "support": lambda s=src, d=dst: K.support(s, d, M, 0.05),
        "polish": lambda s=src, d=dst: K.polish(s, d, M, 0.02, 0.05, 2, 5),
        "corner_covariance": lambda s=src, d=dst: K.corner_covariance(s, d, np.ones(len(s)), M, s[:4], -1.0),
        "dlt_fit": lambda s=src, d=dst: K.dlt_fit(s, d, np.ones(len(s))),
        "refine_transfer": lambda s=src, d=dst: K.refine_transfer(s, d, np.ones(len(s)), M, 5),
        "final_fit": lambda s=src, d=dst: K.final_fit(s, d, M, 0.02, 0.05, 2, 5, 0.85, 10),
        "spaced_subset": lambda s=src, d=dst: spaced_subset(s, 3.0, 50),
        "screen_4pt_batch": lambda s=src, d=dst: K.screen_4pt_batch(np.reshape(s[:8], (2, 4, 2)),
                                                                    np.reshape(d[:8], (2, 4, 2))),
        "solve_4pt_batch": lambda s=src, d=dst: K.solve_4pt_batch(np.reshape(s[:8], (2, 4, 2)),
                                                                  np.reshape(d[:8], (2, 4, 2)), True),
    }


ENTRY_POINTS = ("normalise_pair", "transfer_errors", "ransac_loop", "support", "polish", "corner_covariance", "dlt_fit",
                "refine_transfer", "spaced_subset", "screen_4pt_batch", "solve_4pt_batch", "adaptive_iterations", "final_fit")


def test_every_entry_point_is_tested():
    public = {n for mod in (K, _boundary) for n in dir(mod)
              if not n.startswith("_") and type(getattr(mod, n)).__name__.startswith("cython_function")}
    public.add("spaced_subset")  # the features' kernel, behind the same boundary
    assert public == set(ENTRY_POINTS), public ^ set(ENTRY_POINTS)


@pytest.mark.parametrize("bad, needle", [
    ({"thr": 0.02}, "missing"), (dict(_options(), extra=1), "unknown extra"), ([1, 2], "expected"),
    (_options(thr=-1.0), "thr"), (_options(score=7), "score"), (_options(confidence=1.0), "confidence"),
    (_options(max_iters=0), "max_iters"), (_options(seed=-1), "seed"), (_options(rival_fraction=2.0), "rival"),
])
def test_the_loops_options_are_checked(bad, needle):
    _, src, dst = _problem()
    with pytest.raises(InvalidInputError, match=needle):
        K.ransac_loop(K.Model.HOMOGRAPHY, src, dst, bad)


def test_the_loop_reports_its_statistics_by_name():
    H, src, dst = _problem(outliers=0.3)
    Ta, xs, Tb, xd = K.normalise_pair(src, dst)
    M, rival, stats = K.ransac_loop(K.Model.HOMOGRAPHY, xs, xd, _options(thr=3.0 * Tb[0, 0], score_thr=7.5 * Tb[0, 0]))
    assert set(stats) == {"score", "inliers", "iterations", "n_lo", "n_degenerate", "n_rejected", "rival_score"}
    assert 120 <= stats["inliers"] <= 145 and stats["iterations"] >= 5  # 140 inliers planted (70%)
    assert int(K.Model.AFFINE) == 1 and int(K.Score.MAGSAC) == 1  # the numbers the core uses


def _same(a, b):
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and np.allclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True)
    if a is None or b is None:
        return a is b
    return a == b or abs(a - b) <= 1e-6 * max(1.0, abs(a))


@pytest.mark.parametrize("kind", ["float32", "int", "fortran", "strided", "list"])
def test_other_layouts_and_dtypes_are_converted_not_crashed_on(kind):
    _, src, dst = _problem()
    Ta, xs, Tb, xd = K.normalise_pair(src, dst)
    xs, xd = np.round(xs, 3), np.round(xd, 3)  # exact in float32 and as integers x 1000 alike
    if kind == "int":
        xs, xd = np.round(xs * 1000), np.round(xd * 1000)
    reference = {k: f() for k, f in _calls(xs, xd).items()}

    def convert(a):
        if kind == "float32":
            return a.astype(np.float32)
        if kind == "int":
            return a.astype(np.int64)
        if kind == "fortran":
            return np.asfortranarray(a)
        if kind == "strided":
            big = np.zeros((a.shape[0], 5))
            big[:, ::2][:, :2] = a
            return big[:, ::2][:, :2]
        return a.tolist()

    got = {k: f() for k, f in _calls(convert(xs), convert(xd)).items()}
    for k in reference:
        assert _same(got[k], reference[k]), k


BAD = {
    "nan": lambda a: np.where(np.arange(a.size).reshape(a.shape) == 3, np.nan, a),
    "inf": lambda a: np.where(np.arange(a.size).reshape(a.shape) == 3, np.inf, a),
    "three columns": lambda a: np.hstack([a, a[:, :1]]),
    "one dimension": lambda a: a.ravel(),
    "text": lambda a: np.full(a.shape, "x"),
    "object": lambda a: np.array([object()] * a.size).reshape(a.shape),
    "complex": lambda a: a.astype(np.complex128),
}


@pytest.mark.parametrize("bad", list(BAD))
def test_bad_arrays_are_refused_with_invalid_input(bad):
    _, src, dst = _problem()
    Ta, xs, Tb, xd = K.normalise_pair(src, dst)
    for name, call in _calls(BAD[bad](xs), xd).items():
        if name.endswith("4pt_batch"):
            continue  # samples of shape (B, 4, 2): below
        with pytest.raises(InvalidInputError):
            call()
    samples = np.reshape(xs[:8], (2, 4, 2))
    for batch in (K.screen_4pt_batch, lambda a, b: K.solve_4pt_batch(a, b, True)):
        for wrong in (samples[:, :3], samples.astype(np.complex128), np.full(samples.shape, "x"),
                      np.array([object()] * 16).reshape(2, 4, 2)):
            with pytest.raises(InvalidInputError):
                batch(wrong, samples)


def test_non_finite_samples_are_screened_out_or_refused():
    _, src, dst = _problem()
    samples = np.reshape(src[:8], (2, 4, 2)).copy()
    samples[1, 2, 0] = np.nan
    M, ok = K.solve_4pt_batch(samples, np.reshape(dst[:8], (2, 4, 2)), False)
    assert ok[0] and not ok[1]  # a batch may hold a few: not solved, not refused
    with pytest.raises(InvalidInputError, match="NaN"):
        K.screen_4pt_batch(samples, samples)


def test_empty_and_mismatched_inputs():
    empty = np.zeros((0, 2))
    assert K.normalise_pair(empty, empty)[1].shape == (0, 2)
    assert K.transfer_errors(np.eye(3), empty, empty).shape == (0,)
    assert K.support(empty, empty, np.eye(3), 1.0) == 0
    assert spaced_subset(empty, 1.0, 5).shape == (0,)
    assert K.dlt_fit(empty, empty, np.zeros(0)) is None
    with pytest.raises(InvalidInputError, match="at least 4"):
        K.ransac_loop(K.Model.HOMOGRAPHY, empty, empty, _options(thr=0.1, score_thr=0.2, max_iters=10, min_iters=1, seed=0, lo_iters=1))
    with pytest.raises(InvalidInputError, match="same number"):
        K.transfer_errors(np.eye(3), np.zeros((5, 2)), np.zeros((4, 2)))
    with pytest.raises(InvalidInputError, match=r"\(3, 3\)"):
        K.support(np.zeros((5, 2)), np.zeros((5, 2)), np.eye(4), 1.0)
    with pytest.raises(InvalidInputError, match="max_iters"):
        K.ransac_loop(K.Model.HOMOGRAPHY, np.zeros((5, 2)), np.zeros((5, 2)), _options(max_iters=2**63 - 1))
    with pytest.raises(InvalidInputError, match="confidence"):
        K.adaptive_iterations(0.5, 4, 1.0, 0.0, 100)
    with pytest.raises(InvalidInputError, match="seed"):
        K.ransac_loop(K.Model.HOMOGRAPHY, np.zeros((5, 2)), np.zeros((5, 2)), _options(seed=-1))


def test_the_battery_does_not_crash_a_fresh_interpreter():
    # The same hostile inputs in a process of their own: a crash there (a segmentation fault) is a
    # failure here, with its exit code, instead of taking the test run down.
    code = ("import numpy as np, sys; sys.path.insert(0, %r); import test_kernels as t\n"
            "for kind in ('float32', 'int', 'fortran', 'strided', 'list'): t.test_other_layouts_and_dtypes_are_"
            "converted_not_crashed_on(kind)\n"
            "for bad in t.BAD: t.test_bad_arrays_are_refused_with_invalid_input(bad)\n"
            "t.test_empty_and_mismatched_inputs(); print('survived')") % str(ROOT / "tests")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "survived" in res.stdout, (res.returncode, res.stderr[-2000:])


@pytest.mark.slow
def test_the_gil_is_released_while_the_loop_runs():
    # Random correspondences: no model has support, so the loop draws until max_iters (about
    # half a second). With the GIL held by the call, the main thread could not run at all.
    rng = np.random.default_rng(0)
    xs, xd = rng.normal(size=(3000, 2)), rng.normal(size=(3000, 2))
    done = threading.Event()

    def work():
        K.ransac_loop(K.Model.HOMOGRAPHY, xs, xd, _options(thr=1e-3, score_thr=2.5e-3, confidence=0.999,
                                                             max_iters=200_000, min_iters=10, seed=1, lo_iters=5,
                                                             sprt=False))
        done.set()

    t = threading.Thread(target=work)
    t.start()
    ticks = 0
    while not done.is_set():
        ticks += 1  # Python code, needing the GIL
    t.join()
    assert ticks > 10_000, ticks  # measured millions; a held GIL leaves a handful


def test_a_stale_build_is_refused(monkeypatch):
    monkeypatch.setitem(K.BUILD, "source_sha256", "0" * 64)
    with pytest.raises(ImportError, match="rebuild"):
        _core._refuse_if_stale()


def test_the_build_in_use_is_this_checkouts():
    from homog_cli._kernels.sources import digest

    assert K.BUILD["source_sha256"] == digest(ROOT / "homog_cli")
    # Portable unless asked otherwise (HOMOG_NATIVE=1 at build time).
    assert "portable" in K.BUILD["instructions"] or os.environ.get("HOMOG_NATIVE") == "1", K.BUILD


def test_without_a_c_compiler_the_build_stops_at_once_saying_what_to_install():
    res = subprocess.run([sys.executable, "setup.py", "--name"], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "CC": "no-such-compiler-here"}, timeout=60)
    assert res.returncode != 0
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "needs a C compiler" in lines[0] and "apt-get install gcc" in lines[0], res.stderr


def test_no_process_imports_numba():
    code = ("import sys, numpy as np; from homog_cli import find_homography; from homog_cli.solvers import dlt; "
            "s = np.random.default_rng(0).uniform(0, 500, (80, 2)); r = find_homography(s, s * 2 + 1); "
            "r.corner_uncertainty; dlt(s, s + 1); "
            "bad = [m for m in ('numba', 'llvmlite', 'scipy') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_version_says_which_build_runs():
    from click.testing import CliRunner

    from homog_cli.cli import main

    res = CliRunner().invoke(main, ["--version"])
    assert res.exit_code == 0
    assert "homog, version" in res.output and "kernels: compiled (Cython" in res.output
    assert K.BUILD["source_sha256"][:12] in res.output
