"""Benchmark: the two-image pipeline against the plain OpenCV script, per sequence, on every data
set with ground truth, and leave-one-sequence-out figures for the rules that were tuned.

Run by hand (about ten minutes):

    python benchmarks/bench_pipeline.py                       # everything; --write-docs rewrites docs/benchmarks.md
    python benchmarks/bench_pipeline.py --only real,oxford    # the dev sets alone
    python benchmarks/bench_pipeline.py --only extreme --extreme 12

Sets: ``../shared/data/real`` (20 pairs) and ``../shared/data/oxford`` (30 pairs, with a check of
each published truth: where it is above 1 px the truth, not the estimate, limits what an error can
show), the committed synthetic suite, a synthetic suite of extreme views (``--preset views``:
grazing tilts, 4-6x zooms, both) and unrelated pairs (the first image of each sequence against the
next sequence's). The peer is the ten-line OpenCV script (SIFT, ratio 0.8, USAC_MAGSAC at 3 px)
on the same images in the same process, one thread for OpenCV and numpy's BLAS for both.

Leave-one-sequence-out: each rule's setting is chosen on nine sequences and scored on the tenth,
for the refit's photometric margin (``pipeline.refit_photometric_gain``) and the evidence threshold
that refuses unrelated pairs (``overlap.EVIDENCE_LOG_NFA``). Both are evaluated offline from what
the default run records (the evidence each pair's selection read, every attempt's support).
"""

from __future__ import annotations

import os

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

from homog_cli.bounds import chance_support  # noqa: E402
from homog_cli.config import load_config  # noqa: E402
from homog_cli.errors import HomogError  # noqa: E402
from homog_cli.geometry import corner_error  # noqa: E402
from homog_cli.io import read_homography, read_image, read_json, read_manifest  # noqa: E402
from homog_cli.pipeline import align_pair  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
SETS = ("real", "oxford", "synthetic", "extreme", "unrelated")


# ----------------------------------------------------------------------------- the pairs
def is_reliable(pair_id: str, truth: float | None) -> bool:
    """Whether a shared pair's published truth is good to 1 px: its check against the images'
    matches (``truth_vs_matches_px``) where the set has one; boat 1-6 aside, whose pixels prefer
    homog's H to the published one (docs/benchmarks.md, calibration)."""
    return truth <= 1.0 if truth is not None else pair_id != "boat 1-6"


def checked_truths(path: Path = ROOT / "benchmarks" / "results" / "truth_check.json") -> dict:
    """``{(set, pair id): px}``: how far each published truth is from what the images say, by
    ``benchmarks/truth_check.py`` (its SIFT figure, the Oxford README's method); empty if it
    has not been run."""
    if not path.exists():
        return {}
    return {(r["set"], r["id"]): r["sift"]["px"] for r in json.loads(path.read_text())}


def shared_pairs(name: str) -> list[dict]:
    d = DATA / name
    if not (d / "manifest.json").exists():
        return []
    out = []
    for p in json.loads((d / "manifest.json").read_text())["pairs"]:
        truth = p.get("truth_vs_matches_px")
        pid = f"{p['a'].split('/')[0]} 1-{Path(p['b']).stem[-1]}"
        out.append({"id": pid, "set": name, "seq": p["a"].split("/")[0],
                    "a": d / p["a"], "b": d / p["b"], "H": read_homography(d / p["H_a_to_b"]), "truth": truth,
                    "reliable": is_reliable(pid, truth), "within3": truth is None or truth <= 3.0})
    return out


def synthetic_pairs() -> list[dict]:
    rows = read_manifest(ROOT / "data" / "synthetic" / "manifest.csv")
    return [{"id": r["id"], "set": "synthetic", "seq": r["id"].split("-")[0], "a": r["a"], "b": r["b"],
             "H": np.asarray(read_json(r["truth"])["H"]), "truth": 0.0, "reliable": True, "within3": True} for r in rows]


