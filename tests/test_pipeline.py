import dataclasses

import cv2
import numpy as np
import pytest

from homog_cli.config import Config, FeatureConfig, MatchConfig, PipelineConfig
from homog_cli.errors import EstimationError, InvalidInputError
from homog_cli.features import detect, match, to_grey
from homog_cli.geometry import corner_error
from homog_cli.pipeline import align_pair
from homog_cli.quality import assess, triage
from homog_cli.robust import find_homography
from homog_cli.synthetic import render_scene, scene_seed


@pytest.fixture(scope="module")
def medium_scene():
    return render_scene("medium", rng=scene_seed(11, 0))


def test_align_pair_recovers_synthetic_truth(medium_scene):
    pair = align_pair(medium_scene.image_a, medium_scene.image_b, rng=0)
    assert pair.verdict == "ok", pair.quality.reasons
    assert corner_error(pair.H, medium_scene.H, *medium_scene.size) < 0.16  # px; measured 0.053
    d = pair.to_dict()
    assert {"H", "verdict", "reasons", "timings", "config", "seed", "version", "n_inliers"} <= set(d)


def test_align_pair_is_deterministic(medium_scene):
    a = align_pair(medium_scene.image_a, medium_scene.image_b, rng=3)
    b = align_pair(medium_scene.image_a, medium_scene.image_b, rng=3)
    assert np.array_equal(a.H, b.H) and np.array_equal(a.robust.inliers, b.robust.inliers)


def test_flann_matching_is_deterministic(medium_scene):
    cfg = Config(matching=MatchConfig(matcher="flann"), pipeline=PipelineConfig(escalate=False))
    a = align_pair(medium_scene.image_a, medium_scene.image_b, cfg)
    b = align_pair(medium_scene.image_a, medium_scene.image_b, cfg)
    assert np.array_equal(a.H, b.H) and a.n_matches == b.n_matches


def test_guided_matching_adds_inliers():
    scene = render_scene("hard", rng=scene_seed(2, 0))
    # Tracking off: it would replace the matches that this test counts.
    on = align_pair(scene.image_a, scene.image_b, Config(pipeline=PipelineConfig(escalate=False, track=False)))
    off = align_pair(scene.image_a, scene.image_b,
                     Config(matching=MatchConfig(guided=False), pipeline=PipelineConfig(escalate=False, track=False)))
    assert on.robust.n_inliers > off.robust.n_inliers
    assert corner_error(on.H, scene.H, *scene.size) <= corner_error(off.H, scene.H, *scene.size) + 0.2


def _guided_only(n_seed: int, rng):
    """Keypoints whose matches support H0 by ``n_seed`` globally matched pairs, while 190 more
    agree with H0 but are findable only by a search under it (each has a twin far away with the
    same descriptor, which the global ratio test rejects), among 100 confident random matches."""
    from homog_cli.features import Keypoints
    from homog_cli.geometry import apply_homography

    H0 = np.array([[0.9, 0.05, 30.0], [-0.04, 1.1, -20.0], [1e-4, 5e-5, 1.0]])
    n_on = n_seed + 190
    pa = rng.uniform(40, [600, 440], (n_on + 100, 2))
    da = rng.normal(0, 1, (len(pa), 32)).astype(np.float32)
    on = da[:n_on] + rng.normal(0, 0.01, (n_on, 32)).astype(np.float32)
    pb = np.vstack([apply_homography(H0, pa[:n_on]) + rng.normal(0, 0.3, (n_on, 2)),
                    rng.uniform(0, [640, 480], (190, 2)), rng.uniform(0, [640, 480], (100, 2))])
    db = np.vstack([on, on[n_seed:], da[n_on:] + rng.normal(0, 0.4, (100, 32)).astype(np.float32)])
    return (Keypoints(pa, np.full(len(pa), 4.0), da, False), Keypoints(pb, np.full(len(pb), 4.0), db, False))


