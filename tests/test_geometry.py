import numpy as np
import pytest

from homog_cli.errors import EstimationError, InvalidInputError
from homog_cli.geometry import (
    apply_homography,
    check_points,
    corner_error,
    from_homogeneous,
    hartley_normalization,
    homography_from_plane,
    normalize_homography,
    rotation_matrix,
    symmetric_transfer_error,
    transfer_error,
)

from conftest import random_homography


def _random_cameras(rng):
    K_a = np.array([[800.0, 0, 319.5], [0, 820.0, 239.5], [0, 0, 1]])
    K_b = np.array([[650.0, 0.5, 300.0], [0, 660.0, 250.0], [0, 0, 1]])
    R_ba = rotation_matrix(rng.normal(0, 0.3, 3))
    t_ba = rng.normal(0, 0.5, 3)
    n_a = rng.normal(0, 1, 3)
    n_a[2] = -abs(n_a[2]) - 1.0  # facing camera a
    n_a /= np.linalg.norm(n_a)
    d_a = rng.uniform(2, 6)
    return K_a, K_b, R_ba, t_ba, n_a, d_a


def test_homography_from_plane_matches_projection_of_plane_points(rng):
    for _ in range(20):
        K_a, K_b, R_ba, t_ba, n_a, d_a = _random_cameras(rng)
        H = homography_from_plane(K_a, K_b, R_ba, t_ba, n_a, d_a)
        # Random 3-D points on the plane n^T p + d = 0 in front of camera a.
        e1 = np.cross(n_a, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n_a, e1)
        coeff = rng.uniform(-2, 2, (200, 2))
        P_a = -d_a * n_a + coeff[:, :1] * e1 + coeff[:, 1:] * e2
        assert np.allclose(P_a @ n_a + d_a, 0)
        P_b = P_a @ R_ba.T + t_ba
        keep = (P_a[:, 2] > 0.1) & (P_b[:, 2] > 0.1)
        x_a = from_homogeneous(P_a[keep] @ K_a.T)
        x_b = from_homogeneous(P_b[keep] @ K_b.T)
        assert keep.sum() > 20
        assert transfer_error(H, x_a, x_b).max() < 1e-6  # px


def test_homography_from_plane_rejects_bad_input(rng):
    K_a, K_b, R_ba, t_ba, n_a, d_a = _random_cameras(rng)
    with pytest.raises(InvalidInputError, match="d_a"):
        homography_from_plane(K_a, K_b, R_ba, t_ba, n_a, 0.0)
    with pytest.raises(InvalidInputError, match="unit normal"):
        homography_from_plane(K_a, K_b, R_ba, t_ba, 2 * n_a, d_a)
    with pytest.raises(InvalidInputError, match="rotation"):
        homography_from_plane(K_a, K_b, 2 * R_ba, t_ba, n_a, d_a)
    with pytest.raises(InvalidInputError, match="K_a"):
        homography_from_plane(np.eye(2), K_b, R_ba, t_ba, n_a, d_a)
    with pytest.raises(InvalidInputError, match="NaN"):
        homography_from_plane(K_a, K_b, R_ba, [np.nan, 0, 0], n_a, d_a)


def test_normalize_homography_scale_rules():
    H = np.array([[2.0, 0, 4], [0, 2, 6], [0, 0, 2]])
    assert np.allclose(normalize_homography(H), H / 2)
    assert normalize_homography(-H)[2, 2] == 1.0
    H0 = np.array([[0.0, 0, -3], [0, 4, 0], [1e-3, 0, 0]])  # h33 = 0: unit norm, sign fixed
    N = normalize_homography(H0)
    assert np.isclose(np.linalg.norm(N), 1) and N[1, 1] > 0
    assert np.allclose(normalize_homography(-H0), N)
    stack = normalize_homography(np.stack([H, H0]))
    assert np.allclose(stack[0], H / 2) and np.allclose(stack[1], N)


