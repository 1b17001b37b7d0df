"""How far each shared pair's published truth is from what its images say.

Not a benchmark of homog: a check of the data the benchmarks score against, made the way
``../shared/data/oxford/README.md`` describes its ``truth_vs_matches_px``: image b is warped onto
image a with the published H, features are detected and matched again in the two (now nearly
identical) views, the homography G that best fits those matches is found (MAGSAC++ at 1 px), and
the images' own homography ``H @ G`` is compared with H by the benchmarks' metric (mean corner
error, px of b). Each pair is checked with two detectors (SIFT and AKAZE), whose spread says how
well the images themselves pin the metric down; iguazu, whose truth is the identity by
construction, gives the check's floor.

``--start homog`` starts the same check at homog's estimate instead of the published H (what the
images say near homog's answer, scored against the truth): on the synthetic suite, whose truth is
exact, that is a refinement of homog's H by re-matching, measured beside homog's own.

Run by hand: ``python benchmarks/truth_check.py [--only real,oxford,synthetic] [--start truth|homog]
[--write-docs]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_pipeline import shared_pairs, synthetic_pairs, write_docs  # noqa: E402
from homog_cli.features import to_grey  # noqa: E402
from homog_cli.geometry import corner_error  # noqa: E402
from homog_cli.io import read_image  # noqa: E402
from homog_cli.pipeline import align_pair  # noqa: E402

METHODS = ("sift", "akaze")


def images_homography(a: np.ndarray, b: np.ndarray, H: np.ndarray, method: str) -> tuple[np.ndarray, int]:
    """What the images say the homography is, found near ``H``: ``(H @ G, inliers of G)``."""
    import cv2

    h, w = a.shape
    H_inv = np.linalg.inv(H)
    warped = cv2.warpPerspective(b, H_inv, (w, h), flags=cv2.INTER_LINEAR)
    valid = cv2.warpPerspective(np.full(b.shape, 255, np.uint8), H_inv, (w, h), flags=cv2.INTER_NEAREST)
    valid = cv2.erode(valid, np.ones((25, 25), np.uint8))  # no keypoint on the warp's border
    if method == "sift":
        det, norm = cv2.SIFT_create(8000), cv2.NORM_L2
    else:
        factory = getattr(cv2, "AKAZE_create", None) or cv2.xfeatures2d.AKAZE_create
        det, norm = factory(), cv2.NORM_HAMMING
    ka, da = det.detectAndCompute(a, valid)
    kb, db = det.detectAndCompute(warped, valid)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return H, 0
    good = [m for m, n in (x for x in cv2.BFMatcher(norm).knnMatch(da, db, k=2) if len(x) == 2)
            if m.distance < 0.8 * n.distance]
    pa = np.float64([ka[m.queryIdx].pt for m in good]).reshape(-1, 2)
    pb = np.float64([kb[m.trainIdx].pt for m in good]).reshape(-1, 2)
    near = np.linalg.norm(pa - pb, axis=1) < 3.0  # the views agree to a few px where H is right
    if near.sum() < 8:
        return H, 0
    cv2.setRNGSeed(0)
    G, inl = cv2.findHomography(pa[near], pb[near], cv2.USAC_MAGSAC, 1.0, maxIters=10000, confidence=0.9999)
    if G is None:
        return H, 0
    return H @ G, int(inl.sum())


def check_pair(a_path, b_path, H: np.ndarray, start: str = "truth") -> dict | None:
    """The images' homography found near the published ``H`` (``start="truth"``) or near homog's
    estimate (``"homog"``), scored against ``H`` per method; None when homog finds no H."""
    A, B = read_image(a_path), read_image(b_path)
    a, b = to_grey(A)[0], to_grey(B)[0]
    size = (a.shape[1], a.shape[0])
    out = {}
    H0 = H
    if start == "homog":
        H0 = align_pair(A, B, rng=0).H
        if H0 is None:
            return None
        out["homog"] = float(corner_error(H0, H, *size))
    for m in METHODS:
        H_img, n = images_homography(a, b, H0, m)
        out[m] = {"px": float(corner_error(H_img, H, *size)), "inliers": n}
    return out


def report(rows: list[dict], start: str = "truth") -> str:
    if start == "homog":
        lines = ["| pair | homog, px | re-matched from it: SIFT, px | AKAZE, px |", "|---|---|---|---|"]
        lines += [f"| {r['set']}/{r['id']} | {r['homog']:.3f} | {r['sift']['px']:.3f} | {r['akaze']['px']:.3f} |"
                  for r in rows]
        groups = {name: {name} for name in dict.fromkeys(r["set"] for r in rows)}
        if {"real", "oxford"} <= set(groups):
            groups["real + oxford"] = {"real", "oxford"}
        for name, sets in groups.items():
            e = np.array([[r["homog"], r["sift"]["px"], r["akaze"]["px"]] for r in rows if r["set"] in sets])
            lines.append(f"| **{name}: median / within 1 px** | {np.median(e[:, 0]):.3f} / {(e[:, 0] < 1).sum()} | "
                         f"{np.median(e[:, 1]):.3f} / {(e[:, 1] < 1).sum()} | "
                         f"{np.median(e[:, 2]):.3f} / {(e[:, 2] < 1).sum()} |")
        return "\n".join(lines)
    lines = ["| pair | SIFT, px | AKAZE, px | the set's own check, px |", "|---|---|---|---|"]
    for r in rows:
        pub = "" if r["published"] is None else f"{r['published']:.2f}"
        lines.append(f"| {r['set']}/{r['id']} | {r['sift']['px']:.2f} ({r['sift']['inliers']}) | "
                     f"{r['akaze']['px']:.2f} ({r['akaze']['inliers']}) | {pub} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="real,oxford", help="comma-separated sets of real, oxford, synthetic")
    ap.add_argument("--start", choices=("truth", "homog"), default="truth",
                    help="start the check at the published H (default) or at homog's estimate")
    ap.add_argument("--json", type=Path, default=None,
                    help="records (default benchmarks/results/truth_check.json, or truth_check_homog.json)")
    ap.add_argument("--write-docs", action="store_true", help="rewrite this check's section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    rows = []
    for name in args.only.split(","):
        for p in synthetic_pairs() if name == "synthetic" else shared_pairs(name):
            # Only the reliable pairs are worth scoring homog on; every pair's truth is worth checking.
            if args.start == "homog" and not p["reliable"]:
                continue
            found = check_pair(p["a"], p["b"], p["H"], args.start)
            if found is None:
                print(f"{p['set']:>9} {p['id']:<14} homog found no H", flush=True)
                continue
            r = {"id": p["id"], "set": p["set"], "published": p["truth"], **found}
            rows.append(r)
            print(f"{p['set']:>9} {p['id']:<14}" + (f" homog {r['homog']:6.3f}" if "homog" in r else "")
                  + f" sift {r['sift']['px']:6.3f} akaze {r['akaze']['px']:6.3f}"
                  + ("" if not p["truth"] else f"  published check {p['truth']:.2f}"), flush=True)
    out = args.json or ROOT / "benchmarks" / "results" / ("truth_check.json" if args.start == "truth"
                                                          else "truth_check_homog.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    text = report(rows, args.start)
    print("\n" + text)
    if args.write_docs:
        write_docs(text + "\n", "truth_check" if args.start == "truth" else "truth_check_homog")


if __name__ == "__main__":
    main()
