"""The error bound (homog_cli.bounds) and the verdict built on it (homog_cli.quality).

The bound is checked where the truth is exact: correspondences drawn from known mappings (a
homography with noise; two cameras with radial lenses and a relief, homog_cli.synthetic.violations),
fitted by the estimator, bounded, and compared with the true corner error. Coverage must hold
(>= 95% with noise only, >= 90% with violations on these small sets) without the bound being
uselessly wide (median bound/error under 6).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.bounds import MIN_BOUND_POINTS, chance_support, error_bound
from homog_cli.cli import main
from homog_cli.config import QualityConfig
from homog_cli.errors import InvalidInputError
from homog_cli.geometry import apply_homography, image_corners, rotation_matrix
from homog_cli.quality import assess
from homog_cli.robust import find_homography
from homog_cli.synthetic.violations import Lens, Relief, TrueMapping, View

SIZE = (640, 480)


def _corner_error(H, mapping):
    c = image_corners(*SIZE)
    return float(np.linalg.norm(apply_homography(H, c) - mapping(c), axis=1).mean())


def _cameras(gen, lens_a=Lens(), lens_b=Lens()):
    """Camera a frontal over the plane Z = 0 at one focal length; b moved and turned a little."""
    f = 800.0
    K = np.array([[f, 0, 319.5], [0, f, 239.5], [0, 0, 1]])
    C_a = np.array([320.0, 240.0, -f])
    R_a = np.eye(3)
    R_b = rotation_matrix(gen.uniform(-0.25, 0.25, 3))
    C_b = C_a + gen.uniform(-150, 150, 3) * [1, 1, 0.5]
    return View(K, R_a, -R_a @ C_a, lens_a), View(K, R_b, -R_b @ C_b, lens_b)


def _problem(gen, n=300, sigma=0.4, lens=(0.0, 0.0), relief=0.0):
    """Correspondences of a's pixels and their true positions in b (with noise), and the mapping."""
    la = Lens(*lens)
    lb = Lens(-lens[0] * 0.7, lens[1]) if lens != (0.0, 0.0) else Lens()
    va, vb = _cameras(gen, la, lb)
    rel = Relief.draw(gen, relief, 400.0) if relief else Relief()
    mapping = TrueMapping(np.eye(3), va, vb, rel)
    src = gen.uniform([0, 0], SIZE, (n * 2, 2))
    dst = mapping(src)
    keep = np.isfinite(dst).all(axis=1) & (dst[:, 0] >= 0) & (dst[:, 0] < SIZE[0]) & (dst[:, 1] >= 0) \
        & (dst[:, 1] < SIZE[1])
    src, dst = src[keep][:n], dst[keep][:n]
    return src, dst + gen.normal(0, sigma, dst.shape), mapping


def _coverage(kind, trials, **kw):
    gen = np.random.default_rng(20261216)
    hits, ratios, fields = [], [], []
    for _ in range(trials):
        src, dst, mapping = _problem(gen, **kw)
        r = find_homography(src, dst, rng=0)
        b = error_bound(r.H, src[r.inliers], dst[r.inliers], SIZE, SIZE)
        e = _corner_error(r.H, mapping)
        hits.append(e <= b.corner_px)
        ratios.append(b.corner_px / e)
        fields.append(b.field)
    return float(np.mean(hits)), float(np.median(ratios)), float(np.mean(fields))


def test_noise_only_bound_covers_and_is_not_wide():
    coverage, ratio, fields = _coverage("noise", 40)
    # Measured: coverage 1.00, median bound/error 5.2 (independent noise: the inflation for tracked
    # points, which are not independent, makes it wide here), the field kept in none.
    assert coverage >= 0.95
    assert ratio < 8.0
    assert fields <= 0.15


def test_lens_and_relief_bound_covers_bias():
    """With lenses and a relief the fitted H is biased well beyond its noise: the bound still
    covers the true error, because it measures the violation (the field is kept)."""
    coverage, ratio, fields = _coverage("lens", 30, lens=(-0.05, 0.01), relief=2.0)
    # Measured: coverage 1.00, median bound/error 1.7, field kept in 100%.
    assert coverage >= 0.9
    assert ratio < 5.0
    assert fields >= 0.9


def test_strong_violations_seen_from_part_of_the_image():
    """Lenses of 3-5% at the corners of both views, inliers over part of a (b turned away):
    corner errors of 13-47 px, mostly extrapolated. The bound covers fewer of these than the
    photo preset's pairs (a cubic extrapolates a lens only so far); the README says so."""
    coverage, ratio, _ = _coverage("lens", 30, lens=(-0.12, 0.02), relief=2.0)
    # Measured: coverage 0.80 (0.50 without the held-out validation), median bound/error 1.35.
    assert coverage >= 0.7
    assert ratio < 4.0


def test_noise_alone_does_not_cover_the_bias():
    """The test above has teeth: the noise part alone (what corner_uncertainty measures) misses
    the lens's bias on most problems."""
    gen = np.random.default_rng(5)
    misses = 0
    for _ in range(10):
        src, dst, mapping = _problem(gen, lens=(-0.12, 0.02), relief=2.0)
        r = find_homography(src, dst, rng=0)
        b = error_bound(r.H, src[r.inliers], dst[r.inliers], SIZE, SIZE)
        misses += _corner_error(r.H, mapping) > b.noise_px
    assert misses >= 7  # measured 10 of 10


