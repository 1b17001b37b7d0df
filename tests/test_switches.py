"""Options that change what runs: each test checks that the switch takes effect (an observable that
differs) and that the result stays right. Escalation, the estimator's switches, and the stitch,
warp and eval options."""

import csv
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli import find_homography
from homog_cli.cli import main
from homog_cli.config import Config, PipelineConfig, RobustConfig
from homog_cli.geometry import apply_homography, corner_error
from homog_cli.io import read_image, read_json, read_manifest
from homog_cli.pipeline import align_pair
from homog_cli.synthetic import render_strip

from conftest import SUITE, random_homography


@pytest.fixture(scope="module")
def problem():
    """400 correspondences, 60% outliers, 0.7 px noise on the inliers."""
    rng = np.random.default_rng(7)
    H = random_homography(rng)
    src = rng.uniform(0, 640, (400, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.7, (400, 2))
    out = rng.random(400) < 0.6
    dst[out] = rng.uniform(0, 640, (int(out.sum()), 2))
    return src, dst, H, ~out


def _fit(problem, **kw):
    src, dst, H, inl = problem
    r = find_homography(src, dst, rng=0, config=RobustConfig(**kw))
    assert (r.inliers == inl).mean() == 1.0  # the planted inliers, exactly
    assert corner_error(r.H, H, 640, 480) < 0.66  # px; measured 0.22 with every switch
    return r


def test_sprt_changes_the_sampling_and_keeps_the_answer(problem):
    on, off = _fit(problem), _fit(problem, sprt=False)
    assert on.iterations != off.iterations  # measured 84 and 53


def test_local_optimisation_off_runs_none(problem):
    assert _fit(problem).local_optimisations >= 1
    assert _fit(problem, local_optimisation=0).local_optimisations == 0


def test_magsac_score_is_a_different_score(problem):
    msac, magsac = _fit(problem), _fit(problem, score="magsac")
    assert not np.isclose(msac.score, magsac.score)  # measured 157.0 and 139.7


def test_refine_off_returns_the_loops_model(problem):
    refined, raw = _fit(problem), _fit(problem, refine=False)
    assert not np.allclose(refined.H, raw.H, rtol=0, atol=1e-9)


@pytest.mark.parametrize("min_iters, expected", [(0, None), (20, 20), (100, 100)])
def test_min_iters_is_a_floor(min_iters, expected):
    rng = np.random.default_rng(3)
    H = random_homography(rng)
    src = rng.uniform(0, 640, (100, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.5, (100, 2))
    r = find_homography(src, dst, rng=0, config=RobustConfig(min_iters=min_iters))
    if expected is None:
        assert r.iterations < 20  # clean data: a few hypotheses prove the model (measured 7)
    else:
        assert r.iterations == expected


@pytest.mark.slow
def test_escalation_to_asift_with_a_guided_refit():
    row = next(r for r in read_manifest(SUITE / "manifest.csv") if r["id"] == "extreme-0019")
    a, b = read_image(row["a"]), read_image(row["b"])
    H = np.asarray(read_json(row["truth"])["H"])
    plain = align_pair(a, b, Config(pipeline=PipelineConfig(escalate=False, track=False)), rng=0)
    assert plain.verdict == "suspect" and not plain.escalated  # SIFT alone is not verified here
    # The escalation, when the suspect fit is not tracked first (decision 012).
    pair = align_pair(a, b, Config(pipeline=PipelineConfig(track_before_escalating=False)), rng=0)
    dets = [att["detector"] for att in pair.attempts]
    assert pair.escalated and dets[:3] == ["sift", "asift", "asift+guided"], dets
    assert pair.verdict == "ok" and pair.detector.startswith("asift")
    assert corner_error(pair.H, H, 640, 480) < 0.15  # measured 0.049
    # By default the tracks verify SIFT's fit first, and nothing escalates.
    pair = align_pair(a, b, rng=0)
    assert [att["detector"] for att in pair.attempts] == ["sift", "sift+track"] and not pair.escalated
    assert pair.verdict == "ok" and corner_error(pair.H, H, 640, 480) < 0.4  # measured 0.138


def _strip_files(tmp_path, views=3):
    strip = render_strip(views, "easy", rng=5, texture="coffee")
    paths = []
    for k, img in enumerate(strip.images):
        paths.append(str(tmp_path / f"v{k}.png"))
        cv2.imwrite(paths[-1], img)
    return strip, paths


@pytest.mark.parametrize("opts", [["--blend", "multiband", "--gain"], ["--seams"], ["--crop"], ["--ref", "2"]],
                         ids=["multiband-gain", "seams", "crop", "ref"])
@pytest.mark.slow
def test_stitch_options(tmp_path, opts):
    strip, paths = _strip_files(tmp_path)
    out = tmp_path / "p.png"
    res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(out), "--json", "--no-escalate", *opts])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    pano = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert pano.shape[:2] == (d["canvas"][1], d["canvas"][0])
    T = {t["image"]: np.asarray(t["H"]) for t in d["transforms"]}
    for k in range(1, 3):  # registration survives every option (measured <= 0.23 px)
        H_est = np.linalg.inv(T[paths[0]]) @ T[paths[k]]
        assert corner_error(H_est, strip.H_to_ref[k], 640, 480) < 0.7
    if "--crop" in opts:
        assert (pano[..., 3] == 255).all()  # every pixel of the cropped mosaic is covered
    else:
        assert (pano[..., 3] == 0).any()
    if "--ref" in opts:
        assert d["reference"] == paths[2] and np.allclose(T[paths[2]][:2, :2], np.eye(2))