def test_guided_matches_refine_a_fit_but_cannot_verify_it():
    # Guided matching searches around the first fit's predictions, so its matches agree with that
    # fit whether it is right or not (graf 1-5 with seeds 1, 4 and 5: 34 of 71 guided "inliers"
    # around a chance fit, 21.6 px off the truth, had verdict ok).
    img = np.zeros((480, 640), np.uint8)
    cfg = Config(pipeline=PipelineConfig(escalate=False, track=False))
    weak = align_pair(img, img, cfg, keypoints=_guided_only(10, np.random.default_rng(0)))
    assert weak.n_matches == weak.robust.n_inliers == 200  # the guided refit is kept ...
    assert weak.verdict == "failed"  # ... with the first fit's verdict (10 of 110 inliers)
    assert weak.quality.reasons[-1].startswith("verdict of the first fit kept: 200 guided matches")
    assert "first fit: only 10 inliers (at least 12 needed)" in weak.quality.reasons
    # A first fit that passes on its own (30 of 130 inliers) is refined and stays ok.
    strong = align_pair(img, img, cfg, keypoints=_guided_only(30, np.random.default_rng(0)))
    assert strong.verdict == "ok" and strong.robust.n_inliers == 220, strong.quality.reasons


def test_downscaled_detection_maps_keypoints_back_exactly():
    # b is rendered at twice the size and only b is downscaled for detection: a half-pixel slip in
    # mapping its keypoints back would show as ~0.5 px of corner error.
    from homog_cli.geometry import pixel_scale

    big = render_scene("easy", rng=scene_seed(4, 0), width=1280, height=960)
    small_a = cv2.resize(big.image_a, (640, 480), interpolation=cv2.INTER_AREA)
    # Tracking off: it would hide a slip in the keypoints.
    cfg = Config(features=FeatureConfig(max_size=640), pipeline=PipelineConfig(escalate=False, track=False))
    pair = align_pair(small_a, big.image_b, cfg)
    H_expected = big.H @ pixel_scale(2.0)  # small a -> big a -> big b
    assert corner_error(pair.H, H_expected, 640, 480) < 0.45  # measured 0.154


def test_input_kinds(medium_scene):
    a, b = medium_scene.image_a, medium_scene.image_b
    grey_a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    kinds = {
        "grey": (grey_a, cv2.cvtColor(b, cv2.COLOR_BGR2GRAY)),
        "16bit": ((a.astype(np.uint16) * 257), (b.astype(np.uint16) * 257)),
        "rgba": (cv2.cvtColor(a, cv2.COLOR_BGR2BGRA), cv2.cvtColor(b, cv2.COLOR_BGR2BGRA)),
        "float": (a.astype(np.float32) / 255, b.astype(np.float32) / 255),
    }
    for name, (x, y) in kinds.items():
        pair = align_pair(x, y, Config(pipeline=PipelineConfig(escalate=False)))
        assert corner_error(pair.H, medium_scene.H, *medium_scene.size) < 0.16, name  # measured 0.053 for each
    with pytest.raises(InvalidInputError, match="shape"):
        to_grey(np.zeros((4, 4, 5), np.uint8))
    with pytest.raises(InvalidInputError, match="alpha"):
        to_grey(np.zeros((4, 4, 2), np.uint8))  # grey + alpha, as homog writes grey warps
    with pytest.raises(InvalidInputError, match="alpha"):
        to_grey(np.zeros((4, 4, 4), np.uint8))


def test_alpha_masks_detection(medium_scene):
    a = cv2.cvtColor(medium_scene.image_a, cv2.COLOR_BGR2BGRA)
    a[:, 320:, 3] = 0
    grey, mask = to_grey(a)
    k = detect(grey, FeatureConfig(), mask)
    assert len(k) > 50 and k.points[:, 0].max() < 322


def test_identical_pair_gives_identity(medium_scene):
    pair = align_pair(medium_scene.image_a, medium_scene.image_a)
    assert corner_error(pair.H, np.eye(3), *medium_scene.size) < 1e-11  # measured 7.6e-14


def test_textureless_pair_raises_with_counts():
    flat = np.full((240, 320, 3), 128, np.uint8)
    with pytest.raises(EstimationError) as e:
        align_pair(flat, flat)
    assert e.value.counts["n_features_a"] == 0 and "n_matches" in e.value.counts


# The detector's own precision (tracking off), px: about 3x what each measures on this scene.
DETECTOR_TOLERANCE = {"sift": 0.6, "rootsift": 0.55, "orb": 0.75, "akaze": 2.3, "brisk": 1.45}
# measured:               0.19,        0.18,        0.25,        0.75,          0.48


