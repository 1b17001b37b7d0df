import json

import cv2
import numpy as np
import pytest

from homog_cli.errors import InvalidInputError
from homog_cli.geometry import apply_homography, corner_error
from homog_cli.io import read_manifest
from homog_cli.synthetic import iter_suite, render_scene, render_view, scene_seed
from homog_cli.synthetic.scenes import CLASSIC

from conftest import SUITE, plain_opencv_pipeline


@pytest.mark.slow
def test_independent_estimate_agrees_with_truth_on_easy_scenes():
    errs = []
    for i in range(6):
        scene = render_scene("easy", rng=scene_seed(7, i))
        H = plain_opencv_pipeline(scene.image_a, scene.image_b, threshold=1.0, confidence=0.9999)
        errs.append(corner_error(H, scene.H, *scene.size))
    # A half-pixel slip in the renderer shows up as >= 0.5 px here.
    assert np.median(errs) < 0.27, errs  # measured median 0.089 (0.03-0.20)


def test_render_view_is_exact_on_a_linear_ramp():
    # Bilinear sampling, box filtering and Gaussian prefiltering all keep a linear function, so
    # under an affine map the rendered value is the ramp at the mapped pixel centre exactly.
    ys, xs = np.mgrid[0:2048, 0:2048].astype(np.float32)
    ramp = 0.1 * xs + 0.05 * ys
    c, s = np.cos(0.3), np.sin(0.3)
    for scale in (1.7, 0.9, 0.37, 0.2):  # magnified, ~1:1, minified (supersampled), strongly minified
        H_tv = np.array([[scale * c, -scale * s, 0.0], [scale * s, scale * c, 0.0], [0, 0, 1]])
        H_tv[:2, 2] = [159.5, 119.5] - H_tv[:2, :2] @ [1023.5, 1023.5]  # texture centre -> view centre
        view = render_view(ramp, H_tv, 320, 240, border="reflect")
        gy, gx = np.mgrid[0:240, 0:320]
        pts = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
        tex = apply_homography(np.linalg.inv(H_tv), pts)
        expected = (0.1 * tex[:, 0] + 0.05 * tex[:, 1]).reshape(240, 320)
        err_px = np.abs(view - expected).max() / 0.1  # value error expressed in texture px along x
        assert err_px < 0.05, (scale, err_px)


def test_integer_translation_shifts_pixels_exactly():
    tex = np.random.default_rng(0).uniform(0, 255, (600, 600)).astype(np.float32)
    H = np.array([[1.0, 0, -100], [0, 1, -80], [0, 0, 1]])
    T = np.array([[1.0, 0, 3], [0, 1, 2], [0, 0, 1]])
    a = render_view(tex, H, 200, 150)
    b = render_view(tex, T @ H, 200, 150)
    assert np.allclose(b[2:, 3:], a[:-2, :-3], atol=1e-3)


def test_same_seed_same_pixels_different_seed_different():
    s1 = render_scene("hard", rng=scene_seed(3, 1))
    s2 = render_scene("hard", rng=scene_seed(3, 1))
    s3 = render_scene("hard", rng=scene_seed(4, 1))
    assert np.array_equal(s1.image_a, s2.image_a) and np.array_equal(s1.image_b, s2.image_b)
    assert np.array_equal(s1.H, s2.H)
    assert not np.array_equal(s1.image_b, s3.image_b)


def test_truth_is_consistent_and_serialisable():
    scene = render_scene("extreme", rng=scene_seed(0, 3))
    d = json.loads(scene.to_json())
    assert np.allclose(d["H"], scene.H)
    assert set(d) >= {"H", "K_a", "K_b", "R_ba", "t_ba", "n_a", "d_a", "nuisances", "seed", "version", "preset"}
    from homog_cli.geometry import homography_from_plane

    H = homography_from_plane(d["K_a"], d["K_b"], d["R_ba"], d["t_ba"], d["n_a"], d["d_a"])
    assert corner_error(H, scene.H, 640, 480) < 1e-9


def test_nuisances_are_applied():
    clean = render_scene("easy", rng=scene_seed(1, 0))
    assert clean.nuisances.noise_sigma == 0 and clean.second_plane is None
    hard = [render_scene("extreme", rng=scene_seed(1, i)) for i in range(4)]
    assert all(s.nuisances.occluders >= 2 and s.nuisances.jpeg_quality > 0 for s in hard)
    assert any(s.second_plane is not None for s in hard)


def test_bad_preset_and_size_raise():
    with pytest.raises(InvalidInputError, match="unknown preset"):
        render_scene("impossible")
    with pytest.raises(InvalidInputError, match="width"):
        render_scene("easy", width=5)
    with pytest.raises(InvalidInputError, match="count"):
        list(iter_suite(0, ["easy"]))


@pytest.mark.slow
def test_committed_suite_regenerates():
    """data/synthetic is reproduced by `homog synth -o data/synthetic --count 24 --preset all --seed 0 --grey`
    and its four photo pairs (model violations) by `homog synth -o data/synthetic --count 4 --first 24
    --preset photo --seed 0 --grey --append`.

    Images may differ by at most 2 grey levels (and on < 0.5% of pixels) to allow for resampling
    changes across OpenCV builds; the truth must agree to 1e-9.
    """
    rows = read_manifest(SUITE / "manifest.csv")
    classic = [r for r in rows if not r["id"].startswith("photo-")]
    photo = [r for r in rows if r["id"].startswith("photo-")]
    assert len(classic) == 24 and len(photo) == 4
    regenerated = dict(iter_suite(24, list(CLASSIC), 0, grey=True))
    regenerated.update(iter_suite(4, ["photo"], 0, grey=True, first=24))
    for row in rows:
        scene = regenerated[row["id"]]
        truth = json.loads(row["truth"].read_text())
        assert np.allclose(truth["H"], scene.H, rtol=0, atol=1e-9)
        assert ("violations" in truth) == row["id"].startswith("photo-")
        if "violations" in truth:
            assert truth["violations"] == json.loads(json.dumps(scene.violations.to_dict()))
        for key, img in (("a", scene.image_a), ("b", scene.image_b)):
            stored = cv2.imread(str(row[key]), cv2.IMREAD_UNCHANGED)
            diff = np.abs(stored.astype(int) - img.astype(int))
            assert diff.max() <= 2 and (diff > 0).mean() < 0.005, (row["id"], key, diff.max())
