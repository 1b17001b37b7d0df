import json
import tracemalloc

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.compose import compose_mosaic, warp_image, warp_to_canvas
from homog_cli.config import Config, PipelineConfig, StitchConfig
from homog_cli.errors import CanvasError, EstimationError
from homog_cli.geometry import corner_error
from homog_cli.mosaic import stitch_images
from homog_cli.synthetic import render_strip


def _psnr(x, y):
    mse = np.mean((np.asarray(x, float) - np.asarray(y, float)) ** 2)
    return 10 * np.log10(255.0**2 / mse)


def test_warp_round_trip_psnr():
    ys, xs = np.mgrid[0:480, 0:640].astype(np.float32)
    smooth = (127 + 60 * np.sin(xs / 37.0) * np.cos(ys / 23.0) + 0.1 * xs).clip(0, 255).astype(np.uint8)
    H = np.array([[0.95, 0.08, 12.0], [-0.06, 1.02, 8.0], [2e-5, -1e-5, 1.0]])
    fwd, m1 = warp_image(smooth, H, (640, 480), interpolation="cubic")
    back, m2 = warp_image(fwd, np.linalg.inv(H), (640, 480), interpolation="cubic")
    valid = cv2.erode(((m1 > 0) & (warp_image(m1, np.linalg.inv(H), (640, 480))[0] > 0) & (m2 > 0)).astype(np.uint8),
                      np.ones((5, 5), np.uint8)) > 0
    assert valid.mean() > 0.6
    assert _psnr(back[valid], smooth[valid]) > 40


@pytest.fixture(scope="module", params=[2, 3])
def strip(request):
    return render_strip(request.param, "easy", rng=5, texture="coffee")


@pytest.mark.slow
@pytest.mark.parametrize("blend", ["feather", "multiband", "none"])
def test_mosaic_matches_ground_truth(strip, blend):
    result = stitch_images(strip.images, Config(stitch=StitchConfig(blend=blend)), reference=0)
    T0 = result.transforms[0]
    for k, H_true in enumerate(strip.H_to_ref):
        H_est = np.linalg.inv(T0) @ result.transforms[k]
        # registration, px: the worst view measures 0.075 (2 views) and 0.23 (3 views)
        assert corner_error(H_est, H_true, 640, 480) < {2: 0.25, 3: 0.7}[len(strip.images)], (k, blend)
    pano = result.pano
    gt = strip.render_mosaic(T0, pano.shape[1], pano.shape[0])
    valid = pano[..., 3] == 255
    assert _psnr(pano[..., :3][valid], gt[valid]) >= 30, blend
    # Alpha is the union of the footprints warped by the estimated transforms.
    foot = np.zeros(pano.shape[:2], np.uint8)
    for k, img in enumerate(strip.images):
        _, m = warp_image(img, result.transforms[k], (pano.shape[1], pano.shape[0]), interpolation="nearest")
        foot |= m
    assert np.mean((foot > 0) != valid) < 0.002


def test_crop_gain_and_seams_keep_a_covered_picture(strip):
    cfg = Config(stitch=StitchConfig(blend="multiband", gain=True, crop=True, seams=True))
    result = stitch_images(strip.images, cfg, reference=0)
    assert (result.pano[..., 3] == 255).all()
    assert result.pano.shape[1] >= 600


def test_canvas_guards_fail_fast_and_allocate_nothing_large():
    img = np.zeros((480, 640, 3), np.uint8)
    horizon = np.array([[1.0, 0, 0], [0, 1, 0], [-0.01, 0, 1]])  # w = 0 at x = 100
    huge = np.diag([150.0, 150.0, 1.0])  # a 96 000 x 72 000 canvas, ~7e9 pixels
    tracemalloc.start()
    with pytest.raises(CanvasError, match="horizon"):
        compose_mosaic([img, img], [np.eye(3), horizon])
    with pytest.raises(CanvasError, match="max_pixels"):
        compose_mosaic([img, img], [np.eye(3), huge])
    with pytest.raises(CanvasError, match="max_pixels"):
        warp_to_canvas(img, np.diag([1000.0, 1000.0, 1.0]))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 50e6  # bytes: nothing canvas-sized was allocated