@pytest.mark.slow
@pytest.mark.parametrize("detector", ["sift", "rootsift", "orb", "akaze", "brisk"])
def test_detectors(medium_scene, detector):
    cfg = Config(features=FeatureConfig(detector=detector), pipeline=PipelineConfig(escalate=False, track=False))
    pair = align_pair(medium_scene.image_a, medium_scene.image_b, cfg)
    assert pair.detector == detector
    assert corner_error(pair.H, medium_scene.H, *medium_scene.size) < DETECTOR_TOLERANCE[detector], detector
    # With tracking, every detector's H is refined to the tracks' precision (measured 0.04-0.07 px).
    tracked = align_pair(medium_scene.image_a, medium_scene.image_b,
                         Config(features=FeatureConfig(detector=detector), pipeline=PipelineConfig(escalate=False)))
    assert tracked.detector == f"{detector}+track"
    assert corner_error(tracked.H, medium_scene.H, *medium_scene.size) < 0.2, detector


def test_mutual_check_keeps_a_subset(medium_scene):
    ga, _ = to_grey(medium_scene.image_a)
    gb, _ = to_grey(medium_scene.image_b)
    ka, kb = detect(ga), detect(gb)
    plain = match(ka, kb)
    mutual = match(ka, kb, MatchConfig(mutual=True))
    assert 0 < len(mutual) <= len(plain)
    assert len(np.unique(plain.idx_b)) == len(plain)  # one a per b


def test_quality_verdicts(rng):
    src = rng.uniform(0, 640, (200, 2))
    mirror = np.array([[-1.0, 0, 640], [0, 1, 0], [0, 0, 1]])
    # Our sampler screens out orientation-flipping samples, so OpenCV's fits the mirror here.
    r = find_homography(src, src @ mirror[:2, :2].T + mirror[:2, 2], method="opencv-ransac")
    dst = src @ mirror[:2, :2].T + mirror[:2, 2]
    q = assess(r, src, (640, 480), points_b=dst)
    assert q.verdict == "failed" and any("mirror" in s for s in q.reasons)
    noisy = src + [3.0, 1.0] + rng.normal(0, 0.3, src.shape)
    good = find_homography(src, noisy)
    q = assess(good, src, (640, 480), points_b=noisy)
    assert q.verdict == "ok" and q.metrics["error_bound_px"] < 1.0  # measured 0.33 px (sigma 0.3 px)
    few = find_homography(src[:8], src[:8] + 1.0)
    q = assess(few, src[:8], (640, 480), points_b=src[:8] + 1.0)
    assert q.verdict == "failed" and "inliers" in q.reasons[0]
    corner = rng.uniform(0, 60, (40, 2))  # every inlier in one corner cell of image a
    moved = corner + 2.0 + rng.normal(0, 0.3, corner.shape)
    fit = find_homography(corner, moved)
    # The pipeline's triage names the coverage; the reported verdict names the bound it makes
    # (the far corners extrapolate from one cell: measured 125 px).
    assert any("cover" in s for s in triage(fit, corner, (640, 480)).reasons)
    q = assess(fit, corner, (640, 480), points_b=moved)
    assert q.verdict == "suspect" and q.metrics["error_bound_px"] > 10
    assert any("error bound" in s and "extrapolate" in s for s in q.reasons)
    with pytest.raises(InvalidInputError, match="points_b"):
        assess(fit, corner, (640, 480))


def test_exact_l2_matching_agrees_with_opencv_brute_force(rng):
    # The matrix-product k-NN must rank as cv2.batchDistance does (distinct random descriptors,
    # so that no ties hide a disagreement) and report the same distances.
    from homog_cli.features import knn_l2

    a = rng.uniform(0, 200, (700, 128)).astype(np.float32)
    b = rng.uniform(0, 200, (900, 128)).astype(np.float32)
    idx, dist = knn_l2(a, b, 2, block=50_000)  # several blocks of rows
    d_cv, i_cv = cv2.batchDistance(a, b, cv2.CV_32F, normType=cv2.NORM_L2, K=2)
    assert np.array_equal(idx, i_cv.astype(np.int64))
    assert np.allclose(dist, d_cv, rtol=1e-4)