@pytest.mark.slow
@pytest.mark.parametrize("interp", ["nearest", "linear", "cubic", "lanczos", "area"])
def test_warp_interpolations_and_inverse(tmp_path, interp):
    strip, paths = _strip_files(tmp_path, 2)
    H = strip.H_to_ref[1]  # view 1 -> view 0
    hp = tmp_path / "H.json"
    hp.write_text(json.dumps({"H": H.tolist()}))
    out = tmp_path / "w.png"
    res = CliRunner().invoke(main, ["warp", paths[1], "--H", str(hp), "-o", str(out), "--ref", paths[0],
                                    "--interpolation", interp])
    assert res.exit_code == 0, res.output
    w = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    ref = cv2.imread(paths[0])
    valid = cv2.erode(w[..., 3], np.ones((5, 5), np.uint8)) > 0
    diff = np.abs(w[..., :3].astype(int) - ref.astype(int))[valid].mean()
    assert diff < 12, (interp, diff)  # measured 2-5 grey levels: the views agree where they overlap
    back = tmp_path / "b.png"
    res = CliRunner().invoke(main, ["warp", paths[0], "--H", str(hp), "-o", str(back), "--inverse", "--size",
                                    "640x480"])
    assert res.exit_code == 0
    w2 = cv2.imread(str(back), cv2.IMREAD_UNCHANGED)
    valid2 = cv2.erode(w2[..., 3], np.ones((5, 5), np.uint8)) > 0
    assert np.abs(w2[..., :3].astype(int) - cv2.imread(paths[1]).astype(int))[valid2].mean() < 12


@pytest.mark.slow
def test_eval_estimators_side_by_side_and_baseline_files(tmp_path):
    with open(SUITE / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))[:2]
    m = tmp_path / "m.csv"
    m.write_text("id,a,b,truth\n" + "".join(f"{r['id']},{SUITE / r['a']},{SUITE / r['b']},{SUITE / r['truth']}\n"
                                           for r in rows))
    base, md = tmp_path / "base.json", tmp_path / "e.md"
    res = CliRunner().invoke(main, ["eval", str(m), "--estimators", "homog,opencv-magsac", "--save-baseline", str(base),
                                    "--markdown", str(md), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    rows_ = ["pipeline", "homog (no refit)", "opencv-magsac (no refit)"]
    assert d["estimators"] == rows_ and set(d["pairs"]) == set(rows_)
    assert all(f"| {r} |" in md.read_text() for r in rows_)
    b = json.loads(base.read_text())
    assert b["estimator"] == "pipeline" and set(b["pairs"]) == {r["id"] for r in rows}
    # A baseline that claims 0 px makes every pair a regression: exit 1, each named.
    b["pairs"] = {k: 0.0 for k in b["pairs"]}
    strict = tmp_path / "strict.json"
    strict.write_text(json.dumps(b))
    res = CliRunner().invoke(main, ["eval", str(m), "--baseline", str(strict), "--abs-tol", "0", "--rel-tol", "0",
                                    "--no-escalate"])
    assert res.exit_code == 1 and all(f"regression: {r['id']}" in res.stderr for r in rows)