def test_cli_canvas_guards(tmp_path):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.full((100, 120, 3), 90, np.uint8))
    for name, H in (("horizon", [[1, 0, 0], [0, 1, 0], [-0.05, 0, 1]]), ("max_pixels", np.diag([1e5, 1e5, 1]).tolist())):
        hp = tmp_path / f"{name}.json"
        hp.write_text(json.dumps({"H": H}))
        out = tmp_path / f"{name}.png"
        res = CliRunner().invoke(main, ["warp", str(img), "--H", str(hp), "-o", str(out)])
        assert res.exit_code == 1, res.output
        assert name in res.stderr and len(res.stderr.strip().splitlines()) == 1
        assert not out.exists()


@pytest.mark.slow
def test_non_overlapping_images_are_named(tmp_path):
    strip = render_strip(2, "easy", rng=6, texture="astronaut")
    other = render_strip(1, "easy", rng=7, texture="coins").images[0]
    images = [strip.images[0], strip.images[1], other]
    with pytest.raises(EstimationError, match="connect to no other: lonely"):
        stitch_images(images, names=["first", "second", "lonely"])
    r = stitch_images(images, names=["first", "second", "lonely"], partial=True)
    assert r.skipped == (2,) and r.transforms[2] is None and len(r.used) == 2
    paths = []
    for k, im in enumerate(images):
        paths.append(tmp_path / f"v{k}.png")
        cv2.imwrite(str(paths[-1]), im)
    out = tmp_path / "pano.png"
    res = CliRunner().invoke(main, ["stitch", *map(str, paths), "-o", str(out), "--no-escalate"])
    assert res.exit_code == 1 and "v2.png" in res.stderr and not out.exists()
    res = CliRunner().invoke(main, ["stitch", *map(str, paths), "-o", str(out), "--no-escalate", "--partial",
                                    "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["skipped"] == [str(paths[2])]
    assert [t["image"] for t in report["transforms"]] == [str(paths[0]), str(paths[1])]
    pano = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert pano.shape[2] == 4 and pano.shape[:2] == (report["canvas"][1], report["canvas"][0])


def test_cli_warp_modes(tmp_path):
    strip = render_strip(2, "easy", rng=8, texture="rocket")
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), strip.images[1])
    cv2.imwrite(str(b), strip.images[0])
    hp = tmp_path / "H.json"
    hp.write_text(json.dumps({"H": strip.H_to_ref[1].tolist()}))
    r = CliRunner()
    out = tmp_path / "w.png"
    assert r.invoke(main, ["warp", str(a), "--H", str(hp), "-o", str(out), "--ref", str(b)]).exit_code == 0
    w = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert w.shape == (480, 640, 4)
    valid = w[..., 3] == 255
    assert _psnr(w[..., :3][valid], strip.images[0][valid]) > 30
    assert r.invoke(main, ["warp", str(a), "--H", str(hp), "-o", str(out), "--size", "300x200"]).exit_code == 0
    assert cv2.imread(str(out), cv2.IMREAD_UNCHANGED).shape == (200, 300, 4)
    assert r.invoke(main, ["warp", str(a), "--H", str(hp), "-o", str(out), "--inverse"]).exit_code == 0
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n3 4\n")
    res = r.invoke(main, ["warp", str(a), "--H", str(bad), "-o", str(out)])
    assert res.exit_code == 2 and "(3, 3)" in res.stderr
    sing = tmp_path / "sing.txt"
    sing.write_text("1 0 0\n0 0 0\n0 0 1\n")
    res = r.invoke(main, ["warp", str(a), "--H", str(sing), "-o", str(out)])
    assert res.exit_code == 2 and "singular" in res.stderr


def test_half_size_detection_with_tracking_is_precise():
    # The default stitching detects on half-size copies (fast) and tracks at full resolution:
    # it must be at least as close to the truth as full-size detection without tracking.

    strip = render_strip(3, "medium", rng=301, seed=301)
    slow = Config(pipeline=PipelineConfig(track=False), stitch=StitchConfig(detect_scale=1.0))

    def worst(result):
        T0 = np.linalg.inv(result.transforms[0])
        return max(corner_error(T0 @ result.transforms[k], strip.H_to_ref[k], 640, 480) for k in range(3))

    fast_err = worst(stitch_images(strip.images, reference=0))
    slow_err = worst(stitch_images(strip.images, slow, reference=0))
    assert fast_err < 0.2 and fast_err <= slow_err, (fast_err, slow_err)


