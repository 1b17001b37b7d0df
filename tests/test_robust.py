import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from homog_cli import find_homography
from homog_cli.config import METHODS
from homog_cli.errors import EstimationError, InvalidInputError
from homog_cli.geometry import apply_homography, corner_error, transfer_error
from homog_cli.robust import adaptive_iterations, find_affine

from conftest import random_homography


def _problem(rng, n=300, outliers=0.5, sigma=0.5, H=None):
    H = random_homography(rng) if H is None else H
    src = rng.uniform(0, 640, (n, 2))
    dst = apply_homography(H, src) + rng.normal(0, sigma, (n, 2))
    out_idx = rng.choice(n, int(outliers * n), replace=False)
    # Gross outliers: at least 40 px from where the truth sends them.
    dst[out_idx] = apply_homography(H, src[out_idx]) + rng.uniform(40, 200, (out_idx.size, 1)) * \
        np.stack([np.cos(a := rng.uniform(0, 2 * np.pi, out_idx.size)), np.sin(a)], 1)
    return H, src, dst, np.sort(out_idx)


def test_planted_outliers_found_exactly(rng):
    H, src, dst, out_idx = _problem(rng, n=400, outliers=0.6, sigma=0.3)
    r = find_homography(src, dst, threshold=3.0)
    assert np.array_equal(np.flatnonzero(~r.inliers), out_idx)
    assert corner_error(r.H, H, 640, 480) < 0.3  # px


def test_exact_recovery_on_clean_data(rng):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (100, 2))
    r = find_homography(src, apply_homography(H, src))
    assert r.inliers.all()
    assert corner_error(r.H, H, 640, 480) < 1e-8  # px, float64 throughout
    assert r.H[2, 2] == 1.0


def test_exactly_four_points(rng):
    H = random_homography(rng)
    src = np.array([[10.0, 10], [600, 20], [620, 450], [30, 400]])
    r = find_homography(src, apply_homography(H, src))
    assert r.n_inliers == 4 and corner_error(r.H, H, 640, 480) < 1e-8


def test_mask_is_consistent_with_h(rng):
    _, src, dst, _ = _problem(rng, n=500, outliers=0.4, sigma=1.5)
    for thr in (1.0, 3.0, 6.0):
        r = find_homography(src, dst, threshold=thr)
        err = transfer_error(r.H, src, dst)
        assert np.array_equal(r.inliers, err <= thr)
        assert np.allclose(r.residuals, err)


def test_seed_reproducibility(rng):
    _, src, dst, _ = _problem(rng, n=300, outliers=0.7, sigma=1.0)
    a = find_homography(src, dst, rng=7)
    b = find_homography(src, dst, rng=7)
    assert np.array_equal(a.H, b.H) and np.array_equal(a.inliers, b.inliers)  # bit-identical
    c = find_homography(src, dst, rng=8)
    assert c.iterations != a.iterations or not np.array_equal(c.H, a.H)


@pytest.mark.parametrize("s, row", [
    (4, {0.05: 3, 0.10: 5, 0.20: 9, 0.25: 13, 0.30: 17, 0.40: 34, 0.50: 72}),
    (2, {0.05: 2, 0.10: 3, 0.20: 5, 0.25: 6, 0.30: 7, 0.40: 11, 0.50: 17}),
])
def test_adaptive_bound_matches_hartley_zisserman_table_4_3(s, row):
    for outlier_ratio, n in row.items():
        assert adaptive_iterations(1 - outlier_ratio, confidence=0.99, sample_size=s) == n


def test_prosac_scores_find_the_model_with_few_iterations(rng):
    H, src, dst, out_idx = _problem(rng, n=1000, outliers=0.85, sigma=0.5)
    scores = np.zeros(len(src))
    scores[np.setdiff1d(np.arange(len(src)), out_idx)] = 1.0  # good matches scored higher
    # 50 hypotheses at 15% inliers (about 500 samples, nine in ten screened out): uniform sampling
    # draws an all-inlier sample with p ~ 0.2; PROSAC tries the well-scored matches first.
    r = find_homography(src, dst, scores=scores, max_iters=50)
    assert corner_error(r.H, H, 640, 480) < 0.5
    failures = 0
    for seed in range(20):
        try:
            u = find_homography(src, dst, max_iters=50, rng=seed)
            failures += corner_error(u.H, H, 640, 480) > 3
        except EstimationError:
            failures += 1
    assert failures >= 10, failures  # measured 19 of 20
    with pytest.raises(InvalidInputError, match="scores"):
        find_homography(src, dst, scores=scores[:-1])


