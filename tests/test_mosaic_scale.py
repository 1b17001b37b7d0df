"""Mosaics at scale: the grid renderer's truth, candidate pairs, the global adjustment, executors."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.config import Config
from homog_cli.errors import InvalidInputError
from homog_cli.evaluation import view_errors
from homog_cli.features import detect, to_grey
from homog_cli.geometry import apply_homography, corner_error, translation
from homog_cli.io import read_views
from homog_cli.mosaic import adjust_transforms, candidate_pairs, image_votes, stitch_images
from homog_cli.mosaic.graph import chain, spanning_tree
from homog_cli.mosaic.verification import subsample
from homog_cli.pipeline import align_pair
from homog_cli.solvers import dlt
from homog_cli.synthetic import render_grid, render_strip

SIZE = (640, 480)


@pytest.fixture(scope="module")
def grid():
    return render_grid(4, 4, "medium", rng=3)


@pytest.mark.slow
def test_grid_truth_agrees_with_an_independent_estimate(grid):
    # Neighbours' truth (H_to_ref composed) against align_pair on the rendered pixels.
    H_to_ref = grid.H_to_ref
    assert grid.reference == 2 * 4 + 2 and np.allclose(H_to_ref[grid.reference], np.eye(3))
    worst = 0.0
    for i, j in [(0, 1), (5, 9), (10, 15), (12, 13)]:
        truth = np.linalg.inv(H_to_ref[j]) @ H_to_ref[i]
        est = align_pair(grid.images[i], grid.images[j], rng=0).H
        worst = max(worst, corner_error(est, truth, *SIZE))
    assert worst < 0.3  # measured 0.1 px


def test_grid_layout_overlaps_as_asked(grid):
    from homog_cli.geometry import footprint_overlap

    ov = footprint_overlap(grid.H_to_ref, [SIZE] * 16)
    # right and lower neighbours share about half a view, diagonal ones about a quarter, views
    # two apart about nothing (tilt and zoom move these by a few percent)
    assert 0.35 < ov[5, 6] < 0.65 and 0.35 < ov[5, 9] < 0.65
    assert 0.12 < ov[5, 10] < 0.4
    assert ov[0, 3] < 0.05 and ov[0, 15] == 0.0
    pairs = set(grid.overlapping_pairs(0.1))
    assert set(grid.neighbours()) <= pairs


@pytest.mark.slow
def test_grid_is_deterministic_and_bad_layouts_are_refused():
    a, b = render_grid(2, 2, "easy", rng=11), render_grid(2, 2, "easy", rng=11)
    assert all(np.array_equal(x, y) for x, y in zip(a.images, b.images))
    assert not np.array_equal(render_grid(2, 2, "easy", rng=12).images[0], a.images[0])
    for args in [(0, 3), (3, -1), (30, 30)]:
        with pytest.raises(InvalidInputError):
            render_grid(*args)


@pytest.mark.slow
def test_synth_grid_writes_views_json_with_the_truth(tmp_path):
    res = CliRunner().invoke(main, ["synth", "-o", str(tmp_path), "--grid", "2x3", "--seed", "4"])
    assert res.exit_code == 0, res.output
    views = read_views(tmp_path / "easy-grid-0000" / "views.json")
    assert views["reference"] == 4 and len(views["views"]) == 6  # centre of 2x3: row 1, column 1
    again = render_grid(2, 3, "easy", rng=np.random.default_rng(np.random.SeedSequence([4, 0])))
    for v, H in zip(views["views"], again.H_to_ref):
        assert np.allclose(v["H"], H)
        assert (tmp_path / "easy-grid-0000" / v["image"].split("/")[-1]).exists()
    rows = (tmp_path / "manifest.csv").read_text().strip().splitlines()[1:]
    assert len(rows) == len(again.neighbours()) == 3 + 4 + 4  # across, down, diagonals
    # strips write the same file
    res = CliRunner().invoke(main, ["synth", "-o", str(tmp_path / "s"), "--views", "3"])
    assert res.exit_code == 0, res.output
    strip = read_views(tmp_path / "s" / "easy-strip-0000" / "views.json")
    assert strip["reference"] == 0 and len(strip["views"]) == 3
    for bad in (["--grid", "3by3"], ["--grid", "3x3", "--views", "4"], ["--grid", "0x2"]):
        res = CliRunner().invoke(main, ["synth", "-o", str(tmp_path / "bad"), *bad])
        assert res.exit_code == 2, (bad, res.output)


@pytest.mark.slow
def test_candidates_keep_every_true_neighbour_and_grow_with_the_neighbours():
    g = render_grid(5, 5, "medium", rng=0)
    cfg = Config()
    small = [subsample(detect(to_grey(im)[0], cfg.features, None, max_scale=0.5), 600) for im in g.images]
    votes = image_votes(small)
    cands = set(candidate_pairs(votes, 12, 12))
    truth = set(g.overlapping_pairs(0.1))
    assert truth <= cands, sorted(truth - cands)
    assert len(cands) <= 25 * 12 / 2 + 25 and len(cands) < 25 * 24 / 2  # measured 170 of 300
    # the votes rank true neighbours above the rest: no pair sharing nothing gets as many as the
    # weakest true neighbour (measured: weakest neighbour 77 votes both ways, strongest stranger 45)
    S = votes + votes.T
    strangers = [S[i, j] for i in range(25) for j in range(i + 1, 25)
                 if (i, j) not in set(g.overlapping_pairs(0.01))]
    assert max(strangers) < min(S[i, j] for i, j in g.neighbours())


def test_candidate_pairs_rules():
    assert candidate_pairs(np.zeros((5, 5)), 12) == [(i, j) for i in range(5) for j in range(i + 1, 5)]
    v = np.zeros((20, 20), np.int64)
    v[0, 1] = v[3, 7] = 50
    c = candidate_pairs(v, 3, 12, min_partners=1)
    assert (0, 1) in c and (3, 7) in c and len(c) <= 20
    with pytest.raises(InvalidInputError):
        candidate_pairs(np.zeros((3, 4)))


def _grid_of_transforms(rows, cols, rng):
    """True transforms (image -> plane) of a rows x cols grid with small perspective jitter."""
    T = {}
    for k in range(rows * cols):
        r, c = divmod(k, cols)
        a = rng.normal(0, 0.02)
        s = 1 + rng.normal(0, 0.03)
        J = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0],
                      [rng.normal(0, 2e-5), rng.normal(0, 2e-5), 1]])
        T[k] = translation(c * 320.0, r * 240.0) @ J
    return T


def _noisy_pairs(T, rows, cols, rng, n_points=30, sigma=0.7):
    """Correspondences of every 8-neighbour pair: points of the overlap, seen with noise."""
    corr = {}
    for i in T:
        for j in T:
            ri, ci = divmod(i, cols)
            rj, cj = divmod(j, cols)
            if j <= i or max(abs(ri - rj), abs(ci - cj)) > 1:
                continue
            pa = rng.uniform([20, 20], [620, 460], (4000, 2))
            pb = apply_homography(np.linalg.inv(T[j]) @ T[i], pa)
            inside = np.flatnonzero((pb[:, 0] > 5) & (pb[:, 0] < 635) & (pb[:, 1] > 5) & (pb[:, 1] < 475))[:n_points]
            corr[(i, j)] = (pa[inside] + rng.normal(0, sigma, (len(inside), 2)),
                            pb[inside] + rng.normal(0, sigma, (len(inside), 2)))
    return corr


def test_adjustment_closes_the_loops_a_chain_leaves_open():
    rng = np.random.default_rng(3)
    rows = cols = 7
    T_true = _grid_of_transforms(rows, cols, rng)
    ref = 24  # the centre, as stitching picks the best connected: chains of up to 6 pairs
    truth = [np.linalg.inv(T_true[ref]) @ T_true[k] for k in range(rows * cols)]
    # 200 correspondences a pair (stitch.adjust_points), 0.1 px noise (tracked corners)
    corr = _noisy_pairs(T_true, rows, cols, rng, n_points=200, sigma=0.1)
    H_pair = {p: dlt(a, b) for p, (a, b) in corr.items()}
    weights = {p: len(a) for p, (a, _) in corr.items()}
    T_chain = chain(spanning_tree(rows * cols, weights, ref), ref, H_pair)
    chained = view_errors([T_chain[k] for k in range(rows * cols)], truth, [SIZE] * len(truth), ref)
    assert max(chained) > 1.0  # measured 8.7 px: the premise of the test
    adj = adjust_transforms(T_chain, ref, corr, [SIZE] * len(truth))
    adjusted = view_errors([adj.transforms[k] for k in range(rows * cols)], truth, [SIZE] * len(truth), ref)
    assert max(adjusted) < 0.5  # measured 0.17 px
    assert adj.rms_after < adj.rms_before and not adj.dropped
    assert np.allclose(adj.transforms[ref], np.eye(3))


def _tailed_pairs(T, rows, cols, rng, bulk, tail, fraction, n_points=200):
    """As :func:`_noisy_pairs`, errors in image j only: a Gaussian bulk of ``bulk`` px, and a
    ``fraction`` of each pair's points ``tail`` px off in one direction of the pair's own (the
    tracks of a region that blur or clipping biases)."""
    corr = {}
    for (i, j), (pa, _) in _noisy_pairs(T, rows, cols, rng, n_points=n_points, sigma=0.0).items():
        pb = apply_homography(np.linalg.inv(T[j]) @ T[i], pa)
        d = rng.normal(0, 1, 2)
        off = (rng.random(len(pb)) < fraction)[:, None] * (tail * d / np.linalg.norm(d))
        corr[(i, j)] = (pa, pb + rng.normal(0, bulk, pb.shape) + off)
    return corr


def test_correspondence_noise_is_the_bulk_scale():
    from homog_cli.mosaic.adjustment import correspondence_noise

    rng = np.random.default_rng(0)
    T = _grid_of_transforms(3, 3, rng)
    assert correspondence_noise(_tailed_pairs(T, 3, 3, rng, 0.1, 0.0, 0.0)) == pytest.approx(0.1, rel=0.1)  # 0.102
    assert correspondence_noise({}) == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 3])
def test_auto_loss_scale_outweighs_a_heavy_tail(seed):
    # Tracked correspondences are heavy-tailed (on the 10x10 grids: MAD scale 0.03 px, RMS 0.08
    # px); a loss quadratic to 1 px lets the tail place the views.
    rng = np.random.default_rng(seed)
    rows = cols = 7
    ref = 24
    T_true = _grid_of_transforms(rows, cols, rng)
    truth = [np.linalg.inv(T_true[ref]) @ T_true[k] for k in range(rows * cols)]
    corr = _tailed_pairs(T_true, rows, cols, rng, 0.03, 0.3, 0.2)
    H_pair = {p: dlt(a, b) for p, (a, b) in corr.items()}
    T_chain = chain(spanning_tree(rows * cols, {p: 1 for p in corr}, ref), ref, H_pair)
    worst = {}
    for scale in (1.0, "auto"):
        adj = adjust_transforms(T_chain, ref, corr, [SIZE] * len(truth), loss_scale=scale)
        worst[scale] = max(view_errors([adj.transforms[k] for k in range(rows * cols)], truth, [SIZE] * len(truth),
                                       ref))
    # measured: seed 1 0.71 -> 0.17 px, seed 3 0.50 -> 0.20 px (noise 0.069 px, scale 0.035 px)
    assert worst["auto"] < 0.5 * worst[1.0] and worst["auto"] < 0.5
    assert adj.noise == pytest.approx(0.069, abs=0.01) and adj.loss_scale == pytest.approx(0.5 * adj.noise)
    assert adj.to_dict()["loss_scale_px"] == round(adj.loss_scale, 4)
    for bad in ("l1", 0.0, -1.0, float("nan")):
        with pytest.raises(InvalidInputError, match="loss_scale"):
            adjust_transforms(T_chain, ref, corr, [SIZE] * len(truth), loss_scale=bad)


def test_the_sparse_solve_gives_the_dense_one(monkeypatch):
    # Long sequences are solved sparse (SuperLU) above SPARSE_ABOVE_PARAMETERS; this 7x7 grid
    # (384 parameters) is solved both ways. Measured: 6e-13 px apart, the same 11 evaluations.
    from homog_cli.mosaic import solver

    rng = np.random.default_rng(5)
    rows = cols = 7
    T_true = _grid_of_transforms(rows, cols, rng)
    corr = _tailed_pairs(T_true, rows, cols, rng, 0.03, 0.3, 0.2)
    H_pair = {p: dlt(a, b) for p, (a, b) in corr.items()}
    T_chain = chain(spanning_tree(rows * cols, {p: 1 for p in corr}, 24), 24, H_pair)
    dense = adjust_transforms(T_chain, 24, corr, [SIZE] * 49)
    monkeypatch.setattr(solver, "SPARSE_ABOVE_PARAMETERS", 0)
    sparse = adjust_transforms(T_chain, 24, corr, [SIZE] * 49)
    apart = max(view_errors([sparse.transforms[k] for k in range(49)], [dense.transforms[k] for k in range(49)],
                            [SIZE] * 49, 24))
    assert apart < 1e-6 and sparse.evaluations == dense.evaluations
    assert max(view_errors([dense.transforms[k] for k in range(49)], [T_chain[k] for k in range(49)],
                           [SIZE] * 49, 24)) > 1.0  # it moved the chain (11 px): the comparison means something


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 4])
def test_every_view_of_a_10x10_grid_within_a_pixel(seed):
    # The seeds whose worst view was 0.99 and 1.20 px with the loss at 1 px (issue 27's target:
    # every view within 1 px of its truth); measured 0.35 and 0.33 px. The error had been one
    # homography of the whole grid relative to the reference view (0.1 px left once it is
    # removed), the tail of the reference's own pairs carried out to the far corners.
    g = render_grid(10, 10, "medium", rng=seed)
    r = stitch_images(g.images, rng=0)
    err = view_errors(r.transforms, g.H_to_ref, [SIZE] * 100, g.reference)
    assert max(err) < 1.0
    assert r.adjustment["loss_scale_px"] < 0.05 and not r.skipped


def test_adjustment_drops_a_pair_that_disagrees_with_the_loops():
    rng = np.random.default_rng(8)
    rows = cols = 4
    T_true = _grid_of_transforms(rows, cols, rng)
    truth = [np.linalg.inv(T_true[5]) @ T_true[k] for k in range(16)]
    corr = _noisy_pairs(T_true, rows, cols, rng, n_points=200, sigma=0.1)
    a, b = corr[(9, 10)]
    corr[(9, 10)] = (a, b + [15.0, -9.0])  # a pair "verified" 17 px off (a repeated pattern)
    adj = adjust_transforms({k: truth[k] for k in range(16)}, 5, corr, [SIZE] * 16)
    assert adj.dropped == ((9, 10),)
    err = view_errors([adj.transforms[k] for k in range(16)], truth, [SIZE] * 16, 5)
    assert max(err) < 0.4  # measured 0.14 px
    with pytest.raises(InvalidInputError):
        adjust_transforms({0: np.eye(3)}, 1, {}, [SIZE])


@pytest.mark.slow
def test_stitching_a_grid_registers_every_view_and_any_executor_agrees(grid, tmp_path):
    from distributed import LocalCluster

    one = stitch_images(grid.images)
    err = view_errors(one.transforms, grid.H_to_ref, [SIZE] * 16, grid.reference)
    assert max(err) < 0.45  # measured 0.15 px
    assert one.adjustment is not None and one.adjustment["rms_after_px"] < one.adjustment["rms_before_px"]
    tried = {(e["i"], e["j"]) for e in one.edges}
    assert set(grid.overlapping_pairs(0.1)) <= tried and len(tried) < 16 * 15 / 2
    verified = {(e["i"], e["j"]) for e in one.edges if e["verdict"] == "ok"}
    assert set(grid.overlapping_pairs(0.1)) <= verified  # measured: 46 of 46
    # The pre-screen's consensus stops the pairs that share nothing: none reaches the pipeline
    # (measured 0 of 61; with the match count alone, most of them did).
    some = set(grid.overlapping_pairs(0.01))
    assert not [e for e in one.edges if (e["i"], e["j"]) not in some and "no overlap" not in e.get("error", "")]
    two = stitch_images(grid.images, workers=2)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        remote = stitch_images(grid.images, scheduler=cluster.scheduler_address)
    for other in (two, remote):
        assert all(np.array_equal(x, y) for x, y in zip(one.transforms, other.transforms))
        assert np.array_equal(one.pano, other.pano)


@pytest.mark.slow
def test_adjustment_off_gives_the_chain(grid):
    cfg = Config()
    import dataclasses

    off = dataclasses.replace(cfg, stitch=dataclasses.replace(cfg.stitch, adjust=False))
    r = stitch_images(grid.images, off)
    assert r.adjustment is None and all("residual_px" not in e for e in r.edges)


def test_strips_have_no_loop_to_adjust():
    strip = render_strip(3, "easy", rng=5, texture="coffee")
    r = stitch_images(strip.images, reference=0)
    assert r.adjustment is None  # views 0 and 2 share nothing: the verified pairs are a tree


@pytest.mark.slow
def test_cli_stitch_report_names_candidates_and_adjustment(grid, tmp_path):
    import cv2

    paths = []
    for k, img in enumerate(grid.images[:8]):  # two rows of the grid
        p = tmp_path / f"v{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(tmp_path / "m.png"), "--json", "-q"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert {e["candidate"] for e in d["pairs"]} == {"all"}
    assert d["adjustment"]["pairs"] == sum(e["verdict"] == "ok" for e in d["pairs"])
    res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(tmp_path / "m2.png"), "--json", "-q",
                                    "--no-adjust"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["adjustment"] is None


@pytest.mark.slow
def test_cli_stitch_workers_give_the_same_report(tmp_path):
    import cv2

    strip = render_strip(3, "easy", rng=5, texture="coffee")
    paths = []
    for k, img in enumerate(strip.images):
        p = tmp_path / f"v{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    out = {}
    for w in ("1", "2"):
        res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(tmp_path / f"m{w}.png"), "--json", "-q",
                                        "--workers", w])
        assert res.exit_code == 0, res.output
        out[w] = json.loads(res.stdout)
    assert out["1"]["transforms"] == out["2"]["transforms"]
    assert (tmp_path / "m1.png").read_bytes() == (tmp_path / "m2.png").read_bytes()
    res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(tmp_path / "m0.png"), "--workers", "0"])
    assert res.exit_code == 2 and not (tmp_path / "m0.png").exists()
