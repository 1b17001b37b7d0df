"""The rough edges a new user meets (issue 34), each through the real command line in a
subprocess: numbers the options print are accepted, every file written gets one "wrote" line,
progress counts what was asked for, summaries agree with the exit code, outputs keep the bands
and depth that came in. The georeferenced items are in ``test_geo.py``.
"""

from __future__ import annotations

import csv
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import SUITE

HOMOG = [sys.executable, "-m", "homog_cli.cli"]
PAIR = SUITE / "easy-0000"


def run(*args, cwd=None, timeout=300):
    r = subprocess.run([*HOMOG, *map(str, args)], capture_output=True, cwd=cwd, timeout=timeout)
    return r.returncode, r.stdout.decode(), r.stderr.decode()


def png_header(path) -> tuple[int, int, int, int]:
    """``(width, height, bit depth, colour type)`` of a PNG (colour type 0 grey, 2 RGB, 4 grey +
    alpha, 6 RGBA), read from its IHDR chunk."""
    data = Path(path).read_bytes()[:33]
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    w, h, depth, colour = struct.unpack(">IIBB", data[16:26])
    return w, h, depth, colour


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("newuser")
    for name in ("a.png", "b.png", "truth.json"):
        shutil.copy(PAIR / name, d / name)
    return d


def _manifest(folder: Path, rows: list[tuple], name="m.csv") -> Path:
    path = folder / name
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "a", "b"])
        w.writerows(rows)
    return path


# ----------------------------------------------------------------------------- 6: numbers as printed
def test_max_pixels_accepts_the_default_as_its_help_prints_it(work):
    code, _, err = run("estimate", work / "a.png", work / "b.png", "--max-pixels", "1e8", "-q")
    assert code == 0, err
    code, _, err = run("estimate", work / "a.png", work / "b.png", "--max-pixels", "2.5")
    assert code == 2 and "--max-pixels" in err and "whole number" in err, err


# ----------------------------------------------------------------------------- 9: one "wrote" rule
def test_every_file_written_gets_one_wrote_line_on_stderr_and_quiet_silences_it(work, tmp_path):
    code, out, err = run("estimate", work / "a.png", work / "b.png", "-o", tmp_path / "r.json", "--overlay",
                         tmp_path / "ov.png", "--warped", tmp_path / "w.png")
    assert code == 0, err
    for name in ("r.json", "ov.png", "w.png"):
        assert err.count(f"homog: wrote {tmp_path / name}") == 1, err
    assert "wrote" not in out  # stdout carries results, not logs
    code, out, err = run("warp", work / "a.png", "--H", tmp_path / "r.json", "--ref", work / "b.png", "-o",
                         tmp_path / "w2.png", "-v")
    assert code == 0 and err.count("wrote") == 1 and "wrote" not in out, (out, err)
    code, out, err = run("warp", work / "a.png", "--H", tmp_path / "r.json", "--ref", work / "b.png", "-o",
                         tmp_path / "w3.png", "-q")
    assert code == 0 and "wrote" not in err + out and (tmp_path / "w3.png").is_file()


# ----------------------------------------------------------------------------- 4: bands and depth
@pytest.mark.parametrize("depth", [8, 16])
def test_grey_views_stitch_to_grey_with_alpha_at_their_depth(tmp_path, depth):
    from homog_cli.synthetic import render_strip

    strip = render_strip(2, "easy", rng=6, texture="astronaut")
    paths = []
    for k, img in enumerate(strip.images):
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if depth == 16:
            g = g.astype(np.uint16) * 257
        paths.append(tmp_path / f"v{k}.png")
        cv2.imwrite(str(paths[-1]), g)
    code, _, err = run("stitch", *paths, "-o", tmp_path / "pano.png", "--no-escalate")
    assert code == 0, err
    _, _, bits, colour = png_header(tmp_path / "pano.png")
    assert (bits, colour) == (depth, 4), (bits, colour)  # grey + alpha, not RGBA (issue 34.4)


