"""Benchmark: homog's robust estimator against OpenCV's, on synthetic two-camera plane scenes.

Run by hand (not in CI); a few minutes on 2 cores:

    python benchmarks/bench_estimator.py                 # the full grid, 30 trials a cell
    python benchmarks/bench_estimator.py --trials 5      # quicker
    python benchmarks/bench_estimator.py --json out.json

Every estimator runs in the same process on the same correspondences, single-threaded
(cv2.setNumThreads(1)). pydegensac and PoseLib join as peers when they are installed
(``pip install pydegensac poselib``). Scenes: two pinhole cameras (f = 800 px, 640x480) look at a random plane;
the truth H comes from ``homography_from_plane``. Inliers get Gaussian noise of sigma px in both
images; outliers are uniform in image b. The oracle is DLT + Levenberg-Marquardt on the true
inliers. Reported per cell and overall: median corner error (HPatches metric, px), success rate at
1/3/5 px, median ms per call, and ratios to USAC_MAGSAC and to the oracle; per outlier band the
median time ratio to USAC_MAGSAC.

Real correspondences (``--real``, on by default when ``../shared/data/real`` is there): the 20
real pairs' putative matches as homog matches them (its default features and ratio test, the
points ``homog match`` writes), 10 seeds each, scored against the pairs' ground truth.
"""

from __future__ import annotations

import os

# One thread everywhere, as cv2.setNumThreads(1) does for OpenCV: numpy's BLAS (homog's matching)
# would otherwise use both cores while the peers use one.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from homog_cli import find_homography  # noqa: E402
from homog_cli.config import RobustConfig  # noqa: E402
from homog_cli.errors import HomogError  # noqa: E402
from homog_cli.geometry import apply_homography, corner_error, homography_from_plane, rotation_matrix  # noqa: E402
from homog_cli.solvers import dlt, refine_homography  # noqa: E402

W, H_IMG = 640, 480
SIGMAS = (0.5, 1.0, 2.0)
OUTLIERS = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9)
SIZES = (100, 500, 2000)
METHODS = ("homog", "homog-magsac", "opencv-magsac", "opencv-accurate", "opencv-ransac")
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
#: Sizes of the thin subsets of the real matches.
THIN = (20, 40, 60)


def _peers() -> tuple:
    """The optional peers that import here."""
    out = []
    for name, module in (("pydegensac", "pydegensac"), ("poselib", "poselib")):
        try:
            __import__(module)
            out.append(name)
        except ImportError:
            print(f"({name} is not installed: pip install {module} to add it as a peer)")
    return tuple(out)


def random_scene(rng: np.random.Generator):
    """A random plane homography between two cameras, through homography_from_plane."""
    K = np.array([[800.0, 0, (W - 1) / 2], [0, 800.0, (H_IMG - 1) / 2], [0, 0, 1]])
    for _ in range(1000):
        tilt = rng.uniform(0, math.radians(40))
        az = rng.uniform(0, 2 * math.pi)
        n_a = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
        d_a = rng.uniform(3, 8)
        R_ba = rotation_matrix(rng.normal(0, math.radians(12), 3))
        t_ba = rng.normal(0, 0.6, 3)
        H = homography_from_plane(K, K, R_ba, t_ba, n_a, d_a)
        # Keep scenes where image a's corners land at a sane place in front of camera b.
        c = np.array([[0, 0], [W - 1, 0], [W - 1, H_IMG - 1], [0, H_IMG - 1]], float)
        w = np.c_[c, np.ones(4)] @ H.T
        if (w[:, 2] > 0).all():
            m = apply_homography(H, c)
            if np.abs(m).max() < 3 * W:
                return H
    raise RuntimeError("no scene")


def make_problem(rng, sigma, outlier_ratio, n):
    H = random_scene(rng)
    n_in = n - int(round(outlier_ratio * n))
    src = rng.uniform(0, [W - 1, H_IMG - 1], (n, 2))
    dst = apply_homography(H, src)
    is_in = np.zeros(n, bool)
    is_in[:n_in] = True
    dst[~is_in] = rng.uniform(0, [W - 1, H_IMG - 1], ((~is_in).sum(), 2))
    src = src + rng.normal(0, sigma, src.shape) * is_in[:, None]
    dst = dst + rng.normal(0, sigma, dst.shape) * is_in[:, None]
    perm = rng.permutation(n)
    return H, src[perm], dst[perm], is_in[perm]