def extreme_pairs(n: int) -> list[dict]:
    from homog_cli.synthetic import EXTREME_VIEWS, render_scene, scene_seed

    out = []
    for k in range(n):
        name = EXTREME_VIEWS[k % len(EXTREME_VIEWS)]
        s = render_scene(name, rng=scene_seed(7, k))
        out.append({"id": f"{name}-{k:04d}", "set": "extreme", "seq": name, "images": (s.image_a, s.image_b),
                    "H": s.H, "truth": 0.0, "reliable": True, "within3": True})
    return out


def unrelated_pairs(related: list[dict]) -> list[dict]:
    firsts = {}
    for p in related:
        firsts.setdefault(p["seq"], p["a"])
    seqs = list(firsts)
    return [{"id": f"{s} x {seqs[(i + 1) % len(seqs)]}", "set": "unrelated", "seq": s, "a": firsts[s],
             "b": firsts[seqs[(i + 1) % len(seqs)]], "H": None} for i, s in enumerate(seqs)]


# ----------------------------------------------------------------------------- the runs
def opencv_script(a, b):
    import cv2

    ga = a if a.ndim == 2 else cv2.cvtColor(a[..., :3], cv2.COLOR_BGR2GRAY)
    gb = b if b.ndim == 2 else cv2.cvtColor(b[..., :3], cv2.COLOR_BGR2GRAY)
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(ga, None)
    kb, db = sift.detectAndCompute(gb, None)
    if da is None or db is None or len(ka) < 4 or len(kb) < 4:
        return None
    good = [m for m, n in (x for x in cv2.BFMatcher().knnMatch(da, db, k=2) if len(x) == 2)
            if m.distance < 0.8 * n.distance]
    if len(good) < 4:
        return None
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    H, _ = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, 3.0, maxIters=10000, confidence=0.999)
    return H


def _err(H, truth, size):
    if H is None or truth is None:
        return None
    try:
        return float(corner_error(np.asarray(H), truth, *size))
    except HomogError:
        return None


def _nfa(att: dict, size_b) -> float:
    thr = att.get("effective", {}).get("robust", {}).get("threshold", 3.0)
    return chance_support(att["n_matches"], att.get("n_inliers", 0), thr, size_b[0] * size_b[1])


def run_pair(p: dict, config=None) -> dict:
    a, b = p["images"] if "images" in p else (read_image(p["a"]), read_image(p["b"]))
    size, size_b = (a.shape[1], a.shape[0]), (b.shape[1], b.shape[0])
    rec = {k: p[k] for k in ("id", "set", "seq", "truth", "reliable", "within3") if k in p}
    t = time.perf_counter()
    try:
        r = align_pair(a, b, config, rng=0)
    except HomogError as exc:
        r, rec["error"] = None, str(exc)
    rec["s"] = time.perf_counter() - t
    if r is not None:
        sel = r.quality.metrics.get("selection") or {}
        rec.update(verdict=str(r.verdict), detector=r.detector, err=_err(r.H, p["H"], size),
                   escalated=r.escalated, esc_s=r.timings["escalation"] / 1e3,
                   refused="no overlap" in " ".join(r.quality.reasons))
        if sel:
            base = r.attempts[sel["base_attempt"]]
            # The refit is the last tracked attempt (a suspect first fit's may precede the
            # escalation's steps, decision 012).
            refit = next(x for x in reversed(r.attempts) if x["detector"] == sel["refinement"])
            rec["sel"] = {"taken": sel["taken"], "admits": sel["evidence"].get("bound_admits"),
                          "dist": sel["evidence"].get("corner_distance_px"),
                          "bound": sel["evidence"].get("base_error_bound_px"),
                          "worse_verdict": "verdict" in sel.get("why", ""),
                          "gain": (sel["evidence"].get("photometric") or {}).get("gain"),
                          "base_err": _err(base.get("H"), p["H"], size),
                          "refit_err": _err(refit.get("H"), p["H"], size)}
        # Support of the attempts up to the escalation's first step (what a refusal reads).
        first_steps = [x for x in r.attempts if not x["detector"].endswith(("+track", "+guided"))][:2]
        rec["min_log_nfa"] = min(_nfa(x, size_b) for x in first_steps)
    else:
        rec.update(verdict="failed", err=None, refused="no overlap" in rec.get("error", ""), min_log_nfa=math.inf)
    t = time.perf_counter()
    rec["cv_err"] = _err(opencv_script(a, b), p["H"], size)
    rec["cv_s"] = time.perf_counter() - t
    return rec


