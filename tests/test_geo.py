"""Georeferenced alignment (issue 27, the ``geo`` extra): synthetic references with a CRS, a photo
registered onto one (whole, and by window for a large one), outputs in its CRS, ground control
points, the warp into its grid as a Cloud-Optimized GeoTIFF, bad input, and life without the extra.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.geometry import apply_homography, corner_error

rasterio = pytest.importorskip("rasterio", reason="the geo extra (rasterio) is not installed: pip install '.[geo]'")


@pytest.fixture(scope="module")
def geo_suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("geo") / "suite"
    res = CliRunner().invoke(main, ["synth", "--geo", "--count", "3", "-o", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _truth(suite, k):
    return np.array(json.loads((suite / f"geo-{k:04d}.json").read_text())["H"])


def test_synth_geo_writes_a_georeferenced_reference(geo_suite):
    with rasterio.open(geo_suite / "reference.tif") as ds:
        assert ds.crs.to_epsg() == 32633 and ds.count == 3 and ds.dtypes[0] == "uint16"
        assert tuple(ds.transform)[:6] == (0.5, 0.0, 500000.0, 0.0, -0.5, 5300000.0)
    truth = json.loads((geo_suite / "geo-0000.json").read_text())
    assert truth["geo"]["epsg"] == 32633 and truth["geo"]["ground_per_px"] == 0.5


def test_estimate_onto_a_reference_gives_h_and_the_crs(geo_suite, tmp_path):
    res = CliRunner().invoke(main, ["estimate", str(geo_suite / "geo-0000.png"), str(geo_suite / "reference.tif"),
                                    "--json", "--gcps", str(tmp_path / "g.points")])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    H, H_true = np.array(d["H"]), _truth(geo_suite, 0)
    assert corner_error(H, H_true, 640, 480) < 0.05  # px of the reference; measured 0.011
    g = d["geo"]
    # The CRS mapping is the geotransform (pixel corners) after H: the photo's four outer corners
    # (pixel edges) by hand.
    a, b, c, dd, e, f = g["reference"]["transform"]
    outer = np.array([[-0.5, -0.5], [639.5, -0.5], [639.5, 479.5], [-0.5, 479.5]])
    x, y = apply_homography(H_true, outer).T
    XY = np.column_stack([c + a * (x + 0.5) + b * (y + 0.5), f + dd * (x + 0.5) + e * (y + 0.5)])
    # rtol=0: at UTM northings of 5.3e6 m the default rtol alone would allow 53 m.
    assert np.allclose(g["corners_crs"], XY, rtol=0, atol=0.05)  # m; measured 0.001-0.005
    assert g["error_bound_ground"] == pytest.approx(d["error_bound_px"] * 0.5)
    # QGIS's georeferencer format: map coordinates of photo pixels (rows negative).
    lines = (tmp_path / "g.points").read_text().splitlines()
    assert lines[0].startswith("#CRS: ") and lines[1].startswith("mapX,mapY,sourceX,sourceY")
    pts = np.array([[float(v) for v in line.split(",")[:4]] for line in lines[2:]])
    assert len(pts) == 25
    truth_xy = apply_homography(H_true, np.column_stack([pts[:, 2] - 0.5, -pts[:, 3] - 0.5]))
    ground = np.column_stack([c + a * (truth_xy[:, 0] + 0.5), f + e * (truth_xy[:, 1] + 0.5)])
    assert np.abs(ground - pts[:, :2]).max() < 0.1  # m


@pytest.mark.slow
def test_a_large_reference_is_read_by_window(geo_suite, monkeypatch):
    # Make the 1536 x 1536 reference "large": located on a decimated whole, then read by window.
    from homog_cli import georef
    from homog_cli.io import read_image

    monkeypatch.setattr(georef, "REF_WORK_PIXELS", 600_000)
    monkeypatch.setattr(georef, "COARSE_PIXELS", 300_000)
    errors = []
    for k in range(3):
        g = georef.align_to_reference(read_image(geo_suite / f"geo-{k:04d}.png"), geo_suite / "reference.tif", rng=0)
        assert g.coarse is not None and g.window[2] * g.window[3] < 1536 * 1536
        errors.append(corner_error(g.H, _truth(geo_suite, k), 640, 480))
    assert max(errors) < 0.05, errors  # px of the full-resolution reference; measured 0.005-0.015


def test_warp_into_the_reference_grid_as_a_cog(geo_suite, tmp_path):
    h = tmp_path / "H.json"
    assert CliRunner().invoke(main, ["estimate", str(geo_suite / "geo-0001.png"), str(geo_suite / "reference.tif"),
                                     "-o", str(h)]).exit_code == 0
    out = tmp_path / "out.tif"
    res = CliRunner().invoke(main, ["warp", str(geo_suite / "geo-0001.png"), "--H", str(h), "--ref",
                                    str(geo_suite / "reference.tif"), "-o", str(out)])
    assert res.exit_code == 0, res.output
    with rasterio.open(out) as ds, rasterio.open(geo_suite / "reference.tif") as ref:
        assert ds.crs == ref.crs and ds.transform == ref.transform and ds.shape == ref.shape
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG" and ds.overviews(1)
        assert ds.profile["tiled"] and ds.count == 2  # grey photo + alpha
        warped, alpha = ds.read(1).astype(float), ds.read(2) > 0
        r = ref.read(1).astype(float)
    m = alpha & (warped > 15) & (warped < 240)
    assert m.sum() > 50_000 and np.corrcoef(warped[m], r[m])[0, 1] > 0.98  # measured 0.994
    assert sorted(p.name for p in tmp_path.iterdir()) == ["H.json", "out.tif"]  # no temporary left


@pytest.mark.slow
def test_a_georeferenced_uint16_photo_keeps_its_bands_and_dtype(geo_suite, tmp_path):
    from homog_cli.io import write_geotiff

    with rasterio.open(geo_suite / "reference.tif") as ref:
        crop = ref.read(window=((400, 900), (300, 900)))
        crs = ref.crs.to_wkt()
    photo = tmp_path / "photo.tif"
    write_geotiff(photo, crop, crs, (0.5, 0.0, 500150.0, 0.0, -0.5, 5299800.0))
    H = np.array([[1.0, 0, 300], [0, 1, 400], [0, 0, 1]])
    np.savetxt(tmp_path / "H.txt", H)
    out = tmp_path / "w.tif"
    res = CliRunner().invoke(main, ["warp", str(photo), "--H", str(tmp_path / "H.txt"), "--ref",
                                    str(geo_suite / "reference.tif"), "-o", str(out)])
    assert res.exit_code == 0, res.output
    with rasterio.open(out) as ds:
        assert ds.count == 4 and ds.dtypes[0] == "uint16"
        back = ds.read(window=((400, 900), (300, 900)))
    assert np.array_equal(back[:3, 1:-1, 1:-1], crop[:, 1:-1, 1:-1])  # a shift by whole pixels: exact
    assert back[3].max() == 65535


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")  # the test's own plain TIFF
def test_bad_references(geo_suite, tmp_path):
    from homog_cli.errors import InvalidInputError
    from homog_cli.io import render, write_geotiff

    photo = str(geo_suite / "geo-0000.png")
    # No CRS: aligned as pixels, with a note.
    with rasterio.open(geo_suite / "reference.tif") as ref:
        data = ref.read()
    plain = tmp_path / "plain.tif"
    with rasterio.open(plain, "w", driver="GTiff", width=data.shape[2], height=data.shape[1], count=3,
                       dtype="uint16") as ds:
        ds.write(data)
    res = CliRunner().invoke(main, ["estimate", photo, str(plain), "--json", "--no-escalate"])
    assert "has no CRS (a plain TIFF): read through GDAL and aligned as pixels" in res.stderr, res.output
    assert "geo" not in json.loads(res.stdout)
    # Another CRS for a georeferenced photo: refused.
    other = tmp_path / "other.tif"
    write_geotiff(other, data[:, :400, :400], "EPSG:4326", (0.001, 0, 15.0, 0, -0.001, 47.8))
    res = CliRunner().invoke(main, ["estimate", str(other), str(geo_suite / "reference.tif")])
    assert res.exit_code == 2 and "different CRSs" in res.stderr
    # A photo of somewhere else: failed, with one line.
    rng = np.random.default_rng(3)
    import cv2

    cv2.imwrite(str(tmp_path / "elsewhere.png"), rng.integers(0, 255, (480, 640), dtype=np.uint8))
    res = CliRunner().invoke(main, ["estimate", str(tmp_path / "elsewhere.png"), str(geo_suite / "reference.tif"),
                                    "-o", str(tmp_path / "r.txt")])
    assert res.exit_code == 1 and not (tmp_path / "r.txt").exists(), res.output
    # Nodata only.
    empty = tmp_path / "empty.tif"
    write_geotiff(empty, np.zeros((1, 64, 64), np.uint16), "EPSG:32633", (0.5, 0, 5e5, 0, -0.5, 5.3e6), nodata=0)
    with pytest.raises(InvalidInputError, match="nodata only"):
        render(empty)
    # A footprint outside the grid: no output at all.
    np.savetxt(tmp_path / "far.txt", np.array([[1.0, 0, 5000.0], [0, 1, 5000.0], [0, 0, 1]]))
    res = CliRunner().invoke(main, ["warp", photo, "--H", str(tmp_path / "far.txt"), "--ref",
                                    str(geo_suite / "reference.tif"), "-o", str(tmp_path / "far.tif")])
    assert res.exit_code == 1 and "outside the reference" in res.stderr
    assert not list(tmp_path.glob("*far.tif*"))


@pytest.mark.slow
def test_batch_and_eval_of_a_georeferenced_suite(geo_suite, tmp_path):
    res = CliRunner().invoke(main, ["eval", str(geo_suite / "manifest.csv"), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    errs = [p["error"] for p in d["pairs"]["homog"]]
    assert max(errs) < 0.05, errs  # px of the reference; measured 0.005-0.011
    assert [p["error_ground"] for p in d["pairs"]["homog"]] == pytest.approx([0.5 * e for e in errs])
    res = CliRunner().invoke(main, ["eval", str(geo_suite / "manifest.csv"), "--no-escalate"])
    assert "median error" in res.stdout and "ground units (m)" in res.stdout, res.stdout


def test_without_the_extra_every_geo_feature_says_so(geo_suite, tmp_path):
    # rasterio hidden: GeoTIFFs read as pictures, and each geo feature refused in one line.
    code = ("import sys; sys.modules['rasterio'] = None; from homog_cli.cli import run; "
            "sys.argv = ['homog'] + sys.argv[1:]; run()")
    for args, text in ((["synth", "--geo", "-o", str(tmp_path / "s")], "--geo needs homog[geo]"),
                       (["estimate", str(geo_suite / "geo-0000.png"), str(geo_suite / "reference.tif"), "--gcps",
                         str(tmp_path / "g.points")], "--gcps needs homog[geo]")):
        r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and text in r.stderr, r.stderr
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    deps = pyproject.split("dependencies = [", 1)[1].split("]", 1)[0]
    assert "rasterio" not in deps  # pip install . does not pull it


def _crops(geo_suite, tmp_path, gain: float = 1.0):
    """Two overlapping 640x480 crops of the reference as plain photos (the second one's grey
    levels times ``gain``), and where they lie."""
    import cv2

    with rasterio.open(geo_suite / "reference.tif") as ref:
        band = (ref.read(1) // 257).astype(np.uint8)
    spots = [(300, 400), (620, 520)]  # (col, row) of each crop's top-left pixel
    for k, (c, r) in enumerate(spots):
        crop = band[r:r + 480, c:c + 640].astype(float) * (gain if k == 1 else 1.0)
        cv2.imwrite(str(tmp_path / f"crop{k}.png"), np.clip(crop, 0, 255).astype(np.uint8))
    return band, spots


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")  # reading the plain mosaic
def test_stitch_above_the_canvas_guard_is_written_block_by_block(geo_suite, tmp_path):
    # The second crop darker: in the overlap the feather weights decide every grey level.
    band, spots = _crops(geo_suite, tmp_path, gain=0.7)
    imgs = [str(tmp_path / f"crop{k}.png") for k in range(2)]
    # In memory (PNG) and block by block (a .tif whose canvas is above --max-pixels): the same mosaic.
    res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(tmp_path / "m.png"), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(tmp_path / "m.tif"), "--json", "--no-escalate",
                                    "--max-pixels", "400000"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["raster"]["tiles"] > 0 and d["raster"]["georeferenced"] is False
    import cv2

    mem = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    with rasterio.open(tmp_path / "m.tif") as ds:
        assert ds.profile["tiled"] and ds.count == 2 and ds.crs is None  # grey crops: grey + alpha
        blk = np.moveaxis(ds.read(), 0, -1)
    assert blk.shape[:2] == mem.shape[:2] == (d["canvas"][1], d["canvas"][0])
    assert np.array_equal(blk[..., 1] > 0, mem[..., 3] > 0)  # OpenCV reads the grey + alpha PNG as BGRA
    both = (blk[..., 1] > 0) & (mem[..., 3] > 0)
    diff = np.abs(blk[..., 0].astype(int) - mem[..., 2].astype(int))[both]
    assert diff.mean() < 0.5 and diff.max() <= 2, (diff.mean(), diff.max())  # measured: identical but rounding
    # With gain compensation too: the same gains (both from one downscaled canvas), the same mosaic.
    for out, extra in ((tmp_path / "g.png", []), (tmp_path / "g.tif", ["--max-pixels", "400000"])):
        res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(out), "--gain", "--no-escalate", *extra])
        assert res.exit_code == 0, res.output
    with rasterio.open(tmp_path / "g.tif") as ds:
        gblk = ds.read(1).astype(int)
    gmem = cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED)[..., 2].astype(int)
    assert np.abs(gblk - gmem)[both].max() <= 2
    assert np.abs(gblk - blk[..., 0].astype(int))[both].mean() > 1  # the gains changed it (crop 1 at 0.7)


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_block_by_block_crops_blends_and_cuts_seams_as_asked(geo_suite, tmp_path):
    # --crop, --blend multiband and --seams above the canvas guard: done, not dropped in silence.
    import cv2

    _crops(geo_suite, tmp_path, gain=0.7)
    imgs = [str(tmp_path / f"crop{k}.png") for k in range(2)]
    opts = ["--crop", "--blend", "multiband", "--seams", "--no-escalate"]
    res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(tmp_path / "c.png"), *opts])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(tmp_path / "c.tif"), "--json", "--max-pixels", "400000",
                                    *opts])
    assert res.exit_code == 0, res.output
    mem = cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_UNCHANGED)
    with rasterio.open(tmp_path / "c.tif") as ds:
        blk = np.moveaxis(ds.read(), 0, -1)
    # Cropped: every pixel covered, the in-memory rectangle (one crop, from the footprints).
    assert blk[..., -1].min() == 255 and mem[..., 3].min() == 255
    assert blk.shape[:2] == mem.shape[:2], (blk.shape, mem.shape)
    res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(tmp_path / "g.tif"), "--crop",
                                    "--georef", str(geo_suite / "reference.tif")])
    assert res.exit_code == 2 and "crop with a georeferenced reference" in res.output
    assert not (tmp_path / "g.tif").exists()


def test_stitch_onto_a_georeferenced_reference(geo_suite, tmp_path):
    band, spots = _crops(geo_suite, tmp_path)
    imgs = [str(tmp_path / f"crop{k}.png") for k in range(2)]
    out = tmp_path / "geo.tif"
    res = CliRunner().invoke(main, ["stitch", *imgs, "-o", str(out), "--georef", str(geo_suite / "reference.tif"),
                                    "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    with rasterio.open(out) as ds, rasterio.open(geo_suite / "reference.tif") as ref:
        assert ds.crs == ref.crs and ds.transform == ref.transform
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert ds.count == 2  # grey crops: one band + alpha
        mosaic, alpha = ds.read(1).astype(float), ds.read(2) > 0
    # Each crop lands where it was cut from: the mosaic is the reference there.
    inside = np.zeros_like(alpha)
    for c, r in spots:
        inside[r + 2:r + 478, c + 2:c + 638] = True
    assert alpha[inside].all() and alpha.sum() < inside.sum() * 1.1
    assert np.abs(mosaic[inside] - band[inside]).mean() < 1.0  # grey levels; measured 0.3


# ----------------------------------------------------------------------------- issue 34: georeferenced flows
HOMOG = [sys.executable, "-m", "homog_cli.cli"]


def _run(*args, cwd=None):
    r = subprocess.run([*HOMOG, *map(str, args)], capture_output=True, cwd=cwd, timeout=300)
    return r.returncode, r.stdout.decode(), r.stderr.decode()


def test_warp_onto_a_georeferenced_reference_to_a_picture(geo_suite, tmp_path):
    # 34.1: a PNG in the reference's pixel frame, not "not an image that can be decoded".
    import cv2

    ref = geo_suite / "reference.tif"
    code, _, err = _run("estimate", geo_suite / "geo-0001.png", ref, "-o", tmp_path / "H.json")
    assert code == 0, err
    code, _, err = _run("warp", geo_suite / "geo-0001.png", "--H", tmp_path / "H.json", "--ref", ref, "-o",
                        tmp_path / "w.png")
    assert code == 0, err
    w = cv2.imread(str(tmp_path / "w.png"), cv2.IMREAD_UNCHANGED)
    with rasterio.open(ref) as ds:
        assert w.shape[:2] == ds.shape
        r = ds.read(1).astype(float)
    alpha = w[..., -1] > 0
    grey = w[..., 0].astype(float)
    m = alpha & (grey > 15) & (grey < 240)
    assert m.sum() > 50_000 and np.corrcoef(grey[m], r[m])[0, 1] > 0.95  # measured 0.99


def test_estimate_draws_its_overlay_on_a_georeferenced_reference(geo_suite, tmp_path):
    # 34.2: the overlay (and --warped) of a reference registered whole, in its pixel frame.
    import cv2

    ref = geo_suite / "reference.tif"
    code, _, err = _run("estimate", geo_suite / "geo-0000.png", ref, "--overlay", tmp_path / "ov.png", "--warped",
                        tmp_path / "w.png", "--overlay-mode", "blend")
    assert code == 0, err
    assert f"homog: wrote {tmp_path / 'ov.png'} (blend of a on the reference)" in err, err
    ov = cv2.imread(str(tmp_path / "ov.png"), cv2.IMREAD_UNCHANGED)
    w = cv2.imread(str(tmp_path / "w.png"), cv2.IMREAD_UNCHANGED)
    with rasterio.open(ref) as ds:
        assert ov.shape[:2] == w.shape[:2] == ds.shape
    covered = w[..., -1] > 0
    assert 0.05 < covered.mean() < 0.5  # the photo's footprint, nothing else


@pytest.mark.slow
def test_stitch_on_a_reference_places_every_photo_that_registers_onto_it(geo_suite, tmp_path):
    # 34.3: the suite's photos overlap each other little or not at all; each registers onto the
    # reference, so each belongs in the mosaic, at its truth.
    from homog_cli.geometry import corner_error

    photos = [geo_suite / f"geo-{k:04d}.png" for k in range(3)]
    out = tmp_path / "m.tif"
    code, _, err = _run("stitch", *photos, "-o", out, "--georef", geo_suite / "reference.tif", "--report",
                        tmp_path / "r.json")
    assert code == 0, err
    d = json.loads((tmp_path / "r.json").read_text())
    assert d["skipped"] == [] and len(d["raster"]["placed"]) == 3, d["raster"]
    assert {p["via"] for p in d["raster"]["placed"]} <= {"mosaic", "reference"}
    errors = [corner_error(np.array(d["transforms"][k]["H"]), _truth(geo_suite, k), 640, 480) for k in range(3)]
    assert max(errors) < 0.05, errors  # px of the reference; measured 0.005-0.011
    with rasterio.open(out) as ds:
        assert ds.count == 2 and ds.dtypes[0] == "uint8"  # grey photos: one band + alpha (34.4)


# ----------------------------------------------------------------------------- issue 35: references as they come
@pytest.mark.slow
def test_south_up_nan_and_sizeless_references(geo_suite, tmp_path):
    from homog_cli.errors import InvalidInputError
    from homog_cli.georef import align_to_reference
    from homog_cli.io import georeferenced_info, read_image, render, write_geotiff

    with rasterio.open(geo_suite / "reference.tif") as ds:
        data, t, crs = ds.read(), ds.transform, ds.crs.to_wkt()
    photo = read_image(geo_suite / "geo-0000.png")
    north = align_to_reference(photo, geo_suite / "reference.tif", rng=0)
    # South-up (rows run north): registered with its rows reversed, to the same ground.
    south = tmp_path / "south.tif"
    write_geotiff(south, np.ascontiguousarray(data[:, ::-1]), crs, (t.a, t.b, t.c, t.d, -t.e, t.f + t.e * data.shape[1]))
    g = align_to_reference(photo, south, rng=0)
    assert g.pair.verdict == "ok"
    assert np.abs(np.array(g.to_dict()["corners_crs"]) - north.to_dict()["corners_crs"]).max() < 0.01  # m; measured 0
    # NaN without a declared nodata: no data all the same (alpha 0).
    f = data[:1].astype(np.float32)
    f[:, :100, :100] = np.nan
    nan = tmp_path / "nan.tif"
    write_geotiff(nan, f, crs, (t.a, t.b, t.c, t.d, t.e, t.f))
    img = render(nan)
    assert (img[:100, :100, 3] == 0).all() and (img[200:, 200:, 3] == 255).all()
    # A geotransform without a pixel size: refused, not "ok" with a 0 m bound.
    flat = tmp_path / "flat.tif"
    write_geotiff(flat, data[:1, :256, :256], crs, (0.0, 0.0, t.c, 0.0, 0.0, t.f))
    with pytest.raises(InvalidInputError, match="no pixel size"):
        georeferenced_info(flat)
