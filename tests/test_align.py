"""``homog align`` (issue 36): stacks and sequences onto one frame, against the rendered truth of
synthetic brackets, focus stacks and timelapses; the outputs' bands and depth; merges; failures
that name the frame; a video stabilised. Tolerances are about 3x what the code achieves (the
measured value beside each)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from homog_cli.align import merge_frames, register_stack, stabilise
from homog_cli.config import AlignConfig, Config
from homog_cli.errors import InvalidInputError
from homog_cli.geometry import corner_error
from homog_cli.synthetic.stacks import render_stack

HOMOG = [sys.executable, "-m", "homog_cli.cli"]


def run(*args, cwd=None, timeout=300):
    r = subprocess.run([*HOMOG, *map(str, args)], capture_output=True, cwd=cwd, timeout=timeout)
    return r.returncode, r.stdout.decode(), r.stderr.decode()


def _errors(reg, stack) -> list:
    r = reg.reference
    T = stack.H_to_ref
    return [corner_error(f.H, np.linalg.inv(T[r]) @ T[f.index], *f.size) for f in reg.frames if f.index != r]


def _cfg(**align):
    return Config(align=AlignConfig(**align))


def _write(folder: Path, stack, grey=False, depth=8) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, name in enumerate(stack.names):
        img = stack.frame(k)
        if grey:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if depth == 16:
            img = img.astype(np.uint16) * 257
        cv2.imwrite(str(folder / name), img)
        paths.append(folder / name)
    return paths


# ----------------------------------------------------------------------------- registration
@pytest.mark.parametrize("frames, ev, tol", [(3, 2.0, 0.3), (5, 3.0, 0.9)])
def test_an_exposure_bracket_aligns_to_its_middle_frame(frames, ev, tol):
    stack = render_stack("bracket", frames, rng=1, ev=ev)
    reg = register_stack([stack.frame(k) for k in range(frames)], _cfg())
    assert reg.reference == frames // 2 and reg.mode == "direct"
    assert all(f.verdict == "ok" for f in reg.frames), [(f.name, f.verdict, f.reasons) for f in reg.frames]
    errs = _errors(reg, stack)
    assert max(errs) < tol, errs  # measured 0.009 and 0.09 (+-2 EV); up to 0.27 px at +3 EV


def test_threads_give_the_same_registration():
    stack = render_stack("bracket", 3, rng=2, ev=2.0)
    frames = [stack.frame(k) for k in range(3)]
    one, two = (register_stack(frames, _cfg(), workers=w) for w in (1, 2))
    assert [f.name for f in one.frames] == [f.name for f in two.frames]
    for a, b in zip(one.frames, two.frames):
        assert np.array_equal(a.H, b.H) and a.verdict == b.verdict and a.error_bound_px == b.error_bound_px


@pytest.mark.slow
def test_the_frames_themselves_register_a_wide_bracket_better_than_normalised_copies():
    # The choice of the default (docs/decisions/009): on this +-3 EV bracket the +3 EV frame, most
    # of it clipped, is placed to 0.04 px from the frames themselves, 0.28 px from equalised copies.
    stack = render_stack("bracket", 5, rng=1, ev=3.0)
    frames = [stack.frame(k) for k in range(5)]
    raw = max(_errors(register_stack(frames, _cfg(reference="middle")), stack))
    norm = register_stack(frames, _cfg(reference="middle", normalise=True))
    assert not norm.failed
    assert raw < 0.15 and raw < max(_errors(norm, stack)) < 0.9, raw  # measured 0.039 and 0.284


def test_a_focus_stack_aligns_through_magnification_and_blur():
    stack = render_stack("focus", 5, rng=2)
    reg = register_stack([stack.frame(k) for k in range(5)], _cfg())
    assert not reg.failed
    errs = _errors(reg, stack)
    assert max(errs) < 0.9, errs  # measured 0.12-0.30 px


@pytest.mark.slow
def test_a_chained_sequence_does_not_drift():
    # 40 frames panning 80 px: each frame to its two neighbours, chained and adjusted.
    stack = render_stack("timelapse", 40, rng=5)
    reg = register_stack([stack.frame(k) for k in range(40)], _cfg(chain="on", reference="first"))
    assert reg.mode == "chain" and not reg.failed and reg.adjustment is not None
    errs = _errors(reg, stack)
    assert max(errs) < 0.5, max(errs)  # measured 0.06 px at worst (the bound: 0.5 px)


def test_the_reference_is_chosen_as_asked():
    stack = render_stack("bracket", 3, rng=1)
    frames = [stack.frame(k) for k in range(3)]
    assert register_stack(frames, _cfg(reference="first")).reference == 0
    assert register_stack(frames, _cfg(reference="2")).reference == 2
    with pytest.raises(InvalidInputError, match="frame index"):
        register_stack(frames, _cfg(reference="7"))
    with pytest.raises(InvalidInputError, match="at least 2"):
        register_stack(frames[:1], _cfg())


# ----------------------------------------------------------------------------- merges
def _aligned(frames):
    return [np.dstack([f, np.full(f.shape[:2], 255, np.uint8)]) for f in frames]


def test_mean_and_median_merges_reduce_noise_and_keep_depth():
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3)).astype(np.float32), (0, 0), 3)
    frames = [np.clip(base + rng.normal(0, 8, base.shape), 0, 255).astype(np.uint8) for _ in range(9)]
    for kind in ("mean", "median"):
        m = merge_frames(_aligned(frames), kind)
        assert m.shape == (120, 160, 4) and m.dtype == np.uint8 and (m[..., 3] == 255).all()
        noise = np.abs(m[..., :3].astype(float) - base).mean()
        single = np.abs(frames[0].astype(float) - base).mean()
        assert noise < single / 2, (kind, noise, single)  # measured ~1/3 (mean) and ~2/5 (median)


def test_the_focus_merge_takes_the_sharp_part_of_each_frame():
    # Frames already aligned (the merge alone): the reference view of a focus stack, sharp in
    # the top, middle and bottom band in turn.
    from homog_cli.synthetic.stacks import _focused

    stack = render_stack("focus", 3, rng=2)
    view = cv2.cvtColor(stack.frame(1), cv2.COLOR_BGR2RGB).astype(np.float32)
    frames = [cv2.cvtColor(np.clip(_focused(view, f), 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
              for f in (0.1, 0.5, 0.9)]
    m = merge_frames(_aligned(frames), "focus")

    def sharpness(img, rows):
        g = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2GRAY).astype(float)[rows]
        return np.abs(cv2.Laplacian(g, cv2.CV_64F)).mean()

    h = frames[0].shape[0]
    for k, rows in enumerate((slice(0, h // 4), slice(3 * h // 8, 5 * h // 8), slice(3 * h // 4, h))):
        best = max(sharpness(f, rows) for f in frames)
        assert sharpness(m, rows) > 0.7 * best, k  # each band as sharp as its sharpest frame (measured 1.00x)


def test_the_exposure_merge_is_an_image_of_the_frames_depth():
    stack = render_stack("bracket", 3, rng=1)
    m = merge_frames(_aligned([stack.frame(k) for k in range(3)]), "exposure")
    assert m.shape[2] == 4 and m.dtype == np.uint8 and 40 < m[..., :3].mean() < 220


def test_merges_refuse_what_they_cannot_merge():
    with pytest.raises(InvalidInputError):
        merge_frames([], "mean")
    with pytest.raises(InvalidInputError):
        merge_frames([np.zeros((4, 4, 3), np.uint8)], "mean")
    with pytest.raises(InvalidInputError):
        merge_frames(_aligned([np.zeros((4, 4, 3), np.uint8)]), "sharpest")
    # 8- and 16-bit frames of one shape: stacked, they would merge on one scale.
    eight, sixteen = _aligned([np.zeros((4, 4, 3), np.uint8)])[0], _aligned([np.zeros((4, 4, 3), np.uint16)])[0]
    with pytest.raises(InvalidInputError, match=r"the frames differ \(a is 4x4 px, 3 bands \+ alpha, uint8, b is 4x4 px, "
                                                r"3 bands \+ alpha, uint16\)"):
        merge_frames([eight, sixteen], "mean", names=["a", "b"])


# ----------------------------------------------------------------------------- the command line
@pytest.mark.filterwarnings("ignore:Dataset has no geotransform")  # GDAL reading our plain TIFFs
def test_align_writes_each_frame_in_its_bands_and_depth_and_a_record(tmp_path):
    stack = render_stack("bracket", 3, rng=1)
    paths = _write(tmp_path / "in", stack, grey=True, depth=16)
    code, out, err = run("align", *paths, "-o", tmp_path / "out", "--merge", "mean")
    assert code == 0, err
    rec = json.loads((tmp_path / "out" / "align.json").read_text())
    assert [f["name"] for f in rec["frames"]] == ["frame00", "frame01", "frame02"]
    assert all(f["verdict"] == "ok" for f in rec["frames"]) and rec["reference"] == 1
    for name in ("frame00", "frame02", "merged-mean"):
        data = (tmp_path / "out" / f"{name}.tif").read_bytes()
        assert data[:4] == b"II*\x00"
        # Grey 16-bit in, grey 16-bit + alpha out: a TIFF of two 16-bit samples.
        rasterio = pytest.importorskip("rasterio")
        with rasterio.open(tmp_path / "out" / f"{name}.tif") as ds:
            assert ds.count == 2 and ds.dtypes[0] == "uint16"
    assert f"homog: wrote {tmp_path / 'out' / 'align.json'}" in err
    # Run again: the outputs are there, and --overwrite is what replaces them.
    code, _, err = run("align", *paths, "-o", tmp_path / "out")
    assert code == 2 and "--overwrite" in err, err


@pytest.mark.slow  # 4.8 s: two runs of the CLI
def test_a_merge_of_grey_and_colour_frames_is_refused_before_anything_is_written(tmp_path):
    stack = render_stack("bracket", 3, rng=1)
    paths = _write(tmp_path / "in", stack)
    grey = cv2.cvtColor(cv2.imread(str(paths[2])), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(paths[2]), grey)
    code, _, err = run("align", *paths, "-o", tmp_path / "out", "--merge", "mean")
    assert code == 2, err
    assert err.strip().splitlines()[-1:] == ["homog: error: merge: the frames differ (frame00 is 640x480 px, 3 bands + "
                                             "alpha, uint8, frame02 is 640x480 px, grey + alpha, uint8); a merge takes "
                                             "frames of one size, bands and depth"], err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    # Without the merge, the same frames align, each in its own bands.
    code, _, err = run("align", *paths, "-o", tmp_path / "out")
    assert code == 0 and (tmp_path / "out" / "align.json").exists(), err


def test_a_frame_that_does_not_align_is_named_and_partial_writes_the_rest(tmp_path):
    stack = render_stack("bracket", 3, rng=1)
    paths = _write(tmp_path / "in", stack)
    noise = tmp_path / "in" / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(3).integers(0, 255, (480, 640), dtype=np.uint8))
    code, _, err = run("align", *paths, noise, "-o", tmp_path / "out", "--no-escalate", "--ref", "0")
    assert code == 1 and "noise" in err and "--partial" in err, err
    assert not (tmp_path / "out" / "frame00.tif").exists()
    code, _, err = run("align", *paths, noise, "-o", tmp_path / "out", "--no-escalate", "--ref", "0", "--partial")
    assert code == 0 and "noise did not align" in err, err
    assert (tmp_path / "out" / "frame02.tif").exists() and not (tmp_path / "out" / "noise.tif").exists()
    rec = json.loads((tmp_path / "out" / "align.json").read_text())
    assert rec["frames"][3]["H"] is None and rec["frames"][3]["verdict"] == "failed" and rec["frames"][3]["reasons"]


@pytest.mark.slow
def test_align_takes_a_list_on_stdin_a_glob_and_crops_to_the_common_area(tmp_path):
    stack = render_stack("bracket", 3, rng=1)
    paths = _write(tmp_path / "in", stack)
    listing = "\n".join(str(p) for p in paths).encode()
    r = subprocess.run([*HOMOG, "align", "-", "-o", str(tmp_path / "a"), "--crop"], input=listing,
                       capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rec = json.loads((tmp_path / "a" / "align.json").read_text())
    w, h = rec["output"]["size"]
    assert w < 640 and h < 480 and w * h > 0.6 * 640 * 480  # the frames moved up to 12 px
    img = cv2.imread(str(tmp_path / "a" / "frame00.tif"), cv2.IMREAD_UNCHANGED)
    assert img.shape[:2] == (h, w) and (img[..., 3] == 255).all()  # every frame covers all of it
    code, _, err = run("align", str(tmp_path / "in" / "frame*.png"), "-o", tmp_path / "b", "-q")
    assert code == 0, err
    assert len(list((tmp_path / "b").glob("frame*.tif"))) == 3


@pytest.mark.slow
def test_synth_writes_stacks_that_eval_scores(tmp_path):
    code, _, err = run("synth", "--stack", "bracket", "--count", "1", "-o", tmp_path / "s")
    assert code == 0, err
    views = json.loads((tmp_path / "s" / "bracket-0000" / "views.json").read_text())
    assert views["kind"] == "bracket" and len(views["views"]) == 3 and views["reference"] == 1
    code, out, err = run("eval", tmp_path / "s" / "manifest.csv", "--json")
    assert code == 0, err
    scores = json.loads(out)
    assert scores["summary"]["homog"]["n"] == 2 and scores["summary"]["homog"]["failures"] == 0, scores["summary"]


# ----------------------------------------------------------------------------- video
def _shaky(n: int = 40, size=(320, 240)):
    from homog_cli.synthetic.render import plane_texture, render_view

    gen = np.random.default_rng(9)
    tex = plane_texture("astronaut", gen, tiles=2, tile=400)
    w, h = size
    frames, truth = [], []
    for k in range(n):
        a = np.radians(gen.normal(0, 0.3))
        tx, ty = 200 + gen.normal(0, 2.5), 150 + gen.normal(0, 2.5)
        H = np.array([[np.cos(a), -np.sin(a), -tx], [np.sin(a), np.cos(a), -ty], [0, 0, 1.0]])
        frames.append(cv2.cvtColor(np.clip(render_view(tex, H, w, h), 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        truth.append(H)
    return frames, truth


def test_a_shaky_clip_is_locked_to_its_first_frame():
    frames, _ = _shaky()
    out = []
    res = stabilise(iter(frames), (320, 240), out.append, Config())
    assert res.frames == 40 and len(out) == 40 and not res.held

    def jitter(seq):  # mean shift of the centre 128 px patch against the first frame
        ref = cv2.cvtColor(seq[0], cv2.COLOR_BGR2GRAY)[56:184, 96:224].astype(np.float32)
        return np.mean([np.hypot(*cv2.phaseCorrelate(ref, cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)[56:184, 96:224]
                                                     .astype(np.float32))[0]) for f in seq[1:]])

    before, after = jitter(frames), jitter(out)
    assert after < 0.3 and after < before / 5, (before, after)  # measured 3.2 px -> 0.05 px


def _video_file(path: Path, n: int, fourcc: str) -> Path:
    """A shaky clip of ``n`` frames written by OpenCV."""
    frames, _ = _shaky(n)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 30, (320, 240))
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def test_a_video_file_is_stabilised_into_a_video_file(tmp_path):
    src = _video_file(tmp_path / "shaky.mp4", 30, "mp4v")
    code, out, err = run("align", src, "-o", tmp_path / "stable.mp4", "--smooth", "5", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["frames"] == 30
    cap = cv2.VideoCapture(str(tmp_path / "stable.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 320
    cap.release()
    code, _, err = run("align", src, "-o", tmp_path / "frames")
    assert code == 2 and "video file" in err, err


def test_a_video_cut_short_is_refused_and_nothing_is_written(tmp_path):
    src = _video_file(tmp_path / "shaky.avi", 40, "MJPG")
    data = src.read_bytes()
    src.write_bytes(data[: int(len(data) * 0.6)])  # its header still declares 40 frames
    code, out, err = run("align", src, "-o", tmp_path / "stable.avi")
    assert code == 2 and "decoding stopped after" in err and "of the 40 frames" in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shaky.avi"]  # no output, no temporary file
    # A file cut inside its header: OpenCV's and FFmpeg's own warnings are not the user's to read.
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[:3000])
    code, _, err = run("align", cut, "-o", tmp_path / "stable.mp4")
    assert code == 2 and err.strip().splitlines() == [f"homog: error: {cut}: not a video OpenCV's FFmpeg can decode"], err
