"""Benchmark: is the error bound calibrated, and does the verdict mean what it says?

Run by hand (not in CI); about 15 minutes on 2 cores with the defaults:

    python benchmarks/bench_calibration.py                        # 200 violated + 100 clean + the real pairs
    python benchmarks/bench_calibration.py --violated 40 --clean 20 --seeds 5   # quicker
    python benchmarks/bench_calibration.py --json calib.json

What it measures (issue 24's targets):

* **Synthetic pairs that break the plane model** (``--violated``, every preset with radial lens
  distortion and relief drawn per pair; the photo preset's ranges, with longer waves for hard and
  a lower relief for extreme so that their steep views stay valid), seeds ``--seed`` (202 by default; the bound's
  constants were chosen on seed 101, the committed suite is seed 0): the fraction of pairs whose
  true mean corner error (against the true mapping) is at most ``error_bound_px``, the median
  bound/error, the same for ``overlap_error_bound_px`` against the RMS error over the overlap.
* **Clean synthetic pairs** (``--clean``, the four classic presets): the same.
* **The 20 real pairs** (``../shared/data/real``): error <= bound + 0.5 px (the ground truth's own
  accuracy), with the photometric agreement of homog's H and of the truth's.
* **Verdicts** over all of the above: of the ok results, the fraction under 3 px; of the results
  under 1 px, the fraction ok; the verdict-by-error table.
* **Seeds**: the estimator on the real pairs' own matches (``homog match``) and on thin subsets of
  them (20, 40, 60 matches), ``--seeds`` seeds each: every answer within its bound of the seed-0
  answer, or a rival reported.
* **Cost**: the verdict stage's time (bound and photometric score) as a fraction of a small pair's
  ``homog estimate`` process.

Peers: no estimator gives an error bound. Beside homog's bound the tables show what users had
before, twice the corner uncertainty (a 2-sigma noise bar), and on the same pairs the plain
OpenCV pipeline's error (SIFT, ratio 0.8, USAC_MAGSAC at 3 px; run in the same process).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from _env import user_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
CLASSIC = ("easy", "medium", "hard", "extreme")
VIOLATED = ("photo", "easy", "medium", "hard", "extreme")
THIN = (20, 40, 60)


def _ranges(preset: str):
    from homog_cli.synthetic.scenes import PHOTO_VIOLATIONS, ViolationRanges

    # Steep views: longer (and for extreme lower) relief keeps the rays off its slopes.
    if preset == "extreme":
        return ViolationRanges(k1=(-0.12, 0.12), k2=(-0.03, 0.03), relief=(0.0, 3.0), wavelength=(350.0, 700.0))
    if preset == "hard":
        return ViolationRanges(k1=(-0.12, 0.12), k2=(-0.03, 0.03), relief=(0.0, 4.0), wavelength=(300.0, 700.0))
    return PHOTO_VIOLATIONS


def _opencv_error(a, b, mapping, size_a, size_b):
    """The plain OpenCV pipeline's true mean corner error on the pair (inf when it fails)."""
    import cv2

    from homog_cli.evaluation import true_errors

    sift = cv2.SIFT_create(8000)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    if da is None or db is None or len(ka) < 4 or len(kb) < 4:
        return math.inf
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in knn if len(p) == 2) if m.distance < 0.8 * n.distance]
    if len(good) < 4:
        return math.inf
    src = np.float64([ka[m.queryIdx].pt for m in good])
    dst = np.float64([kb[m.trainIdx].pt for m in good])
    H, _ = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
    if H is None:
        return math.inf
    return true_errors(H, mapping, size_a, size_b)[0]


