"""What a report shows, from batch records (and, where the manifest gives truth, their scores):
one row per pair and the header's numbers. No file is read here; the caller brings the records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..evaluation import SUCCESS_PX
from ..quality import Verdict



@dataclass
class ReportData:
    """Everything the page shows.

    Attributes
    ----------
    title : str
    rows : list of dict
        One per pair: ``id``, ``a``, ``b``, ``verdict`` (ok | suspect | failed), ``error`` and
        ``overlap_error`` (px against the truth, None without truth or without an H), ``bound`` and
        ``overlap_bound`` (the result's own 95% bounds, px), ``n_inliers``, ``n_matches``,
        ``detector``, ``seconds``, ``reasons`` (one string), ``H`` (or None), ``images`` (what
        reading did to each image), ``overlay`` (a saved overlay's path, or None).
    counts : dict
        ``{"ok": n, "suspect": n, "failed": n}``.
    truth : bool
        Whether errors against the truth exist.
    success : dict or None
        Fraction of pairs within 1/3/5/10 px of the truth (failed pairs count as misses).
    coverage : dict or None
        How often the error bound held: ``{"covered": k, "bounded": n}``.
    provenance : dict
        ``versions`` and ``config_digests`` found in the records, ``config`` and ``seed`` when the
        batch wrote them (``batch.json``), ``started``/``written`` times.
    notes : list of str
        Anything the page must say it could not show (records missing, torn lines).
    """

    title: str
    rows: list
    counts: dict
    truth: bool
    success: dict | None = None
    coverage: dict | None = None
    provenance: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def _finite(x):
    return None if x is None or not isinstance(x, (int, float)) or not math.isfinite(x) else float(x)


def _row(rec: dict, score=None, row_id: str | None = None, overlay: str | None = None) -> dict:
    status = rec.get("status", "failed")
    verdict = "failed" if status != "ok" else (rec.get("verdict") or "ok")
    reasons = "; ".join(rec.get("reasons") or [])
    message = rec.get("error") or ""
    return {
        "id": rec.get("id", row_id),
        "a": rec.get("a"), "b": rec.get("b"),
        "verdict": verdict,
        "error": _finite(score.error) if score is not None else None,
        "overlap_error": _finite(score.overlap_error) if score is not None else None,
        "bound": _finite(rec.get("error_bound_px")),
        "overlap_bound": _finite(rec.get("overlap_error_bound_px")),
        "n_inliers": rec.get("n_inliers"), "n_matches": rec.get("n_matches"),
        "detector": rec.get("detector") or "",
        "seconds": _finite(rec.get("seconds")),
        "reasons": message if verdict == "failed" and message else reasons,
        "H": rec.get("H") if verdict != "failed" else None,
        "images": rec.get("images") or {},
        "overlay": overlay,
    }


def report_data(records: list[dict], *, title: str, scores: list | None = None, ids: list | None = None,
                overlays: dict | None = None, meta: dict | None = None, notes: list | None = None) -> ReportData:
    """The report of ``records`` (batch records, as :func:`homog_cli.io.load_results` reads them).

    Parameters
    ----------
    records : list of dict
    title : str
    scores : list of PairScore, optional
        The same pairs' scores against the truth (:func:`homog_cli.evaluation.score_record`), in
        the order of ``records``.
    ids : list of str, optional
        The ids, in the order of ``records``, for records that lack one (a pair the results do not
        hold, scored as failed).
    overlays : dict, optional
        ``{id: path}`` of overlays the batch saved (``--save-overlays``), reused for thumbnails.
    meta : dict, optional
        What the batch wrote about itself (``batch.json``: config, seed, version, started).
    notes : list of str, optional
    """
    overlays = overlays or {}
    rows = []
    for k, rec in enumerate(records):
        rid = rec.get("id") or (ids[k] if ids else f"pair {k}")
        rows.append(_row(rec, scores[k] if scores is not None else None, rid, overlays.get(rid)))
    counts = {v: sum(r["verdict"] == v for r in rows) for v in ("ok", "suspect", "failed")}
    success = coverage = None
    truth = scores is not None
    if truth and rows:
        errs = [s.error for s in scores]
        success = {f"{t:g}px": sum(math.isfinite(e) and e <= t for e in errs) / len(errs) for t in SUCCESS_PX}
        bounded = [(s.error, s.error_bound) for s in scores if s.error_bound is not None and math.isfinite(s.error)]
        coverage = {"covered": sum(e <= b for e, b in bounded), "bounded": len(bounded)}
    prov = {"versions": sorted({str(r.get("version")) for r in records if r.get("version")}),
            "config_digests": sorted({str(r.get("config_digest")) for r in records if r.get("config_digest")})}
    if meta:
        prov.update({k: meta[k] for k in ("config", "seed", "version", "started", "manifest") if k in meta})
    return ReportData(title=title, rows=rows, counts=counts, truth=truth, success=success, coverage=coverage,
                      provenance=prov, notes=list(notes or []))


def sort_key(row: dict):
    """Worst first: failed, then the largest error against the truth, else the largest bound."""
    bad = Verdict.parse(row["verdict"]).rank  # the worst first
    e = row["error"] if row["error"] is not None else (math.inf if row["verdict"] == "failed" else -1.0)
    b = row["bound"] if row["bound"] is not None else -1.0
    return (bad, -e, -b, row["id"] or "")