# ----------------------------------------------------------------------------- the tables
def _e(x):
    return math.inf if x is None else x


def _med(xs):
    xs = [_e(x) for x in xs]
    return float(np.median(xs)) if xs else math.nan


def sequence_table(recs: list[dict]) -> list[str]:
    lines = ["| sequence | pairs | truth reliable to 3 px: homog / script within 3 px | truth reliable to 1 px: "
             "homog / script within 1 px | median error homog / script (px) | median s homog / script |",
             "|---|---|---|---|---|---|"]
    seqs = list(dict.fromkeys(r["seq"] for r in recs))
    for s in seqs:
        R = [r for r in recs if r["seq"] == s]
        r3 = [r for r in R if r["within3"]]
        r1 = [r for r in R if r["reliable"]]
        lines.append(f"| {s} | {len(R)} | {len(r3)}: {sum(_e(r['err']) <= 3 for r in r3)} / "
                     f"{sum(_e(r['cv_err']) <= 3 for r in r3)} | {len(r1)}: {sum(_e(r['err']) <= 1 for r in r1)} / "
                     f"{sum(_e(r['cv_err']) <= 1 for r in r1)} | {_med([r['err'] for r in R]):.2f} / "
                     f"{_med([r['cv_err'] for r in R]):.2f} | {np.median([r['s'] for r in R]):.2f} / "
                     f"{np.median([r['cv_s'] for r in R]):.2f} |")
    return lines


def reliable_summary(recs: list[dict]) -> list[str]:
    rel = [r for r in recs if r["reliable"]]
    if not rel:
        return []
    out = [_counts(f"On the {len(rel)} pairs whose truth is reliable to 1 px", rel)]
    checked = checked_truths()
    if checked:
        # The real set has no check of its own: benchmarks/truth_check.py makes the Oxford one there.
        def check(r):
            return r["truth"] if r.get("truth") is not None else checked.get((r["set"], r["id"]), math.inf)
        ok = [r for r in recs if check(r) <= 1.0 and r["id"] != "boat 1-6"]
        out += ["", _counts(f"On the {len(ok)} pairs whose truth passes the check at 1 px (the real set's by "
                            f"benchmarks/truth_check.py; it sets aside {', '.join(r['id'] for r in rel if r not in ok) or 'none'} "
                            f"of the above)", ok)]
    return out


def _counts(title: str, rel: list[dict]) -> str:
    mh, mc = _med([r["err"] for r in rel]), _med([r["cv_err"] for r in rel])
    off = ", ".join(f"{r['id']} {_e(r['err']):.1f}" for r in rel if _e(r["err"]) > 3) or "none"
    return (f"{title}: within 3 px homog {sum(_e(r['err']) <= 3 for r in rel)}, "
            f"the script {sum(_e(r['cv_err']) <= 3 for r in rel)}; within 1 px homog {sum(_e(r['err']) <= 1 for r in rel)}, "
            f"the script {sum(_e(r['cv_err']) <= 1 for r in rel)}; median error {mh:.3f} px against {mc:.3f} "
            f"({mh / mc:.2f}x). Over 3 px: {off}.")


# ----------------------------------------------------------------------------- leave one sequence out
def _select(rec, floor: float, gain: float) -> float | None:
    """The error the pipeline would report with ``refit_admit_px = floor`` and
    ``refit_photometric_gain = gain``."""
    s = rec.get("sel")
    if not s or s.get("dist") is None or s["worse_verdict"]:
        return rec["err"]
    g = s["gain"]
    take = s["dist"] <= max(floor, s["bound"] or 0.0) or (g is not None and g >= gain)
    return s["refit_err"] if take else s["base_err"]


RULE_GRID = [(f, g) for f in (0.0, 0.25, 0.5, 1.0, 2.0, 4.0) for g in (0.005, 0.01, 0.02, 0.05)]


