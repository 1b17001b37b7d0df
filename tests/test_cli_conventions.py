"""Command-line conventions: -o by extension and '-', round trips between commands, point files,
capped match drawings, RGBA warps, eval's per-pair table, JUnit properties and plots."""

import csv
import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.geometry import apply_homography, corner_error

from conftest import SUITE


@pytest.fixture(scope="module")
def pair():
    with open(SUITE / "manifest.csv", newline="") as fh:
        row = next(csv.DictReader(fh))
    truth = np.asarray(json.loads((SUITE / row["truth"]).read_text())["H"])
    return str(SUITE / row["a"]), str(SUITE / row["b"]), truth


def test_estimate_output_follows_the_extension_and_dash_is_stdout(pair, tmp_path):
    a, b, truth = pair
    for ext in ("json", "txt", "npy"):
        out = tmp_path / f"r.{ext}"
        res = CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "-o", str(out)])
        assert res.exit_code == 0, res.output
        H = (np.array(json.loads(out.read_text())["H"]) if ext == "json" else
             np.loadtxt(out) if ext == "txt" else np.load(out, allow_pickle=False))
        assert H.shape == (3, 3) and corner_error(H, truth, 640, 480) < 0.03  # measured 0.0094
    assert not (tmp_path / "-").exists()
    res = CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "-o", "-"])
    assert res.exit_code == 0 and json.loads(res.stdout)["verdict"] == "ok"  # stdout is only the JSON
    assert not __import__("pathlib").Path("-").exists()
    res = CliRunner().invoke(main, ["estimate", a, b, "-o", str(tmp_path / "res.png")])
    assert res.exit_code == 2 and ".json" in res.stderr and ".txt" in res.stderr and ".npy" in res.stderr
    assert not (tmp_path / "res.png").exists()


def test_estimate_txt_and_npy_feed_warp(pair, tmp_path):
    a, b, truth = pair
    for ext in ("txt", "npy"):
        h = tmp_path / f"H.{ext}"
        assert CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "-o", str(h)]).exit_code == 0
        out = tmp_path / f"w_{ext}.png"
        res = CliRunner().invoke(main, ["warp", a, "--H", str(h), "-o", str(out), "--ref", b])
        assert res.exit_code == 0, res.output
        assert cv2.imread(str(out), cv2.IMREAD_UNCHANGED).shape == (480, 640, 4)


def test_estimate_dash_pipes_into_json_load(pair):
    a, b, _ = pair
    est = subprocess.run([sys.executable, "-m", "homog_cli.cli", "estimate", a, b, "--no-escalate", "-o", "-"],
                         capture_output=True, timeout=300)
    assert est.returncode == 0
    check = subprocess.run([sys.executable, "-c", "import json, sys; print(json.load(sys.stdin)['verdict'])"],
                           input=est.stdout, capture_output=True, timeout=60)
    assert check.returncode == 0 and check.stdout.decode().strip() == "ok"


def test_match_npy_feeds_fit(pair, tmp_path):
    a, b, truth = pair
    m = tmp_path / "m.npy"
    assert CliRunner().invoke(main, ["match", a, b, "-o", str(m)]).exit_code == 0
    arr = np.load(m, allow_pickle=False)  # a real array, not CSV text behind a .npy name
    assert arr.ndim == 2 and arr.shape[1] == 5 and arr.dtype == np.float64
    res = CliRunner().invoke(main, ["fit", str(m), "--json"])
    assert res.exit_code == 0, res.output
    assert corner_error(np.array(json.loads(res.stdout)["H"]), truth, 640, 480) < 0.15  # measured 0.047
    tsv = tmp_path / "m.tsv"
    assert CliRunner().invoke(main, ["match", a, b, "-o", str(tsv)]).exit_code == 0
    assert "\t" in tsv.read_text().splitlines()[0]
    assert CliRunner().invoke(main, ["fit", str(tsv)]).exit_code == 0
    res = CliRunner().invoke(main, ["match", a, b, "-o", str(tmp_path / "m.json")])
    assert res.exit_code == 2 and ".npy" in res.stderr


def _points(rng, n=60):
    src = rng.uniform(0, 600, (n, 2))
    H = np.array([[1.05, 0.02, 7.0], [-0.03, 0.97, -4.0], [1e-5, 2e-5, 1.0]])
    return src, apply_homography(H, src), H


def test_fit_reads_headerless_whitespace_and_two_point_files(tmp_path, rng):
    src, dst, H = _points(rng)
    plain = tmp_path / "m.txt"
    np.savetxt(plain, np.hstack([src, dst]))  # no header, spaces
    res = CliRunner().invoke(main, ["fit", str(plain), "--json"])
    assert res.exit_code == 0, res.output
    assert corner_error(np.array(json.loads(res.stdout)["H"]), H, 600, 600) < 1e-6
    pa, pb = tmp_path / "a.txt", tmp_path / "b.csv"
    np.savetxt(pa, src)
    pb.write_text("x,y\n" + "".join(f"{float(x)!r},{float(y)!r}\n" for x, y in dst))
    res = CliRunner().invoke(main, ["fit", str(pa), str(pb), "--json"])
    assert res.exit_code == 0, res.output
    assert corner_error(np.array(json.loads(res.stdout)["H"]), H, 600, 600) < 1e-6
    np.savetxt(pa, src[:-1])
    res = CliRunner().invoke(main, ["fit", str(pa), str(pb)])
    assert res.exit_code == 2 and "same number" in res.stderr


