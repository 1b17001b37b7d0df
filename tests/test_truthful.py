"""Results that never hide a failure: exit codes from the state of the results, failed JSON without
an H, explanations on stderr, progress, orphaned workers, internal errors. Each test runs the
command itself (CliRunner or a real process) and fails without the behaviour it names."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.batch import RESULTS_NAME
from homog_cli.cli import main

from conftest import SUITE


def _suite_rows(n):
    with open(SUITE / "manifest.csv", newline="") as fh:
        return list(csv.DictReader(fh))[:n]


def _manifest(folder: Path, rows, name="manifest.csv") -> Path:
    """A manifest in ``folder`` whose paths point into the committed suite (absolute)."""
    path = folder / name
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["id", "a", "b", "truth"])
        w.writeheader()
        for r in rows:
            w.writerow({k: (str(SUITE / r[k]) if k != "id" and r.get(k) else r.get(k, "")) for k in w.fieldnames})
    return path


@pytest.fixture(scope="module")
def failing_manifest(tmp_path_factory):
    """Two solvable pairs and two that fail (textureless images)."""
    d = tmp_path_factory.mktemp("truthful")
    flat = d / "flat.png"
    cv2.imwrite(str(flat), np.full((240, 320), 90, np.uint8))
    rows = _suite_rows(2)
    path = _manifest(d, rows)
    with open(path, "a", newline="") as fh:
        fh.write(f"flat-1,{flat},{flat},\nflat-2,{flat},{flat},\n")
    return path


@pytest.mark.slow
def test_batch_exit_code_is_the_state_of_the_results_also_on_resume(failing_manifest, tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["batch", str(failing_manifest), "-o", str(out), "--no-escalate"])
    assert res.exit_code == 1
    assert "flat-1" in res.stderr and "flat-2" in res.stderr
    # Failures grouped by reason; --retry-failed is not offered for what a rerun cannot change.
    assert "homog: 2 pair(s): " in res.stderr and "--retry-failed" not in res.stderr, res.stderr
    assert "a rerun with the same inputs and config gives the same answer" in res.stderr
    # Resuming runs nothing, but the file still holds two failed records: still exit 1, named.
    res = CliRunner().invoke(main, ["batch", str(failing_manifest), "-o", str(out), "--no-escalate", "--resume"])
    assert res.exit_code == 1, res.output
    # stdout's summary says the state the exit code reports (item 34.11: it said "0 failed").
    assert "2 failed (0 run now, 4 recorded before)" in res.stdout, res.stdout
    assert "flat-1" in res.stderr and "flat-2" in res.stderr
    # --retry-failed reruns exactly the failed pairs.
    res = CliRunner().invoke(main, ["batch", str(failing_manifest), "-o", str(out), "--no-escalate",
                                    "--retry-failed"])
    assert res.exit_code == 1 and "2 failed (2 run now, 2 recorded before)" in res.stdout
    recs = [json.loads(line) for line in (out / RESULTS_NAME).read_text().splitlines()]
    assert sorted(r["id"] for r in recs) == sorted(["flat-1", "flat-2"] + [r["id"] for r in _suite_rows(2)])


@pytest.mark.slow
def test_batch_refuses_to_overwrite_results_unless_asked(failing_manifest, tmp_path):
    out = tmp_path / "out"
    two = _manifest(tmp_path, _suite_rows(2), "two.csv")
    assert CliRunner().invoke(main, ["batch", str(two), "-o", str(out), "--no-escalate"]).exit_code == 0
    before = (out / RESULTS_NAME).read_text()
    res = CliRunner().invoke(main, ["batch", str(two), "-o", str(out), "--no-escalate"])
    assert res.exit_code == 2 and "--resume" in res.stderr and "--overwrite" in res.stderr
    assert (out / RESULTS_NAME).read_text() == before
    res = CliRunner().invoke(main, ["batch", str(two), "-o", str(out), "--no-escalate", "--overwrite"])
    assert res.exit_code == 0 and "2 pair(s): 2 solved, 0 failed (2 run now" in res.stdout


@pytest.mark.slow
def test_failed_records_and_failed_json_carry_no_H(failing_manifest, tmp_path):
    out = tmp_path / "out"
    CliRunner().invoke(main, ["batch", str(failing_manifest), "-o", str(out), "--no-escalate"])
    recs = {r["id"]: r for r in map(json.loads, (out / RESULTS_NAME).read_text().splitlines())}
    assert recs["flat-1"]["status"] == "failed" and recs["flat-1"].get("H") is None
    assert all(recs[r["id"]]["H"] is not None for r in _suite_rows(2))


def test_estimate_on_unrelated_views_says_null_and_keeps_the_candidates_in_attempts(tmp_path):
    from homog_cli.synthetic import render_scene, scene_seed

    a = render_scene("easy", rng=scene_seed(3, 0)).image_a
    b = render_scene("easy", rng=scene_seed(40, 0)).image_b  # another texture, another plane
    pa, pb = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(pa), a)
    cv2.imwrite(str(pb), b)
    out = tmp_path / "r.json"
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--no-escalate", "-o", str(out), "--json"])
    assert res.exit_code == 1, res.output
    for d in (json.loads(out.read_text()), json.loads(res.stdout)):
        assert d["verdict"] == "failed" and d["H"] is None
        with_candidate = [att for att in d["attempts"] if "H" in att]
        assert with_candidate and all(att["reasons"] for att in with_candidate)


def test_eval_refuses_results_of_another_manifest(failing_manifest, tmp_path):
    out = tmp_path / "out"
    CliRunner().invoke(main, ["batch", str(failing_manifest), "-o", str(out), "--no-escalate"])
    other = _manifest(tmp_path, _suite_rows(6)[3:], "other.csv")
    res = CliRunner().invoke(main, ["eval", str(other), "--results", str(out / RESULTS_NAME)])
    assert res.exit_code == 2, res.output
    assert "no record matches" in res.stderr and _suite_rows(6)[3]["id"] in res.stderr


def test_eval_names_missing_pairs_and_counts_them_failed(tmp_path):
    rows = _suite_rows(3)
    out = tmp_path / "out"
    two = _manifest(tmp_path, rows[:2], "two.csv")
    CliRunner().invoke(main, ["batch", str(two), "-o", str(out), "--no-escalate"])
    three = _manifest(tmp_path, rows, "three.csv")
    res = CliRunner().invoke(main, ["eval", str(three), "--results", str(out / RESULTS_NAME), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["missing"] == [rows[2]["id"]] and rows[2]["id"] in res.stderr
    assert d["summary"]["homog"]["failures"] == 1 and d["summary"]["homog"]["n"] == 3


def test_eval_refuses_a_manifest_without_truth(tmp_path):
    rows = [dict(r, truth="") for r in _suite_rows(2)]
    path = _manifest(tmp_path, rows)
    res = CliRunner().invoke(main, ["eval", str(path)])
    assert res.exit_code == 2 and "no truth" in res.stderr


def _tiff_declaring(path: Path, width: int, height: int) -> None:
    """A small valid deflate TIFF whose header then declares ``width x height`` (a bomb)."""
    from PIL import Image, TiffImagePlugin

    Image.fromarray(np.zeros((16, 16), np.uint8)).save(path, compression="tiff_adobe_deflate")
    with Image.open(path) as im:
        ifd = TiffImagePlugin.ImageFileDirectory_v2(prefix=im.tag_v2.prefix)
        for k, v in im.tag_v2.items():
            ifd[k] = v
    data = bytearray(path.read_bytes())
    # Patch ImageWidth (256) and ImageLength (257) in the first IFD, in place.
    little = data[:2] == b"II"
    order = "little" if little else "big"
    off = int.from_bytes(data[4:8], order)
    n = int.from_bytes(data[off:off + 2], order)
    for k in range(n):
        e = off + 2 + 12 * k
        tag = int.from_bytes(data[e:e + 2], order)
        if tag in (256, 257):
            typ = int.from_bytes(data[e + 2:e + 4], order)
            value = width if tag == 256 else height
            size = 2 if typ == 3 else 4
            data[e + 8:e + 8 + size] = value.to_bytes(size, order)
    path.write_bytes(bytes(data))


def test_a_tiff_bomb_is_refused_before_decoding(tmp_path):
    bomb = tmp_path / "bomb.tif"
    _tiff_declaring(bomb, 25000, 25000)
    b = tmp_path / "b.png"
    cv2.imwrite(str(b), np.zeros((32, 32), np.uint8))
    res = CliRunner().invoke(main, ["estimate", str(bomb), str(b)])
    assert res.exit_code == 2 and "25000x25000" in res.stderr and "max_pixels" in res.stderr


def _bigtiff(pages) -> bytes:
    """A BigTIFF (64-bit offsets) written by hand: one uncompressed 8-bit grey strip per page
    ``(width, height)``; the pixel data of a page declared larger than the file is absent."""
    import struct

    body = bytearray(b"II" + struct.pack("<HHHQ", 43, 8, 0, 16))
    for k, (w, h) in enumerate(pages):
        tags = [(256, 4, w), (257, 4, h), (258, 3, 8), (259, 3, 1), (262, 3, 1), (273, 16, 0), (277, 3, 1),
                (278, 4, h), (279, 16, w * h)]
        ifd_size = 8 + 20 * len(tags) + 8
        data_at = len(body) + ifd_size
        next_at = data_at + (w * h if w * h <= 4096 else 16) if k + 1 < len(pages) else 0
        body += struct.pack("<Q", len(tags))
        for tag, typ, val in tags:
            body += struct.pack("<HHQQ", tag, typ, 1, data_at if tag == 273 else val)
        body += struct.pack("<Q", next_at)
        body += bytes(min(w * h, 4096) if w * h <= 4096 else 16)
    return bytes(body)


@pytest.mark.parametrize("pages", [[(25000, 25000)], [(16, 16), (25000, 25000)]], ids=["bigtiff", "second-page"])
def test_a_bigtiff_or_a_large_later_page_is_refused_before_decoding(tmp_path, pages):
    small = tmp_path / "small.tif"
    small.write_bytes(_bigtiff([(16, 16)]))
    assert cv2.imread(str(small), cv2.IMREAD_UNCHANGED).shape == (16, 16)  # a BigTIFF OpenCV decodes
    bomb = tmp_path / "bomb.tif"
    bomb.write_bytes(_bigtiff(pages))
    res = CliRunner().invoke(main, ["estimate", str(bomb), str(small)])
    assert res.exit_code == 2 and "25000x25000" in res.stderr, res.stderr


def test_a_format_whose_header_cannot_be_checked_is_refused(tmp_path):
    # OpenCV decodes Radiance HDR; Pillow cannot read its header, so homog cannot check it first.
    hdr = tmp_path / "x.hdr"
    hdr.write_bytes(cv2.imencode(".hdr", np.ones((8, 8, 3), np.float32))[1].tobytes())
    assert cv2.imread(str(hdr), cv2.IMREAD_UNCHANGED) is not None
    b = tmp_path / "b.png"
    cv2.imwrite(str(b), np.zeros((32, 32), np.uint8))
    res = CliRunner().invoke(main, ["estimate", str(hdr), str(b)])
    assert res.exit_code == 2 and "check before decoding" in res.stderr


def test_warp_into_a_frame_never_draws_what_lies_behind_the_horizon(tmp_path):
    img = np.full((100, 200, 3), 200, np.uint8)
    src = tmp_path / "a.png"
    cv2.imwrite(str(src), img)
    # The horizon w = 0 is the column x = 100 of the source: its right half is behind the camera,
    # and a plain projective warp draws it mirrored at x < 200 of this 1000x300 output.
    H = np.array([[1.0, 0, 400], [0, 1.0, 150], [0, 0, 1.0]]) @ np.array([[1.0, 0, 0], [0, 1.0, 0], [-0.01, 0, 1.0]])
    hfile = tmp_path / "H.txt"
    np.savetxt(hfile, H)
    out = tmp_path / "w.png"
    res = CliRunner().invoke(main, ["warp", str(src), "--H", str(hfile), "-o", str(out), "--size", "1000x300"])
    assert res.exit_code == 0, res.output
    alpha = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)[..., 3]
    ys, xs = np.mgrid[0:300, 0:1000]
    lam = (np.linalg.inv(H)[2] @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])).reshape(300, 1000)
    plain = cv2.warpPerspective(np.full((100, 200), 255, np.uint8), H, (1000, 300), flags=cv2.INTER_NEAREST)
    assert (plain[lam <= 0] > 0).sum() > 1000  # without the guard, pixels from behind are drawn
    assert alpha[lam <= 0].max() == 0  # nothing drawn from behind the horizon
    assert (alpha[lam > 0] > 0).sum() > 1000  # the front half is drawn
    # Its own canvas is refused (unbounded), exit 1 and no file.
    out2 = tmp_path / "w2.png"
    res = CliRunner().invoke(main, ["warp", str(src), "--H", str(hfile), "-o", str(out2)])
    assert res.exit_code == 1 and "horizon" in res.stderr and not out2.exists()


def test_verbose_after_the_command_logs_each_stage(tmp_path):
    rows = _suite_rows(1)
    a, b = str(SUITE / rows[0]["a"]), str(SUITE / rows[0]["b"])
    res = CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "-v"])
    assert res.exit_code == 0, res.output
    assert "sift:" in res.stderr and "features" in res.stderr and "ms" in res.stderr
    quiet = CliRunner().invoke(main, ["estimate", a, b, "--no-escalate"])
    assert "sift:" not in quiet.stderr


def test_escalation_says_so_at_the_default_level(tmp_path, monkeypatch):
    # A verdict made suspect on purpose, and a cheap escalation detector (with the threshold of a
    # noticeable wait lowered to match), so that the test is fast.
    import homog_cli.pipeline.align

    monkeypatch.setattr(homog_cli.pipeline.align, "NOTICE_ESCALATION_S", 0.0)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[quality]\nsuspect_inliers = 1000000\n[pipeline]\nescalation = ['orb']\ntrack = false\n")
    rows = _suite_rows(1)
    res = CliRunner().invoke(main, ["estimate", str(SUITE / rows[0]["a"]), str(SUITE / rows[0]["b"]),
                                    "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    lines = [line for line in res.stderr.splitlines() if "escalated" in line]
    assert len(lines) == 1 and "orb" in lines[0] and " s," in lines[0], res.stderr
    assert "escalated" not in CliRunner().invoke(main, ["estimate", str(SUITE / rows[0]["a"]),
                                                        str(SUITE / rows[0]["b"]), "--config", str(cfg),
                                                        "-q"]).stderr


def test_batch_progress_lines_when_stderr_is_not_a_terminal(tmp_path):
    two = _manifest(tmp_path, _suite_rows(2), "two.csv")
    res = CliRunner().invoke(main, ["batch", str(two), "-o", str(tmp_path / "o"), "--no-escalate"])
    assert res.exit_code == 0 and "batch: 2/2 pairs" in res.stderr


def test_failed_stitch_explains_itself_and_still_writes_its_report(tmp_path):
    from conftest import two_views_and_a_stranger

    paths = two_views_and_a_stranger(tmp_path)
    report, pano = tmp_path / "report.json", tmp_path / "pano.png"
    res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(pano), "--report", str(report), "--no-escalate"])
    assert res.exit_code == 1, res.output
    assert not pano.exists()
    assert "--partial" in res.stderr and f"{paths[2]} connects to no other image (best pair with" in res.stderr
    d = json.loads(report.read_text())
    assert d["status"] == "failed" and d["unconnected"][0]["image"] == paths[2]
    assert len(d["pairs"]) == 3 and {p["verdict"] for p in d["pairs"]} >= {"ok"}


def test_an_internal_error_exits_3_and_asks_for_a_report(tmp_path, monkeypatch):
    import homog_cli.robust

    def broken(*args, **kwargs):
        raise ZeroDivisionError("planted")

    monkeypatch.setattr(homog_cli.robust, "find_homography", broken)
    m = tmp_path / "m.csv"
    m.write_text("x_a,y_a,x_b,y_b\n" + "".join(f"{i},{i * i % 7},{i + 1},{i * i % 7}\n" for i in range(10)))
    res = CliRunner().invoke(main, ["fit", str(m)])
    assert res.exit_code == 3
    assert "internal error, please report" in res.stderr and "--debug" in res.stderr


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry))
    return kids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc (Linux)")
def test_pool_workers_exit_when_the_batch_is_killed(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "homog_cli.cli", "batch", str(SUITE / "manifest.csv"), "-o",
                             str(out), "--workers", "2", "--no-escalate"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = out / RESULTS_NAME
    deadline = time.time() + 240
    while time.time() < deadline and not (results.exists() and results.read_text().count("\n") >= 1):
        time.sleep(0.2)
    workers = [k for k in _children(proc.pid)]
    assert workers, "no pool worker found"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.time() + 15
    alive = workers
    while time.time() < deadline and alive:
        time.sleep(0.25)
        alive = [w for w in alive if Path(f"/proc/{w}").exists()
                 and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    for w in alive:  # do not leave them behind if the test fails
        os.kill(w, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived their batch"
