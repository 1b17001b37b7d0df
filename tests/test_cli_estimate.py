import json
import struct
import zlib

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.geometry import corner_error
from homog_cli.synthetic import render_scene, scene_seed


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    scene = render_scene("medium", rng=scene_seed(21, 0))
    cv2.imwrite(str(d / "a.png"), scene.image_a)
    cv2.imwrite(str(d / "b.png"), scene.image_b)
    return scene, d / "a.png", d / "b.png"


def _one_line_error(res, code, needle):
    assert res.exit_code == code, (res.exit_code, res.output)
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], res.stderr
    assert "Traceback" not in res.stderr


def test_estimate_json_and_artefacts(pair_files, tmp_path):
    scene, a, b = pair_files
    outs = {k: tmp_path / f"{k}.png" for k in ("draw", "overlay", "warped")}
    res = CliRunner().invoke(main, ["estimate", str(a), str(b), "--json", "-o", str(tmp_path / "r.json"),
                                    "--draw-matches", str(outs["draw"]), "--overlay", str(outs["overlay"]),
                                    "--warped", str(outs["warped"])])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)  # stdout is pure JSON
    assert d == json.loads((tmp_path / "r.json").read_text())
    assert corner_error(np.array(d["H"]), scene.H, 640, 480) < 0.04  # measured 0.0128
    assert d["verdict"] == "ok" and d["config"]["robust"]["threshold"] == 3.0 and d["seed"] == 0
    for p in outs.values():
        img = cv2.imread(str(p))
        assert img is not None and img.size > 0
    warped = cv2.imread(str(outs["warped"]))
    assert warped.shape == scene.image_b.shape
    # The warped picture of a lines up with b where both have content.
    mask = warped.sum(axis=2) > 0
    diff = np.abs(warped.astype(int) - scene.image_b.astype(int))[mask].mean()
    assert diff < 25


def test_estimate_human_summary(pair_files):
    _, a, b = pair_files
    res = CliRunner().invoke(main, ["estimate", str(a), str(b), "--no-escalate"])
    assert res.exit_code == 0 and "verdict: ok" in res.stdout and "# maps a to b" in res.stdout
    # The H block is aligned and pasteable: valid JSON (and Python) after "H = ", the same numbers
    # as --json to the 10 significant digits printed.
    block = res.stdout.split("# maps a to b")[0].split("H = ", 1)[1]
    rows = res.stdout.splitlines()[:3]
    assert rows[0].startswith("H = [[") and len({row.index(",") for row in rows}) == 1  # columns line up
    H_text = np.array(json.loads(block))
    H_json = np.array(json.loads(CliRunner().invoke(main, ["estimate", str(a), str(b), "--no-escalate",
                                                           "--json"]).stdout)["H"])
    assert np.allclose(H_text, H_json, rtol=1e-9, atol=1e-12)


def _png_with_header(width, height):
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = lambda t, data: struct.pack(">I", len(data)) + t + data + struct.pack(">I", zlib.crc32(t + data))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 10)) + chunk(b"IEND", b"")


def test_estimate_bad_inputs(pair_files, tmp_path):
    _, a, b = pair_files
    r = CliRunner()
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(a.read_bytes()[:5000])
    text = tmp_path / "text.png"
    text.write_text("not an image")
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(_png_with_header(100_000, 100_000))
    out = tmp_path / "r.json"
    cases = [(tmp_path / "missing.png", "no such file"), (empty, "empty"), (trunc, "cut short"),
             (text, "not an image"), (tmp_path, "folder"), (bomb, "header declares")]
    for bad, needle in cases:
        res = r.invoke(main, ["estimate", str(bad), str(b), "-o", str(out)])
        _one_line_error(res, 2, needle)
        assert str(bad.name) in res.stderr or str(bad) in res.stderr
        assert not out.exists()


def test_estimate_textureless_is_exit_1(tmp_path):
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((200, 300), 120, np.uint8))
    out = tmp_path / "r.json"
    res = CliRunner().invoke(main, ["estimate", str(flat), str(flat), "-o", str(out), "--overlay",
                                    str(tmp_path / "o.png")])
    _one_line_error(res, 1, "features")
    assert not out.exists() and not (tmp_path / "o.png").exists()


def test_match_writes_the_csv_fit_reads(pair_files, tmp_path):
    scene, a, b = pair_files
    csv = tmp_path / "m.csv"
    res = CliRunner().invoke(main, ["match", str(a), str(b), "-o", str(csv)])
    assert res.exit_code == 0, res.output
    assert csv.read_text().splitlines()[0] == "x_a,y_a,x_b,y_b,score"
    res = CliRunner().invoke(main, ["fit", str(csv), "--json"])
    assert corner_error(np.array(json.loads(res.stdout)["H"]), scene.H, 640, 480) < 0.3  # measured 0.101


def test_demo(tmp_path):
    out = tmp_path / "demo"
    res = CliRunner().invoke(main, ["demo", "-o", str(out)])
    assert res.exit_code == 0, res.output
    for name in ("a.png", "b.png", "overlay.png", "stitched.png", "result.json"):
        assert (out / name).stat().st_size > 0
    d = json.loads((out / "result.json").read_text())
    assert d["corner_error"] < 0.07 and d["verdict"] == "ok"  # measured 0.021
    pano = cv2.imread(str(out / "stitched.png"), cv2.IMREAD_UNCHANGED)
    assert pano.shape[2] == 4 and (pano[..., 3] == 255).mean() > 0.3