@pytest.mark.parametrize("tone", ["same", "gain and gamma"])
def test_tracking_recovers_subpixel_correspondences(tone):
    # Corners tracked under an H that is off by ~1.5 px land on the truth to within a few
    # hundredths of a pixel, also when b's exposure differs (gain 1.25, gamma 0.85).
    from homog_cli.features import track
    from homog_cli.geometry import apply_homography

    scene = render_scene("easy", rng=scene_seed(7, 0))
    ga, _ = to_grey(scene.image_a)
    gb, _ = to_grey(scene.image_b)
    if tone != "same":
        gb = np.clip(255.0 * (1.25 * gb / 255.0) ** 0.85, 0, 255).astype(np.uint8)
    H_off = np.array([[1, 0, 1.2], [0, 1, -0.9], [0, 0, 1.0]]) @ scene.H
    pa, pb = track(ga, gb, H_off, max_points=800)
    assert len(pa) > 300
    err = np.hypot(*(pb - apply_homography(scene.H, pa)).T)
    assert np.median(err) < 0.05 and np.percentile(err, 90) < 0.15, np.percentile(err, [50, 90])


def test_tracking_across_a_zoom_compares_patches_at_one_resolution(monkeypatch):
    # b shows a's plane 4-6x smaller (the extreme "zoom" views): b resampled onto a's grid
    # aliases, and a's sharp patches are compared with blurred ones unless a is first blurred to
    # b's resolution (resolution_blur). Measured over 3 scenes, both directions, px of a: 0.29
    # with the blur, 0.75 without it (0.38x).
    from homog_cli.features import tracking
    from homog_cli.geometry import apply_homography, local_scale

    scenes = [render_scene("zoom", rng=scene_seed(3, k)) for k in range(3)]

    def mean_error():
        errs = []
        for scene in scenes:
            ga, gb = to_grey(scene.image_a)[0], to_grey(scene.image_b)[0]
            s = float(local_scale(scene.H, np.array([[320.0, 240.0]]))[0])
            pa, pb = tracking.track(ga, gb, scene.H, max_points=400)
            qb, qa = tracking.track(gb, ga, np.linalg.inv(scene.H), max_points=400)
            assert len(pa) > 50 and len(qb) > 50
            errs += [np.hypot(*(pb - apply_homography(scene.H, pa)).T).mean() / s,
                     np.hypot(*(qa - apply_homography(np.linalg.inv(scene.H), qb)).T).mean()]
        return float(np.mean(errs))

    with_blur = mean_error()
    monkeypatch.setattr(tracking, "CAMERA_BLUR", 0.0)
    without = mean_error()
    assert with_blur < 0.8 and with_blur < 0.6 * without, (with_blur, without)


def test_resolution_blur_adds_in_quadrature():
    from homog_cli.features.tracking import CAMERA_BLUR, resolution_blur

    assert resolution_blur(1.0) == 0.0 and resolution_blur(0.5) == 0.0
    # The finer image's blur and the added one make the coarser image's, in the finer one's px.
    for s in (1.5, 3.0, 8.0):
        assert np.hypot(CAMERA_BLUR, resolution_blur(s)) == pytest.approx(CAMERA_BLUR * s)


def test_tracking_refines_a_coarse_estimate():
    # Features found on a quarter-size copy give a coarse H; the tracked refit is several
    # times closer to the truth, and is what align_pair keeps.
    scene = render_scene("medium", rng=scene_seed(3, 0))
    coarse = Config(features=FeatureConfig(max_size=200), pipeline=PipelineConfig(escalate=False, track=False))
    fine = Config(features=FeatureConfig(max_size=200), pipeline=PipelineConfig(escalate=False))
    a = align_pair(scene.image_a, scene.image_b, coarse)
    b = align_pair(scene.image_a, scene.image_b, fine)
    e_a, e_b = corner_error(a.H, scene.H, *scene.size), corner_error(b.H, scene.H, *scene.size)
    assert b.detector == "sift+track" and b.timings["track"] > 0
    assert e_b < 0.2 and e_b < 0.5 * e_a, (e_a, e_b)


