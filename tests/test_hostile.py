"""Hostile input and faults, through the real command line in subprocesses: no exit 3 for anything
a user, a disk or a signal can cause, no record lost, no wrong frame.

Every input is built here on the fly (noise and tiny images, oriented TIFFs, corrupt and sparse
JPEGs, oversized sparse files, far outliers, a small file-size limit, signals, a second manifest).
Exit codes: 0 success, 1 no estimate or a resource (disk, memory), 2 bad input, 3 a bug only.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from conftest import SUITE

PAIR = SUITE / "easy-0000"


def homog(*args, cwd=None, stdin=None, stdout=subprocess.PIPE, shell_prefix=None, timeout=240, env=None):
    """Run ``homog ARGS`` as a user would; ``(exit code, stdout, stderr)``."""
    cmd = [sys.executable, "-m", "homog_cli.cli", *map(str, args)]
    if shell_prefix:  # e.g. "ulimit -f 4" before the command
        cmd = ["bash", "-c", shell_prefix + "; exec " + " ".join(f"'{c}'" for c in cmd)]
    r = subprocess.run(cmd, cwd=cwd, stdin=stdin, stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=timeout,
                       env=env)
    return r.returncode, (r.stdout or ""), r.stderr


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("homog: error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    shutil.copy(PAIR / "a.png", d / "a.png")
    shutil.copy(PAIR / "b.png", d / "b.png")
    rng = np.random.default_rng(0)
    cv2.imwrite(str(d / "noise1.png"), rng.integers(0, 255, (200, 200), dtype=np.uint8))
    cv2.imwrite(str(d / "noise2.png"), rng.integers(0, 255, (200, 200), dtype=np.uint8))
    cv2.imwrite(str(d / "tiny.png"), np.zeros((2, 2), np.uint8))
    cv2.imwrite(str(d / "line.png"), np.zeros((1, 5000), np.uint8))
    return d


# ----------------------------------------------------------------------------- images
@pytest.mark.parametrize("fmt,ext", [("TIFF", "tif"), ("JPEG", "jpg"), ("PNG", "png"), ("WEBP", "webp")])
def test_orientation_is_applied_once_for_every_format(tmp_path, fmt, ext):
    from PIL import Image

    from homog_cli.io import apply_orientation, load_image

    arr = np.zeros((40, 60, 3), np.uint8)
    arr[:10, :20] = 255  # a block in the stored top-left corner
    for o in (3, 6, 8):
        exif = Image.Exif()
        exif[0x0112] = o
        path = tmp_path / f"o{o}.{ext}"
        Image.fromarray(arr).save(path, format=fmt, exif=exif.tobytes())
        shown, stored = load_image(path), load_image(path, ignore_orientation=True)
        expect = apply_orientation(arr[..., 0], o)
        assert shown.pixels.shape[:2] == expect.shape and stored.pixels.shape[:2] == (40, 60), (fmt, o)
        assert np.abs(shown.pixels[..., 0].astype(float) - expect).mean() < 20, (fmt, o)  # displayed frame
        assert np.abs(stored.pixels[..., 0].astype(float) - arr[..., 0]).mean() < 20, (fmt, o)  # stored frame
        assert shown.stored_size == (60, 40) and shown.orientation_applied


def test_an_oriented_tiff_pair_is_estimated_in_the_displayed_frame(tmp_path, work):
    """Both images stored sideways with orientation 6: H is the one between the displayed images."""
    from PIL import Image

    H_true = np.array(json.loads((PAIR / "truth.json").read_text())["H"])
    for k in ("a", "b"):
        img = cv2.imread(str(work / f"{k}.png"), cv2.IMREAD_GRAYSCALE)
        exif = Image.Exif()
        exif[0x0112] = 6
        # Stored turned a quarter anticlockwise, so that orientation 6 shows the original.
        Image.fromarray(np.rot90(img, k=1).copy()).save(tmp_path / f"{k}.tif", exif=exif.tobytes())
    code, out, err = homog("estimate", tmp_path / "a.tif", tmp_path / "b.tif", "--json", "--no-escalate")
    assert code == 0, err
    d = json.loads(out)
    assert d["images"]["a"]["stored_size"] == [480, 640] and d["images"]["a"]["size"] == [640, 480]
    from homog_cli.geometry import corner_error

    assert corner_error(np.array(d["H"]), H_true, 640, 480) < 0.1  # measured 0.01 px


@pytest.mark.slow
def test_noise_and_tiny_images_are_no_estimate_not_a_bug(work):
    code, _, err = homog("estimate", work / "noise1.png", work / "noise2.png", "--no-escalate")
    assert code == 1 and "0 matches" in one_line_error(err)
    code, out, err = homog("match", work / "noise1.png", work / "noise2.png")
    assert code == 0 and out.strip() == "x_a,y_a,x_b,y_b,score"
    code, _, err = homog("stitch", work / "noise1.png", work / "noise2.png", "-o", work / "p.png", "--no-escalate")
    assert code == 1 and "connect to no other" in one_line_error(err)
    for small in ("tiny.png", "line.png"):
        code, _, err = homog("estimate", work / small, work / "a.png")
        assert code == 1 and "too small to have features" in one_line_error(err)


@pytest.mark.slow
def test_corrupt_and_sparse_jpegs_are_refused(work, tmp_path):
    img = cv2.imread(str(work / "a.png"))
    data = cv2.imencode(".jpg", img)[1].tobytes()
    (tmp_path / "half.jpg").write_bytes(data[: len(data) // 2] + b"\xff\xd9")  # cut, and closed again
    code, _, err = homog("estimate", tmp_path / "half.jpg", work / "b.png")
    assert code == 2 and "corrupt JPEG data" in one_line_error(err)
    # libjpeg's own warning is quoted once inside homog's line, never printed as a line of its own.
    assert err.count("Corrupt JPEG data:") == 1 and len(err.strip().splitlines()) == 1, err
    small = bytearray(cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))[1].tobytes())
    sof = small.find(b"\xff\xc0")
    small[sof + 5:sof + 9] = struct.pack(">HH", 9000, 9000)  # declares 9000x9000 over 64x48 of data
    (tmp_path / "sparse.jpg").write_bytes(bytes(small))
    t = time.perf_counter()
    code, _, err = homog("estimate", tmp_path / "sparse.jpg", work / "b.png")
    assert code == 2 and "holds" in one_line_error(err) and time.perf_counter() - t < 10  # decoded: 3.5 s, 840 MB
    good = cv2.imencode(".jpg", img)[1].tobytes()
    (tmp_path / "good.jpg").write_bytes(good)
    code, _, err = homog("estimate", tmp_path / "good.jpg", work / "b.png", "--no-escalate")
    assert code == 0, err


def test_unreadable_exif_is_reported_once(work, tmp_path):
    data = cv2.imencode(".jpg", cv2.imread(str(work / "a.png")))[1].tobytes()
    app1 = b"Exif\x00\x00" + np.random.default_rng(1).integers(0, 255, 200, dtype=np.uint8).tobytes()
    seg = b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1
    (tmp_path / "x.jpg").write_bytes(data[:2] + seg + data[2:])
    code, _, err = homog("estimate", tmp_path / "x.jpg", work / "b.png", "--no-escalate")
    assert code == 0
    assert err.count("unreadable EXIF block") == 1 and "UserWarning" not in err


# ----------------------------------------------------------------------------- numbers and files
def test_far_points_and_extreme_values_are_refused(work, tmp_path):
    rng = np.random.default_rng(2)
    src = rng.uniform(0, 600, (60, 2))
    rows = np.hstack([src, src + 5.0])
    rows[7, 0] = 1e12
    np.savetxt(tmp_path / "far.csv", rows, delimiter=",", header="x_a,y_a,x_b,y_b", comments="")
    code, _, err = homog("fit", tmp_path / "far.csv")
    assert code == 2 and "beyond" in one_line_error(err)
    for flag, value in (("--threshold", "1e-300"), ("--max-iters", str(2**63)), ("--max-features", "99999999999")):
        code, _, err = homog("estimate", work / "a.png", work / "b.png", flag, value)
        assert code == 2, (flag, err)
        one_line_error(err)
    for text in ('[matching]\nguided = "false"\n', "[quality]\nmin_inliers = -1\n"):
        (tmp_path / "c.toml").write_text(text)
        code, _, err = homog("estimate", work / "a.png", work / "b.png", "--config", tmp_path / "c.toml")
        assert code == 2
        one_line_error(err)


def test_reads_are_capped_before_they_happen(tmp_path):
    big = tmp_path / "big.csv"
    with open(big, "wb") as fh:  # sparse: 3 GiB declared, nothing on disk
        fh.truncate(3 * 1024**3)
    code, _, err = homog("fit", big)
    assert code == 2 and "reads at most" in one_line_error(err)
    with open("/dev/zero", "rb") as zero:
        code, _, err = homog("fit", "-", stdin=zero, timeout=60)
    assert code == 2 and "binary data" in one_line_error(err)
    hdr = np.lib.format.header_data_from_array_1_0(np.zeros((2, 4)))
    hdr["shape"] = (10**11, 4)
    with open(tmp_path / "huge.npy", "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, hdr)
        fh.write(b"\0" * 64)
    code, _, err = homog("fit", tmp_path / "huge.npy")
    assert code == 2 and "truncated or corrupt" in one_line_error(err)


def test_negated_h_warps_as_h(work, tmp_path):
    H = np.array(json.loads((PAIR / "truth.json").read_text())["H"])
    np.savetxt(tmp_path / "neg.txt", -H)
    code, _, err = homog("warp", work / "a.png", "--H", tmp_path / "neg.txt", "-o", tmp_path / "w.png",
                         "--ref", work / "b.png")
    assert code == 0, err
    alpha = cv2.imread(str(tmp_path / "w.png"), cv2.IMREAD_UNCHANGED)[..., 3]
    assert (alpha > 0).mean() > 0.5  # measured 0.96 (was 0: everything "behind the camera")


def test_outputs_may_not_overwrite_inputs(work, tmp_path):
    shutil.copy(work / "a.png", tmp_path / "a.png")
    np.savetxt(tmp_path / "H.txt", np.eye(3))
    code, _, err = homog("warp", tmp_path / "a.png", "--H", tmp_path / "H.txt", "-o", tmp_path / "a.png")
    assert code == 2 and "would destroy" in one_line_error(err)
    code, _, err = homog("estimate", tmp_path / "a.png", work / "b.png", "--overlay", str(tmp_path / "." / "a.png"))
    assert code == 2 and "would destroy" in one_line_error(err)


def test_stdout_on_a_full_disk_is_exit_1(work):
    with open("/dev/full", "w") as full:
        code, _, err = homog("estimate", work / "a.png", work / "b.png", "--no-escalate", stdout=full)
    assert code == 1 and "No space left" in one_line_error(err)


def test_a_closed_pipe_is_exit_0_and_quiet(work):
    # `homog estimate --json | head -c 0`: the reader wanted nothing more; no error, no traceback.
    cmd = [sys.executable, "-m", "homog_cli.cli", "estimate", str(work / "a.png"), str(work / "b.png"), "--json",
           "--no-escalate"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader goes away before homog writes: its write meets EPIPE
    err = p.stderr.read().decode()
    assert p.wait(timeout=240) == 0, err
    assert "Traceback" not in err and "error" not in err, err


def test_synth_refusals_leave_no_folder(tmp_path):
    for args in (["--width", "5"], ["--views", "40"], ["--grid", "30x30"], ["--distortion", "-0.9"]):
        out = tmp_path / "s"
        code, _, err = homog("synth", "-o", out, *args)
        assert code == 2 and not out.exists(), args
        one_line_error(err)


# ----------------------------------------------------------------------------- manifests and batches
def _manifest(path, rows, header="id,a,b"):
    path.write_text(header + "\n" + "".join(",".join(r) + "\n" for r in rows))
    return path


@pytest.mark.slow
def test_bad_manifests_are_exit_2(work, tmp_path):
    cases = {
        "missing.csv": "id,a,b\nx,a.png\n",
        "nul.csv": "id,a,b\nx,a\x00.png,b.png\n",
        "long.csv": "id,a,b\nx," + "a" * 131072 + ",b.png\n",
        "empty.csv": "id,a,b,truth\n",
    }
    for name, text in cases.items():
        (work / name).write_text(text)
        code, _, err = homog("batch", work / name, "-o", tmp_path / name)
        assert code == 2, (name, err)
        one_line_error(err)
    code, _, err = homog("eval", work / "empty.csv")
    assert code == 2 and "no pairs" in one_line_error(err)
    (work / "bom.csv").write_text("\ufeffid,a,b\nx,a.png,b.png\n", encoding="utf-8")
    code, _, err = homog("batch", work / "bom.csv", "-o", tmp_path / "bom", "--no-escalate")
    assert code == 0, err


@pytest.mark.slow
def test_eval_reads_truth_first_and_points_from_the_manifests_folder(work, tmp_path):
    (work / "bad_truth.json").write_text("{not json")
    _manifest(work / "badtruth.csv", [["x", "a.png", "b.png", "bad_truth.json"]], "id,a,b,truth")
    t = time.perf_counter()
    code, _, err = homog("eval", work / "badtruth.csv")
    assert code == 2 and "bad_truth.json" in one_line_error(err) and time.perf_counter() - t < 20
    H = np.array(json.loads((PAIR / "truth.json").read_text())["H"])
    pts = np.random.default_rng(0).uniform(50, 500, (30, 2))
    from homog_cli.geometry import apply_homography

    np.savetxt(work / "val.csv", np.hstack([pts, apply_homography(H, pts)]), delimiter=",",
               header="x_a,y_a,x_b,y_b", comments="")
    shutil.copy(PAIR / "truth.json", work / "truth.json")
    _manifest(work / "pts.csv", [["x", "a.png", "b.png", "truth.json", "val.csv"]], "id,a,b,truth,points")
    code, out, err = homog("eval", work / "pts.csv", "--json", "--no-escalate", cwd=tmp_path)  # another folder
    assert code == 0, err
    assert json.loads(out)["pairs"]["homog"][0]["point_error"] < 0.1


@pytest.mark.slow
def test_another_manifests_resume_is_refused_and_loses_nothing(work, tmp_path):
    _manifest(work / "mA.csv", [["A1", "a.png", "b.png"]])
    _manifest(work / "mB.csv", [["B1", "b.png", "a.png"]])
    out = tmp_path / "out"
    assert homog("batch", work / "mA.csv", "-o", out, "--no-escalate")[0] == 0
    code, _, err = homog("batch", work / "mB.csv", "-o", out, "--resume", "--no-escalate")
    assert code == 2 and "another manifest" in one_line_error(err)
    ids = [json.loads(line)["id"] for line in (out / "results.ndjson").read_text().splitlines()]
    assert ids == ["A1"]


@pytest.mark.slow
def test_a_second_batch_on_the_same_folder_is_refused(work, tmp_path):
    rows = [[f"p{i}", "a.png", "b.png"] for i in range(6)]
    _manifest(work / "m6.csv", rows)
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "homog_cli.cli", "batch", str(work / "m6.csv"), "-o", str(out),
                              "--no-escalate"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / ".homog.lock").exists():
        time.sleep(0.05)
    time.sleep(0.3)
    code, _, err = homog("batch", work / "m6.csv", "-o", out, "--resume", "--no-escalate")
    first.communicate(timeout=240)
    assert first.returncode == 0
    assert code == 2 and f"pid {first.pid}" in one_line_error(err)


@pytest.mark.slow
def test_a_full_disk_leaves_complete_lines_and_exit_1(work, tmp_path):
    rows = [[f"p{i}", "a.png", "b.png"] for i in range(4)]
    _manifest(work / "m4.csv", rows)
    out = tmp_path / "out"
    out.mkdir()
    # 4 KiB per file: a record is ~2.5 KB, so the second line does not fit.
    code, _, err = homog("batch", work / "m4.csv", "-o", out, "--no-escalate", shell_prefix="ulimit -f 4")
    assert code == 1, err
    line = one_line_error(err)
    assert "cannot write" in line and "--resume" in line
    text = (out / "results.ndjson").read_text()
    assert text.endswith("\n") and all(json.loads(x) for x in text.splitlines())  # no torn line
    code, _, err = homog("batch", work / "m4.csv", "-o", out, "--resume", "--no-escalate")
    assert code == 0, err
    assert len((out / "results.ndjson").read_text().splitlines()) == 4


@pytest.mark.slow
def test_a_pair_that_kills_the_single_worker_is_recorded(work, tmp_path):
    _manifest(work / "m3.csv", [["c1", "a.png", "b.png"], ["c2", "b.png", "a.png"], ["c3", "a.png", "b.png"]])
    env = dict(os.environ, HOMOG_FAULT_CRASH_ID="c2")
    code, _, err = homog("batch", work / "m3.csv", "-o", tmp_path / "out", "--no-escalate", env=env)
    assert code == 1 and "--retry-failed reruns the 1" in one_line_error(err) and "resource_tracker" not in err
    assert "1 pair(s): the worker process died on this pair twice: c2" in err
    recs = {json.loads(x)["id"]: json.loads(x) for x in (tmp_path / "out" / "results.ndjson").read_text().splitlines()}
    assert recs["c1"]["status"] == recs["c3"]["status"] == "ok" and recs["c2"]["status"] == "failed"


@pytest.mark.slow
def test_sigterm_leaves_no_temporary_file(tmp_path):
    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", "homog_cli.cli", "synth", "-o", str(out), "--count", "40",
                             "--width", "1600", "--height", "1200"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out.exists() and len(list(out.glob("*/a.png"))) >= 1):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    assert not [p for p in out.rglob("*") if ".tmp" in p.name or p.name.startswith(".homog")], list(out.rglob("*"))


@pytest.mark.slow
def test_dask_addresses_are_refused_in_seconds(work, tmp_path):
    pytest.importorskip("distributed", reason="dask.distributed is the dask extra")
    _manifest(work / "md.csv", [["d1", "a.png", "b.png"]])
    code, _, err = homog("batch", work / "md.csv", "-o", tmp_path / "o1", "--scheduler", "nonsense")
    assert code == 2 and "neither a scheduler file" in one_line_error(err) and not (tmp_path / "o1").exists()
    t = time.perf_counter()
    code, _, err = homog("batch", work / "md.csv", "-o", tmp_path / "o2", "--scheduler", "tcp://127.0.0.1:9")
    assert code == 2 and "cannot reach" in one_line_error(err) and time.perf_counter() - t < 30
    assert not (tmp_path / "o2").exists()


def test_a_refused_canvas_still_writes_the_report(work, tmp_path):
    code, _, err = homog("stitch", work / "a.png", work / "b.png", "-o", tmp_path / "p.png", "--report",
                         tmp_path / "r.json", "--max-pixels", "310000", "--no-escalate")
    assert code == 1 and "max_pixels" in one_line_error(err)
    assert json.loads((tmp_path / "r.json").read_text())["status"] == "failed"
    assert not (tmp_path / "p.png").exists()