def test_draw_matches_is_capped_and_says_so(pair, tmp_path):
    a, b, _ = pair
    out = tmp_path / "m.png"
    res = CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "--no-track", "--draw-matches", str(out),
                                    "--max-draw", "50"])
    assert res.exit_code == 0, res.output
    assert f"homog: wrote {out} (50 of " in res.stderr, res.stderr


def test_warped_is_rgba_like_warp(pair, tmp_path):
    a, b, _ = pair
    out = tmp_path / "w.png"
    assert CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "--warped", str(out)]).exit_code == 0
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640, 4) and 0 < (img[..., 3] > 0).mean() < 1


def test_stitch_and_warp_write_png_to_stdout(pair, tmp_path):
    a, b, _ = pair
    h = tmp_path / "H.txt"
    CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "-o", str(h)])
    res = CliRunner().invoke(main, ["warp", a, "--H", str(h), "-o", "-", "--ref", b])
    assert res.exit_code == 0
    img = cv2.imdecode(np.frombuffer(res.stdout_bytes, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (480, 640, 4)


def _manifest(tmp_path, n=3):
    with open(SUITE / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))[:n]
    path = tmp_path / "m.csv"
    path.write_text("id,a,b,truth\n" + "".join(f"{r['id']},{SUITE / r['a']},{SUITE / r['b']},{SUITE / r['truth']}\n"
                                              for r in rows))
    return path, rows


@pytest.mark.slow
def test_eval_lists_the_pairs_that_are_off_and_junit_carries_the_numbers(tmp_path):
    path, rows = _manifest(tmp_path)
    out = tmp_path / "out"
    assert CliRunner().invoke(main, ["batch", str(path), "-o", str(out), "--no-escalate"]).exit_code == 0
    results = out / "results.ndjson"
    recs = [json.loads(line) for line in results.read_text().splitlines()]
    # Plant an error: one pair's H moved by 20 px.
    recs[0]["H"] = (np.array(recs[0]["H"]) @ np.array([[1, 0, 20.0], [0, 1, 0], [0, 0, 1]])).tolist()
    results.write_text("".join(json.dumps(r) + "\n" for r in recs))
    junit = tmp_path / "e.xml"
    res = CliRunner().invoke(main, ["eval", str(path), "--results", str(results), "--junit", str(junit)])
    assert res.exit_code == 0, res.output
    assert "pairs off by more than 3 px" in res.stdout and recs[0]["id"] in res.stdout
    assert all(r["id"] not in res.stdout.split("failed:")[1] for r in recs[1:])
    res = CliRunner().invoke(main, ["eval", str(path), "--results", str(results), "--per-pair"])
    assert all(r["id"] in res.stdout for r in recs)
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    props = {p.get("name"): p.get("value") for p in cases[recs[0]["id"]].iter("property")}
    assert float(props["error_px"]) > 3 and float(props["threshold_px"]) == 3.0
    assert cases[recs[0]["id"]].find("failure") is not None


@pytest.mark.slow
@pytest.mark.parametrize("ext, magic", [("png", b"\x89PNG"), ("svg", b"<?xml"), ("pdf", b"%PDF")])
def test_eval_plots_by_extension(tmp_path, ext, magic):
    pytest.importorskip("matplotlib", reason="matplotlib is in the test extras (and the plot extra)")
    path, _ = _manifest(tmp_path, 2)
    out = tmp_path / "o"
    CliRunner().invoke(main, ["batch", str(path), "-o", str(out), "--no-escalate"])
    plot = tmp_path / f"curves.{ext}"
    res = CliRunner().invoke(main, ["eval", str(path), "--results", str(out / "results.ndjson"), "--plot", str(plot)])
    assert res.exit_code == 0, res.output
    assert plot.read_bytes().startswith(magic)
    if ext == "svg":
        text = plot.read_text()
        assert "2 pairs" in text and "AUC@3" in text and "log scale" in text
    bad = CliRunner().invoke(main, ["eval", str(path), "--results", str(out / "results.ndjson"), "--plot",
                                    str(tmp_path / "c.gif")])
    assert bad.exit_code == 2 and ".svg" in bad.stderr


def test_help_writes_defaults_one_way():
    # Either click's show_default or "[default: X]" taken from config.py: never a bare "[3.0]".
    import re

    bare = re.compile(r"\[(?!default: )[^\]]*\]")
    for name, cmd in main.commands.items():
        for p in cmd.params:
            if getattr(p, "help", None):
                assert not bare.search(p.help), (name, p.name, p.help)
    from homog_cli.config import Config

    threshold = next(p for p in main.commands["estimate"].params if p.name == "threshold")
    assert f"[default: {Config().robust.threshold}]" in threshold.help


def test_warp_reads_the_image_from_stdin(pair, tmp_path):
    a, b, _ = pair
    h = tmp_path / "H.txt"
    CliRunner().invoke(main, ["estimate", a, b, "--no-escalate", "-o", str(h)])
    with open(a, "rb") as fh:
        res = CliRunner().invoke(main, ["warp", "-", "--H", str(h), "-o", str(tmp_path / "w.png"), "--ref", b],
                                 input=fh.read())
    assert res.exit_code == 0, res.output
    assert cv2.imread(str(tmp_path / "w.png"), cv2.IMREAD_UNCHANGED).shape == (480, 640, 4)
    res = CliRunner().invoke(main, ["warp", "-", "--H", str(h), "-o", str(tmp_path / "x.png")], input=b"")
    assert res.exit_code == 2 and "stdin" in res.stderr