def run_one(method, src, dst, is_in, threshold, seed):
    t = time.perf_counter()
    try:
        if method == "pydegensac":
            import pydegensac

            Hs, _ = pydegensac.findHomography(src, dst, threshold, 0.999, 10000)
            Hs = None if Hs is None or not np.isfinite(Hs).all() else Hs
        elif method == "poselib":
            import poselib

            Hs, _ = poselib.estimate_homography(src, dst, {"max_reproj_error": threshold, "max_iterations": 10000,
                                                           "success_prob": 0.999, "seed": int(seed)}, {})
            Hs = None if Hs is None or not np.isfinite(Hs).all() or abs(Hs).max() == 0 else Hs
        elif method == "oracle":
            Hs = refine_homography(dlt(src[is_in], dst[is_in]), src[is_in], dst[is_in])
        else:
            # "homog-magsac": our loop with the MAGSAC++ score instead of the default MSAC.
            config = RobustConfig(score="magsac") if method == "homog-magsac" else None
            Hs = find_homography(src, dst, threshold=threshold, confidence=0.999, max_iters=10000,
                                 rng=seed, method=None if config else method, config=config).H
    except HomogError:
        Hs = None
    return Hs, (time.perf_counter() - t) * 1e3


def summarise(rows):
    err = np.array([r["err"] for r in rows])
    ms = np.array([r["ms"] for r in rows])
    return {"median_err": float(np.median(err)), "succ1": float(np.mean(err < 1)), "succ3": float(np.mean(err < 3)),
            "succ5": float(np.mean(err < 5)), "median_ms": float(np.median(ms)), "n": len(rows)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--threshold", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "bench_estimator.json")
    ap.add_argument("--quick", action="store_true", help="a smoke run: sigma 1, three outlier ratios, N=500")
    ap.add_argument("--outliers", type=str, default=None,
                    help="comma-separated outlier ratios to run instead of all (e.g. 0.9)")
    ap.add_argument("--real", action=argparse.BooleanOptionalAction, default=True,
                    help="also the real pairs' putative matches (needs ../shared/data/real)")
    ap.add_argument("--real-seeds", type=int, default=10)
    args = ap.parse_args(argv)

    import cv2

    cv2.setNumThreads(1)
    sigmas, outliers, sizes = (SIGMAS, OUTLIERS, SIZES) if not args.quick else ((1.0,), (0.0, 0.5, 0.8), (500,))
    if args.outliers:
        outliers = tuple(float(v) for v in args.outliers.split(","))
    peers = _peers()
    methods = ("oracle",) + METHODS + peers
    # Warm-up: load compiled code once so that no call pays for it.
    _, s, d, i = make_problem(np.random.default_rng(123), 1.0, 0.5, 200)
    for m in METHODS + peers:
        run_one(m, s, d, i, args.threshold, 0)

    rng = np.random.default_rng(args.seed)
    results = {m: [] for m in methods}
    cells = []
    for sigma in sigmas:
        for outl in outliers:
            for n in sizes:
                cell = {"sigma": sigma, "outliers": outl, "n": n}
                per = {m: [] for m in methods}
                for trial in range(args.trials):
                    H, src, dst, is_in = make_problem(rng, sigma, outl, n)
                    for m in methods:
                        Hs, ms = run_one(m, src, dst, is_in, args.threshold, trial)
                        err = corner_error(Hs, H, W, H_IMG) if Hs is not None else math.inf
                        row = {"err": err if math.isfinite(err) else 1e9, "ms": ms}
                        per[m].append(row)
                        results[m].append(row)
                cell.update({m: summarise(per[m]) for m in methods})
                cells.append(cell)
                h, mg, orc = cell["homog"], cell["opencv-magsac"], cell["oracle"]
                print(f"sigma={sigma:<4} out={outl:<4} N={n:<5} | homog err {h['median_err']:7.3f} s3 {h['succ3']:.2f} "
                      f"{h['median_ms']:6.2f} ms | magsac err {mg['median_err']:7.3f} s3 {mg['succ3']:.2f} "
                      f"{mg['median_ms']:6.2f} ms | oracle {orc['median_err']:.3f} | err/magsac "
                      f"{h['median_err'] / max(mg['median_err'], 1e-12):.2f} err/oracle "
                      f"{h['median_err'] / max(orc['median_err'], 1e-12):.2f} ms/magsac "
                      f"{h['median_ms'] / max(mg['median_ms'], 1e-12):.2f}", flush=True)

    overall = {m: summarise(results[m]) for m in methods}
    mg = overall["opencv-magsac"]
    print("\noverall (all cells)")
    print(f"{'estimator':<18} {'median err':>10} {'succ@1':>7} {'succ@3':>7} {'succ@5':>7} {'median ms':>10} "
          f"{'err/magsac':>10} {'ms/magsac':>10} {'err/oracle':>10}")
    for m in methods:
        o = overall[m]
        print(f"{m:<18} {o['median_err']:>10.3f} {o['succ1']:>7.2f} {o['succ3']:>7.2f} {o['succ5']:>7.2f} "
              f"{o['median_ms']:>10.2f} {o['median_err'] / mg['median_err']:>10.2f} "
              f"{o['median_ms'] / mg['median_ms']:>10.2f} {o['median_err'] / overall['oracle']['median_err']:>10.2f}")
    # Median error ratio to the oracle over the cells up to 80% outliers (the target).
    upto80 = [c["homog"]["median_err"] / c["oracle"]["median_err"] for c in cells if c["outliers"] <= 0.8]
    worst = max(cells, key=lambda c: c["opencv-magsac"]["succ3"] - c["homog"]["succ3"])
    if upto80:
        print(f"\nhomog median err / oracle, cells <= 80% outliers: median {np.median(upto80):.3f}, "
              f"max {max(upto80):.3f}")
    print(f"cell where homog trails USAC_MAGSAC most in succ@3: sigma={worst['sigma']} out={worst['outliers']} "
          f"N={worst['n']}: {worst['homog']['succ3']:.2f} vs {worst['opencv-magsac']['succ3']:.2f}")
    print("\nmedian time ratio to USAC_MAGSAC per outlier band (median over the band's cells):")
    for band in outliers:
        cs = [c for c in cells if c["outliers"] == band]
        print(f"  {int(band * 100):>2}% outliers: " + ", ".join(
            f"{m} {np.median([c[m]['median_ms'] / c['opencv-magsac']['median_ms'] for c in cs]):.2f}x "
            f"(succ@3 {np.mean([c[m]['succ3'] for c in cs]):.2f})" for m in ("homog", "opencv-magsac") + peers))
    # Scale: 100 000 correspondences at 50% outliers (sigma 1), median of 5 runs each.
    scale = {}
    for m in ("homog", "opencv-magsac"):
        times = []
        for k in range(5):
            _, src, dst, is_in = make_problem(np.random.default_rng(1000 + k), 1.0, 0.5, 100_000)
            times.append(run_one(m, src, dst, is_in, args.threshold, k)[1])
        scale[m] = float(np.median(times))
    print(f"100 000 correspondences, 50% outliers: homog {scale['homog']:.0f} ms, USAC_MAGSAC "
          f"{scale['opencv-magsac']:.0f} ms ({scale['homog'] / scale['opencv-magsac']:.2f}x)")
    threads = thread_scaling(args.threshold)
    real = real_correspondences(methods[1:], args.threshold, args.real_seeds) if args.real and REAL.exists() else None
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"cells": cells, "overall": overall, "scale_100k_ms": scale, "real": real,
                                     "threads": threads,
                                     "trials": args.trials,
                                     "threshold": args.threshold, "seed": args.seed}, indent=1))
    print(f"wrote {args.json}")