def loso_refit(recs: list[dict]) -> list[str]:
    rel = [r for r in recs if r["reliable"] and r.get("sel")]
    seqs = list(dict.fromkeys(r["seq"] for r in rel))

    def score(rs, rule):
        # Within 1 px first, then the geometric mean error: every pair counts (the median sits
        # on one pair and ties over most of the grid); the first rule of the grid wins a tie.
        es = np.array([_e(_select(r, *rule)) for r in rs])
        return (int((es <= 1).sum()), -float(np.mean(np.log10(np.clip(es, 1e-3, 1e3)))))

    lines = ["| held-out sequence | rules tied best on the others (of 24) | the defaults (1, 0.02) among them | "
             "held out, the first of them: within 1 px / median (px) | held out, the defaults |",
             "|---|---|---|---|---|"]
    for s in seqs:
        train = [r for r in rel if r["seq"] != s]
        test = [r for r in rel if r["seq"] == s]
        best = max(score(train, x) for x in RULE_GRID)
        tied = [x for x in RULE_GRID if score(train, x) == best]
        rule = tied[0]
        es, e0 = [_e(_select(r, *rule)) for r in test], [_e(_select(r, 1.0, 0.02)) for r in test]
        lines.append(f"| {s} | {len(tied)}: ({rule[0]:g}, {rule[1]:g}) first | {'yes' if (1.0, 0.02) in tied else 'no'} | "
                     f"{sum(e <= 1 for e in es)} of {len(es)} / {np.median(es):.2f} | "
                     f"{sum(e <= 1 for e in e0)} / {np.median(e0):.2f} |")
    return lines


def loso_evidence(recs: list[dict], grid=(-2.0, -5.0, -10.0, -20.0, -40.0, -80.0), default: float = -10.0) -> list[str]:
    """Each sequence held out: the thresholds of the evidence that refuse no related pair of the
    others and the most unrelated ones (a plateau: it is reported whole, with its middle in log
    NFA, the rule the default follows), and what the default does to the held-out sequence."""
    related = [r for r in recs if r["set"] != "unrelated"]
    unrelated = [r for r in recs if r["set"] == "unrelated"]
    seqs = list(dict.fromkeys(r["seq"] for r in related))

    def refused(r, t):
        return r["min_log_nfa"] >= t

    def score(rel, unrel, t):  # no related pair refused, then as many unrelated as possible
        return (-sum(refused(r, t) for r in rel), sum(refused(r, t) for r in unrel))

    lines = ["| held-out sequence | thresholds best on the others (log10 NFA) | their middle | held out with the "
             "default: related refused / unrelated refused | most support of a related pair at the first steps |",
             "|---|---|---|---|---|"]
    for s in seqs:
        tr = [r for r in related if r["seq"] != s]
        tu = [r for r in unrelated if r["seq"] != s]
        best = max(score(tr, tu, x) for x in grid)
        plateau = [x for x in grid if score(tr, tu, x) == best]
        rs = [r for r in related if r["seq"] == s]
        us = [r for r in unrelated if r["seq"] == s]
        worst = max(r["min_log_nfa"] for r in rs)
        middle = min(plateau, key=lambda x: abs(x - (max(plateau) + min(plateau)) / 2))
        lines.append(f"| {s} | {max(plateau):g} to {min(plateau):g} | {middle:g} | "
                     f"{sum(refused(r, default) for r in rs)} of {len(rs)} / {sum(refused(r, default) for r in us)} of "
                     f"{len(us)} | {worst:.0f} |")
    return lines


