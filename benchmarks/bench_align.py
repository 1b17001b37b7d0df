"""``homog align`` against Hugin's ``align_image_stack``, each tool as its own process on the same
frames: exposure brackets (3 frames +-2 EV, 5 frames +-3 EV, four scenes), focus stacks (5 frames,
1-5% magnification, a band of focus moving down), a 200-frame timelapse (chained; memory against
a 50-frame one) and a 10 s 720p video stabilised.

The residual of an aligned frame is measured the same way for both tools: the median, over 64 px
patches with texture that both it and the aligned reference cover unclipped, of the shift that
phase correlation finds between them (on histogram-equalised grey, so that exposures compare);
a stack's residual is the median over its frames. homog's frames are also scored against the
truth (mean corner error of H). Wall time and peak RSS are the process's (``os.wait4``).

``python benchmarks/bench_align.py [--only bracket,focus,timelapse,video] [--quick] [--write-docs]``
(needs ``apt-get install hugin-tools`` for the peer; without it, homog's figures alone).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _env import user_env

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from homog_cli.geometry import corner_error  # noqa: E402
from homog_cli.synthetic.stacks import render_stack  # noqa: E402

PATCH = 64
# Runs of each tool on each stack (the median is reported); one with --quick.
STACK_RUNS = 3
HOMOG = [sys.executable, "-m", "homog_cli.cli"]


def run(cmd: list, cwd=None) -> dict:
    """One process: wall s, peak RSS MB, exit code, stderr's tail. The peak is GNU time's (``%M``):
    a child forked from this process would count this process's memory from before its exec."""
    timer = ["/usr/bin/time", "-f", "homog-bench-rss %M"] if os.path.exists("/usr/bin/time") else []
    t0 = time.perf_counter()
    p = subprocess.run([*timer, *(str(c) for c in cmd)], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       env=user_env())
    s = time.perf_counter() - t0
    lines = p.stderr.decode("utf-8", "replace").strip().splitlines()
    rss = [float(x.split()[1]) / 1024 for x in lines if x.startswith("homog-bench-rss ")]
    return {"s": s, "rss_mb": rss[-1] if rss else float("nan"), "code": p.returncode,
            "err": [x for x in lines if not x.startswith("homog-bench-rss ")][-3:]}


def run_median(cmd: list, runs: int) -> dict:
    """:func:`run` ``runs`` times: the median wall time and peak RSS, the last run's code and tail
    (a stack takes 1-3 s, where one run's noise on a shared machine is a tenth of it)."""
    results = [run(cmd) for _ in range(runs)]
    last = results[-1]
    return {**last, "s": float(np.median([r["s"] for r in results])),
            "rss_mb": float(np.median([r["rss_mb"] for r in results])), "runs": runs}