def thread_scaling(threshold: float, calls: int = 30, rounds: int = 5) -> dict:
    """Throughput of two threads running estimates at once against one thread running them in turn
    (2000 correspondences, 90% outliers, sigma 1): the estimator releases the GIL, so two threads
    of a library user's pool (or of ``homog stitch``) should nearly double it on 2 cores. The two
    are measured in alternating rounds, and the median ratio over the rounds is reported with its
    range (this machine is shared: a round's ratio moves with the neighbours' load), beside the
    CPU time the two-thread rounds got per wall second (2.0 = both cores)."""
    import threading

    problems = [make_problem(np.random.default_rng(500 + k), 1.0, 0.9, 2000) for k in range(calls)]
    out = {}
    for m in ("homog", "opencv-magsac"):
        def batch(part, m=m):
            for k, (_, src, dst, is_in) in part:
                run_one(m, src, dst, is_in, threshold, k)

        items = list(enumerate(problems))
        ratios, cores = [], []
        for _ in range(rounds):
            t0 = time.perf_counter()
            batch(items)
            one = calls / (time.perf_counter() - t0)
            workers = [threading.Thread(target=batch, args=(items[i::2],)) for i in range(2)]
            t0, c0 = time.perf_counter(), time.process_time()
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            wall = time.perf_counter() - t0
            ratios.append(calls / wall / one)
            cores.append((time.process_time() - c0) / wall)
        out[m] = {"ratio": float(np.median(ratios)), "min": float(min(ratios)), "max": float(max(ratios)),
                  "cores_used": float(np.median(cores))}
    print("two threads against one (2000 correspondences, 90% outliers; median of "
          f"{rounds} alternating rounds [range], CPU seconds per wall second of the two-thread rounds): "
          + ", ".join(f"{m} {v['ratio']:.2f}x [{v['min']:.2f}-{v['max']:.2f}], {v['cores_used']:.2f} cores"
                      for m, v in out.items()))
    return out