def test_tracking_raises_a_verdict_only_on_strong_evidence():
    # Tracks start at the prediction of the H they refine: a handful of them agreeing leaves a
    # suspect estimate suspect; hundreds agreeing to a pixel (photometric evidence) make it ok.
    from homog_cli.pipeline.attempt import PairImages, features_attempt, track_attempt

    scene = render_scene("easy", rng=scene_seed(8, 0))
    pair = PairImages.of(scene.image_a, scene.image_b)
    base = features_attempt(pair, Config(), "sift", 0)
    assert base.quality.verdict == "ok"
    base.quality = dataclasses.replace(base.quality, verdict="suspect", reasons=("made suspect by the test",))
    few = Config(pipeline=PipelineConfig(track_points=60))
    weak = track_attempt(base, pair, few, 0)
    assert weak.robust.n_inliers < 100
    # The base's reasons are carried, labelled as the feature matches' (the numbers the result
    # reports are the tracked fit's own).
    assert weak.quality.verdict == "suspect" and "feature matches: made suspect by the test" in weak.quality.reasons
    strong = track_attempt(base, pair, Config(), 0)
    assert strong.robust.n_inliers >= 100 and strong.quality.verdict == "ok"
    assert corner_error(strong.robust.H, scene.H, *scene.size) < 0.1


def test_tracks_under_a_wrong_homography_do_not_verify_it():
    # Views of two different scenes, "aligned" by one scene's H: the tracks must not make it ok.
    from homog_cli.pipeline.attempt import PairImages, features_attempt, track_attempt

    s1, s2 = render_scene("easy", rng=scene_seed(0, 0)), render_scene("easy", rng=scene_seed(10, 0))
    base = features_attempt(PairImages.of(s1.image_a, s1.image_b), Config(), "sift", 0)
    assert base.quality.verdict == "ok"
    base.quality = dataclasses.replace(base.quality, verdict="suspect")
    wrong = track_attempt(base, PairImages.of(s1.image_a, s2.image_b), Config(), 0)
    assert wrong.robust is None or wrong.quality.verdict != "ok"


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["oblique", "zoom", "wide"])
def test_extreme_views_are_solved(preset):
    # Grazing tilts (60-80 degrees), 4-6x zooms, and both (45-65 degrees at 2.5-4x): the synthetic
    # suite of extreme views. Measured over seed 7's first 24 pairs: 23 within 3 px, the worst
    # 1.0 px, and zoom-0019 failed with its reasons (bench_pipeline's extreme set).
    errs = []
    for k in range(2):
        scene = render_scene(preset, rng=scene_seed(7, 3 * k + ("oblique", "zoom", "wide").index(preset)))
        pair = align_pair(scene.image_a, scene.image_b, rng=0)
        errs.append(corner_error(pair.H, scene.H, *scene.size) if pair.H is not None else np.inf)
    assert max(errs) < 3.0, errs


def test_a_suspect_fit_that_the_tracks_verify_is_not_escalated():
    # A 5x zoom: the overlap is a fifth of b, SIFT finds 16 inliers (suspect: fewer than 30),
    # and ASIFT's small views find less (4-10 s for three steps that fail). 783 of 784 tracks
    # under SIFT's H agree: the refit is ok without escalating, 0.05 px from the truth.
    scene = render_scene("zoom", rng=scene_seed(7, 10))
    pair = align_pair(scene.image_a, scene.image_b, rng=0)
    assert [a["detector"] for a in pair.attempts] == ["sift", "sift+track"]
    assert pair.attempts[0]["verdict"] == "suspect" and str(pair.verdict) == "ok" and not pair.escalated
    assert corner_error(pair.H, scene.H, *scene.size) < 0.2
    assert pair.timings["escalation"] == 0.0 and pair.timings["track"] > 0
    assert pair.quality.metrics["selection"]["before_escalation"] is True


def test_the_escalation_plan_is_checked():
    with pytest.raises(InvalidInputError, match="listed 2 times"):
        PipelineConfig(escalation=("asift", "asift"))
    with pytest.raises(InvalidInputError, match="asift_views"):
        PipelineConfig(asift_views=((320, 2), (320, 2)))
    with pytest.raises(InvalidInputError, match="asift_views"):
        PipelineConfig(asift_views=((32, 2),))
    with pytest.raises(InvalidInputError, match="asift_views"):
        PipelineConfig(asift_views="320")
    assert PipelineConfig(asift_views=[[480, 3]]).asift_views == ((480, 3),)
