"""Benchmark: batch throughput with 1 and 2 workers and on a dask LocalCluster, on the synthetic suite.

Run by hand (about a minute):

    python benchmarks/bench_batch.py            # the 28 pairs of data/synthetic, twice over
    python benchmarks/bench_batch.py --repeat 4
    python benchmarks/bench_batch.py --real     # the 20 real pairs of ../shared/data/real, once

Prints pairs/s for --workers 1, --workers 2 and a 2-worker dask LocalCluster (127.0.0.1, no
dashboard), the speed-ups, and the peak memory (max RSS) of the worker processes; checks that the
three runs give the same H for every pair.
"""

from __future__ import annotations

import os

# One thread everywhere, as cv2.setNumThreads(1) does for OpenCV: numpy's BLAS (homog's matching)
# would otherwise use both cores while the peers use one.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from homog_cli.batch import RESULTS_NAME, run_batch  # noqa: E402
from homog_cli.config import Config  # noqa: E402
from homog_cli.io import read_manifest  # noqa: E402


def _children_max_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=None, help="copies of the suite in the manifest (2; real: 1)")
    ap.add_argument("--real", action="store_true", help="the 20 real pairs instead of the synthetic suite")
    args = ap.parse_args(argv)
    if args.real:
        real = ROOT.parent / "shared" / "data" / "real"
        pairs = json.loads((real / "manifest.json").read_text())["pairs"]
        base = [{"id": f"{p['a']}>{p['b']}", "a": real / p["a"], "b": real / p["b"], "truth": None} for p in pairs]
        what = "the real pairs"
    else:
        base = read_manifest(ROOT / "data" / "synthetic" / "manifest.csv")
        what = "the synthetic suite"
    repeat = args.repeat or (1 if args.real else 2)
    rows = [dict(r, id=f"{r['id']}#{k}") for k in range(repeat) for r in base]
    cfg = Config()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        # One pair first, so that no timed run pays for first imports and page-ins.
        run_batch(rows[:1], cfg, Path(tmp) / "warm")
        for label, kw in (("workers=1", {"workers": 1}), ("workers=2", {"workers": 2})):
            t = time.perf_counter()
            run_batch(rows, cfg, Path(tmp) / label, **kw)
            out[label] = len(rows) / (time.perf_counter() - t)
        from distributed import LocalCluster

        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster:
            run_batch(rows[:2], cfg, Path(tmp) / "dask-warm", scheduler=cluster.scheduler_address)
            t = time.perf_counter()
            run_batch(rows, cfg, Path(tmp) / "dask", scheduler=cluster.scheduler_address)
            out["dask (2 workers)"] = len(rows) / (time.perf_counter() - t)
        Hs = [{json.loads(l)["id"]: json.loads(l)["H"] for l in (Path(tmp) / d / RESULTS_NAME).read_text().splitlines()}
              for d in ("workers=1", "workers=2", "dask")]
    print(f"{len(rows)} pairs ({what} x {repeat}), default config")
    for k, v in out.items():
        print(f"{k:<18} {v:6.2f} pairs/s  ({v / out['workers=1']:.2f}x workers=1)")
    print(f"peak RSS of a pool worker: {_children_max_rss_mb():.0f} MB")
    print("same H in all three runs:", Hs[0] == Hs[1] == Hs[2])


if __name__ == "__main__":
    main()