def test_large_input(rng):
    _, src, dst, out_idx = _problem(rng, n=100_000, outliers=0.5, sigma=0.5)
    r = find_homography(src, dst)
    assert np.array_equal(np.flatnonzero(~r.inliers), out_idx)


def test_affine_through_the_same_loop(rng):
    A = np.array([[1.1, 0.2, 30.0], [-0.15, 0.9, -12.0], [0, 0, 1]])
    src = rng.uniform(0, 640, (200, 2))
    dst = apply_homography(A, src)
    dst[:80] += rng.uniform(30, 100, (80, 2))
    r = find_affine(src, dst)
    assert np.allclose(r.H, A, atol=1e-9)
    assert np.array_equal(np.flatnonzero(~r.inliers), np.arange(80))


@pytest.mark.parametrize("method", [m for m in METHODS if m != "homog"])
def test_opencv_methods_behind_the_same_interface(rng, method):
    H, src, dst, out_idx = _problem(rng, n=300, outliers=0.3, sigma=0.5)
    r = find_homography(src, dst, method=method)
    assert np.array_equal(r.inliers, transfer_error(r.H, src, dst) <= 3.0)
    assert corner_error(r.H, H, 640, 480) < 5.0
    assert r.to_dict()["config"]["method"] == method


def test_opencv_ek_case_matches_opencv_ransac(opencv_fixtures):
    p1 = opencv_fixtures["ek_pt1"].astype(np.float64)
    p2 = opencv_fixtures["ek_pt2"].astype(np.float64)
    ours = find_homography(p1, p2, threshold=3.0)
    peer = find_homography(p1, p2, threshold=3.0, method="opencv-ransac")
    assert ours.n_inliers >= peer.n_inliers >= 8
    assert np.isfinite(ours.H).all()


@pytest.mark.parametrize("kwargs, msg", [
    (dict(src=np.zeros((5, 2)), dst=np.zeros((6, 2))), "same number"),
    (dict(src=np.zeros((5, 3)), dst=np.zeros((5, 3))), r"shape \(N, 2\)"),
    (dict(src=np.r_[np.zeros((4, 2)), [[np.nan, 1]]], dst=np.zeros((5, 2))), "rows 4"),
    (dict(threshold=0.0), "threshold"),
    (dict(threshold=-1.0), "threshold"),
    (dict(confidence=1.0), "confidence"),
    (dict(confidence=0.0), "confidence"),
    (dict(max_iters=0), "max_iters"),
    (dict(method="bogus"), "method"),
    (dict(rng=-3), "rng"),
    (dict(rng="x"), "rng"),
])
def test_bad_input_raises_invalid_input(rng, kwargs, msg):
    base = dict(src=rng.uniform(0, 100, (20, 2)), dst=rng.uniform(0, 100, (20, 2)))
    base.update(kwargs)
    with pytest.raises(InvalidInputError, match=msg):
        find_homography(**base)
    assert issubclass(InvalidInputError, ValueError)


def test_degenerate_data_raises_estimation_error(rng):
    # Too few correspondences is a failed estimate (DESIGN.md), not bad input: exit 1, not 2.
    with pytest.raises(EstimationError, match="too few correspondences: 3") as e:
        find_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    assert e.value.counts["n_points"] == 3 and not isinstance(e.value, InvalidInputError)
    same = np.ones((10, 2))
    with pytest.raises(EstimationError, match="coincide") as e:
        find_homography(same, same)
    line = np.stack([np.arange(10.0), 3 * np.arange(10.0)], 1)
    with pytest.raises(EstimationError, match="collinear") as e:
        find_homography(line, line + 5)
    assert e.value.counts["n_points"] == 10
    three = np.array([[0.0, 0], [10, 0], [0, 10]] * 4)
    with pytest.raises(EstimationError, match="distinct") as e:
        find_homography(three, three + 1)
    assert e.value.counts["n_distinct"] == 3
    # Pure noise: no model is supported beyond its own sample.
    src = rng.uniform(0, 640, (6, 2))
    dst = rng.uniform(0, 640, (6, 2))
    with pytest.raises(EstimationError, match="support") as e:
        find_homography(src, dst, threshold=0.5)
    assert "best_support" in e.value.counts