# ----------------------------------------------------------------------------- main
def report(recs: list[dict]) -> str:
    out = ["Each pair in this process, the plain OpenCV script beside it (`python benchmarks/bench_pipeline.py`; "
           "mean corner error against the published truth):", ""]
    for name, title in (("real", "`../shared/data/real`"), ("oxford", "`../shared/data/oxford`"),
                        ("synthetic", "the committed synthetic suite"), ("extreme", "extreme views (synthetic)")):
        R = [r for r in recs if r["set"] == name]
        if R:
            out += [f"**{title}**", ""] + sequence_table(R) + [""]
    dev = [r for r in recs if r["set"] in ("real", "oxford")]
    out += reliable_summary(dev) + [""]
    refused = [r["id"] for r in dev + [r for r in recs if r["set"] in ("synthetic", "extreme")] if r.get("refused")]
    esc = [r["esc_s"] for r in dev if r.get("escalated")]
    out.append(f"Refused as \"no overlap\": {', '.join(refused) or 'no related pair'}. Escalation ran on {len(esc)} of "
               f"{len(dev)} dev pairs" + (f", median {np.median(esc):.1f} s." if esc else "."))
    U = [r for r in recs if r["set"] == "unrelated"]
    easy = [r["s"] for r in dev if not r.get("escalated")]
    if U:
        out.append(f"Unrelated pairs: {sum(bool(r.get('refused')) for r in U)} of {len(U)} refused as \"no overlap\", "
                   f"{sum(r['verdict'] == 'failed' for r in U)} failed in all, median {np.median([r['s'] for r in U]):.2f} s "
                   f"({np.median([r['s'] for r in U]) / np.median(easy):.2f}x an unescalated dev pair's median "
                   f"{np.median(easy):.2f} s, in this process).")
    X = [r for r in recs if r["set"] == "extreme"]
    if X:
        out.append(f"Extreme views: {sum(_e(r['err']) <= 3 for r in X)} of {len(X)} within 3 px "
                   f"(the script {sum(_e(r['cv_err']) <= 3 for r in X)}), median {np.median([r['s'] for r in X]):.2f} s.")
    if dev:
        out += ["", "Leave one sequence out, the refit's admission (the dev sequences and the synthetic suite's "
                "presets, truth reliable to 1 px):", ""] + loso_refit([r for r in recs if r["set"] in
                                                                     ("real", "oxford", "synthetic")])
    if U:
        out += ["", "Leave one sequence out, the evidence that refuses a pair:", ""] + loso_evidence(
            recs)
    return "\n".join(out) + "\n"


def write_docs(text: str, section: str = "bench_pipeline") -> None:
    """Replace the section between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->`` of
    docs/benchmarks.md with ``text``."""
    path = ROOT / "docs" / "benchmarks.md"
    doc = path.read_text()
    a, b = f"<!-- {section}:begin -->\n", f"<!-- {section}:end -->"
    i, j = doc.index(a) + len(a), doc.index(b)
    path.write_text(doc[:i] + text + doc[j:])
    print(f"wrote {path} ({section})")


def main(argv=None):
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(SETS), help=f"comma-separated sets of {', '.join(SETS)}")
    ap.add_argument("--extreme", type=int, default=24, help="extreme-view pairs (default 24)")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_pipeline.json")
    ap.add_argument("--config", type=Path, default=None,
                    help="run homog with this TOML config (to compare a setting; default: the defaults)")
    ap.add_argument("--write-docs", action="store_true", help="rewrite this benchmark's section of docs/benchmarks.md")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="report the records of an earlier run (its --json) instead of running")
    args = ap.parse_args(argv)
    if args.from_json is not None:
        recs = json.loads(args.from_json.read_text())
        for r in recs:  # the rule as it is now, not as it was when the records were made
            if r.get("set") in ("real", "oxford"):
                r["reliable"] = is_reliable(r["id"], r.get("truth"))
        text = report(recs)
        print(text)
        if args.write_docs:
            write_docs(text)
        return
    only = set(args.only.split(","))
    cv2.setNumThreads(1)
    pairs = []
    for name in ("real", "oxford"):
        if name in only:
            pairs += shared_pairs(name)
    if "synthetic" in only:
        pairs += synthetic_pairs()
    if "extreme" in only:
        pairs += extreme_pairs(args.extreme)
    if "unrelated" in only:
        pairs += unrelated_pairs(shared_pairs("real") + shared_pairs("oxford"))
    config = load_config(args.config.read_text(), str(args.config)) if args.config is not None else None
    recs = []
    for p in pairs:
        rec = run_pair(p, config)
        recs.append(rec)
        print(f"{p['set']:>9} {rec['id']:<22} homog {_e(rec['err']):8.2f} px {rec['s']:5.2f} s {rec['verdict']:<8} "
              f"script {_e(rec['cv_err']):8.2f} px {rec['cv_s']:5.2f} s", flush=True)
    text = report(recs)
    print("\n" + text)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(recs, indent=1, default=str))
    if args.write_docs:
        write_docs(text)


if __name__ == "__main__":
    main()
