"""The user's files are safe (issue 35): no symbolic link followed into a user's folder, only
homog's own pictures ever deleted, the page's data unbreakable by an id, records that resolve
from OUTDIR, huge declared rasters refused, signals acted on during long GDAL calls, resources
(memory, a file size limit) and damaged rasters as exit 1 and 2, never 3. Each case builds its
inputs on the fly and runs the real command line in a subprocess.
"""

from __future__ import annotations

import csv
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SUITE

HOMOG = [sys.executable, "-m", "homog_cli.cli"]
PAIR = SUITE / "easy-0000"


def run(*args, cwd=None, timeout=300, limits=None):
    """``homog ARGS``: ``(exit code, stdout, stderr)``; ``limits``: ``{resource: bytes}`` set in the
    child before it starts (``ulimit -v``, ``ulimit -f``)."""
    def pre():
        for res, value in (limits or {}).items():
            resource.setrlimit(res, (value, value))

    r = subprocess.run([*HOMOG, *map(str, args)], capture_output=True, cwd=cwd, timeout=timeout,
                       preexec_fn=pre if limits else None)
    return r.returncode, r.stdout.decode(), r.stderr.decode()


def one_line(err: str) -> str:
    lines = [x for x in err.splitlines() if x.startswith("homog: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _manifest(folder: Path, rows) -> Path:
    path = folder / "m.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "a", "b"])
        w.writerows(rows)
    return path


@pytest.fixture(scope="module")
def batch_dir(tmp_path_factory):
    """A finished batch of two pairs, its images in their own folder."""
    d = tmp_path_factory.mktemp("files")
    imgs = d / "images"
    imgs.mkdir()
    for name in ("a.png", "b.png"):
        shutil.copy(PAIR / name, imgs / name)
    m = _manifest(d, [("p1", "images/a.png", "images/b.png"), ("p2", "images/b.png", "images/a.png")])
    code, _, err = run("batch", m, "-o", d / "out", "--no-escalate", cwd=d)
    assert code == 0, err
    return d


def _user_folder(path: Path) -> dict:
    path.mkdir()
    files = {}
    for k in range(3):
        p = path / f"holiday-{k}.jpg"
        p.write_bytes(f"a user's photo {k}".encode())
        files[p.name] = p.read_bytes()
    return files


def _same(path: Path, files: dict) -> bool:
    return {p.name: p.read_bytes() for p in path.iterdir()} == files


# ----------------------------------------------------------------------------- 35.1, 35.3: the report's pictures
def test_the_report_never_writes_through_a_symlinked_pictures_folder(batch_dir, tmp_path):
    photos = tmp_path / "photos"
    files = _user_folder(photos)
    page = tmp_path / "report.html"
    (tmp_path / "report_files").symlink_to(photos, target_is_directory=True)
    code, _, err = run("report", batch_dir / "out", "-o", page)
    assert code == 2 and "symbolic link" in one_line(err), err
    assert _same(photos, files) and not page.exists()


@pytest.mark.slow
def test_the_report_deletes_only_the_pictures_it_wrote(batch_dir, tmp_path):
    # A browser's "save page, complete" makes "<name>_files/" too.
    saved = tmp_path / "Saved page_files"
    files = _user_folder(saved)
    page = tmp_path / "Saved page.html"
    for _ in range(2):  # the second run replaces the first's pictures
        code, _, err = run("report", batch_dir / "out", "-o", page)
        assert code == 0, err
    for name, data in files.items():
        assert (saved / name).read_bytes() == data
    ours = json.loads((saved / ".homog-pictures.json").read_text())["pictures"]
    assert len(ours) == 4 and not set(ours) & set(files)
    # The links are URLs: the folder's space is quoted.
    assert "Saved%20page_files/" in page.read_text()


@pytest.mark.slow
def test_an_id_with_a_script_comment_leaves_the_page_data_whole(tmp_path):
    for name in ("a.png", "b.png"):
        shutil.copy(PAIR / name, tmp_path / name)
    evil = "<!--<script>alert(1)</script>"
    m = _manifest(tmp_path, [(evil, "a.png", "b.png"), ("plain", "b.png", "a.png")])
    code, _, err = run("batch", m, "-o", tmp_path / "out", "--no-escalate")
    assert code == 0, err
    code, _, err = run("report", tmp_path / "out", "-o", tmp_path / "r.html")
    assert code == 0, err
    page = (tmp_path / "r.html").read_text()
    data = re.search(r'<script type="application/json" id=data>(.*?)</script>', page, re.S).group(1)
    assert "<" not in data  # every "<" escaped: neither "</script" nor "<!--" can change the parse
    assert {r["id"] for r in json.loads(data)} == {evil, "plain"}


# ----------------------------------------------------------------------------- 35.2, 35.5: batch's own files
def _one_pair(tmp_path: Path) -> tuple[Path, Path]:
    """A manifest of one pair and an empty OUTDIR for it."""
    for name in ("a.png", "b.png"):
        shutil.copy(PAIR / name, tmp_path / name)
    out = tmp_path / "out"
    out.mkdir()
    return _manifest(tmp_path, [("p1", "a.png", "b.png")]), out


def test_a_lock_planted_as_a_link_is_refused_and_its_target_untouched(tmp_path):
    m, out = _one_pair(tmp_path)
    precious = tmp_path / "thesis.txt"
    precious.write_text("three years of work")
    (out / ".homog.lock").symlink_to(precious)
    code, _, err = run("batch", m, "-o", out, "--no-escalate")
    assert code == 2 and "symbolic link" in one_line(err), err
    assert precious.read_text() == "three years of work"


def test_overlays_are_never_written_through_a_link_out_of_outdir(tmp_path):
    m, out = _one_pair(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "overlays").symlink_to(elsewhere, target_is_directory=True)
    code, _, err = run("batch", m, "-o", out, "--no-escalate", "--save-overlays")
    assert code == 2 and "symbolic link" in one_line(err), err
    assert list(elsewhere.iterdir()) == []


# ----------------------------------------------------------------------------- 35.7: records resolve from OUTDIR
def test_records_resolve_from_outdir_wherever_the_report_runs(batch_dir, tmp_path):
    recs = [json.loads(x) for x in (batch_dir / "out" / "results.ndjson").read_text().splitlines()]
    assert all(not os.path.isabs(r["a"]) and (batch_dir / "out" / r["a"]).is_file() for r in recs)
    code, _, err = run("report", batch_dir / "out", "-o", tmp_path / "r.html", cwd=tmp_path)
    assert code == 0, err
    assert "2 pair(s), 2 with pictures" in err and "missing" not in err, err


# ----------------------------------------------------------------------------- 35.9: seeds
@pytest.mark.parametrize("command", ["estimate", "stitch", "batch"])
def test_a_negative_seed_is_refused_not_turned_into_no_overlap(batch_dir, command):
    a, b = batch_dir / "images" / "a.png", batch_dir / "images" / "b.png"
    args = {"estimate": [a, b], "stitch": [a, b, "-o", batch_dir / "never.png"],
            "batch": [batch_dir / "m.csv", "-o", batch_dir / "never"]}[command]
    code, _, err = run(command, *args, "--seed=-1")
    assert code == 2 and "--seed" in one_line(err), err
    assert not (batch_dir / "never.png").exists() and not (batch_dir / "never").exists()


# ----------------------------------------------------------------------------- 35.6, 35.8: rasters, memory, disk
rasterio = pytest.importorskip("rasterio", reason="the geo extra (rasterio) is not installed: pip install '.[geo]'")


def _vrt(folder: Path, size: int, name: str) -> Path:
    """A few hundred bytes declaring a ``size`` x ``size`` raster (a small source, the rest empty)."""
    from rasterio.transform import Affine

    with rasterio.open(folder / "small.tif", "w", driver="GTiff", width=256, height=256, count=1, dtype="uint8",
                       crs="EPSG:32633", transform=Affine(0.5, 0, 5e5, 0, -0.5, 5.3e6)) as ds:
        ds.write(np.random.default_rng(0).integers(0, 255, (1, 256, 256), dtype=np.uint8))
    path = folder / name
    path.write_text(f'<VRTDataset rasterXSize="{size}" rasterYSize="{size}"><SRS>EPSG:32633</SRS>'
                    '<GeoTransform>500000, 0.5, 0, 5300000, 0, -0.5</GeoTransform>'
                    '<VRTRasterBand dataType="Byte" band="1"><SimpleSource>'
                    '<SourceFilename relativeToVRT="1">small.tif</SourceFilename><SourceBand>1</SourceBand>'
                    '</SimpleSource></VRTRasterBand></VRTDataset>')
    return path


def test_a_huge_declared_reference_is_refused_in_seconds(tmp_path):
    vrt = _vrt(tmp_path, 1_000_000, "huge.vrt")
    t0 = time.perf_counter()
    code, _, err = run("estimate", PAIR / "a.png", vrt, timeout=60)
    assert code == 2 and "without overviews" in one_line(err), err
    assert time.perf_counter() - t0 < 30  # measured 1.3 s (it ran 886 s before the budget)


@pytest.mark.slow
def test_sigterm_during_a_long_gdal_call_is_acted_on_at_once(tmp_path):
    # A 640 x 480 photo warped into a sparse 60 000 px grid: a COG whose overviews take GDAL 100 s.
    vrt = _vrt(tmp_path, 60_000, "big.vrt")
    np.savetxt(tmp_path / "H.txt", np.array([[1.0, 0, 100], [0, 1, 100], [0, 0, 1]]))
    proc = subprocess.Popen([*HOMOG, "warp", str(PAIR / "a.png"), "--H", str(tmp_path / "H.txt"), "--ref", str(vrt),
                             "-o", str(tmp_path / "w.tif")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(8)
    assert proc.poll() is None, proc.stderr.read()
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    took = time.perf_counter() - t0
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert took < 5, took  # measured 0.08 s (56 s before: GDAL held Python's lock)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["H.txt", "big.vrt", "small.tif"]


def test_a_truncated_geotiff_is_bad_input_not_a_device_error(tmp_path):
    from rasterio.transform import Affine

    data = np.random.default_rng(1).integers(0, 65535, (3, 1024, 1024), dtype=np.uint16)
    ref = tmp_path / "ref.tif"
    with rasterio.open(ref, "w", driver="GTiff", width=1024, height=1024, count=3, dtype="uint16", tiled=True,
                       crs="EPSG:32633", transform=Affine(0.5, 0, 5e5, 0, -0.5, 5.3e6)) as ds:
        ds.write(data)
    cut = tmp_path / "cut.tif"
    cut.write_bytes(ref.read_bytes()[: ref.stat().st_size // 2])
    code, _, err = run("estimate", PAIR / "a.png", cut)
    assert code == 2 and "cannot be read as a raster" in one_line(err), err


def test_a_file_size_limit_during_a_geotiff_write_is_exit_1_and_leaves_nothing(tmp_path):
    from rasterio.transform import Affine

    ref = tmp_path / "ref.tif"
    with rasterio.open(ref, "w", driver="GTiff", width=2048, height=2048, count=1, dtype="uint8", tiled=True,
                       crs="EPSG:32633", transform=Affine(0.5, 0, 5e5, 0, -0.5, 5.3e6)) as ds:
        ds.write(np.zeros((1, 2048, 2048), np.uint8))
    np.savetxt(tmp_path / "H.txt", np.array([[1.0, 0, 100], [0, 1, 100], [0, 0, 1]]))
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = run("warp", PAIR / "a.png", "--H", tmp_path / "H.txt", "--ref", ref, "-o", out / "w.tif",
                       limits={resource.RLIMIT_FSIZE: 64 * 1024})
    assert code == 1 and "ulimit -f" in one_line(err), err
    assert len(err.strip().splitlines()) == 1, err  # GDAL's and libtiff's own lines are homog's to say
    assert list(out.iterdir()) == []


def test_opencv_out_of_memory_is_exit_1():
    code, _, err = run("warp", PAIR / "a.png", "--H", PAIR / "truth.json", "--size", "40000x40000", "--max-pixels",
                       "1e10", "-o", "/dev/null", limits={resource.RLIMIT_AS: 1_500_000_000})
    assert code == 1 and "out of memory" in one_line(err), err


# ----------------------------------------------------------------------------- the low items: exit 2, never 3 or a hang
def _deep_json(folder: Path) -> Path:
    p = folder / "deep.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    return p


def _fifo(folder: Path) -> Path:
    p = folder / "fifo"
    os.mkfifo(p)
    return p


LOW = {
    "a JSON H nested 100 000 deep": lambda d: ["warp", PAIR / "a.png", "--H", _deep_json(d), "-o", d / "w.png"],
    "TOML nested 100 000 deep": lambda d: ["estimate", PAIR / "a.png", PAIR / "b.png", "--config",
                                           _write(d / "deep.toml", "x = " + "[" * 100_000 + "]" * 100_000)],
    "/dev/zero as --config": lambda d: ["estimate", PAIR / "a.png", PAIR / "b.png", "--config", "/dev/zero"],
    "/dev/zero as --H": lambda d: ["warp", PAIR / "a.png", "--H", "/dev/zero", "-o", d / "w.png"],
    "/dev/zero as a manifest": lambda d: ["batch", "/dev/zero", "-o", d / "out"],
    "a manifest field of 200 000 characters": lambda d: ["batch", _write(d / "m.csv", "id,a,b\np," + "x" * 200_000
                                                                         + ",b.png\n"), "-o", d / "out"],
    "CR-only line ends and a CR in a field": lambda d: ["batch", _write(d / "m.csv", 'id,a,b\r"p\r1",a.png,b.png\r'),
                                                        "-o", d / "out"],
    "a header naming a column twice": lambda d: ["batch", _write(d / "m.csv", "id,a,b,b\np1,a.png,b.png,c\n"), "-o",
                                                 d / "out"],
    "min_iters above max_iters": lambda d: ["estimate", PAIR / "a.png", PAIR / "b.png", "--config",
                                            _write(d / "c.toml", "[robust]\nmin_iters = 500\nmax_iters = 100\n")],
    "--gcps with an unknown extension": lambda d: ["estimate", PAIR / "a.png", PAIR / "b.png", "--gcps",
                                                   d / "g.xyz"],
    "--workers 100000": lambda d: ["batch", PAIR / "a.png", "-o", d / "out", "--workers", "100000"],
    "synth --count 10**9": lambda d: ["synth", "-o", d / "s", "--count", "1000000000"],
    "a report to standard output": lambda d: ["report", _batch_stub(d), "-o", "-"],
    "a report over the batch's metadata": lambda d: ["report", _batch_stub(d), "-o", d / "out" / "batch.json"],
    "a FIFO planted as results.ndjson": lambda d: ["report", _batch_stub(d, fifo=True)],
}


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _batch_stub(folder: Path, fifo: bool = False) -> Path:
    out = folder / "out"
    out.mkdir(exist_ok=True)
    if fifo:
        os.mkfifo(out / "results.ndjson")
    else:
        (out / "results.ndjson").write_text(json.dumps({"id": "p", "status": "failed", "H": None}) + "\n")
        (out / "batch.json").write_text("{}")
    return out


@pytest.mark.parametrize("case", list(LOW))
def test_low_items_are_bad_input_in_seconds(tmp_path, case):
    args = LOW[case](tmp_path)
    t0 = time.perf_counter()
    code, _, err = run(*args, timeout=60)
    assert code == 2, (case, code, err)
    one_line(err)
    assert time.perf_counter() - t0 < 30, case


def test_crafted_records_are_left_out_of_the_report_not_a_crash(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    good = {"id": "ok1", "status": "failed", "verdict": "failed", "H": None, "a": "x.png", "b": "y.png",
            "schema_version": 2, "error": "no overlap"}
    crafted = [{"id": ["a", "list"]}, {"id": {"a": 1}}, {"id": 7, "status": "ok", "H": "not a matrix"},
               {"id": "h2", "H": [[1, 0], [0, 1]]}, {"id": "img", "images": ["a"]}, {"id": "r", "reasons": [1, 2]},
               {"id": "v", "verdict": "excellent"}, {"id": 8, "status": "failed", "H": None}]
    (out / "results.ndjson").write_text("".join(json.dumps(r) + "\n" for r in [good, *crafted]))
    code, _, err = run("report", out, "-o", tmp_path / "r.html")
    assert code == 0, err
    page = (tmp_path / "r.html").read_text()
    data = json.loads(re.search(r'<script type="application/json" id=data>(.*?)</script>', page, re.S).group(1))
    # Kept: the good record, the one with an int id (read as text), the one whose reasons were ints.
    assert sorted(r["id"] for r in data) == ["8", "ok1", "r"], [r["id"] for r in data]
    assert "could not be read" in page