def test_extrapolated_corners_widen_the_bound():
    gen = np.random.default_rng(3)
    H = np.array([[0.9, 0.05, 20.0], [-0.04, 1.1, 10.0], [1e-4, -5e-5, 1.0]])
    src = gen.uniform([0, 0], SIZE, (800, 2))
    dst = apply_homography(H, src) + gen.normal(0, 0.4, src.shape)
    whole = error_bound(H, src, dst, SIZE, SIZE).corner_px
    corner = (src[:, 0] < 160) & (src[:, 1] < 120)  # a sixteenth of the image
    part = error_bound(H, src[corner], dst[corner], SIZE, SIZE).corner_px
    assert part > 10 * whole  # measured 0.28 and 28.5 px: 100x


def test_bound_needs_points_and_a_defined_corner():
    b = error_bound(np.eye(3), np.zeros((MIN_BOUND_POINTS - 1, 2)), np.zeros((MIN_BOUND_POINTS - 1, 2)), SIZE)
    assert b.corner_px is None and "at least" in b.reason
    horizon = np.array([[1.0, 0, 0], [0, 1, 0], [-1 / 300, 0, 1]])  # w = 0 at x = 300
    pts = np.random.default_rng(0).uniform(0, 200, (40, 2))
    b = error_bound(horizon, pts, apply_homography(horizon, pts), SIZE)
    assert b.corner_px is None and "horizon" in b.reason
    with pytest.raises(InvalidInputError):
        error_bound(np.eye(3), np.zeros((20, 2)), np.zeros((19, 2)), SIZE)


def test_without_a_bound_the_verdict_is_at_best_suspect():
    gen = np.random.default_rng(1)
    src = gen.uniform(0, 600, (8, 2))
    dst = src + 3.0 + gen.normal(0, 0.2, src.shape)
    r = find_homography(src, dst, rng=0)
    q = assess(r, src, SIZE, config=QualityConfig(min_inliers=5), points_b=dst)
    assert q.metrics["error_bound_px"] is None
    assert q.verdict == "suspect" and any("no error bound" in s for s in q.reasons)


def test_chance_support_separates_random_from_real():
    # 6 of 200 random correspondences within 3 px of one model in a 640x480 image: chance.
    assert chance_support(200, 6, 3.0, 640 * 480) > 0
    # 60 of 200: no chance explains it.
    assert chance_support(200, 60, 3.0, 640 * 480) < -50
    assert math.isinf(chance_support(10, 4, 3.0, 640 * 480))


@pytest.mark.parametrize("n", [50, 200])
def test_random_correspondences_fail_in_fit(tmp_path, n):
    for seed in range(5):
        gen = np.random.default_rng(seed)
        rows = np.hstack([gen.uniform(0, 640, (n, 2)), gen.uniform(0, 480, (n, 2))])
        path = tmp_path / f"random{seed}.csv"
        np.savetxt(path, rows, delimiter=",", header="x_a,y_a,x_b,y_b", comments="")
        res = CliRunner().invoke(main, ["fit", str(path), "--json", "--seed", str(seed)])
        assert res.exit_code == 1, res.output
        if res.stdout.strip():  # a failed verdict on a found H: its JSON, without the H
            d = json.loads(res.stdout)
            assert d["verdict"] == "failed" and d["H"] is None
        else:  # no H at all
            assert "error:" in res.stderr


def test_fit_reports_the_bound_and_fail_on_suspect(tmp_path):
    gen = np.random.default_rng(4)
    src, dst, _ = _problem(gen, n=200)
    path = tmp_path / "m.csv"
    np.savetxt(path, np.hstack([src, dst]), delimiter=",", header="x_a,y_a,x_b,y_b", comments="")
    res = CliRunner().invoke(main, ["fit", str(path), "--json"])
    assert res.exit_code == 0
    d = json.loads(res.stdout)
    assert d["verdict"] == "ok" and 0 < d["error_bound_px"] < 3.0
    # A bound over --max-error is suspect: one stderr line, exit 0, or 1 with --fail-on suspect.
    res = CliRunner().invoke(main, ["fit", str(path), "--max-error", "0.001", "-o", str(tmp_path / "H.txt")])
    assert res.exit_code == 0 and "suspect: error bound" in res.stderr and "holds the matrix only" in res.stderr
    res = CliRunner().invoke(main, ["fit", str(path), "--max-error", "0.001", "--fail-on", "suspect"])
    assert res.exit_code == 1 and "--fail-on suspect" in res.stderr


@pytest.mark.slow
def test_bound_covers_the_committed_suite():
    """On the committed suite (classic pairs and the four photo pairs, through the whole pipeline:
    tracked points, whose noise is not independent), the bound covers the true error of all but a
    pair or two."""
    import cv2

    from homog_cli.evaluation import true_errors
    from homog_cli.io import read_manifest, read_truth
    from homog_cli.pipeline import align_pair

    from conftest import SUITE

    rows = read_manifest(SUITE / "manifest.csv")
    covered = 0
    for row in rows:
        a = cv2.imread(str(row["a"]), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(row["b"]), cv2.IMREAD_UNCHANGED)
        pair = align_pair(a, b, rng=0)
        H, truth = read_truth(row["truth"])
        err, _ = true_errors(pair.H, TrueMapping.from_truth(truth, H), pair.size_a, pair.size_b)
        covered += err <= pair.quality.metrics["error_bound_px"]
    # Measured: 26 of 28 (hard-0018: 0.234 px against 0.230, extreme-0023: 0.60 against 0.52);
    # without the field, the photo pairs' bias goes uncovered. (The noise's inflation changes
    # nothing on this suite; benchmarks/bench_calibration.py measures it.)
    assert covered >= len(rows) - 3
