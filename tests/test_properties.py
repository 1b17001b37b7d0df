"""Property tests (hypothesis): geometry round trips, normalisation invariance, and the estimator
never returning a non-finite H nor raising anything but HomogError/ValueError on finite input."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from homog_cli import find_homography
from homog_cli.errors import HomogError
from homog_cli.geometry import apply_homography, corner_error, hartley_normalization, normalize_homography
from homog_cli.solvers import dlt

from conftest import random_homography

seeds = st.integers(0, 2**32 - 1)


@settings(max_examples=60, deadline=None)
@given(seed=seeds)
def test_homography_round_trip(seed):
    rng = np.random.default_rng(seed)
    H = random_homography(rng, jitter=rng.uniform(0.01, 0.3))
    pts = rng.uniform(0, 640, (50, 2))
    back = apply_homography(np.linalg.inv(H), apply_homography(H, pts))
    assert np.abs(back - pts).max() < 1e-8
    # Composition is application in turn.
    G = random_homography(rng)
    assert np.allclose(apply_homography(G @ H, pts), apply_homography(G, apply_homography(H, pts)), atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(seed=seeds, scale=st.floats(1e-6, 1e6), sign=st.sampled_from([-1.0, 1.0]))
def test_normalisation_is_scale_invariant(seed, scale, sign):
    rng = np.random.default_rng(seed)
    H = random_homography(rng)
    assert np.allclose(normalize_homography(sign * scale * H), normalize_homography(H), rtol=1e-10, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, scale=st.floats(0.01, 100), shift=st.floats(-1e4, 1e4))
def test_dlt_is_invariant_to_a_similarity_of_the_coordinates(seed, scale, shift):
    # Hartley normalisation makes the DLT covariant: transforming both images' coordinates by a
    # similarity transforms the estimate accordingly.
    rng = np.random.default_rng(seed)
    H = random_homography(rng)
    src = rng.uniform(0, 640, (30, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.5, (30, 2))
    S = np.array([[scale, 0, shift], [0, scale, -shift], [0, 0, 1.0]])
    H1 = dlt(src, dst)
    H2 = dlt(apply_homography(S, src), apply_homography(S, dst))
    assert corner_error(np.linalg.inv(S) @ H2 @ S, H1, 640, 480) < 1e-5
    T, pn = hartley_normalization(src)
    assert np.isclose(np.linalg.norm(pn, axis=1).mean(), np.sqrt(2))


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(src=arrays(np.float64, st.tuples(st.integers(4, 40), st.just(2)), elements=finite),
       data=st.data())
def test_estimator_on_arbitrary_finite_input(src, data):
    dst = data.draw(arrays(np.float64, src.shape, elements=finite))
    threshold = data.draw(st.floats(1e-3, 1e3))
    try:
        r = find_homography(src, dst, threshold=threshold, max_iters=200)
    except HomogError:  # InvalidInputError or EstimationError; numpy's LinAlgError would be a bug
        return
    assert np.isfinite(r.H).all()
    assert r.inliers.shape == (src.shape[0],)
