"""homog on the 20 real pairs with third-party ground truth (../shared/data/real), against the
plain OpenCV pipeline (SIFT, ratio 0.8, USAC_MAGSAC at 3 px) computed in the same test."""

import json

import numpy as np
import pytest

from homog_cli.errors import HomogError
from homog_cli.geometry import corner_error
from homog_cli.io import read_homography, read_image
from homog_cli.pipeline import align_pair

from conftest import REAL_DATA, plain_opencv_pipeline

SOLVED_PX = 3.0


def _pairs():
    manifest = REAL_DATA / "manifest.json"
    if not manifest.exists():
        pytest.skip(f"real image pairs not found at {REAL_DATA} (the shared data folder is absent)")
    return json.loads(manifest.read_text())["pairs"]


@pytest.mark.slow
def test_homog_solves_more_real_pairs_than_plain_opencv():
    rows = []
    for p in _pairs():
        a = read_image(REAL_DATA / p["a"])
        b = read_image(REAL_DATA / p["b"])
        H_true = read_homography(REAL_DATA / p["H_a_to_b"])
        size = (a.shape[1], a.shape[0])
        try:
            e_homog = corner_error(align_pair(a, b, rng=0).H, H_true, *size)
        except HomogError:
            e_homog = np.inf
        Hb = plain_opencv_pipeline(a, b)
        e_base = corner_error(Hb, H_true, *size) if Hb is not None else np.inf
        rows.append((p["a"], p["b"], e_homog, e_base))
    ours = sum(r[2] < SOLVED_PX for r in rows)
    base = sum(r[3] < SOLVED_PX for r in rows)
    table = "\n".join(f"{a} -> {b}: homog {e1:.2f} px, opencv {e2:.2f} px" for a, b, e1, e2 in rows)
    print(f"\nsolved under {SOLVED_PX} px: homog {ours}/20, plain OpenCV {base}/20\n{table}")
    # The README's claim: 17 of 20 under 3 px against the plain pipeline's 13 (measured 17 and 13).
    assert ours >= 17 and ours >= base + 3, table
    # No pair that the baseline solves may be lost.
    lost = [(a, b) for a, b, e1, e2 in rows if e2 < SOLVED_PX and not e1 < SOLVED_PX]
    assert not lost, lost


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4, 5])
def test_graf_1_5_is_solved_whatever_the_seed(seed):
    # With these seeds the first SIFT fit is a chance one (8-10 inliers) and guided matching
    # around it used to confirm it: 21.6-28 px off the truth with verdict ok. The guided fit may
    # not raise the first fit's verdict, so the pair escalates to ASIFT (1.69-1.70 px; seed 1 was
    # 4.94 px, so the bound is the suite's own "solved").
    _pairs()
    a, b = read_image(REAL_DATA / "graf/img1.png"), read_image(REAL_DATA / "graf/img5.png")
    pair = align_pair(a, b, rng=seed)
    err = corner_error(pair.H, read_homography(REAL_DATA / "graf/H1to5p"), a.shape[1], a.shape[0])
    assert err < SOLVED_PX, (pair.detector, pair.verdict, err)


@pytest.mark.slow
def test_graf_1_3_at_12_mp_registered_at_3_mp_keeps_the_tracked_fit():
    # SIFT's fit on the 3 MP copy is biased by the viewpoint change (20.4 px off at 12 MP) yet as
    # certain of itself as the tracked refit. The refit (3.8 px) is taken on evidence it did not
    # make: the feature fit's own error bound admits it (17.4 px away within 19.2), and the
    # overlap agrees better under it (photometric 0.80 against 0.72).
    import cv2

    from homog_cli.config import Config, FeatureConfig
    from homog_cli.geometry import pixel_scale

    _pairs()
    a0, b0 = read_image(REAL_DATA / "graf/img1.png"), read_image(REAL_DATA / "graf/img3.png")
    f = 4000 / a0.shape[1]

    def copy(img):  # as bench_end_to_end builds its large copies: bicubic, then JPEG at quality 92
        big = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)
        return cv2.imdecode(cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 92])[1], cv2.IMREAD_UNCHANGED)

    a, b = copy(a0), copy(b0)
    S = pixel_scale(a.shape[1] / a0.shape[1], a.shape[0] / a0.shape[0])
    H_true = S @ read_homography(REAL_DATA / "graf/H1to3p") @ np.linalg.inv(S)
    pair = align_pair(a, b, Config(features=FeatureConfig(work_megapixels=3)), rng=0)
    err = corner_error(pair.H, H_true, a.shape[1], a.shape[0])
    assert pair.detector == "sift+track", (pair.detector, err)
    sel = pair.quality.metrics["selection"]
    assert sel["taken"] and sel["evidence"]["photometric"]["gain"] > 0.02, sel
    assert err < 3 * 3.8, err  # measured 3.77 px


@pytest.mark.slow
@pytest.mark.parametrize("name, solved", [("graf/img6.png", True), ("v_dogman/6.ppm", False)])
def test_a_real_overlap_that_needs_escalation_is_never_refused(name, solved):
    # graf 1-6 (a 60 degree viewpoint change) is solved by the escalation's cheapest step (ASIFT on
    # 320 px copies: measured 1.09 px); v_dogman 1-6 (a 28x zoom) is not, and says so: suspect,
    # with a reason (a 196 px error bound), not "no overlap".
    _pairs()
    folder = name.split("/")[0]
    a = read_image(REAL_DATA / folder / ("img1.png" if folder == "graf" else "1.ppm"))
    b = read_image(REAL_DATA / name)
    truth = read_homography(REAL_DATA / folder / ("H1to6p" if folder == "graf" else "H_1_6"))
    pair = align_pair(a, b, rng=0)
    assert pair.escalated and not any("no overlap" in r for r in pair.quality.reasons), pair.quality.reasons
    views = [x["effective"]["features"].get("asift_views") for x in pair.attempts if x["detector"] == "asift"]
    if solved:
        assert pair.verdict == "ok" and corner_error(pair.H, truth, a.shape[1], a.shape[0]) < SOLVED_PX
        assert views == [[320, 2]], views  # stopped at the first step that verified
    else:
        assert pair.verdict == "suspect" and pair.quality.reasons, pair.quality.reasons
        # Each larger step shrinks the corner uncertainty (24, 12, 6.5 px measured), a reason more
        # views can change: the escalation runs its three steps, and says why it is not ok.
        assert views == [[320, 2], [480, 3], [640, 5]], views
        assert any("error bound" in r for r in pair.quality.reasons), pair.quality.reasons
        # The suspect SIFT fit was tracked first (decision 012), its refit not ok; the refit kept
        # is the tracking of the best-ranked fit of features, never of a refit.
        dets = [x["detector"] for x in pair.attempts]
        sel = pair.quality.metrics["selection"]
        assert dets[:2] == ["sift", "sift+track"] and not sel["before_escalation"], dets
        assert dets[-1] == dets[sel["base_attempt"]] + "+track" and not dets[sel["base_attempt"]].endswith("+track")