def test_cli_stitch_detection_and_tracking_options(tmp_path):
    strip = render_strip(2, "easy", rng=6, texture="astronaut")
    paths = []
    for k, im in enumerate(strip.images):
        paths.append(tmp_path / f"v{k}.png")
        cv2.imwrite(str(paths[-1]), im)
    out = tmp_path / "pano.png"
    r = CliRunner()
    res = r.invoke(main, ["stitch", *map(str, paths), "-o", str(out), "--json", "--detect-scale", "1", "--no-track"])
    assert res.exit_code == 0, res.output
    cfg = json.loads(res.stdout)["config"]
    assert cfg["pipeline"]["track"] is False and cfg["stitch"]["detect_scale"] == 1.0
    out.unlink()
    res = r.invoke(main, ["stitch", *map(str, paths), "-o", str(out), "--detect-scale", "0"])
    assert res.exit_code == 2 and "detect_scale" in res.stderr and not out.exists()


@pytest.mark.parametrize("blend,gain,seams",
                         [("feather", False, False), ("feather", True, True), ("none", False, False)])
def test_grey_images_compose_in_one_channel_to_the_same_bytes(blend, gain, seams):
    # All-grey inputs are warped and blended in one channel (a third of the work); the mosaic must
    # be byte for byte the one their BGR copies give, in one band.
    import cv2

    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (0, 0), 2.0)
    views = [base, np.ascontiguousarray(np.roll(base, 40, axis=1)), np.ascontiguousarray(base[::-1])]
    Ts = [np.eye(3), np.array([[1.0, 0.02, 120.0], [0.0, 1.0, 10.0], [0.0, 0.0, 1.0]]),
          np.array([[0.9, 0.0, 60.0], [0.05, 0.95, 90.0], [1e-4, 0.0, 1.0]])]
    grey, Tg = compose_mosaic(views, Ts, blend=blend, gain=gain, seams=seams)
    colour, Tc = compose_mosaic([cv2.cvtColor(v, cv2.COLOR_GRAY2BGR) for v in views], Ts, blend=blend, gain=gain,
                                seams=seams)
    # Grey in, grey out (issue 34.4): grey + alpha, the same pixels as any band of the colour one.
    assert grey.shape[:2] == colour.shape[:2] and grey.shape[2] == 2 and colour.shape[2] == 4
    assert np.array_equal(grey[..., 0], colour[..., 0]) and np.array_equal(grey[..., 1], colour[..., 3])
    assert np.array_equal(colour[..., 0], colour[..., 2]) and np.array_equal(Tg, Tc)
    assert (grey[..., 1] > 0).mean() > 0.5  # a real mosaic, not an empty canvas


@pytest.fixture(scope="module")
def grid3():
    from homog_cli.synthetic import render_grid

    return render_grid(3, 3, "medium", rng=1)


@pytest.mark.slow
@pytest.mark.parametrize("blend", ["feather", "multiband", "none"])
@pytest.mark.parametrize("seams,gain", [(False, False), (True, False), (True, True)])
def test_block_by_block_composes_the_mosaic_in_memory(grid3, blend, seams, gain):
    # 128 px tiles on a 1509 x 1140 canvas: tiles far smaller than the multi-band margin's reach
    # would be, and seams crossing tile edges. Measured: identical but for rounding (feather: 1
    # level at a few pixels); with the multi-band margin at 64 px multi-band differs by 3 levels.
    from homog_cli.compose import bgra, compose_tiles

    pano, T0 = compose_mosaic(grid3.images, grid3.H_to_ref, blend=blend, seams=seams, gain=gain)
    H, W = pano.shape[:2]
    out = np.zeros((H, W, 4), np.uint8)

    def write(win, colour, covered):
        x, y, w, h = win
        out[y:y + h, x:x + w] = bgra(colour, covered)

    n = compose_tiles(grid3.images, [T0 @ T for T in grid3.H_to_ref], (W, H), write, block=128, blend=blend,
                      seams=seams, gain=gain)
    assert n > 40
    assert np.array_equal(out[..., 3] > 0, pano[..., 3] > 0)
    both = (out[..., 3] > 0) & (pano[..., 3] > 0)
    diff = np.abs(out[..., :3].astype(int) - pano[..., :3].astype(int))[both]
    assert diff.max() <= 1 and diff.mean() < 0.01, (diff.max(), diff.mean())
