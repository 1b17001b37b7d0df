"""Benchmark: mosaics at scale, ``homog stitch`` against cv2.Stitcher (SCANS) on synthetic grids.

Run by hand (10x10 takes a few minutes, most of it cv2.Stitcher):

    python benchmarks/bench_mosaic.py                     # 5x5 and 10x10 grids, medium preset
    python benchmarks/bench_mosaic.py --grids 3x3 --quick # smoke run
    python benchmarks/bench_mosaic.py --workers 2         # homog also with 2 worker processes
    python benchmarks/bench_mosaic.py --all-pairs         # homog also verifying every pair
    python benchmarks/bench_mosaic.py --grids 10x10 --seeds 0-11 --loss-scale 1.0
                                        # every view within 1 px for any seed? homog also with the
                                        # adjustment's loss at a fixed 1 px (before issue 27)

Each grid (``render_grid``: views of one plane with the truth of each view to the centre view,
written as PNGs) is stitched by each tool as its own process (imports, compiled-code loading and
writing the mosaic included): wall time and peak RSS (``wait4``). Measured:

* homog: every view's mean corner error against its truth, in the reference view
  (``evaluation.view_errors`` on the transforms of ``--report``), the pairs verified, and the
  adjustment's residuals;
* both: registration of the mosaic against the ground-truth mosaic rendered from the plane (SIFT
  matches, one homography, the median residual of its inliers: a drift-free mosaic is explained
  by one homography) and the PSNR after it; cv2.Stitcher reports no per-view transforms.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_end_to_end import STITCHER_SCRIPT, homog_cmd, run_process, start_launcher  # noqa: E402
from bench_stitch import _score  # noqa: E402


def parse_grid(spec: str) -> tuple[int, int]:
    r, c = spec.lower().split("x")
    return int(r), int(c)


def write_grid(folder: Path, grid) -> list[Path]:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, img in zip(grid.names, grid.images):
        p = folder / name
        cv2.imwrite(str(p), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        paths.append(p)
    return paths


def run_homog(paths, grid, tmp: Path, tag: str, extra: list[str]) -> dict:
    import cv2

    from homog_cli.evaluation import view_errors

    pano, rep = tmp / f"homog-{tag}.png", tmp / f"homog-{tag}.json"
    r = run_process(homog_cmd() + ["stitch", *map(str, paths), "-o", str(pano), "--report", str(rep), "-q", *extra])
    out = {"tool": f"homog {tag}".strip(), "s": r["s"], "mb": r["mb"], "ok": r["code"] == 0}
    if r["code"] != 0:
        out["error"] = r["stderr"]
        return out
    d = json.loads(rep.read_text())
    by_name = {Path(t["image"]).name: np.array(t["H"]) for t in d["transforms"]}
    T = [by_name.get(n) for n in grid.names]
    err = view_errors(T, grid.H_to_ref, [(im.shape[1], im.shape[0]) for im in grid.images], grid.reference)
    out.update(max_view_px=max(err), median_view_px=float(np.median(err)),
               pairs_tried=len(d["pairs"]), pairs_verified=sum(e["verdict"] == "ok" for e in d["pairs"]),
               adjustment=d.get("adjustment"), timings=d.get("timings"))
    out.update(_score(grid, cv2.imread(str(pano), cv2.IMREAD_UNCHANGED)))
    return out


def run_stitcher(paths, grid, tmp: Path) -> dict:
    import cv2

    pano = tmp / "stitcher.png"
    r = run_process([sys.executable, str(tmp / "stitcher_script.py"), str(pano), *map(str, paths)])
    out = {"tool": "cv2.Stitcher", "s": r["s"], "mb": r["mb"], "ok": r["code"] == 0}
    if r["code"] != 0:
        out["error"] = "status not OK"
        return out
    img = cv2.imread(str(pano))
    img = np.dstack([img, np.where(img.sum(axis=2) > 0, 255, 0).astype(np.uint8)])
    out.update(_score(grid, img))
    return out


def parse_seeds(spec: str) -> list[int]:
    """``0-11`` or ``0,2,4`` (or both: ``0-3,7``)."""
    out = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b) + 1) if b else [int(a)])
    return out


def fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def main(argv=None) -> None:
    start_launcher()  # before this process grows: see bench_end_to_end.LAUNCHER
    from homog_cli.synthetic import render_grid

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="5x5,10x10")
    ap.add_argument("--preset", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", default=None, help="several grids per size: 0-11 or 0,2,4 (overrides --seed)")
    ap.add_argument("--loss-scale", type=float, default=None,
                    help="also run homog with stitch.adjust_loss_scale fixed at this many px")
    ap.add_argument("--workers", type=int, default=1, help="also run homog with this many workers (> 1)")
    ap.add_argument("--all-pairs", action="store_true", help="also run homog verifying every pair")
    ap.add_argument("--no-stitcher", action="store_true", help="skip cv2.Stitcher (it takes minutes on 10x10)")
    ap.add_argument("--quick", action="store_true", help="smoke run: no registration scoring of large mosaics")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_mosaic.json")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="homog-bench-mosaic-") as td:
        tmp = Path(td)
        (tmp / "stitcher_script.py").write_text(STITCHER_SCRIPT)
        seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
        for spec, seed in [(g, s) for g in args.grids.split(",") for s in seeds]:
            R, C = parse_grid(spec)
            grid = render_grid(R, C, args.preset, rng=seed)
            paths = write_grid(tmp / f"{spec}-{seed}", grid)
            runs = [run_homog(paths, grid, tmp, "", [])]
            if args.loss_scale is not None:
                cfg = tmp / "loss.toml"
                cfg.write_text(f"[stitch]\nadjust_loss_scale = {args.loss_scale}\n")
                runs.append(run_homog(paths, grid, tmp, f"loss {args.loss_scale:g} px", ["--config", str(cfg)]))
            if args.workers > 1:
                runs.append(run_homog(paths, grid, tmp, f"--workers {args.workers}", ["--workers", str(args.workers)]))
            if args.all_pairs:
                cfg = tmp / "all.toml"
                cfg.write_text("[stitch]\nmax_partners = 100000\n")
                runs.append(run_homog(paths, grid, tmp, "all pairs", ["--config", str(cfg)]))
            if not args.no_stitcher:
                runs.append(run_stitcher(paths, grid, tmp))
            for r in runs:
                r.update(grid=spec, views=R * C, seed=seed)
                print(json.dumps({k: v for k, v in r.items() if k not in ("timings", "adjustment")}), flush=True)
            rows.extend(runs)
    print("\n| grid | seed | tool | s | MB | mosaic | worst view px | median view px | pairs verified / tried "
          "| registration px | PSNR dB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['grid']} | {r['seed']} | {r['tool']} | {r['s']:.2f} | {r['mb']:.0f} | {'ok' if r['ok'] else 'failed'} "
              f"| {fmt(r.get('max_view_px'))} | {fmt(r.get('median_view_px'), '.3f')} "
              f"| {r.get('pairs_verified', '-')} / {r.get('pairs_tried', '-')} "
              f"| {fmt(r.get('registration_px'), '.3f')} | {fmt(r.get('psnr'), '.1f')} |")
    for spec in args.grids.split(","):
        for seed in seeds:
            h = next(r for r in rows if r["grid"] == spec and r["seed"] == seed and r["tool"] == "homog")
            st = next((r for r in rows if r["grid"] == spec and r["seed"] == seed and r["tool"] == "cv2.Stitcher"),
                      None)
            if st is not None:
                print(f"{spec} seed {seed}: homog / cv2.Stitcher time {h['s'] / st['s']:.2f}x, memory "
                      f"{h['mb'] / st['mb']:.2f}x" + ("" if st["ok"] else " (cv2.Stitcher failed)"))
        if len(seeds) > 1:
            for tool in dict.fromkeys(r["tool"] for r in rows if r["grid"] == spec):
                mine = [r for r in rows if r["grid"] == spec and r["tool"] == tool]
                worst = [r.get("max_view_px") for r in mine if r.get("max_view_px") is not None]
                reg = [r.get("registration_px") for r in mine if r.get("registration_px") is not None]
                line = f"{spec} {tool} over {len(mine)} seeds:"
                if worst:
                    line += (f" worst view {min(worst):.2f}-{max(worst):.2f} px, within 1 px on "
                             f"{sum(w < 1 for w in worst)} of {len(mine)};")
                if reg:
                    line += f" registration {min(reg):.3f}-{max(reg):.3f} px;"
                print(line + f" median time {np.median([r['s'] for r in mine]):.2f} s")
    homog = {r["grid"]: r for r in rows if r["tool"] == "homog" and r["seed"] == seeds[0]}
    specs = args.grids.split(",")
    if len(specs) > 1:
        a, b = homog[specs[0]], homog[specs[-1]]
        print(f"homog {specs[-1]} / {specs[0]} time: {b['s'] / a['s']:.2f}x for {b['views'] / a['views']:.0f}x the "
              f"views (all pairs would be {b['views'] * (b['views'] - 1) / (a['views'] * (a['views'] - 1)):.1f}x)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1, default=float))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