# ----------------------------------------------------------------------------- 5: warp keeps its offset
def test_warp_into_its_own_canvas_says_the_offset_and_writes_a_world_file(work, tmp_path):
    code, out, err = run("warp", work / "a.png", "--H", work / "truth.json", "-o", tmp_path / "w.png", "--json",
                         "--world-file")
    assert code == 0, err
    d = json.loads(out)
    H_in = np.array(json.loads((work / "truth.json").read_text())["H"])
    H_out = np.array(d["H"])
    # The output's pixel (0, 0) is at ``offset`` in H's frame: H_out = T(-offset) @ H.
    T = np.array([[1, 0, -d["offset"][0]], [0, 1, -d["offset"][1]], [0, 0, 1.0]])
    M = T @ H_in
    assert np.allclose(H_out, M / M[2, 2], atol=1e-6)
    assert list(d["size"]) == list(png_header(tmp_path / "w.png")[:2])
    world = [float(x) for x in (tmp_path / "w.pgw").read_text().split()]
    assert world == pytest.approx([1, 0, 0, 1, d["offset"][0], d["offset"][1]], abs=1e-6)


# ----------------------------------------------------------------------------- 7, 10, 11, 15: batch
@pytest.mark.slow
def test_batch_summary_progress_and_skip_missing(work, tmp_path):
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(5).integers(0, 255, (480, 640), dtype=np.uint8))
    rows = [("p1", work / "a.png", work / "b.png"), ("p2", work / "a.png", work / "b.png"),
            ("bad", work / "a.png", noise), ("gone", work / "a.png", tmp_path / "missing.png")]
    m = _manifest(tmp_path, rows)
    out = tmp_path / "out"
    # A missing image refuses the manifest and offers --skip-missing (34.15).
    code, _, err = run("batch", m, "-o", f"{out}/", "--no-escalate")
    assert code == 2 and "--skip-missing" in err and "missing.png" in err, err
    code, so, err = run("batch", m, "-o", f"{out}/", "--no-escalate", "--skip-missing")
    assert code == 1, err
    assert "//" not in so + err  # -o out/ joins paths once (34.11)
    assert "4 pair(s): 2 solved, 2 failed (4 run now, 0 recorded before)" in so, so
    assert f"homog: wrote {out / 'results.ndjson'} (4 record(s))" in err, err
    assert "batch: 4/4 pairs" in err, err
    # The grouping says the record's own numbers, never its template (34.7).
    assert " N " not in err and "only N" not in err, err
    recs = {r["id"]: r for r in map(json.loads, (out / "results.ndjson").read_text().splitlines())}
    assert recs["gone"]["status"] == "failed" and recs["gone"]["missing"] is True and recs["gone"]["H"] is None
    assert "no such file" in recs["gone"]["error"]
    # Resume: the count includes what was recorded, stdout agrees with the exit code (34.10, 34.11).
    shutil.copy(work / "b.png", tmp_path / "missing.png")
    code, so, err = run("batch", m, "-o", out, "--no-escalate", "--skip-missing", "--resume")
    assert code == 1, err  # "bad" is still failed
    assert "4 pair(s): 3 solved, 1 failed (1 run now, 3 recorded before)" in so, so
    assert "batch: 4/4 pairs" in err and "(3 recorded before)" in err, err
    assert "1 of 4 pair(s) failed" in err


def test_failure_groups_name_the_numbers_of_the_records():
    from homog_cli.batch import failure_label

    assert failure_label(["only 7 inliers (at least 12 needed)"]) == "only 7 inliers"
    assert failure_label(["only 5 inliers (x)", "only 9 inliers (y)"]) == "only 5-9 inliers"


@pytest.mark.slow
def test_eval_counts_pairs_per_estimator_and_clips_reasons_at_a_phrase(tmp_path):
    rows = [(f"easy-{k:04d}", SUITE / f"easy-{k:04d}" / "a.png", SUITE / f"easy-{k:04d}" / "b.png",
             SUITE / f"easy-{k:04d}" / "truth.json") for k in (0, 4)]
    m = tmp_path / "m.csv"
    with open(m, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "a", "b", "truth"])
        w.writerows(rows)
    code, _, err = run("eval", m, "--estimators", "homog,opencv-magsac", "--no-escalate", "--workers", "1")
    assert code == 0, err
    lines = [x for x in err.splitlines() if "pairs," in x]
    assert lines and all("/2 pairs" in x for x in lines), err  # never 6/6 (pairs x estimators, 34.10)
    from homog_cli.evaluation.reports import clip_phrase

    long = "no overlap found: ASIFT at 320 px: 60 matches, 6 inliers; at 640 px: 80 matches, 7 inliers, " * 3
    cut = clip_phrase(long)
    assert cut.endswith(" …") and not cut[:-2].rstrip().endswith((",", ";")) and len(cut) <= 122