def test_result_to_dict_is_json_ready(rng):
    import json

    _, src, dst, _ = _problem(rng, n=100, outliers=0.2)
    d = find_homography(src, dst, rng=3, image_size=(640, 480)).to_dict()
    text = json.dumps(d)
    assert json.loads(text)["seed"] == 3 and len(d["inliers"]) == 100
    assert d["corner_uncertainty"] > 0 and d["uncertainty_region"] == [640.0, 480.0]
    assert {"version", "config", "timings", "iterations"} <= set(d)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), inlier_fraction=st.floats(0.5, 1.0), n=st.integers(30, 400))
def test_property_recovers_well_conditioned_h(seed, inlier_fraction, n):
    rng = np.random.default_rng(seed)
    H = random_homography(rng)
    src = rng.uniform(0, 640, (n, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.3, (n, 2))
    k = int(round((1 - inlier_fraction) * n))
    dst[:k] = rng.uniform(0, 640, (k, 2))
    r = find_homography(src, dst, rng=seed)
    assert np.isfinite(r.H).all()
    assert corner_error(r.H, H, 640, 480) < 1.5  # px, with 0.3 px noise and >= 15 inliers


def _two_structures(rng, n_each=14, n_out=23):
    """Two homographies each explaining ``n_each`` matches (a repeated structure, a second plane)
    among ``n_out`` random ones: the thin-support tie of the extreme-zoom real pair."""
    H1 = np.array([[1.0, 0.02, 5], [0.01, 1.0, -3], [1e-5, 0, 1]])
    H2 = np.array([[0.9, -0.05, 60], [0.03, 1.05, 40], [0, 2e-5, 1]])
    a1, a2 = rng.uniform(0, 640, (n_each, 2)), rng.uniform(0, 640, (n_each, 2))
    src = np.r_[a1, a2, rng.uniform(0, 640, (n_out, 2))]
    dst = np.r_[apply_homography(H1, a1), apply_homography(H2, a2), rng.uniform(0, 640, (n_out, 2))]
    dst[:2 * n_each] += rng.normal(0, 0.5, (2 * n_each, 2))
    return src, dst, H1, H2


def test_a_thin_support_tie_is_reported_for_every_seed(rng):
    src, dst, H1, H2 = _two_structures(rng)
    for seed in range(8):
        r = find_homography(src, dst, rng=seed, image_size=(640, 480))
        e1, e2 = corner_error(r.H, H1, 640, 480), corner_error(r.H, H2, 640, 480)
        assert min(e1, e2) < 2.0, seed  # one of the two structures, fitted
        assert r.rival is not None, seed
        other = H2 if e1 < e2 else H1
        assert corner_error(np.array(r.rival["H"]), other, 640, 480) < 2.0, seed  # the other one
        assert r.rival["n_inliers"] >= 0.8 * r.n_inliers
    # One structure with the same thin support: no rival, no false alarm.
    one_src, one_dst = src[np.r_[0:14, 28:51]], dst[np.r_[0:14, 28:51]]
    for seed in range(8):
        assert find_homography(one_src, one_dst, rng=seed).rival is None, seed


def test_fit_says_suspect_when_two_models_tie(rng, tmp_path):
    from click.testing import CliRunner

    from homog_cli.cli import main

    src, dst, _, _ = _two_structures(rng)
    path = tmp_path / "m.csv"
    path.write_text("x_a,y_a,x_b,y_b\n" + "".join(f"{a[0]},{a[1]},{b[0]},{b[1]}\n" for a, b in zip(src, dst)))
    res = CliRunner().invoke(main, ["fit", str(path), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["verdict"] == "suspect" and "ambiguous" in d["reasons"][0] and d["rival"]["n_inliers"] >= 11
    assert "suspect: ambiguous" in res.stderr
    res = CliRunner().invoke(main, ["fit", str(path)])
    assert res.exit_code == 0 and "verdict: suspect (ambiguous" in res.stdout


def _two_layers(rng, gap=2.4):
    """Two interleaved sets of correspondences ``gap`` px apart in b (two near-planes, as depth
    in a distant view gives), plus 150 gross outliers; and the homography halfway between."""
    from homog_cli.geometry import translation

    H = np.array([[1.02, 0.03, 12.0], [-0.02, 0.98, -7.0], [2e-5, -1e-5, 1.0]])
    src = rng.uniform(0, [1000, 800], (1200, 2))
    dst = apply_homography(H, src)
    dst[600:] += [gap, 0.0]
    dst += rng.normal(0, 0.25, dst.shape)
    junk = rng.uniform(0, [1000, 800], (300, 2))
    return np.vstack([src, junk[:150]]), np.vstack([dst, junk[150:]]), translation(gap / 2, 0) @ H


def test_reweight_fits_both_layers_whatever_the_seed():
    from homog_cli.refine import reweight

    src, dst, H_mid = _two_layers(np.random.default_rng(5))
    for seed in range(6):
        r = find_homography(src, dst, threshold=1.0, rng=seed, image_size=(1000, 800))
        # The tight consensus is one layer: 1.29-1.73 px from halfway at the corners.
        assert corner_error(r.H, H_mid, 1000, 800) > 1.0
        w = reweight(r, src, dst, cutoff=4.0)
        assert corner_error(w.H, H_mid, 1000, 800) < 0.75  # measured 0.17-0.25 px
        # The result's contract holds for the new H: inliers at the fit's threshold, residuals its own.
        assert np.array_equal(w.inliers, transfer_error(w.H, src, dst) <= 1.0)
        assert np.allclose(w.residuals, transfer_error(w.H, src, dst))
        assert w.method_detail == {"reweight_cutoff": 4.0, "reweight_points": 1200}
        assert w.corner_uncertainty is not None and w.seed == r.seed and w.config == r.config


def test_reweight_returns_the_fit_when_too_few_points_carry_weight(rng):
    from homog_cli.refine import reweight

    src, dst, _ = _two_layers(rng)
    r = find_homography(src, dst, threshold=1.0, rng=0)
    assert reweight(r, src, dst, cutoff=1e-6) is r
    for bad in (0.0, -1.0, float("nan"), "3"):
        with pytest.raises(InvalidInputError, match="cutoff"):
            reweight(r, src, dst, cutoff=bad)
    with pytest.raises(InvalidInputError, match="steps"):
        reweight(r, src, dst, cutoff=3.0, steps=0)


def _located_in_a(rng, n=800, sigma=0.3):
    """Corners of a tracked into b under a strong perspective (H magnifies 0.57-2.96x across a):
    each is located in a to ``sigma`` px, so that in b its error is ``sigma`` times H's local
    scale there."""
    H = np.array([[3.0, 0.05, 20.0], [0.6, 3.0, -40.0], [2.5e-3, 1e-5, 1.0]])
    src = rng.uniform(0, [800, 500], (n, 2))
    dst = apply_homography(H, src + rng.normal(0, sigma, src.shape))
    return src, dst, H


def test_reweight_weighs_each_point_in_the_frame_it_was_located_in():
    from homog_cli.geometry import local_scale
    from homog_cli.refine import reweight

    plain, weighted = [], []
    for seed in range(12):
        src, dst, H = _located_in_a(np.random.default_rng(seed))
        scale = local_scale(H, src)
        assert 0.5 < scale.min() < 0.6 and 2.9 < scale.max() < 3.0  # the perspective the test is about
        r = find_homography(src, dst, threshold=3.0, rng=0, image_size=(800, 500))
        plain.append(corner_error(reweight(r, src, dst, cutoff=5.0).H, H, 800, 500))
        weighted.append(corner_error(reweight(r, src, dst, cutoff=5.0, noise_scale=scale).H, H, 800, 500))
    # Measured: a mean corner error of 0.110 px weighted against 0.121 px plain (the maximum-
    # likelihood weighting), the better on 7 of the 12 seeds; the weights ignored, or squared
    # the wrong way, and the weighted fit is no better.
    assert np.mean(weighted) < np.mean(plain), (np.mean(weighted), np.mean(plain))
    assert np.mean(weighted) < 0.33


def test_reweight_noise_scale_of_ones_is_the_plain_fit_and_bad_ones_are_refused():
    from homog_cli.refine import reweight

    src, dst, _ = _located_in_a(np.random.default_rng(1), n=200)
    r = find_homography(src, dst, threshold=3.0, rng=0)
    assert np.array_equal(reweight(r, src, dst, cutoff=5.0).H,
                          reweight(r, src, dst, cutoff=5.0, noise_scale=np.ones(200)).H)
    for bad in (np.ones(199), np.zeros(200), np.full(200, np.inf), -np.ones(200)):
        with pytest.raises(InvalidInputError, match="noise_scale"):
            reweight(r, src, dst, cutoff=5.0, noise_scale=bad)