def real_correspondences(methods, threshold: float, seeds: int) -> dict:
    """Every estimator on the real pairs' putative matches, ``seeds`` seeds each."""
    import cv2

    from homog_cli.config import Config
    from homog_cli.features import to_grey
    from homog_cli.pipeline import match_pair

    cfg = Config()
    pairs = json.loads((REAL / "manifest.json").read_text())["pairs"]
    rows, thin_ms = {}, {}
    for p in pairs:
        name = f"{p['a'].split('/')[0]} {p['a'].split('/')[1][:-4][-1]}-{p['b'].split('/')[1][:-4][-1]}"
        ga, _ = to_grey(cv2.imread(str(REAL / p["a"]), cv2.IMREAD_UNCHANGED))
        gb, _ = to_grey(cv2.imread(str(REAL / p["b"]), cv2.IMREAD_UNCHANGED))
        ka, kb, m, _ = match_pair(ga, gb, cfg, cfg.features.detector)
        src, dst = ka.points[m.idx_a], kb.points[m.idx_b]
        H_true = np.loadtxt(REAL / p["H_a_to_b"])
        w, h = ga.shape[1], ga.shape[0]
        rows[name] = {"n": len(src)}
        for meth in methods:
            errs, times = [], []
            for seed in range(seeds):
                Hs, ms = run_one(meth, src, dst, None, threshold, seed) if len(src) >= 4 else (None, 0.0)
                e = corner_error(Hs, H_true, w, h) if Hs is not None else math.inf
                errs.append(e if math.isfinite(e) else 1e9)
                times.append(ms)
            rows[name][meth] = {"err": errs, "ms": times}
        # Thin support: subsets of 20, 40 and 60 of the pair's own matches (the same subsets for
        # every estimator), where a fixed cost per call weighs most.
        pick = np.random.default_rng(len(rows))
        for k in THIN:
            if len(src) <= k:
                continue
            sub = np.sort(pick.choice(len(src), k, replace=False))
            for meth in methods:
                times = [run_one(meth, src[sub], dst[sub], None, threshold, seed)[1] for seed in range(seeds)]
                thin_ms.setdefault(meth, []).extend(times)
    cap = 50.0  # px: one blow-up (1e9 for a failure) must not decide a mean of 200 runs
    print(f"\nreal correspondences: 20 pairs x {seeds} seeds, homog's matches ({min(r['n'] for r in rows.values())}-"
          f"{max(r['n'] for r in rows.values())}"
          f" a pair); mean error capped at {cap:.0f} px; median ms over all runs")
    print(f"{'estimator':<16} {'mean err':>9} {'median err':>10} {'succ@3':>7} {'median ms':>10} {'ms/magsac':>10}")
    mg_ms = np.median([t for r in rows.values() for t in r["opencv-magsac"]["ms"]])
    summary = {}
    for meth in methods:
        errs = np.array([e for r in rows.values() for e in r[meth]["err"]])
        ms = np.median([t for r in rows.values() for t in r[meth]["ms"]])
        summary[meth] = {"mean_err_capped": float(np.minimum(errs, cap).mean()), "median_err": float(np.median(errs)),
                         "succ3": float((errs < 3).mean()), "median_ms": float(ms)}
        print(f"{meth:<16} {summary[meth]['mean_err_capped']:>9.2f} {summary[meth]['median_err']:>10.2f} "
              f"{summary[meth]['succ3']:>7.2f} {ms:>10.2f} {ms / mg_ms:>10.2f}")
    thin_mg = np.median(thin_ms["opencv-magsac"])
    print(f"thin subsets of the same matches ({', '.join(map(str, THIN))} a pair, {len(thin_ms['homog'])} calls): "
          + ", ".join(f"{m} {np.median(t):.3f} ms ({np.median(t) / thin_mg:.2f}x)" for m, t in thin_ms.items()))
    summary["thin"] = {m: float(np.median(t)) for m, t in thin_ms.items()}
    worse = [(n, max(r["homog"]["err"])) for n, r in rows.items()
             if max(r["opencv-magsac"]["err"]) < 3 and max(r["homog"]["err"]) > 3]
    print("pairs where a homog seed is over 3 px and every USAC_MAGSAC seed under: "
          + (", ".join(f"{n} (worst seed {e:.1f} px)" for n, e in worse) or "none"))
    spread = sorted(((min(max(r["homog"]["err"]), cap) - min(min(r["homog"]["err"]), cap), n)
                     for n, r in rows.items()), reverse=True)[:3]
    print(f"largest spread of homog's error over seeds (capped at {cap:.0f} px): "
          + ", ".join(f"{n} {d:.2f} px" for d, n in spread))
    return {"pairs": rows, "summary": summary, "worse": worse}


if __name__ == "__main__":
    main()
