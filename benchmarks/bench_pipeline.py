"""Benchmark: the two-image pipeline on real pairs with ground truth and on the synthetic suite.

Run by hand (a few minutes):

    python benchmarks/bench_pipeline.py                # real pairs + data/synthetic
    python benchmarks/bench_pipeline.py --only real
    python benchmarks/bench_pipeline.py --only real --seeds 8   # also: spread over seeds 0-7

Side by side in one process, cv2.setNumThreads(1): homog without escalation, homog with escalation
(the default), the plain OpenCV pipeline (SIFT, ratio 0.8, USAC_MAGSAC at 3 px) and ORB + RANSAC.
Prints success at 1/3/5/10 px (mean corner error), median error, median and total wall time per
pair, the time ratio to the plain pipeline on the pairs it solves, and escalation's cost.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from homog_cli.config import Config, PipelineConfig  # noqa: E402
from homog_cli.errors import HomogError  # noqa: E402
from homog_cli.geometry import corner_error  # noqa: E402
from homog_cli.io import read_homography, read_image, read_json, read_manifest  # noqa: E402
from homog_cli.pipeline import align_pair  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real"


def real_pairs():
    if not (REAL / "manifest.json").exists():
        return []
    pairs = json.loads((REAL / "manifest.json").read_text())["pairs"]
    return [(f"{p['a']}->{p['b']}", REAL / p["a"], REAL / p["b"], read_homography(REAL / p["H_a_to_b"]))
            for p in pairs]


def synthetic_pairs():
    rows = read_manifest(ROOT / "data" / "synthetic" / "manifest.csv")
    return [(r["id"], r["a"], r["b"], np.asarray(read_json(r["truth"])["H"])) for r in rows]


def opencv_pipeline(a, b, detector: str):
    import cv2

    ga = a if a.ndim == 2 else cv2.cvtColor(a[..., :3], cv2.COLOR_BGR2GRAY)
    gb = b if b.ndim == 2 else cv2.cvtColor(b[..., :3], cv2.COLOR_BGR2GRAY)
    if detector == "sift":
        det, norm, method = cv2.SIFT_create(), cv2.NORM_L2, cv2.USAC_MAGSAC
    else:
        det, norm, method = cv2.ORB_create(nfeatures=5000), cv2.NORM_HAMMING, cv2.RANSAC
    ka, da = det.detectAndCompute(ga, None)
    kb, db = det.detectAndCompute(gb, None)
    if da is None or db is None or len(ka) < 4 or len(kb) < 4:
        return None
    good = [m for m, n in (x for x in cv2.BFMatcher(norm).knnMatch(da, db, k=2) if len(x) == 2)
            if m.distance < 0.8 * n.distance]
    if len(good) < 4:
        return None
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    H, _ = cv2.findHomography(pa, pb, method, 3.0, maxIters=10000, confidence=0.999)
    return H


def run(pairs, label):
    methods = {
        "homog": lambda a, b: align_pair(a, b, Config(pipeline=PipelineConfig(escalate=False))),
        "homog+escalation": lambda a, b: align_pair(a, b),
        "opencv sift+magsac": lambda a, b: opencv_pipeline(a, b, "sift"),
        "opencv orb+ransac": lambda a, b: opencv_pipeline(a, b, "orb"),
    }
    rows = {m: [] for m in methods}
    escalation_ms = []
    for pid, pa, pb, H_true in pairs:
        a, b = read_image(pa), read_image(pb)
        size = (a.shape[1], a.shape[0])
        line = [f"{pid:<34}"]
        for name, fn in methods.items():
            t = time.perf_counter()
            try:
                out = fn(a, b)
            except HomogError:
                out = None
            ms = (time.perf_counter() - t) * 1e3
            H = getattr(out, "H", out)
            err = corner_error(H, H_true, *size) if H is not None else math.inf
            if name == "homog+escalation" and out is not None:
                escalation_ms.append(out.timings["escalation"])
            rows[name].append({"id": pid, "err": err if math.isfinite(err) else 1e9, "ms": ms})
            line.append(f"{name.split()[0][:6]} {min(err, 9999):8.2f} px {ms:7.0f} ms")
        print(" | ".join(line), flush=True)

    print(f"\n{label}: {len(pairs)} pairs")
    print(f"{'pipeline':<20} {'@1px':>5} {'@3px':>5} {'@5px':>5} {'@10px':>6} {'median err':>10} "
          f"{'median ms':>10} {'total s':>8}")
    summary = {}
    for name, rs in rows.items():
        e = np.array([r["err"] for r in rs])
        ms = np.array([r["ms"] for r in rs])
        summary[name] = {"succ": {k: int((e < k).sum()) for k in (1, 3, 5, 10)}, "median_err": float(np.median(e)),
                         "median_ms": float(np.median(ms)), "total_s": float(ms.sum() / 1e3)}
        s = summary[name]
        print(f"{name:<20} {s['succ'][1]:>5} {s['succ'][3]:>5} {s['succ'][5]:>5} {s['succ'][10]:>6} "
              f"{s['median_err']:>10.2f} {s['median_ms']:>10.0f} {s['total_s']:>8.1f}")
    base = rows["opencv sift+magsac"]
    solved = [i for i, r in enumerate(base) if r["err"] < 3]
    if solved:
        ratio = np.median([rows["homog+escalation"][i]["ms"] for i in solved]) / np.median(
            [base[i]["ms"] for i in solved])
        ratio0 = np.median([rows["homog"][i]["ms"] for i in solved]) / np.median([base[i]["ms"] for i in solved])
        print(f"median time per pair on the {len(solved)} pairs the plain pipeline solves: homog {ratio0:.2f}x, "
              f"homog+escalation {ratio:.2f}x the plain pipeline's")
    esc = [m for m in escalation_ms if m > 0]
    print(f"escalation ran on {len(esc)} of {len(pairs)} pairs, {sum(esc) / 1e3:.1f} s in all"
          + (f", median {np.median(esc) / 1e3:.1f} s" if esc else ""))
    return {"rows": rows, "summary": summary}


def seed_spread(pairs, n_seeds: int) -> dict:
    """Each pair's homog error over seeds ``0..n_seeds-1``, beside the plain pipeline's one answer:
    ``cv2.findHomography`` with ``USAC_MAGSAC`` draws from a fixed internal seed (``cv2.setRNGSeed``
    does not reach it: on 400 points at 85% outliers and 200 iterations, four seeds gave the same H,
    where ``UsacParams.randomGeneratorState`` gave four), so a user's script answers the same way
    every run."""
    print(f"\nspread over seeds 0-{n_seeds - 1} (mean corner error, px)")
    print(f"{'pair':<34} {'homog min - max (spread)':>28} {'opencv sift+magsac':>20}")
    out = {}
    for pid, pa, pb, H_true in pairs:
        a, b = read_image(pa), read_image(pb)
        size = (a.shape[1], a.shape[0])
        errs = []
        for seed in range(n_seeds):
            try:
                errs.append(corner_error(align_pair(a, b, rng=seed).H, H_true, *size))
            except HomogError:
                errs.append(math.inf)
        H = opencv_pipeline(a, b, "sift")
        e_cv = corner_error(H, H_true, *size) if H is not None else math.inf
        out[pid] = {"homog": errs, "opencv": e_cv}
        print(f"{pid:<34} {min(errs):9.2f} - {max(errs):7.2f} ({max(errs) - min(errs):5.2f}) {e_cv:20.2f}", flush=True)
    spread = [max(e["homog"]) - min(e["homog"]) for e in out.values()]
    print(f"homog: {sum(d <= 0.02 for d in spread)} of {len(spread)} pairs within 0.02 px over the seeds, "
          f"largest spread {max(spread):.2f} px")
    return out


def main(argv=None):
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["real", "synthetic"], default=None)
    ap.add_argument("--seeds", type=int, default=0, help="also run the real pairs with seeds 0..N-1 (0: not)")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_pipeline.json")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    # Warm-up: load compiled code so that no pair pays for it.
    s = synthetic_pairs()[0]
    align_pair(read_image(s[1]), read_image(s[2]))
    out = {}
    if args.only in (None, "real"):
        pairs = real_pairs()
        if pairs:
            out["real"] = run(pairs, "real pairs")
            if args.seeds > 0:
                out["real_seeds"] = seed_spread(pairs, args.seeds)
        else:
            print(f"no real pairs at {REAL}")
    if args.only in (None, "synthetic"):
        out["synthetic"] = run(synthetic_pairs(), "synthetic suite (data/synthetic)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