def _equalised(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    alpha = img[..., -1] > 0 if img.ndim == 3 and img.shape[2] in (2, 4) else np.ones(img.shape[:2], bool)
    col = img[..., :-1] if img.ndim == 3 and img.shape[2] in (2, 4) else img
    if col.dtype != np.uint8:
        col = (col / 257).astype(np.uint8)
    grey = col if col.ndim == 2 or col.shape[2] == 1 else cv2.cvtColor(np.ascontiguousarray(col), cv2.COLOR_BGR2GRAY)
    grey = grey.reshape(grey.shape[:2])
    usable = alpha & (grey > 4) & (grey < 251)
    hist = np.bincount(grey[usable].ravel(), minlength=256).astype(float)
    cdf = np.cumsum(hist)
    lut = np.clip(255 * (cdf - cdf[0]) / max(cdf[-1] - cdf[0], 1), 0, 255).astype(np.float32)
    return lut[grey], usable


def residual(aligned: np.ndarray, reference: np.ndarray) -> float | None:
    """Median phase-correlation shift (px) over textured 64 px patches both cover unclipped."""
    import cv2

    a, ua = _equalised(aligned)
    r, ur = _equalised(reference)
    win = cv2.createHanningWindow((PATCH, PATCH), cv2.CV_32F)
    shifts = []
    h, w = a.shape
    for y in range(0, h - PATCH + 1, PATCH):
        for x in range(0, w - PATCH + 1, PATCH):
            m = ua[y:y + PATCH, x:x + PATCH] & ur[y:y + PATCH, x:x + PATCH]
            pa, pr = a[y:y + PATCH, x:x + PATCH], r[y:y + PATCH, x:x + PATCH]
            if m.mean() < 0.98 or pa.std() < 8 or pr.std() < 8:
                continue
            (dx, dy), resp = cv2.phaseCorrelate(pr, pa, win)
            if resp > 0.2:
                shifts.append(float(np.hypot(dx, dy)))
    return float(np.median(shifts)) if len(shifts) >= 5 else None


def _write_stack(folder: Path, kind: str, n: int, seed: int, ev: float = 2.0) -> tuple[list, dict]:
    import cv2

    s = render_stack(kind, n, rng=seed, ev=ev)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, name in enumerate(s.names):
        cv2.imwrite(str(folder / name), s.frame(k))
        paths.append(folder / name)
    return paths, s.to_dict()


def _truth_errors(record: dict, truth: dict) -> list:
    T = [np.array(v["H"]) for v in truth["views"]]
    r = record["reference"]
    out = []
    for k, f in enumerate(record["frames"]):
        if f["H"] is None:
            out.append(np.inf)
        elif k != r:
            out.append(corner_error(np.array(f["H"]), np.linalg.inv(T[r]) @ T[k], *f["size"]))
    return out


def homog_stack(paths: list, out: Path, extra=(), runs: int = 1) -> dict:
    res = run_median([*HOMOG, "align", *paths, "-o", out, "-q", "--overwrite", *extra], runs)
    rec = json.loads((out / "align.json").read_text()) if res["code"] == 0 else None
    return {**res, "record": rec}


def ais_stack(paths: list, ref: int, out: Path, extra=(), runs: int = 1) -> dict:
    if not shutil.which("align_image_stack"):
        return {"code": None}
    out.mkdir(parents=True, exist_ok=True)
    order = [paths[ref]] + [p for k, p in enumerate(paths) if k != ref]  # the first given is the reference
    res = run_median(["align_image_stack", "--align-to-first", "-f", "50", "-a", out / "ais_", *extra, *order], runs)
    res["order"] = [ref] + [k for k in range(len(paths)) if k != ref]
    return res


def stack_residuals_homog(rec: dict, out: Path) -> list:
    import cv2

    ref = cv2.imread(str(out / f"{rec['frames'][rec['reference']]['name']}.tif"), cv2.IMREAD_UNCHANGED)
    vals = []
    for f in rec["frames"]:
        if f["index"] == rec["reference"] or f["H"] is None:
            continue
        vals.append(residual(cv2.imread(str(out / f"{f['name']}.tif"), cv2.IMREAD_UNCHANGED), ref))
    return vals


def stack_residuals_ais(res: dict, out: Path) -> list:
    import cv2

    if res.get("code") != 0:
        return []
    files = sorted(out.glob("ais_*.tif"))
    if len(files) != len(res["order"]):
        return []
    ref = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
    return [residual(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), ref) for f in files[1:]]


