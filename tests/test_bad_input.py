"""Bad input across every command, through the real CLI: the documented exit code, one line on
stderr naming the problem, no traceback, and no partial output file."""

import json
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.geometry import corner_error
from homog_cli.synthetic import render_scene, scene_seed


def _png_header(width, height):
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 8)) + chunk(b"IEND", b"")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    scene = render_scene("easy", rng=scene_seed(31, 0))
    a, b = d / "a.png", d / "b.png"
    cv2.imwrite(str(a), scene.image_a)
    cv2.imwrite(str(b), scene.image_b)
    (d / "empty.png").write_bytes(b"")
    (d / "trunc.png").write_bytes(a.read_bytes()[: a.stat().st_size // 3])
    (d / "text.png").write_text("hello")
    (d / "bomb.png").write_bytes(_png_header(60_000, 60_000))
    jpg = d / "a.jpg"
    cv2.imwrite(str(jpg), scene.image_a)
    (d / "trunc.jpg").write_bytes(jpg.read_bytes()[:2000])
    (d / "folder").mkdir()
    (d / "flat.png").write_bytes(cv2.imencode(".png", np.full((200, 260), 77, np.uint8))[1].tobytes())
    (d / "bad.toml").write_text("[robust]\nthreshold = 3\nnope = 1\n")
    (d / "badval.toml").write_text("[robust]\nthreshold = -2\n")
    (d / "notoml.toml").write_text("[robust\n")
    (d / "h2x2.txt").write_text("1 0\n0 1\n")
    (d / "hsing.txt").write_text("1 0 0\n2 0 0\n0 0 1\n")
    (d / "nan.csv").write_text("x_a,y_a,x_b,y_b\n1,2,3,4\nnan,2,3,4\n")
    (d / "short.csv").write_text("x_a,y_a,x_b,y_b\n1,2,3,4\n")
    (d / "head.csv").write_text("xa,ya,xb,yb\n1,2,3,4\n")
    return scene, d


CASES = [
    # (args, exit code, words in the one stderr line); {d} is the fixture folder
    (["estimate", "{d}/missing.png", "{d}/b.png"], 2, "no such file"),
    (["estimate", "{d}/empty.png", "{d}/b.png"], 2, "empty file"),
    (["estimate", "{d}/trunc.png", "{d}/b.png"], 2, "cut short"),
    (["estimate", "{d}/trunc.jpg", "{d}/b.png"], 2, "cut short"),
    (["estimate", "{d}/text.png", "{d}/b.png"], 2, "not an image"),
    (["estimate", "{d}/folder", "{d}/b.png"], 2, "is a folder"),
    (["estimate", "{d}/bomb.png", "{d}/b.png"], 2, "header declares"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--max-pixels", "1000"], 2, "max_pixels"),
    (["estimate", "{d}/flat.png", "{d}/flat.png"], 1, "features"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--config", "{d}/bad.toml"], 2, "'nope'"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--config", "{d}/badval.toml"], 2, "threshold"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--config", "{d}/notoml.toml"], 2, "TOML"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--config", "{d}/missing.toml"], 2, "no such"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--ratio", "2"], 2, "ratio"),
    (["estimate", "{d}/a.png", "{d}/b.png", "--bogus"], 2, "--bogus"),
    (["estimate", "{d}/a.png", "{d}/b.png", "-o", "{d}/nowhere/r.json"], 2, "does not exist"),
    (["estimate", "{d}/a.png", "{d}/b.png", "-o", "/proc/homog-x/r.json"], 2, "does not exist"),
    (["fit", "{d}/nan.csv"], 2, "NaN or inf"),
    (["fit", "{d}/short.csv"], 1, "too few correspondences: 1"),  # an estimate that cannot be made
    (["fit", "{d}/head.csv"], 2, "header"),
    (["warp", "{d}/a.png", "--H", "{d}/h2x2.txt", "-o", "{d}/w.png"], 2, "(3, 3)"),
    (["warp", "{d}/a.png", "--H", "{d}/hsing.txt", "-o", "{d}/w.png"], 2, "singular"),
    (["warp", "{d}/a.png", "--H", "{d}/missing.txt", "-o", "{d}/w.png"], 2, "no such"),
    (["stitch", "{d}/a.png", "-o", "{d}/p.png"], 2, "at least two"),
    (["synth", "-o", "{d}/s", "--preset", "impossible"], 2, "unknown preset"),
    (["batch", "{d}/missing.csv", "-o", "{d}/bo"], 2, "no such"),
    (["eval", "{d}/missing.csv"], 2, "no such"),
]


@pytest.mark.parametrize("args, code, needle", CASES, ids=[" ".join(c[0][:2]) + f" {i}" for i, c in enumerate(CASES)])
def test_bad_input(files, args, code, needle):
    _, d = files
    argv = [a.format(d=d) for a in args]
    outputs = [argv[i + 1] for i, a in enumerate(argv) if a in ("-o", "--output")]
    res = CliRunner().invoke(main, argv)
    assert res.exit_code == code, (res.exit_code, res.output)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert "Traceback" not in res.output
    for out in outputs:
        assert not __import__("pathlib").Path(out).is_file()


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback(files, where):
    # Without --debug the CLI turns the error into SystemExit(2); with it the library's own
    # exception propagates (CliRunner keeps it), wherever the flag is typed.
    from homog_cli.errors import InvalidInputError

    _, d = files
    args = ["estimate", str(d / "text.png"), str(d / "b.png")]
    argv = ["--debug", *args] if where == "before" else [*args, "--debug"]
    res = CliRunner().invoke(main, argv)
    assert isinstance(res.exception, InvalidInputError), repr(res.exception)
    plain = CliRunner().invoke(main, args)
    assert isinstance(plain.exception, SystemExit) and plain.exit_code == 2


@pytest.mark.parametrize("kind", ["16bit", "grey", "rgba", "palette"])
def test_image_kinds_are_accepted(files, tmp_path, kind):
    scene, d = files
    a = scene.image_a
    if kind == "16bit":
        img = a.astype(np.uint16) * 257
    elif kind == "grey":
        img = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    elif kind == "rgba":
        img = cv2.cvtColor(a, cv2.COLOR_BGR2BGRA)
    path = tmp_path / f"{kind}.png"
    if kind == "palette":
        # An 8-bit palette PNG written by hand: OpenCV expands it on reading.
        grey = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
        chunk = lambda t, b: struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))
        h, w = grey.shape
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)
        plte = bytes(v for i in range(256) for v in (i, i, i))
        raw = b"".join(b"\0" + grey[r].tobytes() for r in range(h))
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"PLTE", plte)
                         + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    else:
        cv2.imwrite(str(path), img)
    res = CliRunner().invoke(main, ["estimate", str(path), str(d / "b.png"), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    assert corner_error(np.array(json.loads(res.stdout)["H"]), scene.H, 640, 480) < 0.04  # measured 0.012-0.013


def test_identical_pair_is_identity(files):
    _, d = files
    res = CliRunner().invoke(main, ["estimate", str(d / "a.png"), str(d / "a.png"), "--json"])
    assert res.exit_code == 0
    assert corner_error(np.array(json.loads(res.stdout)["H"]), np.eye(3), 640, 480) < 1e-11  # measured 1.3e-13


def test_real_process_one_line_no_traceback(files):
    _, d = files
    proc = subprocess.run([sys.executable, "-m", "homog_cli.cli", "estimate", str(d / "bomb.png"), str(d / "b.png")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and "bomb.png" in proc.stderr