def test_apply_homography_and_errors(rng):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (50, 2))
    dst = apply_homography(H, src)
    assert np.allclose(apply_homography(np.linalg.inv(H), dst), src, atol=1e-9)
    assert transfer_error(H, src, dst).max() < 1e-9
    assert symmetric_transfer_error(H, src, dst).max() < 1e-9
    shifted = dst + [3.0, 4.0]
    assert np.allclose(transfer_error(H, src, shifted), 5.0)
    # A point on the horizon maps to infinity and gets an infinite error, not a warning.
    Hh = np.array([[1.0, 0, 0], [0, 1, 0], [1.0, 0, 0]])
    assert np.isinf(transfer_error(Hh, np.array([[0.0, 5.0]]), np.array([[0.0, 0.0]]))[0])


def test_hartley_normalization(rng):
    pts = rng.uniform(100, 600, (30, 2))
    T, pn = hartley_normalization(pts)
    assert np.allclose(pn.mean(0), 0, atol=1e-12)
    assert np.isclose(np.linalg.norm(pn, axis=1).mean(), np.sqrt(2))
    assert np.allclose(apply_homography(T, pts), pn)
    with pytest.raises(EstimationError, match="coincide"):
        hartley_normalization(np.ones((5, 2)))


def test_corner_error():
    H = np.eye(3)
    assert corner_error(H, H, 640, 480) == 0.0
    T = np.array([[1.0, 0, 2], [0, 1, 0], [0, 0, 1]])
    assert np.isclose(corner_error(T, H, 640, 480), 2.0)
    singular = np.zeros((3, 3))
    assert not np.isfinite(corner_error(singular, H, 640, 480))  # a failure, not an exception
    with pytest.raises(InvalidInputError):
        corner_error(H, H, 0, 480)


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((5, 3)), "shape"),
    (np.array([[0.0, np.nan], [1, 2], [np.inf, 0]]), r"rows 0, 2"),
    ([["a", "b"]], "numeric"),
    (np.zeros(4), "shape"),
])
def test_check_points_rejects(bad, msg):
    with pytest.raises(InvalidInputError, match=msg):
        check_points(bad)


def test_large_translations_are_homographies_and_rank_deficient_matrices_are_not():
    # A photo placed on a 20 000 px orthophoto: translations of 10^4 px dominate ||H||; the old
    # |det| <= 1e-12 ||H||^3 test refused them (issue 27). Rank 2 stays refused.
    from homog_cli.errors import InvalidInputError
    from homog_cli.geometry import check_homography

    check_homography([[0.93, 0.02, 14000.0], [-0.01, 0.95, 11000.0], [1e-6, 2e-6, 1.0]])
    with pytest.raises(InvalidInputError, match="singular"):
        check_homography([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]])


def test_local_scale_is_the_root_of_the_jacobian_determinant(rng):
    from homog_cli.geometry import local_scale

    # A similarity magnifies by its scale everywhere, whatever the matrix's own scale.
    S = 7.0 * np.array([[2.0 * np.cos(0.3), -2.0 * np.sin(0.3), 5.0], [2.0 * np.sin(0.3), 2.0 * np.cos(0.3), -3.0], [0, 0, 1]])
    assert np.allclose(local_scale(S, rng.uniform(0, 500, (10, 2))), 2.0)
    # A homography: against the numerical Jacobian.
    H = np.array([[1.6, 0.05, 20.0], [0.3, 1.5, -40.0], [1.1e-3, 1e-5, 1.0]])
    p = rng.uniform(0, [800, 500], (20, 2))
    eps = 1e-4
    jx = (apply_homography(H, p + [eps, 0]) - apply_homography(H, p - [eps, 0])) / (2 * eps)
    jy = (apply_homography(H, p + [0, eps]) - apply_homography(H, p - [0, eps])) / (2 * eps)
    det = jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0]
    assert np.allclose(local_scale(H, p), np.sqrt(np.abs(det)), rtol=1e-6)
    assert local_scale(H, [[-1.0 / 1.1e-3, 0.0]])[0] == np.inf  # on the horizon