def _med(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else float("nan")


def bench_stacks(work: Path, kind: str, quick: bool) -> list:
    rows = []
    cases = [(3, 2.0), (5, 3.0)] if kind == "bracket" else [(5, 0.0)]
    seeds = [1] if quick else [1, 2, 3, 4]
    for n, ev in cases:
        for seed in seeds:
            name = f"{kind}-{n}-{seed}"
            paths, truth = _write_stack(work / name / "in", kind, n, seed, ev)
            runs = 1 if quick else STACK_RUNS
            h = homog_stack(paths, work / name / "homog", runs=runs)
            a = ais_stack(paths, truth["reference"], work / name / "ais", ["-m"] if kind == "focus" else [], runs=runs)
            rec = h["record"]
            row = {"case": name, "frames": n, "ev": ev, "runs": runs, "homog_s": h["s"], "homog_mb": h["rss_mb"],
                   "homog_code": h["code"], "ais_s": a.get("s"), "ais_mb": a.get("rss_mb"), "ais_code": a.get("code")}
            if rec:
                row["homog_res"] = _med(stack_residuals_homog(rec, work / name / "homog"))
                row["homog_truth"] = _med(_truth_errors(rec, truth))
                row["verdicts"] = [f["verdict"] for f in rec["frames"]]
            row["ais_res"] = _med(stack_residuals_ais(a, work / name / "ais")) if a.get("code") == 0 else None
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def bench_timelapse(work: Path, quick: bool) -> list:
    rows = []
    for n in ([60] if quick else [50, 200]):
        name = f"timelapse-{n}"
        paths, truth = _write_stack(work / name / "in", "timelapse", n, 5)
        h = homog_stack(paths, work / name / "homog", ["--ref", "first"])
        rec = h["record"]
        errs = _truth_errors(rec, truth) if rec else [np.inf]
        row = {"case": name, "frames": n, "homog_s": h["s"], "homog_mb": h["rss_mb"], "homog_code": h["code"],
               "max_truth": float(np.max(errs)), "last_truth": float(errs[-1]), "mode": rec and rec["mode"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def _video(path: Path, seconds: float, fps: int = 30, size=(1280, 720)) -> None:
    """A shaky 720p clip of a plane: a slow pan with a hand's tremor (1-3 px, 0.3 degree)."""
    import cv2

    from homog_cli.synthetic.render import plane_texture, render_view

    gen = np.random.default_rng(9)
    tex = plane_texture("astronaut", gen, tiles=3, tile=900)
    w, h = size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for k in range(int(seconds * fps)):
        a = np.radians(0.3 * np.sin(k / 7.0) + gen.normal(0, 0.05))
        tx = (tex.shape[1] - w) / 2 + 1.5 * k * 0.3 + gen.normal(0, 2.0)
        ty = (tex.shape[0] - h) / 2 + gen.normal(0, 2.0)
        H = np.array([[np.cos(a), -np.sin(a), -tx], [np.sin(a), np.cos(a), -ty], [0, 0, 1.0]])
        out.write(cv2.cvtColor(np.clip(render_view(tex, H, w, h, max_supersample=2), 0, 255).astype(np.uint8),
                               cv2.COLOR_RGB2BGR))
    out.release()


def bench_video(work: Path, quick: bool) -> list:
    seconds = 3.0 if quick else 10.0
    src = work / "shaky.mp4"
    _video(src, seconds)
    rows = []
    for smooth in (0, 15):
        h = run([*HOMOG, "align", src, "-o", work / f"stable-{smooth}.mp4", "-q", "--smooth", str(smooth)])
        row = {"case": f"video {seconds:g} s 720p, smooth {smooth}", "seconds": seconds, "homog_s": h["s"],
               "homog_mb": h["rss_mb"], "homog_code": h["code"], "realtime": seconds / h["s"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def report(rows: dict) -> str:
    runs = max([r.get("runs", 1) for r in rows.get("bracket", []) + rows.get("focus", [])] or [1])
    timing = f"; times and memory the median of {runs} runs" if runs > 1 else ""
    out = [f"Each tool as its own process on the same frames (`python benchmarks/bench_align.py`{timing}); residual: the "
           "median phase-correlation shift of 64 px patches against the aligned reference, then the median over "
           "frames; truth: homog's mean corner error against the rendered truth.", ""]
    stacks = rows.get("bracket", []) + rows.get("focus", [])
    if stacks:
        out += ["| stack | homog residual / truth (px) | align_image_stack residual (px) | ratio | homog s / MB | "
                "align_image_stack s / MB | verdicts |", "|---|---|---|---|---|---|---|"]
        for r in stacks:
            ais = r.get("ais_res")
            ratio = f"{r['homog_res'] / ais:.2f}x" if ais and r.get("homog_res") is not None else "n/a"
            ais_text = "n/a" if ais is None else f"{ais:.3f}"
            ais_cost = "n/a" if r.get("ais_s") is None else f"{r['ais_s']:.1f} / {r['ais_mb']:.0f}"
            verdicts = " ".join(v[0] for v in r.get("verdicts", []))
            out.append(f"| {r['case']} | {r.get('homog_res', float('nan')):.3f} / "
                       f"{r.get('homog_truth', float('nan')):.3f} | {ais_text} | {ratio} | "
                       f"{r['homog_s']:.1f} / {r['homog_mb']:.0f} | {ais_cost} | {verdicts} |")
        out.append("")
    for r in rows.get("timelapse", []):
        out.append(f"- {r['case']} ({r['mode']}): every frame within {r['max_truth']:.3f} px of its truth (the last "
                   f"{r['last_truth']:.3f} px), {r['homog_s']:.1f} s, peak {r['homog_mb']:.0f} MB.")
    for r in rows.get("video", []):
        out.append(f"- {r['case']}: {r['homog_s']:.1f} s ({r['realtime']:.2f}x real time), peak {r['homog_mb']:.0f} MB.")
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="bracket,focus,timelapse,video")
    ap.add_argument("--quick", action="store_true", help="one scene, a 60-frame timelapse and a 3 s clip (CI's smoke)")
    ap.add_argument("--write-docs", action="store_true")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_align.json")
    ap.add_argument("--from-json", type=Path, nargs="+", default=None,
                    help="report the records of earlier runs (their --json; later files' sets replace earlier ones)")
    args = ap.parse_args(argv)
    only = set(args.only.split(","))
    rows = {}
    if args.from_json:
        for path in args.from_json:
            rows.update(json.loads(path.read_text()))
        text = report(rows)
        print(text)
        if args.write_docs:
            sys.path.insert(0, str(ROOT / "benchmarks"))
            from bench_pipeline import write_docs

            write_docs(text, "bench_align")
        return
    # The bytecode a pip install writes (an editable install leaves it to the first run).
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "homog_cli")], env=user_env(), check=False)
    with tempfile.TemporaryDirectory(prefix="homog-bench-align-") as tmp:
        work = Path(tmp)
        for kind in ("bracket", "focus"):
            if kind in only:
                rows[kind] = bench_stacks(work, kind, args.quick)
        if "timelapse" in only:
            rows["timelapse"] = bench_timelapse(work, args.quick)
        if "video" in only:
            rows["video"] = bench_video(work, args.quick)
    text = report(rows)
    print("\n" + text)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1, default=str))
    if args.write_docs:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from bench_pipeline import write_docs

        write_docs(text, "bench_align")


if __name__ == "__main__":
    main()
