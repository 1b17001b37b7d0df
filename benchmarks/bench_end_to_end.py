"""Benchmark: homog as users run it, one process per job, beside the plain OpenCV script and
cv2.Stitcher run the same way.

Run by hand (10-20 minutes; ``--quick`` for a smoke run of a minute):

    python benchmarks/bench_end_to_end.py                  # small real pairs, large copies, stitching
    python benchmarks/bench_end_to_end.py --only large --sizes 12
    python benchmarks/bench_end_to_end.py --quick

Each tool is its own process (interpreter start, imports, compiled-code loading, decoding and
output writing included), with the machine's default threads for both, as a user would run them.
Wall time is measured around the process, peak memory is the child's maximum resident set
(``os.wait4``). Accuracy is the mean corner error (px) of image a against the pair's ground truth.

- small: the 20 real pairs of ``../shared/data/real`` (0.3-0.6 MP) as they are.
- large: pairs 1-2 and 1-3 of each real sequence, resized (bicubic) to a long side of 4000 px
  (12-13 MP) and 6000 px (27-29 MP) and stored as JPEG (quality 92), with the ground truth mapped
  accordingly (``S_b H S_a^-1`` with pixel centres kept). Built in a temporary folder; nothing is
  committed. Their content is upscaled, so it is smoother than a phone photo's, and the ground
  truth's own error (about 1 px at the original size) grows with the scale.
- stitch: the six images of boat and of graf: ``homog stitch`` against cv2.Stitcher (SCANS); for
  homog, each view's agreement with the sequence's ground truth H1toN (mean corner error of image
  1 mapped through the mosaic's transforms).

The peers: ``opencv_script`` below (SIFT, ratio 0.8, USAC_MAGSAC at 3 px, H written as text) and
``stitcher_script`` (cv2.Stitcher_create(cv2.Stitcher_SCANS), mosaic written as PNG).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from _env import user_env

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from homog_cli.geometry import corner_error, pixel_scale  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real"

OPENCV_SCRIPT = '''
import sys
import cv2
import numpy as np
a = cv2.imread(sys.argv[1], cv2.IMREAD_GRAYSCALE)
b = cv2.imread(sys.argv[2], cv2.IMREAD_GRAYSCALE)
sift = cv2.SIFT_create()
ka, da = sift.detectAndCompute(a, None)
kb, db = sift.detectAndCompute(b, None)
good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.8 * n.distance]
pa = np.float64([ka[m.queryIdx].pt for m in good])
pb = np.float64([kb[m.trainIdx].pt for m in good])
H, mask = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, 3.0, maxIters=10000, confidence=0.999)
if H is None:
    sys.exit(1)
np.savetxt(sys.argv[3], H)
'''

STITCHER_SCRIPT = '''
import sys
import cv2
images = [cv2.imread(p) for p in sys.argv[2:]]
status, pano = cv2.Stitcher_create(cv2.Stitcher_SCANS).stitch(images)
if status != cv2.Stitcher_OK:
    sys.exit(1)
cv2.imwrite(sys.argv[1], pano)
'''


# Processes are started by a small launcher, not by the benchmark itself: Linux records the
# memory high-water mark of the process image an exec replaces (exec_mmap), so a child forked from
# a benchmark that holds rendered images and mosaics would report at least the benchmark's own
# peak RSS (measured: 958 MB for a cv2.Stitcher run whose own peak is a third of that).
LAUNCHER = r"""
import json, os, subprocess, sys, time
for line in sys.stdin:
    cmd = json.loads(line)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode(errors="replace")  # to EOF first: a full pipe would block it
    proc.stderr.close()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    print(json.dumps({"s": wall, "mb": usage.ru_maxrss / 1024.0, "code": os.waitstatus_to_exitcode(status),
                      "stderr": err[-300:]}), flush=True)
