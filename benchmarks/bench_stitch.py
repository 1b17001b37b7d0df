"""Benchmark: homog stitch against OpenCV's cv2.Stitcher (SCANS mode) on synthetic strips.

Run by hand (a few minutes):

    python benchmarks/bench_stitch.py             # 2-, 3- and 5-view strips, 4 of each
    python benchmarks/bench_stitch.py --strips 2

Each strip (``render_strip``: views of one plane with known truth, "easy" and "medium" presets
alternating) is stitched by both, each in a fresh process (spawned) so that peak memory (max RSS)
and wall time are their own. Measured:

* success: a mosaic came out;
* registration: SIFT matches between the mosaic and the ground-truth mosaic rendered straight from
  the plane, one homography fitted to them, and the median residual of its inliers in px (a single
  homography explains a drift-free mosaic; drift leaves residuals). For homog also the mean corner
  error of every view's estimated transform against the truth;
* PSNR against the ground-truth mosaic after that homography, over the mosaic's valid pixels.
"""

from __future__ import annotations

import os

# One thread everywhere, as cv2.setNumThreads(1) does for OpenCV: numpy's BLAS (homog's matching)
# would otherwise use both cores while the peers use one.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _job(kind: str, views: int, seed: int, preset: str, queue):
    import resource

    import cv2

    from homog_cli.synthetic import render_strip

    cv2.setNumThreads(1)
    strip = render_strip(views, preset, rng=seed, seed=seed)
    out = {"kind": kind, "views": views, "seed": seed, "preset": preset}
    if kind == "homog":
        from homog_cli.mosaic import stitch_images
        from homog_cli.pipeline import align_pair

        align_pair(strip.images[0], strip.images[0])  # load compiled code before timing
        t = time.perf_counter()
        try:
            r = stitch_images(strip.images, reference=0)
            pano = r.pano
            T0 = r.transforms[0]
            from homog_cli.geometry import corner_error

            out["corner_errors"] = [corner_error(np.linalg.inv(T0) @ r.transforms[k], strip.H_to_ref[k], 640, 480)
                                    for k in range(views)]
        except Exception as exc:  # a failure is a result here
            pano, out["error"] = None, str(exc)
        out["seconds"] = time.perf_counter() - t
    else:
        st = cv2.Stitcher_create(cv2.Stitcher_SCANS)
        t = time.perf_counter()
        status, pano = st.stitch(strip.images)
        out["seconds"] = time.perf_counter() - t
        if status != cv2.Stitcher_OK:
            pano, out["error"] = None, f"cv2.Stitcher status {status}"
        else:
            pano = np.dstack([pano, np.where(pano.sum(axis=2) > 0, 255, 0).astype(np.uint8)])
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if pano is not None:
        out.update(_score(strip, pano))
    queue.put(out)


def _score(strip, pano):
    """Registration residual and PSNR of a mosaic against the ground truth rendered from the plane."""
    import cv2

    from homog_cli import find_homography
    from homog_cli.errors import HomogError
    from homog_cli.compose import plan_canvas

    canvas = plan_canvas([(640, 480)] * len(strip.images), strip.H_to_ref)
    W, H, T = canvas.width, canvas.height, canvas.T
    gt = np.clip(strip.render_mosaic(T, W, H), 0, 255).astype(np.uint8)
    sift = cv2.SIFT_create(8000)
    g1 = cv2.cvtColor(pano[..., :3], cv2.COLOR_BGR2GRAY)
    g2 = cv2.cvtColor(gt, cv2.COLOR_BGR2GRAY)
    k1, d1 = sift.detectAndCompute(g1, (pano[..., 3] > 0).astype(np.uint8))
    k2, d2 = sift.detectAndCompute(g2, None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(d1, d2, k=2) if m.distance < 0.8 * n.distance]
    p1 = np.float64([k1[m.queryIdx].pt for m in good])
    p2 = np.float64([k2[m.trainIdx].pt for m in good])
    try:
        r = find_homography(p1, p2, threshold=3.0)
    except HomogError:
        return {"registration_px": None, "psnr": None}
    warped = cv2.warpPerspective(pano, r.H, (W, H), flags=cv2.INTER_LINEAR)
    valid = cv2.erode((warped[..., 3] == 255).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    mse = np.mean((warped[..., :3][valid].astype(float) - gt[valid].astype(float)) ** 2)
    return {"registration_px": float(np.median(r.residuals[r.inliers])), "n_inliers": r.n_inliers,
            "psnr": float(10 * np.log10(255**2 / mse))}


def run(kind, views, seed, preset):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_job, args=(kind, views, seed, preset, q))
    p.start()
    out = q.get()
    p.join()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strips", type=int, default=4, help="strips per view count")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_stitch.json")
    args = ap.parse_args(argv)
    rows = []
    for views in (2, 3, 5):
        for s in range(args.strips):
            preset = ("easy", "medium")[s % 2]
            for kind in ("homog", "cv2.Stitcher"):
                r = run(kind, views, 100 * views + s, preset)
                rows.append(r)
                print(f"{views} views seed {r['seed']:<4} {preset:<7} {kind:<13} "
                      f"{'ok ' if 'error' not in r else 'FAIL'} {r['seconds']:6.2f} s {r['max_rss_mb']:6.0f} MB "
                      f"reg {r.get('registration_px') or float('nan'):6.3f} px psnr {r.get('psnr') or float('nan'):5.1f} dB"
                      + (f" corners {max(r['corner_errors']):.3f} px" if "corner_errors" in r else "")
                      + (f" ({r['error'][:60]})" if "error" in r else ""), flush=True)
    print(f"\n{'views':>5} {'stitcher':<13} {'success':>8} {'median reg px':>14} {'median psnr':>12} "
          f"{'median s':>9} {'max MB':>7}")
    for views in (2, 3, 5):
        for kind in ("homog", "cv2.Stitcher"):
            rs = [r for r in rows if r["views"] == views and r["kind"] == kind]
            ok = [r for r in rs if "error" not in r and r.get("registration_px") is not None]
            reg = np.median([r["registration_px"] for r in ok]) if ok else float("nan")
            ps = np.median([r["psnr"] for r in ok]) if ok else float("nan")
            print(f"{views:>5} {kind:<13} {len(ok)}/{len(rs):<6} {reg:>14.3f} {ps:>12.1f} "
                  f"{np.median([r['seconds'] for r in rs]):>9.2f} {max(r['max_rss_mb'] for r in rs):>7.0f}")
    # Time ratio where both produced a mosaic (a fast failure is no time to match).
    by_key = {}
    for r in rows:
        by_key.setdefault((r["views"], r["seed"]), {})[r["kind"]] = r
    ratios = {v: [p["homog"]["seconds"] / p["cv2.Stitcher"]["seconds"] for (vv, _), p in by_key.items()
                  if vv == v and "error" not in p["homog"] and "error" not in p["cv2.Stitcher"]] for v in (2, 3, 5)}
    print("homog time / cv2.Stitcher time where both stitched: "
          + ", ".join(f"{v} views median {np.median(x):.2f}x (max {max(x):.2f}x, {len(x)} strips)"
                      for v, x in ratios.items() if x))
    homog_corners = [max(r["corner_errors"]) for r in rows if "corner_errors" in r]
    if homog_corners:
        print(f"homog: worst view corner error against the truth per strip: median {np.median(homog_corners):.3f} px, "
              f"max {max(homog_corners):.3f} px")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