# ----------------------------------------------------------------------------- 10, 14, 11: stitch
def test_stitch_counts_each_pair_once_and_its_report_has_sizes_and_reasons(tmp_path):
    from conftest import two_views_and_a_stranger

    paths = two_views_and_a_stranger(tmp_path)
    code, so, err = run("stitch", *paths, "-o", tmp_path / "p.png", "--partial", "--report", tmp_path / "r.json")
    assert code == 0, err
    counts = [x.split("stitch: ")[1].split(" pairs")[0] for x in err.splitlines() if "stitch: " in x]
    assert counts and all(c.split("/")[1] == "3" for c in counts), err  # 3 pairs, escalated or not
    # The skipped line gives the reason the plain error gives (34.11).
    skipped = [x for x in err.splitlines() if "skipped" in x and "v2.png" in x]
    assert skipped and "best pair with" in skipped[0] and "inliers" in skipped[0], err
    d = json.loads((tmp_path / "r.json").read_text())
    assert isinstance(d["canvas"], list) and len(d["canvas"]) == 2  # [w, h] like every size (34.14)
    assert list(d["canvas"]) == list(png_header(tmp_path / "p.png")[:2])
    failed = [p for p in d["pairs"] if p["verdict"] == "failed"]
    assert failed and all(p.get("reasons") for p in failed)


# ----------------------------------------------------------------------------- 12: messages
def test_messages_name_where_things_live(work, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[pipeline]\nguided = true\n")
    code, _, err = run("estimate", work / "a.png", work / "b.png", "--config", cfg)
    assert code == 2 and "[matching]" in err, err
    code, out, _ = run("synth", "--help")
    assert code == 0 and "reference.tif" in out and "geo-NNNN.png" in out, out
    code, _, err = run("demo", "--preset", "extreme", "-o", tmp_path / "demo")
    assert code == 0 and "an extreme" in err + _ and "a extreme" not in err + _, err


# ----------------------------------------------------------------------------- 13: report charts
@pytest.mark.slow
def test_report_without_truth_does_not_call_the_bounds_a_success_rate(work, tmp_path):
    m = _manifest(tmp_path, [("p1", work / "a.png", work / "b.png")])
    out = tmp_path / "out"
    code, _, err = run("batch", m, "-o", out, "--no-escalate")
    assert code == 0, err
    code, _, err = run("report", out, "-o", tmp_path / "r.html")
    assert code == 0, err
    page = (tmp_path / "r.html").read_text()
    pytest.importorskip("matplotlib")
    assert 'aria-label="error bounds"' in page and 'aria-label="success rate"' not in page
    assert "without a value" not in page and "0 pairs without" not in page


# ----------------------------------------------------------------------------- 16: install line
def test_readme_quick_start_installs_in_a_virtual_environment():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert "python3 -m venv" in quick and "PEP 668" in quick


# ----------------------------------------------------------------------------- 8, 11: one reason, said once
@pytest.mark.parametrize("preset", ["default", "fast"])
def test_unrelated_images_fail_with_one_reason_said_once(work, tmp_path, preset):
    other = sorted(p for p in SUITE.iterdir() if p.is_dir() and p.name.startswith("medium"))[0] / "a.png"
    code, _, err = run("estimate", work / "a.png", other, "--config", preset)
    assert code == 1, err
    line = [x for x in err.splitlines() if x.startswith("homog: error:")]
    assert len(line) == 1 and "no overlap found between" in line[0], err
    assert "n_features_a" not in line[0] and line[0].count("(best:") == 1, line[0]
