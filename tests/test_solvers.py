import numpy as np
import pytest

from homog_cli.errors import EstimationError, InvalidInputError
from homog_cli.geometry import apply_homography, corner_error, image_corners, normalize_homography, transfer_error
from homog_cli.solvers import corner_covariance, corner_uncertainty, dlt, refine_homography, sample_is_valid, solve_4pt

from conftest import random_homography


def test_4pt_recovers_random_homographies_exactly(rng):
    B = 500
    Hs = np.stack([random_homography(rng) for _ in range(B)])
    src = rng.uniform(0, 640, (B, 4, 2))
    dst = np.stack([apply_homography(H, s) for H, s in zip(Hs, src)])
    H_est, valid = solve_4pt(src, dst)
    # Random quadruples sometimes have a nearly collinear triple and are screened out.
    assert valid.mean() > 0.9
    for H, s, d in zip(H_est[valid], src[valid], dst[valid]):
        assert transfer_error(H, s, d).max() < 1e-8  # px, float64


def test_4pt_flags_degenerate_samples_without_raising(rng):
    good = rng.uniform(0, 100, (4, 2))
    H = random_homography(rng)
    collinear = np.array([[0.0, 0], [1, 1], [2, 2], [5, 0]])
    repeated = np.array([[0.0, 0], [0, 0], [2, 7], [5, 0]])
    mirrored_dst = good * [-1, 1]  # x flipped: orientation reversed
    src = np.stack([collinear, repeated, good, good])
    dst = np.stack([apply_homography(H, collinear), apply_homography(H, repeated), mirrored_dst,
                    apply_homography(H, good)])
    H_est, valid = solve_4pt(src, dst)
    assert valid.tolist() == [False, False, False, True]
    assert np.isnan(H_est[:3]).all() and np.isfinite(H_est[3]).all()
    assert sample_is_valid(src, dst).tolist() == [False, False, False, True]


def test_4pt_true_h33_zero(opencv_fixtures):
    p1, p2, ref = opencv_fixtures["notnorm_p1"], opencv_fixtures["notnorm_p2"], opencv_fixtures["notnorm_ref"]
    H, valid = solve_4pt(p1[:4], p2[:4])
    assert valid
    assert np.allclose(H, normalize_homography(ref), atol=1e-9)


@pytest.mark.parametrize("n", [4, 5, 10, 100, 1000])
def test_dlt_exact_on_noise_free_data(rng, n):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (n, 2))
    dst = apply_homography(H, src)
    H_est = dlt(src, dst)
    assert transfer_error(H_est, src, dst).max() < 1e-7  # px
    assert corner_error(H_est, H, 640, 480) < 1e-7


def test_dlt_true_h33_zero(opencv_fixtures):
    p1, p2, ref = opencv_fixtures["notnorm_p1"], opencv_fixtures["notnorm_p2"], opencv_fixtures["notnorm_ref"]
    H = dlt(p1, p2)
    assert H[2, 2] == pytest.approx(0, abs=1e-12)
    assert np.allclose(H, normalize_homography(ref), atol=1e-9)


def test_dlt_noisy_data_within_expected_error(rng):
    H = random_homography(rng)
    sigma, n = 1.0, 300
    errs = []
    for _ in range(20):
        src = rng.uniform(0, 640, (n, 2))
        dst = apply_homography(H, src) + rng.normal(0, sigma, (n, 2))
        errs.append(corner_error(dlt(src, dst), H, 640, 480))
    # First-order theory: the corner error scales like sigma * sqrt(8 / n) ~ 0.16 px here.
    assert np.median(errs) < 0.5 * sigma


def test_dlt_weights_drop_points(rng):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (40, 2))
    dst = apply_homography(H, src)
    dst[:10] += 50  # gross outliers, weighted out
    w = np.ones(40)
    w[:10] = 0
    assert corner_error(dlt(src, dst, w), H, 640, 480) < 1e-7
    with pytest.raises(EstimationError, match="carry weight"):
        dlt(src, dst, np.r_[np.ones(3), np.zeros(37)])
    with pytest.raises(InvalidInputError, match="weights"):
        dlt(src, dst, -w)


def test_dlt_degenerate_data_raises():
    line = np.stack([np.arange(10.0), 2 * np.arange(10.0)], 1)
    with pytest.raises(EstimationError, match="degenerate"):
        dlt(line, line + 1)
    with pytest.raises(EstimationError, match="coincide"):
        dlt(np.ones((6, 2)), np.ones((6, 2)))
    with pytest.raises(InvalidInputError, match="at least 4"):
        dlt(np.zeros((3, 2)), np.zeros((3, 2)))


