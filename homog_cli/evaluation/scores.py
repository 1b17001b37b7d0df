"""Scores against ground truth: per-pair corner error against the true mapping, success rates,
AUC, the calibration of the results' own claims (bound, verdict), baselines, and the runs that
produce them.

The metric is the mean corner error of image a (the HPatches metric,
:func:`homog_cli.geometry.corner_error`) in px, against the *true mapping*: the truth's H, or,
for a synthetic pair that breaks the plane model (``homog synth`` records the lenses, the relief
and the cameras), where each corner of a truly lies in b (:func:`true_errors`). Beside it, the RMS
error over the overlap (the pixels of a whose true position lies inside b: what a user warps). A
failed pair counts as an infinite error. ``AUC@t`` is the area under the cumulative error curve
from 0 to ``t`` px divided by ``t`` (1 = every pair exact).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import SCHEMA_VERSION
from ..io import code_version
from ..config import Config
from ..errors import InvalidInputError

__all__ = ["PairScore", "Evaluation", "summarise", "auc", "compare", "evaluate_manifest", "some_ids", "true_errors",
           "calibration", "view_errors", "SUCCESS_PX", "AUC_PX", "OVERLAP_GRID", "VERDICT_BINS"]


SUCCESS_PX = (1, 3, 5, 10)


AUC_PX = (3, 5, 10)


@dataclass(frozen=True)
class PairScore:
    id: str
    estimator: str
    error: float  # px, inf when failed
    seconds: float
    status: str  # ok | failed
    message: str = ""
    point_error: float | None = None
    overlap_error: float | None = None  # px, RMS over the overlap; None when failed or no overlap
    verdict: str = "failed"  # the result's own: ok | suspect | failed
    error_bound: float | None = None  # px, the result's error_bound_px
    overlap_error_bound: float | None = None  # px, the result's overlap_error_bound_px
    ground_per_px: float | None = None  # ground units (m) per px of b, for a georeferenced truth


def auc(errors: np.ndarray, t: float) -> float:
    """Area under the cumulative curve of ``errors`` from 0 to ``t``, over ``t`` (exact, piecewise)."""
    e = np.sort(np.asarray(errors, float))
    n = e.size
    if n == 0:
        return 0.0
    e = np.minimum(e, t)
    # recall(x) = #(e <= x) / n is a step function; its integral over [0, t] is sum(t - e_i) / n.
    return float(np.sum(t - e) / (n * t))


def summarise(scores: list[PairScore]) -> dict:
    """Success at 1/3/5/10 px, AUC@3/5/10, median error, failures, median and total time."""
    e = np.array([s.error for s in scores], float)
    finite = e[np.isfinite(e)]
    secs = np.array([s.seconds for s in scores], float)
    return {
        "n": len(scores),
        "success": {f"{t}px": float(np.mean(e < t)) if e.size else 0.0 for t in SUCCESS_PX},
        "auc": {f"{t}px": auc(np.where(np.isfinite(e), e, np.inf), t) for t in AUC_PX},
        # None when more than half failed (JSON has no infinity).
        "median_error": float(np.median(e)) if e.size and np.isfinite(np.median(e)) else None,
        "failures": int(sum(s.status != "ok" for s in scores)),
        "median_seconds": float(np.median(secs)) if secs.size else None,
        "total_seconds": float(secs.sum()),
        "finite_mean_error": float(finite.mean()) if finite.size else None,
        "median_overlap_error": _median_or_none([s.overlap_error for s in scores]),
    }


def _median_or_none(values) -> float | None:
    """The median with failures (None) as infinite; None when more than half failed."""
    v = np.array([math.inf if x is None else x for x in values], float)
    return float(np.median(v)) if v.size and np.isfinite(np.median(v)) else None


#: The grid of image a over which the overlap error is measured (pixel centres, columns x rows).
OVERLAP_GRID = (32, 24)


def true_errors(H: np.ndarray, mapping, size_a: tuple, size_b: tuple) -> tuple[float, float | None]:
    """Errors of an estimate ``H`` (a -> b) against the true mapping of a pair.

    Parameters
    ----------
    H : (3, 3) array
    mapping : callable
        Pixels of a ``(N, 2)`` -> their true positions in b ``(N, 2)``, NaN where there is none
        (:class:`~homog_cli.synthetic.violations.TrueMapping`; a homography's mapping for a plain
        truth).
    size_a, size_b : (width, height)

    Returns
    -------
    corner_error : float
        Mean distance (px of b) over the corner pixels of a (centres, as
        :func:`homog_cli.geometry.image_corners`) that have a true position; ``inf`` when ``H``
        sends one of them to infinity; the overlap error when no corner has one.
    overlap_error : float or None
        RMS distance over a :data:`OVERLAP_GRID` of a's pixels whose true position lies inside b;
        None when none does.
    """
    from ..geometry import apply_homography, image_corners

    w_a, h_a = size_a
    w_b, h_b = size_b
    gx, gy = np.meshgrid(np.linspace(0, w_a - 1, OVERLAP_GRID[0]), np.linspace(0, h_a - 1, OVERLAP_GRID[1]))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    t = mapping(grid)
    inside = np.isfinite(t).all(axis=1) & (t[:, 0] >= -0.5) & (t[:, 0] <= w_b - 0.5) & (t[:, 1] >= -0.5) \
        & (t[:, 1] <= h_b - 0.5)
    overlap = None
    if inside.any():
        d = np.linalg.norm(apply_homography(H, grid[inside]) - t[inside], axis=1)
        overlap = float(np.sqrt(np.mean(np.where(np.isfinite(d), d, np.inf) ** 2)))
    c = image_corners(w_a, h_a)
    tc = mapping(c)
    known = np.isfinite(tc).all(axis=1)
    if not known.any():
        return (overlap if overlap is not None else math.inf), overlap
    d = np.linalg.norm(apply_homography(H, c[known]) - tc[known], axis=1)
    return float(np.where(np.isnan(d), np.inf, d).mean()), overlap


@dataclass
class Evaluation:
    """Scores of every estimator on every pair, with their summaries."""

    scores: dict  # estimator -> list[PairScore]
    summaries: dict = field(default_factory=dict)
    missing: list = field(default_factory=list)  # ids without a record in the results scored (as failed)
    records: dict = field(default_factory=dict)  # estimator -> the batch records scored (for homog_cli.report)

    def __post_init__(self):
        self.summaries = {k: summarise(v) for k, v in self.scores.items()}

    def to_dict(self) -> dict:
        return {
            "estimators": list(self.scores),
            "summary": self.summaries,
            "pairs": {k: [{"id": s.id, "error": (None if not math.isfinite(s.error) else s.error),
                           "status": s.status, "seconds": s.seconds, "message": s.message,
                           "point_error": s.point_error, "overlap_error": s.overlap_error,
                           "verdict": s.verdict, "error_bound_px": s.error_bound,
                           "overlap_error_bound_px": s.overlap_error_bound,
                           "error_ground": (s.error * s.ground_per_px if s.ground_per_px and math.isfinite(s.error)
                                            else None)} for s in v]
                      for k, v in self.scores.items()},
            "calibration": {k: calibration(v) for k, v in self.scores.items()},
            "missing": list(self.missing),
            "schema_version": SCHEMA_VERSION, "version": code_version(),
        }

    def baseline(self, estimator: str | None = None) -> dict:
        """The per-pair errors of one estimator, as ``--save-baseline`` writes them."""
        estimator = estimator or next(iter(self.scores))
        return {"estimator": estimator, "schema_version": SCHEMA_VERSION, "version": code_version(),
                "pairs": {s.id: (None if not math.isfinite(s.error) else round(s.error, 6))
                          for s in self.scores[estimator]},
                "summary": self.summaries[estimator]}


#: Error bins of the verdict-by-error table (px): <1, 1-3, 3-10, >10 (failed pairs: "none").
VERDICT_BINS = (1.0, 3.0, 10.0)


_BIN_NAMES = ("<1", "1-3", "3-10", ">10", "none")


def calibration(scores: list[PairScore]) -> dict:
    """How the results' own claims hold against the truth.

    Returns
    -------
    dict
        ``coverage``: fraction of the pairs with an H and a bound whose error is at most its
        ``error_bound_px`` (None when none has one), ``overlap_coverage`` the same for
        ``overlap_error_bound_px``, ``median_ratio``/``overlap_median_ratio``: median of
        bound/error (1 = tight, much above 3 = uselessly wide), ``n_bounded``, ``n_unbounded``
        (an H without a bound), ``verdicts``: per verdict the count of pairs in each error bin
        (:data:`VERDICT_BINS`; ``none``: no H), ``ok_under_3px`` (fraction of the ok results
        under 3 px) and ``under_1px_ok`` (fraction of the results under 1 px that are ok).
    """
    def cover(pairs):
        if not pairs:
            return None, None
        e = np.array([p[0] for p in pairs])
        b = np.array([p[1] for p in pairs])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(e > 0, b / np.maximum(e, 1e-12), np.inf)
        return float(np.mean(e <= b)), float(np.median(ratio))

    solved = [s for s in scores if math.isfinite(s.error)]
    corner = [(s.error, s.error_bound) for s in solved if s.error_bound is not None]
    overlap = [(s.overlap_error, s.overlap_error_bound) for s in solved
               if s.overlap_error_bound is not None and s.overlap_error is not None]
    cov, ratio = cover(corner)
    ocov, oratio = cover(overlap)
    table = {v: dict.fromkeys(_BIN_NAMES, 0) for v in ("ok", "suspect", "failed")}
    for s in scores:
        verdict = s.verdict if s.verdict in table else "failed"
        name = "none" if not math.isfinite(s.error) else _BIN_NAMES[int(np.searchsorted(VERDICT_BINS, s.error,
                                                                                         side="right"))]
        table[verdict][name] += 1
    oks = [s for s in solved if s.verdict == "ok"]
    under1 = [s for s in solved if s.error < 1.0]
    return {"coverage": cov, "median_ratio": ratio, "overlap_coverage": ocov, "overlap_median_ratio": oratio,
            "n_bounded": len(corner), "n_unbounded": len(solved) - len(corner), "verdicts": table,
            "ok_under_3px": float(np.mean([s.error < 3.0 for s in oks])) if oks else None,
            "under_1px_ok": float(np.mean([s.verdict == "ok" for s in under1])) if under1 else None}


def compare(scores: list[PairScore], baseline: dict, *, abs_tol: float = 0.1, rel_tol: float = 0.25,
            solved_px: float = 10.0) -> list[dict]:
    """Pairs that regressed against ``baseline``: error above ``base * (1 + rel_tol) + abs_tol`` px,
    or failed where the baseline had an error under ``solved_px``. Pairs absent from the baseline are
    not judged.

    Raises
    ------
    InvalidInputError
        A baseline without a ``pairs`` table.
    """
    if not isinstance(baseline, dict) or not isinstance(baseline.get("pairs"), dict):
        raise InvalidInputError("baseline: expected a JSON object with a 'pairs' table (as --save-baseline writes)")
    regressions = []
    for s in scores:
        if s.id not in baseline["pairs"]:
            continue
        base = baseline["pairs"][s.id]
        base = math.inf if base is None else float(base)
        limit = base * (1 + rel_tol) + abs_tol
        if not math.isfinite(s.error) and base < solved_px:
            regressions.append({"id": s.id, "error": None, "baseline": base, "by": None,
                                "why": f"failed ({s.message}); baseline {base:.3f} px"})
        elif math.isfinite(s.error) and s.error > limit:
            regressions.append({"id": s.id, "error": s.error, "baseline": None if not math.isfinite(base) else base,
                                "by": s.error - base, "limit": limit,
                                "why": f"{s.error:.3f} px against {base:.3f} px (+{s.error - base:.3f} px)"})
    return regressions


# ----------------------------------------------------------------------------- evaluation runs
def score_record(rec: dict, row: dict, estimator: str):
    """A :class:`PairScore` from a batch record and its manifest row."""
    from ..geometry import transfer_error
    from ..io import read_image, read_matches, read_truth
    from ..synthetic.violations import TrueMapping

    if row.get("truth") is None:
        raise InvalidInputError(f"pair {row['id']!r}: the manifest gives no truth (column 'truth')")
    H_true, truth = read_truth(row["truth"])
    mapping = TrueMapping.from_truth(truth, H_true)
    secs = float(rec.get("seconds", 0.0))
    if rec.get("status") != "ok" or rec.get("H") is None:
        return PairScore(row["id"], estimator, math.inf, secs, "failed", rec.get("error", ""), verdict="failed")
    H = np.asarray(rec["H"], float)
    sizes = []
    for key in ("a", "b"):
        size = rec.get(f"size_{key}")
        if size is None:
            img = read_image(row[key])
            size = (img.shape[1], img.shape[0])
        sizes.append(tuple(size))
    err, overlap_err = true_errors(H, mapping, *sizes)
    point_err = None
    if row.get("points"):
        src, dst, _ = read_matches(row["points"])
        point_err = float(np.mean(transfer_error(H, src, dst)))
    reasons = "; ".join(rec.get("reasons") or [])
    return PairScore(row["id"], estimator, err, secs, "ok", reasons, point_err, overlap_err,
                     verdict=rec.get("verdict") or "ok", error_bound=rec.get("error_bound_px"),
                     overlap_error_bound=rec.get("overlap_error_bound_px"),
                     ground_per_px=(truth.get("geo") or {}).get("ground_per_px"))


def evaluate_manifest(rows: list[dict], config: Config, *, estimators=("homog",), seed: int = 0,
                      results: list[dict] | None = None, workers: int = 1, progress=None):
    """Run (or read from ``results``) every pair for each estimator and score it against its truth.

    Raises
    ------
    InvalidInputError
        An unknown estimator, a pair without truth (checked before anything runs), or ``results``
        that hold no record of any pair of the manifest (those of another manifest). Pairs of the
        manifest missing from ``results`` are scored as failed and listed in ``missing``.

    ``estimators`` are robust methods of :data:`homog_cli.config.METHODS`. One estimator runs the
    whole pipeline with it (``homog``: the default configuration). Several are a comparison of
    estimators: the full pipeline with ``config``'s own method is the first row (``pipeline``,
    what ``results``, a baseline and JUnit judge), then each estimator as an estimator (row
    ``EST (no refit)``): the same features, matching and escalation, without the tracked refit,
    which would replace every estimator's answer with its own and leave rows that differ by noise.
    Returns an :class:`~homog_cli.evaluation.Evaluation`.
    """
    import dataclasses
    import tempfile

    from ..batch import RESULTS_NAME, load_results, run_batch
    from ..config import METHODS
    
    bad = [e for e in estimators if e not in METHODS]
    if bad:
        raise InvalidInputError(f"estimators: unknown {bad[0]!r}; expected some of {', '.join(METHODS)}")
    no_truth = [row["id"] for row in rows if row.get("truth") is None]
    if no_truth:
        # Checked before anything runs: a manifest without truth cannot be scored.
        raise InvalidInputError(f"manifest: {len(no_truth)} of {len(rows)} pair(s) have no truth (column 'truth'): "
                                + some_ids(no_truth))
    # The truth files are read before anything runs too: a bad one is found in a second, not
    # after the last pair.
    from ..io import read_truth

    for row in rows:
        read_truth(row["truth"])
    scores, missing, records = {}, [], {}
    if results is not None:
        recorded = {r["id"] for r in results}
        missing = [row["id"] for row in rows if row["id"] not in recorded]
        if len(missing) == len(rows):
            raise InvalidInputError(f"results: no record matches a pair of the manifest (missing: "
                                    f"{some_ids(missing)}); "
                                    "are they the results of another manifest?")
        # Same ids are not the same pairs: each record must have been made from the manifest
        # row's own images, or it would be scored against another pair's truth.
        by_id = {r["id"]: r for r in results}
        wrong = [row["id"] for row in rows if row["id"] in by_id and not same_inputs(by_id[row["id"]], row)]
        if wrong:
            raise InvalidInputError(f"results: {len(wrong)} record(s) were made from other images than the "
                                    f"manifest's rows: {some_ids(wrong)} (results of another suite with the "
                                    "same ids? rerun them with homog batch)")
    if len(estimators) == 1:
        runs = [(estimators[0], dataclasses.replace(config, robust=dataclasses.replace(config.robust,
                                                                                       method=estimators[0])))]
    else:
        bare = dataclasses.replace(config.pipeline, track=False)
        runs = [("pipeline", config)] + [
            (f"{est} (no refit)", dataclasses.replace(config, pipeline=bare,
                                                      robust=dataclasses.replace(config.robust, method=est)))
            for est in estimators]
    for n, (est, cfg) in enumerate(runs):
        if results is not None and n == 0:
            by_id = {r["id"]: r for r in results}
            # A pair without a record counts as failed, never as skipped: a CI job must not pass
            # because half its results are missing.
            recs = [by_id.get(row["id"], {"status": "failed", "error": "no result recorded"}) for row in rows]
        else:
            if len(runs) > 1 and hasattr(progress, "stage"):
                progress.stage(f"eval {est}", len(rows))  # each estimator counts the pairs again
            with tempfile.TemporaryDirectory(prefix="homog-eval-") as tmp:
                run_batch(rows, cfg, tmp, seed=seed, workers=workers, progress=progress)
                by_id = {r["id"]: r for r in load_results(Path(tmp) / RESULTS_NAME)}
            recs = [by_id[row["id"]] for row in rows]
        scores[est] = [score_record(rec, row, est) for rec, row in zip(recs, rows)]
        records[est] = recs
    return Evaluation(scores, missing=missing, records=records)


def same_inputs(rec: dict, row: dict, *, missing_ok: bool = False) -> bool:
    """Whether a batch record was made from the manifest row's images: by size and SHA-256 when
    the record carries them (``inputs``), else (records of homog before 0.2) by resolved path.
    With ``missing_ok`` an image that no longer exists does not count against it (a report
    shows it as missing)."""
    import os

    from ..io import file_digest

    inputs = rec.get("inputs")
    if not inputs:
        return all(os.path.realpath(str(rec.get(k, ""))) == os.path.realpath(str(row[k])) for k in ("a", "b"))
    for k in ("a", "b"):
        want = inputs.get(k) or {}
        try:
            size = os.stat(row[k]).st_size
        except OSError:
            if missing_ok:
                continue
            return False
        if want.get("size") != size or want.get("sha256") != file_digest(row[k]):
            return False
    return True


def some_ids(ids: list, most: int = 10) -> str:
    """Up to ``most`` ids joined by commas, and how many more: ``"a, b and 3 more"``."""
    return ", ".join(ids[:most]) + (f" and {len(ids) - most} more" if len(ids) > most else "")


def view_errors(transforms: list, truth_to_ref: list, sizes: list, reference: int) -> list[float]:
    """Mean corner error (px, in the reference view) of each view of a mosaic against its truth.

    ``transforms[k]`` maps view k into the mosaic (None for a view left out: ``inf``);
    ``truth_to_ref[k]`` maps it into view ``reference`` (``views.json``). The estimate is taken
    into the same frame, ``inv(transforms[reference]) @ transforms[k]``, so the mosaic's own
    reference and canvas do not matter; the reference view itself scores 0.

    Raises
    ------
    InvalidInputError
        Lists of different lengths, or the reference view left out of the mosaic.
    """
    from ..errors import InvalidInputError
    from ..geometry import corner_error

    if not len(transforms) == len(truth_to_ref) == len(sizes):
        raise InvalidInputError("view_errors: expected as many transforms, truths and sizes")
    if transforms[reference] is None:
        raise InvalidInputError(f"view_errors: the reference view {reference} is not in the mosaic")
    back = np.linalg.inv(transforms[reference])
    return [float("inf") if T is None else corner_error(back @ T, H, w, h)
            for T, H, (w, h) in zip(transforms, truth_to_ref, sizes)]

