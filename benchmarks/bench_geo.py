"""Benchmark: georeferenced alignment (the geo extra), each tool as its own process.

Run by hand:

    python benchmarks/bench_geo.py --accuracy        # 12 synthetic photos onto their reference (about a minute)
    python benchmarks/bench_geo.py --large           # a 12 MP photo onto a 20 000 x 20 000 reference (~10 min)
    python benchmarks/bench_geo.py --mosaic          # a mosaic whose canvas is 3.4x the pixel guard (~15 min)

``--accuracy``: ``homog synth --geo`` photos (oblique views of a 16-bit UTM reference with known H).
homog (``homog estimate PHOTO REF.tif``) against the plain OpenCV pipeline (SIFT, ratio test,
``cv2.findHomography`` RANSAC on the reference rendered the same way) and that pipeline's inlier
matches used as ground control points through GDAL's GCP transformer (order 1, and thin-plate
spline), as ``gdal_translate -gcp`` + ``gdalwarp -order 1`` / ``-tps`` would use them. Error: the
mean distance of the photo's four corners from their true place, in reference pixels (x 0.5 m).

``--large``: a 20 000 x 20 000, 4-band uint16 reference (tiles of procedural texture, with
overviews, as orthophotos ship) is built, and a 4000 x 3000 oblique photo of a 3700 x 2900 px part of it. Timed:
``homog estimate`` of the photo on the whole reference and on a 4000 x 4000 crop of it (wall time
and peak RSS, each as a process), then ``homog warp`` into the reference's grid, whose output is
checked (CRS, transform, COG layout) and whose H is compared with the truth.

``--mosaic``: 20 views of 3000 x 2000 px (6 MP, PNG) of one procedural plane, each a third of a
view right of and a third below the last (a diagonal flight line: a view shares 44% of itself
with the next and 11% with the one after, so the verified pairs hold loops), so that the canvas in
the middle view's frame (the reference) is 22 000 x 14 666 = 323 MP, 3.2x the default ``--max-pixels`` (10^8). ``homog stitch ... -o mosaic.tif`` writes it block by block as a
tiled BigTIFF (wall time, peak RSS; the file's layout and every view's transform against its
truth checked), beside cv2.Stitcher (SCANS) on the same PNGs, each as its own process.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import contextlib
import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

from _env import user_env

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PEER = textwrap.dedent('''
    import json, sys
    import cv2, numpy as np, rasterio
    from rasterio.control import GroundControlPoint
    from rasterio.transform import GCPTransformer
    photo_path, ref_path = sys.argv[1:3]
    photo = cv2.imread(photo_path, cv2.IMREAD_GRAYSCALE)
    with rasterio.open(ref_path) as ds:
        band = ds.read(1).astype(np.float32)
        T = ds.transform
    lo, hi = np.percentile(band, (2, 98))
    ref = np.clip((band - lo) * 255 / (hi - lo), 0, 255).astype(np.uint8)
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(photo, None)
    kb, db = sift.detectAndCompute(ref, None)
    pairs = cv2.BFMatcher().knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.75 * n.distance]
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    H, inl = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    inl = inl.ravel().astype(bool)
    h, w = photo.shape
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    out = {"ransac": cv2.perspectiveTransform(corners[None].astype(np.float64), H)[0].tolist()}
    # OpenCV's keypoints sit at pixel centres = integers, as homog's; GDAL's pixel/line at corners.
    # SIFT repeats a keypoint at one place with two orientations, and two photo points may match one
    # reference point: a thin-plate spline through two GCPs at one place is singular.
    s_in, d_in = src[inl], dst[inl]
    for side in (0, 1):  # one GCP per photo point and per reference point
        _, first = np.unique(np.round((s_in, d_in)[side], 2), axis=0, return_index=True)
        s_in, d_in = s_in[np.sort(first)], d_in[np.sort(first)]
    gcps = [GroundControlPoint(row=float(y + 0.5), col=float(x + 0.5), x=X, y=Y)
            for (x, y), (X, Y) in zip(s_in, [T * (float(u + 0.5), float(v + 0.5)) for u, v in d_in])]
    for name, tps in (("gcp order 1", False), ("gcp tps", True)):
        with GCPTransformer(gcps, tps=tps) as t:
            xs, ys = t.xy(corners[:, 1] + 0.5, corners[:, 0] + 0.5, offset="ul")
        px = [~T * (X, Y) for X, Y in zip(np.atleast_1d(xs), np.atleast_1d(ys))]
        out[name] = [[u - 0.5, v - 0.5] for u, v in px]
    out["n_inliers"] = int(inl.sum())
    print(json.dumps(out))
''')


def _process(args, cwd=None) -> tuple[float, float, str]:
    """Run ``args`` as a process through a wrapper: ``(wall s, peak RSS MB, stdout)``."""
    wrapper = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
               "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
               "print(json.dumps([time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
               "r.stdout, r.returncode, r.stderr[-2000:]]))")
    res = subprocess.run([sys.executable, "-c", "import json; " + wrapper, *args], capture_output=True, text=True,
                         check=True, cwd=cwd, env=user_env())
    wall, rss, out, code, err = json.loads(res.stdout)
    if code != 0 and code != 1:
        raise RuntimeError(f"{args[:3]} exited {code}: {err}")
    return wall, rss / 1024, out


def _corner_error(pts, H_true, w, h) -> float:
    from homog_cli.geometry import apply_homography

    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return float(np.linalg.norm(np.asarray(pts) - apply_homography(H_true, corners), axis=1).mean())


def accuracy(n: int) -> None:
    from homog_cli.synthetic.suites import write_geo_suite

    homog = [sys.executable, "-m", "homog_cli.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = write_geo_suite(tmp, n, seed=7)
        (tmp / "peer.py").write_text(PEER)
        errs = {"homog": [], "opencv ransac": [], "opencv + gdal gcp order 1": [], "opencv + gdal gcp tps": []}
        times = {"homog": [], "opencv (all three)": []}
        for r in rows:
            H_true = np.array(json.loads((tmp / r["truth"]).read_text())["H"])
            wall, _, out = _process([*homog, "estimate", str(tmp / r["a"]), str(tmp / r["b"]), "--json"])
            d = json.loads(out)
            times["homog"].append(wall)
            errs["homog"].append(_corner_error(_to_px(d), H_true, 640, 480) if d.get("H") else np.inf)
            wall, _, out = _process([sys.executable, str(tmp / "peer.py"), str(tmp / r["a"]), str(tmp / r["b"])])
            p = json.loads(out)
            times["opencv (all three)"].append(wall)
            errs["opencv ransac"].append(_corner_error(p["ransac"], H_true, 640, 480))
            errs["opencv + gdal gcp order 1"].append(_corner_error(p["gcp order 1"], H_true, 640, 480))
            errs["opencv + gdal gcp tps"].append(_corner_error(p["gcp tps"], H_true, 640, 480))
    print(f"{n} synthetic georeferenced photos (640x480, oblique) onto a 1536x1536 16-bit reference, 0.5 m/px")
    print("| method | median corner error (px of the reference) | max | median (m) |")
    print("|---|---|---|---|")
    for k, v in errs.items():
        v = np.array(v)
        print(f"| {k} | {np.median(v):.3f} | {v.max():.3f} | {0.5 * np.median(v):.3f} |")
    for k, v in times.items():
        print(f"{k}: median wall {np.median(v):.2f} s per photo (a process each)")


def _to_px(d: dict):
    from homog_cli.geometry import apply_homography

    H = np.array(d["H"])
    return apply_homography(H, np.array([[-0.5, -0.5], [639.5, -0.5], [639.5, 479.5], [-0.5, 479.5]]))


def large(size: int = 20000) -> None:
    homog = [sys.executable, "-m", "homog_cli.cli"]
    keep = os.environ.get("HOMOG_BENCH_DIR")  # a folder to keep (and reuse) the 2.9 GB reference in
    with (contextlib.nullcontext(keep) if keep else tempfile.TemporaryDirectory()) as tmp:
        tmp = Path(tmp)
        tmp.mkdir(parents=True, exist_ok=True)
        ref = tmp / "reference.tif"
        tile = 4000
        if not ref.exists():
            _build_reference(ref, size, tile)
        _large_run(tmp, ref, homog)


def _build_reference(ref, size, tile):
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.windows import Window

    from homog_cli.synthetic import procedural_texture
    from homog_cli.synthetic.geo import geo_transform
    from homog_cli.synthetic.scenes import scene_seed

    profile = dict(driver="GTiff", width=size, height=size, count=4, dtype="uint16", crs="EPSG:32633",
                   transform=rasterio.transform.Affine(*geo_transform()[:6]), tiled=True, blockxsize=512,
                   blockysize=512, compress="deflate", BIGTIFF="YES")
    with rasterio.open(ref, "w", **profile) as ds:
        for r in range(0, size, tile):
            for c in range(0, size, tile):
                tex = procedural_texture(tile, tile, scene_seed(11, r * 7 + c)).astype(np.uint16) * 257
                nir = tex.mean(axis=2).astype(np.uint16)
                ds.write(np.stack([tex[..., 2], tex[..., 1], tex[..., 0], nir]), window=Window(c, r, tile, tile))
        ds.build_overviews([2, 4, 8, 16, 32], Resampling.average)
    print(f"reference: {size}x{size}, 4 bands uint16, {ref.stat().st_size / 1e9:.2f} GB on disk")


def _large_run(tmp, ref, homog):
    import cv2
    import rasterio
    from rasterio.windows import Window

    # The photo: an oblique 4000x3000 view of a 3700 x 2900 px area, rendered from that window.
    W, Hh = 4000, 3000
    x0, y0 = 9000, 11000
    quad = np.array([[x0, y0], [x0 + 3700, y0 + 200], [x0 + 3500, y0 + 2900], [x0 + 150, y0 + 2700]], np.float64)
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, Hh - 0.5], [-0.5, Hh - 0.5]])
    win = (int(quad[:, 0].min()) - 8, int(quad[:, 1].min()) - 8, 3800, 3000)
    with rasterio.open(ref) as ds:
        rgb = ds.read([1, 2, 3], window=Window(*win))
    local = quad - np.array(win[:2])
    H_tv = cv2.getPerspectiveTransform(local.astype(np.float32), corners.astype(np.float32))
    img = np.moveaxis((rgb // 257).astype(np.uint8), 0, -1)[..., ::-1]
    photo = cv2.warpPerspective(np.ascontiguousarray(img), H_tv, (W, Hh), flags=cv2.INTER_AREA)
    cv2.imwrite(str(tmp / "photo.jpg"), photo, [cv2.IMWRITE_JPEG_QUALITY, 92])
    H_true = np.array([[1, 0, win[0]], [0, 1, win[1]], [0, 0, 1.0]]) @ np.linalg.inv(H_tv)
    H_true /= H_true[2, 2]
    # A crop of the reference around the photo, for the comparison.
    crop = tmp / "crop.tif"
    cw = (x0 - 150, y0 - 500, 4000, 4000)  # the photo's footprint (3700 x 2900) and a margin
    with rasterio.open(ref) as ds:
        data = ds.read(window=Window(*cw))
        t = ds.window_transform(Window(*cw))
    with rasterio.open(crop, "w", driver="GTiff", width=cw[2], height=cw[3], count=4, dtype="uint16",
                       crs="EPSG:32633", transform=t, tiled=True, compress="deflate") as ds:
        ds.write(data)
    del data, rgb, img
    wall_big, rss_big, out = _process([*homog, "estimate", str(tmp / "photo.jpg"), str(ref), "-o",
                                       str(tmp / "H.json"), "-q"])
    d = json.loads((tmp / "H.json").read_text())
    from homog_cli.geometry import corner_error

    err = corner_error(np.array(d["H"]), H_true, W, Hh) if d.get("H") else float("inf")
    wall_crop, rss_crop, _ = _process([*homog, "estimate", str(tmp / "photo.jpg"), str(crop), "-o",
                                       str(tmp / "Hc.json"), "-q"])
    dc = json.loads((tmp / "Hc.json").read_text())
    Hc = np.array(dc["H"]) if dc.get("H") else None
    err_c = corner_error(np.array([[1, 0, cw[0]], [0, 1, cw[1]], [0, 0, 1.0]]) @ Hc, H_true, W, Hh) \
        if Hc is not None else float("inf")
    print(f"estimate onto the whole reference: {wall_big:.1f} s, peak RSS {rss_big:.0f} MB, "
          f"verdict {d['verdict']}, {err:.3f} px off the truth (window {d['geo']['window']}, scale "
          f"{d['geo']['scale']})")
    print(f"estimate onto a {cw[2]}x{cw[3]} crop:        {wall_crop:.1f} s, peak RSS {rss_crop:.0f} MB, "
          f"{err_c:.3f} px off; whole/crop wall {wall_big / wall_crop:.2f}x")
    wall_w, rss_w, _ = _process([*homog, "warp", str(tmp / "photo.jpg"), "--H", str(tmp / "H.json"), "--ref",
                                 str(ref), "-o", str(tmp / "out.tif"), "-q"])
    with rasterio.open(tmp / "out.tif") as o, rasterio.open(ref) as r:
        ok = o.crs == r.crs and o.transform == r.transform and o.shape == r.shape
        layout = o.tags(ns="IMAGE_STRUCTURE").get("LAYOUT")
        print(f"warp into the reference's grid: {wall_w:.1f} s, peak RSS {rss_w:.0f} MB, "
              f"{(tmp / 'out.tif').stat().st_size / 1e6:.1f} MB, CRS and transform as the reference: {ok}, "
              f"layout {layout}, overviews {o.overviews(1)}")


MOSAIC_STITCHER = textwrap.dedent('''
    import sys
    import cv2
    images = [cv2.imread(p) for p in sys.argv[2:]]
    status, pano = cv2.Stitcher_create(cv2.Stitcher_SCANS).stitch(images)
    if status != cv2.Stitcher_OK:
        print(f"status {status}")
        sys.exit(1)
    cv2.imwrite(sys.argv[1], pano)
    print(f"{pano.shape[1]}x{pano.shape[0]}")
''')


def mosaic(views: int = 20, width: int = 3000, height: int = 2000, seed: int = 0, stitcher: bool = True,
           step: float = 1 / 3, extra: tuple = ()) -> None:
    """The block-by-block mosaic above the pixel guard (see the module's docstring)."""
    import cv2
    import rasterio

    from homog_cli.evaluation import view_errors
    from homog_cli.geometry import translation
    from homog_cli.synthetic import procedural_texture
    from homog_cli.synthetic.render import render_view

    homog = [sys.executable, "-m", "homog_cli.cli"]
    gen = np.random.default_rng(seed)
    dx, dy = width * step, height * step
    W, H = int(width + dx * (views - 1)), int(height + dy * (views - 1))
    margin = 200
    tex = procedural_texture(W + 2 * margin, H + 2 * margin, gen)
    H_tv = []
    centre = translation(width / 2, height / 2)
    for k in range(views):
        a, sc = np.radians(gen.uniform(-2, 2)), gen.uniform(0.97, 1.03)
        J = np.array([[sc * np.cos(a), -sc * np.sin(a), 0], [sc * np.sin(a), sc * np.cos(a), 0],
                      [gen.normal(0, 1e-6), gen.normal(0, 1e-6), 1]])
        # texture -> view: the view's centre over the plane point (margin + k * (dx, dy) + half a view)
        H_tv.append(centre @ J @ translation(-(margin + k * dx + width / 2), -(margin + k * dy + height / 2)))
    with tempfile.TemporaryDirectory(prefix="homog-bench-mosaic-") as tmp:
        tmp = Path(tmp)
        paths = []
        for k in range(views):
            img = np.clip(render_view(tex, H_tv[k], width, height, crop=True) + 0.5, 0, 255).astype(np.uint8)
            paths.append(tmp / f"v{k:02d}.png")
            cv2.imwrite(str(paths[-1]), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        del tex
        ref = views // 2
        truth = [H_tv[ref] @ np.linalg.inv(T) for T in H_tv]
        out, rep = tmp / "mosaic.tif", tmp / "report.json"
        wall, rss, _ = _process(homog + ["stitch", *map(str, paths), "--ref", str(paths[ref]), "-o", str(out),
                                         "--report", str(rep), "-q", *extra])
        if not out.exists():
            print(f"homog stitch: no mosaic ({wall:.1f} s)")
            return
        d = json.loads(rep.read_text())
        by_name = {Path(t["image"]).name: np.array(t["H"]) for t in d["transforms"]}
        err = view_errors([by_name.get(p.name) for p in paths], truth, [(width, height)] * views, ref)
        with open(out, "rb") as f:
            big = f.read(4) in (b"II+\x00", b"MM\x00+")
        with rasterio.open(out) as ds:
            shape, tiles, blocks = (ds.width, ds.height), ds.block_shapes[0], ds.count
        print(f"homog stitch -o mosaic.tif {' '.join(extra)}: {wall:.1f} s, peak RSS {rss:.0f} MB; {shape[0]} x {shape[1]} = "
              f"{shape[0] * shape[1] / 1e6:.0f} MP ({shape[0] * shape[1] / 1e8:.1f}x the default --max-pixels), "
              f"BigTIFF {big}, tiles {tiles}, {blocks} bands, {out.stat().st_size / 1e6:.0f} MB; "
              f"worst view {max(err):.3f} px, median {np.median(err):.3f} px off its truth", flush=True)
        if stitcher:
            (tmp / "stitcher.py").write_text(MOSAIC_STITCHER)
            try:
                wall_s, rss_s, msg = _process([sys.executable, str(tmp / "stitcher.py"), str(tmp / "stitcher.tif"),
                                               *map(str, paths)])
                print(f"cv2.Stitcher (SCANS): {wall_s:.1f} s, peak RSS {rss_s:.0f} MB, {msg.strip() or 'failed'}; "
                      f"homog / cv2.Stitcher time {wall / wall_s:.2f}x, memory {rss / rss_s:.2f}x")
            except RuntimeError as exc:
                print(f"cv2.Stitcher (SCANS): {exc}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--large", action="store_true")
    ap.add_argument("--mosaic", action="store_true")
    ap.add_argument("--no-stitcher", action="store_true", help="--mosaic without cv2.Stitcher")
    ap.add_argument("--stitch-args", default="", help="--mosaic: more options for homog stitch, e.g. '--blend multiband'")
    ap.add_argument("-n", type=int, default=12, help="photos for --accuracy")
    ap.add_argument("--size", type=int, default=20000, help="reference side for --large")
    args = ap.parse_args(argv)
    if args.accuracy or not (args.large or args.mosaic):
        accuracy(args.n)
    if args.large:
        large(args.size)
    if args.mosaic:
        mosaic(stitcher=not args.no_stitcher, extra=tuple(args.stitch_args.split()))


if __name__ == "__main__":
    main()