@pytest.mark.parametrize("loss", ["transfer", "symmetric"])
def test_refinement_lowers_the_error_of_a_perturbed_h(rng, loss):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (200, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.5, (200, 2))
    H_bad = H.copy()
    H_bad[0, 2] += 4.0
    H_bad[2, 0] += 2e-5
    H_ref = refine_homography(H_bad, src, dst, loss=loss)
    before = corner_error(H_bad, H, 640, 480)
    after = corner_error(H_ref, H, 640, 480)
    assert before > 3 and after < 0.3, (before, after)
    def cost(M):
        c = (transfer_error(M, src, dst) ** 2).sum()
        if loss == "symmetric":
            c += (transfer_error(np.linalg.inv(M), dst, src) ** 2).sum()
        return c

    assert cost(H_ref) <= cost(dlt(src, dst)) + 1e-9  # LM beats the algebraic fit on its own cost


def test_refinement_matches_opencv_refine_case(opencv_fixtures):
    p1, p2 = opencv_fixtures["refine_p1"], opencv_fixtures["refine_p2"]
    H = refine_homography(dlt(p1, p2), p1, p2)
    assert transfer_error(H, p1, p2).max() < 2e-4  # the case is nearly exact


def test_refinement_with_true_h33_zero(opencv_fixtures):
    p1, p2, ref = opencv_fixtures["notnorm_p1"], opencv_fixtures["notnorm_p2"], opencv_fixtures["notnorm_ref"]
    H = refine_homography(normalize_homography(ref) + 1e-3, p1, p2)
    assert transfer_error(H, p1, p2).max() < 1e-6


def test_covariance_matches_monte_carlo_spread(rng):
    H = random_homography(rng)
    n, sigma, trials = 60, 1.0, 400
    src = rng.uniform(0, 640, (n, 2))
    clean = apply_homography(H, src)
    corners = []
    for _ in range(trials):
        dst = clean + rng.normal(0, sigma, (n, 2))
        Hf = refine_homography(dlt(src, dst), src, dst)
        corners.append(apply_homography(Hf, image_corners(640, 480)))
    corners = np.array(corners)  # (trials, 4, 2)
    emp = np.array([np.cov(corners[:, c, :].T) for c in range(4)])
    pred = corner_covariance(H, src, clean, 640, 480, sigma=sigma)
    ratio = np.trace(emp, axis1=1, axis2=2) / np.trace(pred, axis1=1, axis2=2)
    assert np.all(np.abs(ratio - 1) < 0.2), ratio
    # Estimated sigma from residuals on one noisy draw is close to the true one.
    dst = clean + rng.normal(0, sigma, (n, 2))
    Hf = refine_homography(dlt(src, dst), src, dst)
    est = corner_covariance(Hf, src, dst, 640, 480)
    assert 0.6 < corner_uncertainty(est) / corner_uncertainty(pred) < 1.4


def test_covariance_needs_redundancy(rng):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (4, 2))
    with pytest.raises(EstimationError, match="at least 5"):
        corner_covariance(H, src, apply_homography(H, src), 640, 480)


def test_the_public_solvers_agree_with_independent_numpy_references(rng):
    # homog_cli.solvers runs the estimator's compiled code; tests/reference_solvers.py is a numpy
    # implementation written separately (SVD for the DLT, an explicit tangent-space LM).
    import reference_solvers as ref

    H = random_homography(rng)
    src = rng.uniform(0, 640, (80, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.7, (80, 2))
    assert corner_error(dlt(src, dst), ref.dlt(src, dst), 640, 480) < 1e-6
    w = rng.uniform(0, 1, 80)
    assert corner_error(dlt(src, dst, w), ref.dlt(src, dst, w), 640, 480) < 1e-6
    H0 = H.copy()
    H0[0, 2] += 3.0
    H_c = refine_homography(H0, src, dst, max_iters=50)
    H_r = ref.refine_homography(H0, src, dst, max_iters=50)
    assert corner_error(H_c, H_r, 640, 480) < 1e-6
    assert np.allclose(corner_covariance(H_c, src, dst, 640, 480), ref.corner_covariance(H_r, src, dst, 640, 480),
                       rtol=1e-4)
    assert np.allclose(corner_covariance(H_c, src, dst, 640, 480, sigma=0.5),
                       ref.corner_covariance(H_r, src, dst, 640, 480, sigma=0.5), rtol=1e-4)
    s = rng.uniform(0, 640, (50, 4, 2))
    d = apply_homography(H, s.reshape(-1, 2)).reshape(50, 4, 2)
    d[::7] = rng.uniform(0, 640, d[::7].shape)  # some samples that flip or fail
    Hc, okc = solve_4pt(s, d)
    Hr, okr = ref.solve_4pt(s, d)
    assert np.array_equal(okc, okr) and okc.sum() >= 40
    assert np.array_equal(sample_is_valid(s, d), ref.sample_is_valid(s, d))
    for k in np.flatnonzero(okc):
        assert corner_error(Hc[k], Hr[k], 640, 480) < 1e-6
