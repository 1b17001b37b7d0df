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


def test_a_refinement_is_taken_only_on_evidence_it_did_not_make():
    # The selection of the tracked refit reads the base fit's own bound and the overlap's
    # photometric agreement, never the refit's own numbers: a refit within the base's bound is
    # taken; one 6 px off (as far as a sub-plane lock puts it) is not, however many tracks agree
    # with it; nor one whose reported verdict is worse.
    from homog_cli.config import Config
    from homog_cli.geometry import apply_homography, translation
    from homog_cli.pipeline.attempt import PairImages, features_attempt, track_attempt
    from homog_cli.pipeline.select import choose, report
    from homog_cli.robust import find_homography
    from homog_cli.synthetic import render_scene, scene_seed

    scene = render_scene("easy", rng=scene_seed(8, 0))
    pair = PairImages.of(scene.image_a, scene.image_b)
    cfg = Config()
    base = features_attempt(pair, cfg, "sift", 0)
    base_q = report(base, pair, cfg, 0)
    tracked = track_attempt(base, pair, cfg, 0)
    kept, q, sel = choose(base, base_q, tracked, pair, cfg, 0)
    assert sel["taken"] and kept is tracked and sel["evidence"]["bound_admits"], sel
    assert corner_error(kept.robust.H, scene.H, *scene.size) < 0.05  # measured 0.004 px

    # The same tracks, moved 6 px: 2000 of them agree with a wrong H to a hundredth of a pixel.
    wrong = track_attempt(base, pair, cfg, 0)
    wrong.dst = apply_homography(translation(6.0, 0.0), wrong.dst)
    wrong.robust = find_homography(wrong.src, wrong.dst, threshold=1.0, image_size=scene.size)
    kept, q, sel = choose(base, base_q, wrong, pair, cfg, 0)
    assert not sel["taken"] and kept is base and not sel["evidence"]["bound_admits"], sel
    assert sel["evidence"]["photometric"]["gain"] < -0.02 and q is base_q
    assert "agrees worse" in sel["why"] or "admits" in sel["why"]

    # A refit whose reported verdict is worse is not taken, whatever else says.
    worse = track_attempt(base, pair, dataclasses.replace(cfg, quality=dataclasses.replace(
        cfg.quality, min_inliers=10**6)), 0)
    kept, q, sel = choose(base, base_q, worse, pair, dataclasses.replace(cfg, quality=dataclasses.replace(
        cfg.quality, min_inliers=10**6)), 0)
    assert not sel["taken"] and "verdict" in sel["why"], sel
