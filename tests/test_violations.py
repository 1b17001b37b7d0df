"""Ground truth that breaks the plane model (homog_cli.synthetic.violations): the lens and relief
models, the limits they refuse, and renders that agree with the true mapping they record.

The renders are checked against the true mapping by an estimate that shares nothing with the
renderer: around points of view a, a patch of a is warped into b by the mapping's local affine
(its numerical Jacobian) and phase correlation measures what shift is left against b's own
pixels. A render that put the texture elsewhere than the mapping says (a sign slip in the lens, a
relief applied to one view only) leaves shifts of pixels.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.errors import InvalidInputError
from homog_cli.evaluation import true_errors
from homog_cli.geometry import apply_homography
from homog_cli.synthetic import render_scene, render_strip
from homog_cli.synthetic.scenes import PRESETS, Nuisances, ViolationRanges, scene_seed
from homog_cli.synthetic.violations import Lens, Relief, TrueMapping, check_relief


def _residual_shifts(scene, mapping, n=40, half=24, seed=0):
    """Shifts (px) left between b and a's patches carried into b by ``mapping``'s local affine."""
    import cv2

    a = scene.image_a.astype(np.float32)
    b = scene.image_b.astype(np.float32)
    if a.ndim == 3:
        a, b = a.mean(axis=2), b.mean(axis=2)
    h, w = a.shape
    rng = np.random.default_rng(seed)
    win = np.hanning(2 * half) [:, None] * np.hanning(2 * half)[None, :]
    shifts = []
    for _ in range(n * 4):
        p = rng.uniform([60, 60], [w - 60, h - 60])
        q = mapping(p[None])[0]
        if not (np.all(np.isfinite(q)) and 60 <= q[0] <= w - 60 and 60 <= q[1] <= h - 60):
            continue
        e = 0.5
        J = np.stack([(mapping((p + [e, 0])[None])[0] - mapping((p - [e, 0])[None])[0]) / (2 * e),
                      (mapping((p + [0, e])[None])[0] - mapping((p - [0, e])[None])[0]) / (2 * e)], axis=1)
        # Window of b: its top-left pixel centre at c0; a's patch mapped there by x_b = q + J (x_a - p).
        c0 = np.round(q) - half
        A = np.linalg.inv(J)  # b -> a, about q
        M = np.hstack([A, (p - A @ (q - c0))[:, None]])  # window pixel (u, v) -> a
        pa = cv2.warpAffine(a, M, (2 * half, 2 * half), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        pb = b[int(c0[1]):int(c0[1]) + 2 * half, int(c0[0]):int(c0[0]) + 2 * half]
        if pa.std() < 8 or pb.std() < 8:
            continue  # a flat patch says nothing
        (dx, dy), resp = cv2.phaseCorrelate(pa.astype(np.float64), pb.astype(np.float64), win)
        if resp > 0.2:
            shifts.append(math.hypot(dx, dy))
        if len(shifts) == n:
            break
    return np.array(shifts)


PHOTO = ViolationRanges(k1=(-0.12, -0.12), k2=(0.02, 0.02), same_lens=0.0, relief=(4.0, 4.0),
                        wavelength=(300.0, 300.0))


@pytest.fixture(scope="module")
def violated():
    return render_scene("medium", rng=3, violations=PHOTO, nuisances=Nuisances())


@pytest.mark.slow
def test_renders_agree_with_the_true_mapping(violated):
    """The texture lies where the true mapping says, as closely as in a render of the same cameras
    without violations (where the mapping is H exactly): the measurement's own floor, about 0.1 px
    (a local affine over 48 px and phase correlation's bias)."""
    true = _residual_shifts(violated, violated.mapping)
    assert true.size >= 30
    exact = render_scene("medium", rng=3, nuisances=Nuisances())  # the same cameras and texture
    floor = _residual_shifts(exact, exact.mapping)
    # Measured: median 0.128 px against the exact render's 0.121 px; 90th percentile 0.23 px.
    assert np.median(true) < np.median(floor) + 0.05
    assert np.percentile(true, 90) < 0.7
    base = _residual_shifts(violated, TrueMapping(violated.H))
    assert np.median(base) > 0.3  # measured 0.45 px: H alone is not the truth here


def test_a_render_through_the_wrong_lens_is_caught(violated):
    """The check has teeth: the same scene with b's lens sign flipped is pixels off its mapping."""
    from dataclasses import replace

    lens = violated.violations.lens_b
    wrong = TrueMapping(violated.H, violated.views[0], replace(violated.views[1], lens=Lens(-lens.k1, -lens.k2)),
                        violated.violations.relief)
    assert np.median(_residual_shifts(violated, wrong)) > 0.5  # measured 1.4 px


def test_without_violations_the_true_mapping_is_H():
    scene = render_scene("hard", rng=5)
    assert scene.violations.none and scene.mapping.exact_homography
    pts = np.random.default_rng(0).uniform(0, 600, (100, 2))
    view_map = TrueMapping(scene.H, scene.views[0], scene.views[1], Relief())(pts)
    seen = np.isfinite(view_map).all(axis=1)  # b sees the rest beyond its lens's field
    assert seen.mean() > 0.5
    np.testing.assert_allclose(view_map[seen], apply_homography(scene.H, pts[seen]), atol=1e-8)


def test_classic_presets_do_not_draw_violations():
    """The classic presets' pixels do not change with the violations' existence: the committed
    suite still reproduces (tests/test_synthetic_suite.py checks the files); here, no draws."""
    for name in ("easy", "medium", "hard", "extreme"):
        assert PRESETS[name].violations is None
    scene = render_scene("photo", rng=scene_seed(0, 1))
    assert not scene.violations.none


def test_lens_round_trip_and_folds():
    lens = Lens(-0.12, 0.03)
    xy = np.random.default_rng(1).uniform(-0.6, 0.6, (500, 2))
    np.testing.assert_allclose(lens.undistort(lens.distort(xy)), xy, atol=1e-12)
    with pytest.raises(InvalidInputError, match="fold"):
        Lens(-0.9, 0.0).check(0.65)
    with pytest.raises(InvalidInputError, match="at most 25%"):
        Lens(0.9, 0.0).check(0.65)
    with pytest.raises(InvalidInputError, match="from -1 to 1"):
        Lens(float("nan"), 0.0).check(0.65)
    assert Lens(-0.5, 0.0).valid_radius == pytest.approx(math.sqrt(0.8 / 1.5), abs=2e-3)


def test_relief_limits():
    scene = render_scene("easy", rng=0)
    with pytest.raises(InvalidInputError, match=">= 0"):
        check_relief(Relief(-1.0, 300.0, ((1.0, 0.0, 0.0),)), list(scene.views), 640, 480)
    with pytest.raises(InvalidInputError, match="must stay below"):
        check_relief(Relief(60.0, 100.0, ((1.0, 0.0, 0.0),)), list(scene.views), 640, 480)
    with pytest.raises(InvalidInputError, match="too steep"):
        ViolationRanges(relief=(40.0, 40.0), wavelength=(100.0, 100.0)).check(60.0)
    with pytest.raises(InvalidInputError, match="height >= 0"):
        ViolationRanges(relief=(-1.0, 2.0)).check()


def test_true_errors_of_the_truth_are_zero_and_of_H_are_not(violated):
    corner, overlap = true_errors(violated.H, violated.mapping, violated.size, violated.size)
    assert corner > 0.5 and 0.1 < overlap < corner  # measured 3.1 and 1.2 px
    exact = render_scene("easy", rng=1)
    assert true_errors(exact.H, exact.mapping, exact.size, exact.size) == (pytest.approx(0, abs=1e-9),
                                                                          pytest.approx(0, abs=1e-9))


def test_truth_file_round_trip(violated):
    d = json.loads(violated.to_json())
    m = TrueMapping.from_truth(d, np.asarray(d["H"]))
    pts = np.random.default_rng(2).uniform(0, 600, (50, 2))
    np.testing.assert_allclose(m(pts), violated.mapping(pts), atol=1e-9)
    del d["cameras"]
    with pytest.raises(InvalidInputError, match="without the cameras"):
        TrueMapping.from_truth(d, np.asarray(d["H"]))


@pytest.mark.slow
def test_strips_share_one_lens_and_write_pair_truths():
    views = render_strip(3, "photo", rng=4, grey=True)
    assert not views.violations.none and views.violations.lens_a == views.violations.lens_b
    truth = views.pair_truth(0, 1)
    m = TrueMapping.from_truth(truth, np.asarray(truth["H"]))
    assert not m.exact_homography


def test_synth_refuses_violations_before_writing(tmp_path):
    r = CliRunner().invoke(main, ["synth", "-o", str(tmp_path / "x"), "--distortion", "-0.9"])
    assert r.exit_code == 2 and "fold" in r.output and not (tmp_path / "x").exists()
    r = CliRunner().invoke(main, ["synth", "-o", str(tmp_path / "x"), "--relief", "-2"])
    assert r.exit_code == 2 and ">= 0" in r.output and not (tmp_path / "x").exists()
    r = CliRunner().invoke(main, ["synth", "-o", str(tmp_path / "x"), "--distortion", "a,b"])
    assert r.exit_code == 2 and "--distortion" in r.output


@pytest.mark.slow
def test_synth_appends_and_eval_scores_the_true_mapping(tmp_path):
    out = tmp_path / "s"
    assert CliRunner().invoke(main, ["synth", "-o", str(out), "--count", "1", "--grey"]).exit_code == 0
    r = CliRunner().invoke(main, ["synth", "-o", str(out), "--count", "1", "--first", "1", "--append", "--grey",
                                  "--distortion", "-0.1", "--relief", "3"])
    assert r.exit_code == 0, r.output
    assert (out / "manifest.csv").read_text().count("\n") == 3
    truth = json.loads((out / "easy-0001" / "truth.json").read_text())
    assert truth["violations"]["lens_a"]["k1"] == -0.1 and truth["violations"]["relief"]["amplitude"] == 3.0
    r = CliRunner().invoke(main, ["synth", "-o", str(out), "--count", "1", "--append"])
    assert r.exit_code == 2 and "already holds" in r.output
    r = CliRunner().invoke(main, ["eval", str(out / "manifest.csv"), "--json"])
    assert r.exit_code == 0, r.output
    pairs = {p["id"]: p for p in json.loads(r.stdout)["pairs"]["homog"]}
    assert pairs["easy-0000"]["overlap_error"] < 0.1  # the model holds: measured 0.02 px
    # The violated pair: the fitted H cannot follow the lens and relief everywhere.
    assert pairs["easy-0001"]["error"] > pairs["easy-0000"]["error"]