"""
_launcher = None


def start_launcher() -> None:
    """Start the launcher now, while this process is small (call it first thing)."""
    global _launcher
    if _launcher is None:
        _launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=user_env())


def run_process(cmd: list[str]) -> dict:
    """Wall time (s), peak RSS (MB) and exit code of one process, started by the launcher."""
    start_launcher()
    _launcher.stdin.write(json.dumps([str(c) for c in cmd]) + "\n")
    _launcher.stdin.flush()
    return json.loads(_launcher.stdout.readline())


def homog_cmd() -> list[str]:
    exe = shutil.which("homog")
    return [exe] if exe else [sys.executable, "-m", "homog_cli.cli"]


def image_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def real_pairs():
    pairs = json.loads((REAL / "manifest.json").read_text())["pairs"]
    return [(f"{p['a'].split('/')[0]} {p['a'].split('/')[1][:-4][-1]}-{p['b'].split('/')[1][:-4][-1]}",
             REAL / p["a"], REAL / p["b"], np.loadtxt(REAL / p["H_a_to_b"])) for p in pairs]


def scaled_copy(src: Path, long_side: int, dst: Path):
    """``src`` resized to ``long_side`` (bicubic), written as JPEG q92; returns its ``pixel_scale``."""
    import cv2

    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    h, w = img.shape[:2]
    f = long_side / max(w, h)
    size = (round(w * f), round(h * f))
    big = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(dst), big, [cv2.IMWRITE_JPEG_QUALITY, 92])
    return pixel_scale(size[0] / w, size[1] / h)


def compare_pair(name, a, b, H_true, tmp: Path) -> dict:
    w, h = image_size(a)
    out_h = tmp / "homog.json"
    out_c = tmp / "opencv.txt"
    for f in (out_h, out_c):
        f.unlink(missing_ok=True)
    rh = run_process(homog_cmd() + ["estimate", str(a), str(b), "-o", str(out_h), "-q"])
    rc = run_process([sys.executable, str(tmp / "opencv_script.py"), str(a), str(b), str(out_c)])
    e_h = e_c = float("inf")
    if out_h.exists():
        d = json.loads(out_h.read_text())
        if d.get("H") is not None:
            e_h = corner_error(np.asarray(d["H"]), H_true, w, h)
    if out_c.exists():
        e_c = corner_error(np.loadtxt(out_c), H_true, w, h)
    return {"pair": name, "mp": w * h / 1e6, "homog": rh, "opencv": rc, "err_homog": e_h, "err_opencv": e_c}


def fmt_err(e: float) -> str:
    return "fail" if not np.isfinite(e) else f"{e:.2f}"


def report(rows: list[dict], title: str) -> None:
    print(f"\n### {title}\n")
    print("| pair | MP | homog s | OpenCV s | ratio | homog MB | OpenCV MB | ratio | homog err px | OpenCV err px |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['pair']} | {r['mp']:.1f} | {r['homog']['s']:.2f} | {r['opencv']['s']:.2f} | "
              f"{r['homog']['s'] / r['opencv']['s']:.2f} | {r['homog']['mb']:.0f} | {r['opencv']['mb']:.0f} | "
              f"{r['homog']['mb'] / r['opencv']['mb']:.2f} | {fmt_err(r['err_homog'])} | {fmt_err(r['err_opencv'])} |")
    t_ratio = statistics.median(r["homog"]["s"] / r["opencv"]["s"] for r in rows)
    m_ratio = statistics.median(r["homog"]["mb"] / r["opencv"]["mb"] for r in rows)
    solved = lambda key, t: sum(r[key] < t for r in rows)
    worse = [r["pair"] for r in rows if np.isfinite(r["err_opencv"]) and r["err_opencv"] < 10
             and not r["err_homog"] <= r["err_opencv"] + 0.25]
    print(f"\nmedian wall time {statistics.median(r['homog']['s'] for r in rows):.2f} s against "
          f"{statistics.median(r['opencv']['s'] for r in rows):.2f} s (median ratio {t_ratio:.2f}x); "
          f"median peak RSS {statistics.median(r['homog']['mb'] for r in rows):.0f} MB against "
          f"{statistics.median(r['opencv']['mb'] for r in rows):.0f} MB (median ratio {m_ratio:.2f}x)")
    print(f"under 3 px: homog {solved('err_homog', 3)}/{len(rows)}, OpenCV {solved('err_opencv', 3)}/{len(rows)}; "
          f"pairs where homog is worse than OpenCV + 0.25 px (OpenCV under 10 px): {', '.join(worse) or 'none'}")


def bench_small(tmp: Path, quick: bool) -> None:
    pairs = real_pairs()
    if quick:
        pairs = pairs[::5]
    rows = []
    for name, a, b, H in pairs:
        rows.append(compare_pair(name, a, b, H, tmp))
        print(f"  {name}: {rows[-1]['homog']['s']:.2f} s / {rows[-1]['opencv']['s']:.2f} s", file=sys.stderr)
    report(rows, "Small real pairs, one process each")


def bench_large(tmp: Path, sizes: list[int], quick: bool) -> None:
    pairs = [p for p in real_pairs() if p[0].endswith(("1-2", "1-3"))]
    if quick:
        pairs = pairs[:2]
    for mp in sizes:
        long_side = {12: 4000, 27: 6000}.get(mp, int(round((mp * 1e6 * 4 / 3) ** 0.5)))
        rows = []
        for name, a, b, H in pairs:
            ca, cb = tmp / f"a_{long_side}.jpg", tmp / f"b_{long_side}.jpg"
            Sa, Sb = scaled_copy(a, long_side, ca), scaled_copy(b, long_side, cb)
            rows.append(compare_pair(name, ca, cb, Sb @ H @ np.linalg.inv(Sa), tmp))
            print(f"  {name} @ {rows[-1]['mp']:.1f} MP: {rows[-1]['homog']['s']:.2f} s / "
                  f"{rows[-1]['opencv']['s']:.2f} s", file=sys.stderr)
        report(rows, f"Large copies (long side {long_side} px), one process each")


def bench_stitch(tmp: Path) -> None:
    print("\n### Stitching the six images of a sequence, one process each\n")
    print("| sequence | homog s | cv2.Stitcher s | ratio | homog MB | Stitcher MB | homog | Stitcher | "
          "homog vs H1toN (px), views 2..6 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for seq in ("boat", "graf"):
        folder = REAL / seq
        imgs = sorted(p for p in folder.iterdir() if p.stem.startswith("img"))
        pano_h, pano_c, rep = tmp / f"{seq}_homog.png", tmp / f"{seq}_cv.png", tmp / f"{seq}.json"
        for f in (pano_h, pano_c, rep):
            f.unlink(missing_ok=True)
        rh = run_process(homog_cmd() + ["stitch", *map(str, imgs), "-o", str(pano_h), "--report", str(rep), "-q"])
        rc = run_process([sys.executable, str(tmp / "stitcher_script.py"), str(pano_c), *map(str, imgs)])
        agree = []
        if rep.exists() and json.loads(rep.read_text()).get("status") == "ok":
            T = {Path(t["image"]).name: np.asarray(t["H"]) for t in json.loads(rep.read_text())["transforms"]}
            w, h = image_size(imgs[0])
            for k in range(2, 7):
                name = f"img{k}{imgs[0].suffix}"
                if imgs[0].name in T and name in T:
                    est = np.linalg.inv(T[name]) @ T[imgs[0].name]
                    agree.append(f"{corner_error(est, np.loadtxt(folder / f'H1to{k}p'), w, h):.2f}")
                else:
                    agree.append("left out")
        print(f"| {seq} | {rh['s']:.2f} | {rc['s']:.2f} | {rh['s'] / rc['s']:.2f} | {rh['mb']:.0f} | {rc['mb']:.0f} | "
              f"{'ok' if rh['code'] == 0 else 'failed'} | {'ok' if rc['code'] == 0 else 'failed'} | "
              f"{' / '.join(agree) or '-'} |")


def main() -> None:
    start_launcher()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="small,large,stitch", help="comma-separated: small, large, stitch")
    ap.add_argument("--sizes", default="12,27", help="large copies, MP (12 -> 4000 px, 27 -> 6000 px long side)")
    ap.add_argument("--quick", action="store_true", help="a few pairs of each part (smoke run)")
    args = ap.parse_args()
    if not (REAL / "manifest.json").exists():
        sys.exit(f"the real pairs are not at {REAL}")
    parts = {p.strip() for p in args.only.split(",")}
    with tempfile.TemporaryDirectory(prefix="homog-e2e-") as tmp_name:
        tmp = Path(tmp_name)
        (tmp / "opencv_script.py").write_text(OPENCV_SCRIPT)
        (tmp / "stitcher_script.py").write_text(STITCHER_SCRIPT)
        # One untimed run first, so that the files and the compiled module are in the page cache.
        run_process(homog_cmd() + ["estimate", str(REAL / "graf/img1.png"), str(REAL / "graf/img2.png"), "-q",
                                   "-o", str(tmp / "warm.json")])
        if "small" in parts:
            bench_small(tmp, args.quick)
        if "large" in parts:
            bench_large(tmp, [int(s) for s in args.sizes.split(",")], args.quick)
        if "stitch" in parts:
            bench_stitch(tmp)


if __name__ == "__main__":
    main()