def _score(pid, kind, a, b, mapping, seed):
    import cv2

    from homog_cli.errors import HomogError
    from homog_cli.evaluation import true_errors
    from homog_cli.pipeline import align_pair

    cv2.setNumThreads(1)
    size_a, size_b = (a.shape[1], a.shape[0]), (b.shape[1], b.shape[0])
    rec = {"id": pid, "kind": kind, "opencv_error": _opencv_error(a, b, mapping, size_a, size_b)}
    try:
        pair = align_pair(a, b, rng=seed)
    except HomogError as exc:
        rec.update(verdict="failed", error=math.inf, overlap_error=None, bound=None, overlap_bound=None,
                   why=str(exc))
        return rec
    m = pair.quality.metrics
    err, oerr = (true_errors(pair.H, mapping, size_a, size_b) if pair.verdict != "failed" else (math.inf, None))
    rec.update(verdict=pair.verdict, error=err, overlap_error=oerr, bound=m.get("error_bound_px"),
               overlap_bound=m.get("overlap_error_bound_px"), unc=pair.robust.corner_uncertainty,
               photometric=(m.get("photometric") or {}).get("score"), reasons=list(pair.quality.reasons),
               verdict_ms=pair.timings.get("verdict"), total_ms=pair.timings.get("total"))
    if kind == "real":
        from homog_cli.features.agreement import photometric_agreement
        from homog_cli.features import to_grey

        truth = photometric_agreement(to_grey(a)[0], to_grey(b)[0], mapping.H)
        rec["truth_photometric"] = None if truth is None else truth["score"]
    return rec


def _synthetic(job):
    from homog_cli.synthetic.scenes import render_scene, scene_seed

    preset, i, seed, violated = job
    scene = render_scene(preset, rng=scene_seed(seed, i), violations=_ranges(preset) if violated else None,
                         grey=True, index=i, seed=seed)
    kind = "violated" if violated else "clean"
    return _score(f"{preset}{'-v' if violated else ''}-{i:04d}", kind, scene.image_a, scene.image_b, scene.mapping, 0)


def _real(pair):
    import cv2

    from homog_cli.synthetic.violations import TrueMapping

    a = cv2.imread(str(REAL / pair["a"]), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(REAL / pair["b"]), cv2.IMREAD_UNCHANGED)
    H = np.loadtxt(REAL / pair["H_a_to_b"])
    pid = f"{pair['sequence']} {Path(pair['a']).stem[-1]}-{Path(pair['b']).stem[-1]}"
    return _score(pid, "real", a, b, TrueMapping(H), 0)


def _seeds(job):
    """Seeds 0..n-1 of the estimator on one real pair's matches (all, or a thin random subset):
    how many answers lie farther from seed 0's than their bound without a rival."""
    import cv2

    from homog_cli.config import Config
    from homog_cli.errors import HomogError
    from homog_cli.features import to_grey
    from homog_cli.geometry import corner_error
    from homog_cli.pipeline import match_pair
    from homog_cli.quality import assess
    from homog_cli.robust import find_homography

    cv2.setNumThreads(1)
    pair, n_seeds = job
    a = to_grey(cv2.imread(str(REAL / pair["a"]), cv2.IMREAD_UNCHANGED))[0]
    b = to_grey(cv2.imread(str(REAL / pair["b"]), cv2.IMREAD_UNCHANGED))[0]
    cfg = Config()
    ka, kb, m, _ = match_pair(a, b, cfg, cfg.features.detector)
    src, dst = ka.points[m.idx_a], kb.points[m.idx_b]
    pid = f"{pair['sequence']} {Path(pair['a']).stem[-1]}-{Path(pair['b']).stem[-1]}"
    out = []
    subsets = [("all", np.arange(len(src)))]
    gen = np.random.default_rng(7)
    for k in THIN:
        if len(src) > k:
            subsets.append((f"thin {k}", np.sort(gen.choice(len(src), k, replace=False))))
    for name, idx in subsets:
        s, d = src[idx], dst[idx]
        answers = []
        for seed in range(n_seeds):
            try:
                r = find_homography(s, d, rng=seed, config=cfg.robust)
            except HomogError:
                answers.append(None)
                continue
            q = assess(r, s, r.region, config=cfg.quality, points_b=d, rng=seed)
            answers.append((r.H, q.metrics.get("error_bound_px"), bool(r.rival), q.verdict, r.region))
        # No H and a failed verdict are one outcome: no supported model.
        answers = [None if a is None or a[3] == "failed" else a for a in answers]
        ref = answers[0]
        bad = 0
        for ans in answers[1:]:
            if ans is None or ref is None:
                # One seed finds no supported model, the other an ok one: they disagree; a suspect
                # one says that it may be wrong.
                other = ans if ans is not None else ref
                bad += other is not None and other[3] == "ok"
                continue
            H, bound, rival, verdict, region = ans
            dist = corner_error(H, ref[0], *ref[4])
            agreed = bound is not None and dist <= bound
            if not agreed and not rival and not ref[2]:
                bad += 1
        out.append({"pair": pid, "subset": name, "n": len(idx), "disagreeing": bad, "seeds": n_seeds,
                    "verdict0": "failed" if ref is None else ref[3]})
    return out


