"""Corners for tracking: candidates found once per image (corner_candidates), picked per overlap
(pick_corners, spaced_subset), and the tracked refit's threshold and reweighting at the registration scale."""

import dataclasses

import cv2
import numpy as np
import pytest

from homog_cli.features._spacing import spaced_subset
from homog_cli.config import Config, FeatureConfig, PipelineConfig
from homog_cli.features import corner_candidates, pick_corners, to_grey
from homog_cli.geometry import corner_error
from homog_cli.pipeline import align_pair, tracking_corners
from homog_cli.synthetic import render_scene, scene_seed


@pytest.fixture(scope="module")
def scene():
    return render_scene("medium", rng=scene_seed(11, 0))


def test_spaced_subset_is_the_greedy_rule(rng):
    pts = rng.uniform(0, 300, (3000, 2))
    for d, most in ((7.0, 10_000), (7.0, 150), (0.5, 10_000)):
        keep = spaced_subset(pts, d, most)
        kept = pts[keep]
        assert len(keep) <= most and np.all(np.diff(keep) > 0)  # in the given order
        gaps = np.hypot(*(kept[:, None] - kept[None]).transpose(2, 0, 1)) + np.eye(len(kept)) * 1e9
        assert gaps.min() >= d
        if len(keep) < most:  # every point left out is within d of a point kept before it
            dropped = np.setdiff1d(np.arange(len(pts)), keep)
            for i in dropped[:300]:
                earlier = kept[keep < i]
                assert np.hypot(*(earlier - pts[i]).T).min() < d
    # A bounding box that would need too many cells: the grid coarsens, the rule holds.
    far = np.array([[0.0, 0.0], [1e7, 1e7], [1.0, 0.0], [1e7, 1e7 + 0.5], [3.0, 0.0]])
    assert spaced_subset(far, 2.0, 10).tolist() == [0, 1, 4]


def test_candidates_and_picking_are_good_features_to_track(scene):
    # The two halves reproduce OpenCV's goodFeaturesToTrack on a masked region (the order of
    # equal responses aside): measured 100% of its corners.
    grey, _ = to_grey(scene.image_a)
    mask = np.zeros(grey.shape, np.uint8)
    mask[60:400, 100:520] = 255
    ref = cv2.goodFeaturesToTrack(grey, maxCorners=700, qualityLevel=0.01, minDistance=9.0, mask=mask,
                                  blockSize=7).reshape(-1, 2)
    ours = pick_corners(corner_candidates(grey), mask, 700, 9.0)
    assert len(ours) == len(ref)
    shared = {tuple(p) for p in np.rint(ours).astype(int)} & {tuple(p) for p in np.rint(ref).astype(int)}
    assert len(shared) >= 0.98 * len(ref)


def test_corners_found_once_give_the_same_estimate(scene):
    # Stitching passes each image's candidates to every pair; at full scale the picked corners,
    # and so the tracked H, are those the pair finds on its own.
    cfg = Config(pipeline=PipelineConfig(escalate=False))
    alone = align_pair(scene.image_a, scene.image_b, cfg, rng=0)
    from homog_cli.features import detect

    ga, gb = to_grey(scene.image_a)[0], to_grey(scene.image_b)[0]
    ka, kb = detect(ga, cfg.features), detect(gb, cfg.features)
    shared = align_pair(scene.image_a, scene.image_b, cfg, rng=0, keypoints=(ka, kb),
                        corners=(tracking_corners(ga, ka), tracking_corners(gb, kb)))
    assert alone.detector == shared.detector == "sift+track"
    assert np.array_equal(alone.H, shared.H)


def test_tracked_refit_threshold_follows_the_registration_scale(scene):
    # Registered on a 0.1 MP copy of a 0.3 MP pair (s ~ 0.57): the tracks' refit threshold is
    # track_threshold / sqrt(s).
    cfg = Config(features=FeatureConfig(work_megapixels=0.1), pipeline=PipelineConfig(escalate=False))
    r = align_pair(scene.image_a, scene.image_b, cfg, rng=0)
    w, h = scene.size
    s = min(1.0, (0.1e6 / (w * h)) ** 0.5)
    assert r.detector == "sift+track"
    assert r.robust.config.threshold == pytest.approx(cfg.pipeline.track_threshold / s ** 0.5, rel=0.02)
    full = align_pair(scene.image_a, scene.image_b, Config(pipeline=PipelineConfig(escalate=False)), rng=0)
    assert full.robust.config.threshold == cfg.pipeline.track_threshold


def test_tracked_refit_is_reweighted_out_to_the_feature_threshold(scene):
    # The cutoff is the feature fit's threshold in full-resolution px: robust.threshold / s.
    cfg = Config(features=FeatureConfig(work_megapixels=0.1), pipeline=PipelineConfig(escalate=False))
    r = align_pair(scene.image_a, scene.image_b, cfg, rng=0)
    s = min(r.work_scale)
    assert r.detector == "sift+track"
    assert r.robust.method_detail["reweight_cutoff"] == pytest.approx(cfg.robust.threshold / s)
    assert r.robust.method_detail["reweight_points"] >= r.robust.n_inliers
    off = dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, track_reweight=False))
    r_off = align_pair(scene.image_a, scene.image_b, off, rng=0)
    assert "reweight_cutoff" not in r_off.robust.method_detail
    assert not np.array_equal(r.H, r_off.H)
    # Both recover the rendered truth (measured 0.096 px reweighted, 0.093 px not).
    for res in (r, r_off):
        assert corner_error(res.H, scene.H, *scene.size) < 0.3


def _fit(H, rng, n=400, sigma=0.3):
    from homog_cli.geometry import apply_homography
    from homog_cli.quality import triage
    from homog_cli.robust import find_homography

    src = rng.uniform(0, [640, 480], (n, 2))
    dst = apply_homography(H, src) + rng.normal(0, sigma, (n, 2))
    r = find_homography(src, dst, image_size=(640, 480))
    return r, triage(r, src, (640, 480), n_matches=n)  # as the pipeline judges its attempts


def test_a_tracked_fit_far_beyond_the_feature_fits_uncertainty_replaces_it(rng):
    from homog_cli.geometry import translation
    from homog_cli.config import PipelineConfig
    from homog_cli.pipeline.align import tracks_contradict
    from homog_cli.pipeline.attempt import Attempt

    TRACK_CONTRADICTS = PipelineConfig().track_contradiction

    H = np.array([[1.0, 0.02, 5.0], [-0.01, 1.0, 3.0], [1e-5, 0.0, 1.0]])

    def attempt(H_fit, sigma, n):
        r, q = _fit(H_fit, rng, n=n, sigma=sigma)
        return Attempt("x", None, None, None, None, None, {}, robust=r, quality=q)

    base = attempt(H, 0.3, 400)
    sigma = base.robust.corner_uncertainty
    near = attempt(translation(0.5 * TRACK_CONTRADICTS * sigma, 0) @ H, 0.5, 100)
    far = attempt(translation(2.0 * TRACK_CONTRADICTS * sigma, 0) @ H, 0.5, 100)
    assert far.rank() < base.rank()  # the less certain fit: the rank alone would keep base
    assert tracks_contradict(far, base, (640, 480), TRACK_CONTRADICTS)
    assert not tracks_contradict(near, base, (640, 480), TRACK_CONTRADICTS)
    far.quality = dataclasses.replace(far.quality, verdict="suspect")  # a worse verdict never replaces
    assert not tracks_contradict(far, base, (640, 480), TRACK_CONTRADICTS)
