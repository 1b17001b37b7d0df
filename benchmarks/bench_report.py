"""Benchmark: ``homog report`` on a 1 000-pair batch, and the page's first screen in Chromium.

Run by hand (about a minute):

    python benchmarks/bench_report.py            # 1008 pairs: the synthetic suite's 28, 36 times over
    python benchmarks/bench_report.py --copies 4

The batch is run once on the 28 pairs of data/synthetic; its records are then repeated under new
ids (each drawing its own pictures from its images and H), as a 1 000-pair batch of those images
would give. ``homog report`` runs as its own process (imports included); printed: its wall time and
peak RSS, the page's and its pictures' size on disk, and the first contentful paint and the time
until the table's first rows exist, from Chromium's Performance API over 3 loads.

No peer writes such a page (OpenCV, OpenStitching and AROSICS leave numbers or a mosaic), so
there is nothing to set beside it; the issue's targets are the yardstick (<= 20 s, <= 60 MB,
first screen <= 2 s).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from _env import user_env

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from homog_cli.batch import RESULTS_NAME, run_batch  # noqa: E402
from homog_cli.config import Config  # noqa: E402
from homog_cli.io import read_manifest  # noqa: E402


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=36, help="times the suite's records are repeated")
    args = ap.parse_args(argv)
    rows = read_manifest(ROOT / "data" / "synthetic" / "manifest.csv")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run_batch(rows, Config(), tmp / "one", workers=2)
        recs = [json.loads(x) for x in (tmp / "one" / RESULTS_NAME).read_text().splitlines()]
        out = tmp / "big"
        out.mkdir()
        with open(out / RESULTS_NAME, "w") as fh:
            for k in range(args.copies):
                for r in recs:
                    fh.write(json.dumps(dict(r, id=f"{r['id']}#{k}")) + "\n")
        shutil.copy(tmp / "one" / "batch.json", out / "batch.json")
        n = len(recs) * args.copies
        # A wrapper process runs the report, so that its children's peak RSS is the report's alone
        # (this process's children include the batch's pool workers).
        wrapper = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
                   "subprocess.run([sys.executable, '-m', 'homog_cli.cli', 'report', sys.argv[1], '-q'], check=True); "
                   "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
        res = subprocess.run([sys.executable, "-c", wrapper, str(out)], check=True, capture_output=True, text=True,
                             env=user_env())
        wall, peak_kb = (float(v) for v in res.stdout.split())
        page, files = out / "report.html", out / "report_files"
        print(f"{n} pairs: homog report {wall:.1f} s wall, peak RSS {peak_kb / 1024:.0f} MB")
        print(f"page {_size(page) / 1e6:.2f} MB, pictures {_size(files) / 1e6:.1f} MB "
              f"({len(list(files.glob('*.jpg')))} files), {(_size(page) + _size(files)) / 1e6:.1f} MB in all")
        chromium = shutil.which("chromium") or shutil.which("chromium-browser")
        try:
            from playwright.sync_api import sync_playwright
        except ImportError:
            sync_playwright = None
        if not chromium or sync_playwright is None:
            print("no chromium or playwright: the page's load was not measured")
            return
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
            fcps, tables = [], []
            for _ in range(3):
                pg = browser.new_page(viewport={"width": 1280, "height": 900})
                pg.goto(page.as_uri())
                pg.wait_for_selector("#pairs tbody tr")
                fcps.append(pg.evaluate(
                    "performance.getEntriesByName('first-contentful-paint').map(e => e.startTime)[0]"))
                tables.append(pg.evaluate("performance.now()"))
                pg.close()
            browser.close()
        print(f"first contentful paint {sorted(fcps)[1]:.0f} ms, table rows present at {sorted(tables)[1]:.0f} ms "
              "(median of 3 loads)")


if __name__ == "__main__":
    main()