def _table(rows, kind, slack=0.0):
    sel = [r for r in rows if r["kind"] == kind]
    if not sel:
        return None
    solved = [r for r in sel if math.isfinite(r["error"])]
    b = [r for r in solved if r["bound"] is not None]
    e = np.array([r["error"] for r in b])
    bc = np.array([r["bound"] for r in b])
    ob = [r for r in b if r["overlap_bound"] is not None and r["overlap_error"] is not None]
    oe = np.array([r["overlap_error"] for r in ob])
    obc = np.array([r["overlap_bound"] for r in ob])
    unc = [r for r in solved if r.get("unc") is not None]
    ue = np.array([r["error"] for r in unc])
    uc = np.array([2 * r["unc"] for r in unc])
    ocv = np.array([r["opencv_error"] for r in sel])
    return {"kind": kind, "pairs": len(sel), "solved": len(solved), "bounded": len(b),
            "coverage": float(np.mean(e <= bc + slack)) if len(b) else None,
            "median_ratio": float(np.median(bc / np.maximum(e, 1e-12))) if len(b) else None,
            "overlap_coverage": float(np.mean(oe <= obc + slack)) if len(ob) else None,
            "overlap_median_ratio": float(np.median(obc / np.maximum(oe, 1e-12))) if len(ob) else None,
            "unc2_coverage": float(np.mean(ue <= uc + slack)) if len(unc) else None,
            "median_error": float(np.median([r["error"] for r in sel])),
            "opencv_median_error": float(np.median(ocv)),
            "success3": float(np.mean([r["error"] < 3 for r in sel])),
            "opencv_success3": float(np.mean(ocv < 3))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--violated", type=int, default=200, help="Synthetic pairs with violations (all presets).")
    ap.add_argument("--clean", type=int, default=100, help="Clean synthetic pairs (classic presets).")
    ap.add_argument("--seed", type=int, default=202, help="Suite seed (the bound was calibrated on 101).")
    ap.add_argument("--seeds", type=int, default=20, help="Seeds per set in the seed-agreement test.")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, help="Write every record here.")
    args = ap.parse_args()

    jobs = [(VIOLATED[i % len(VIOLATED)], i, args.seed, True) for i in range(args.violated)]
    jobs += [(CLASSIC[i % len(CLASSIC)], i, args.seed, False) for i in range(args.clean)]
    real = json.loads((REAL / "manifest.json").read_text())["pairs"] if REAL.exists() else []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(_synthetic, jobs, chunksize=1))
        rows += list(pool.map(_real, real))
        seeds = [s for chunk in pool.map(_seeds, [(p, args.seeds) for p in real]) for s in chunk]
    print(f"{len(rows)} pairs in {time.perf_counter() - t0:.0f} s\n")

    print("## Coverage of the 95% bound (error <= bound; real pairs: <= bound + 0.5 px)\n")
    print("| pairs | n | bounded | error_bound_px covers | median bound/error | overlap bound covers | "
          "median | 2x corner uncertainty covers | homog median err | OpenCV median err | homog @3px | OpenCV @3px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    tables = []
    for kind, slack in (("violated", 0.0), ("clean", 0.0), ("real", 0.5)):
        t = _table(rows, kind, slack)
        if t is None:
            continue
        tables.append(t)
        f = (lambda v: "n/a" if v is None else f"{v:.3f}")  # noqa: E731
        print(f"| {kind} | {t['pairs']} | {t['bounded']} | {f(t['coverage'])} | {f(t['median_ratio'])} | "
              f"{f(t['overlap_coverage'])} | {f(t['overlap_median_ratio'])} | {f(t['unc2_coverage'])} | "
              f"{f(t['median_error'])} | {f(t['opencv_median_error'])} | {t['success3']:.2f} | "
              f"{t['opencv_success3']:.2f} |")

    print("\n## Real pairs\n")
    print("| pair | error (px) | bound (px) | covered (+0.5) | overlap err | overlap bound | verdict | "
          "photometric: homog's H | the truth's | OpenCV err |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in (r for r in rows if r["kind"] == "real"):
        b = r["bound"]
        cov = "n/a" if b is None else ("yes" if r["error"] <= b + 0.5 else "**no**")
        f = (lambda v: "n/a" if v is None else f"{v:.3f}")  # noqa: E731
        print(f"| {r['id']} | {f(r['error'])} | {f(b)} | {cov} | {f(r['overlap_error'])} | {f(r['overlap_bound'])} | "
              f"{r['verdict']} | {f(r.get('photometric'))} | {f(r.get('truth_photometric'))} | "
              f"{f(r['opencv_error'])} |")

    print("\n## Verdicts over every pair above\n")
    bins = (1.0, 3.0, 10.0)
    names = ("<1", "1-3", "3-10", ">10", "no H")
    print("| verdict | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for v in ("ok", "suspect", "failed"):
        counts = dict.fromkeys(names, 0)
        for r in rows:
            if r["verdict"] != v:
                continue
            e = r["error"]
            counts["no H" if not math.isfinite(e) else names[int(np.searchsorted(bins, e, side="right"))]] += 1
        print(f"| {v} | " + " | ".join(str(counts[n]) for n in names) + " |")
    oks = [r for r in rows if r["verdict"] == "ok"]
    under1 = [r for r in rows if r["error"] < 1.0]
    print(f"\nok results under 3 px: {np.mean([r['error'] < 3 for r in oks]):.3f} ({len(oks)} ok; target >= 0.97)")
    print(f"results under 1 px that are ok: {np.mean([r['verdict'] == 'ok' for r in under1]):.3f} "
          f"({len(under1)}; target >= 0.90)")

    print("\n## Seeds: answers farther from seed 0's than their bound, without a rival\n")
    print("| set | pairs | seeds | disagreeing answers | sets with any |")
    print("|---|---|---|---|---|")
    for name in ["all"] + [f"thin {k}" for k in THIN]:
        sel = [s for s in seeds if s["subset"] == name]
        if sel:
            print(f"| {name} | {len(sel)} | {sel[0]['seeds']} | {sum(s['disagreeing'] for s in sel)} | "
                  f"{sum(s['disagreeing'] > 0 for s in sel)} |")
    for s in seeds:
        if s["disagreeing"]:
            print(f"  {s['pair']} {s['subset']}: {s['disagreeing']} of {s['seeds'] - 1} (seed 0: {s['verdict0']})")

    print("\n## Cost of the verdict stage (bound + photometric score)\n")
    small = [r for r in rows if r["kind"] == "real" and r.get("verdict_ms") is not None]
    if small:
        procs = []
        for pair in real[:4]:
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "homog_cli.cli", "estimate", str(REAL / pair["a"]),
                            str(REAL / pair["b"]), "--json"], capture_output=True, check=False, env=user_env())
            procs.append(time.perf_counter() - t)
        vms = np.array([r["verdict_ms"] for r in small])
        print(f"verdict stage: median {np.median(vms):.1f} ms (max {vms.max():.1f}) over the real pairs; "
              f"a small pair's homog estimate process: median {1e3 * np.median(procs):.0f} ms "
              f"-> {np.median(vms) / (1e3 * np.median(procs)):.1%} (target <= 10%)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "seeds": seeds, "tables": tables}, indent=1,
                                              default=lambda o: None if isinstance(o, float) and not
                                              math.isfinite(o) else str(o)))


if __name__ == "__main__":
    main()
