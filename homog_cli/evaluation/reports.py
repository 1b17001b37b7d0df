"""Reports of an :class:`~homog_cli.evaluation.scores.Evaluation`: Markdown tables (summary,
calibration, per pair), JUnit XML for CI dashboards, and figures (cumulative error curves, the
bound's reliability diagram; matplotlib, the ``plot`` extra)."""

from __future__ import annotations

import math
import re

import numpy as np

from ..errors import InvalidInputError
from .scores import _BIN_NAMES, AUC_PX, SUCCESS_PX, Evaluation, PairScore, calibration

__all__ = ["markdown_table", "calibration_table", "per_pair_table", "junit_xml", "plot_curves", "plot_reliability",
           "PLOT_FORMATS"]


def _pyplot(fmt: str, flag: str):
    """matplotlib's pyplot on the Agg backend, for a figure in ``fmt``.

    Raises
    ------
    InvalidInputError
        An unknown format, or matplotlib missing (naming ``flag``).
    """
    if f".{fmt}" not in PLOT_FORMATS:
        raise InvalidInputError(f"plot: unknown format {fmt!r}; expected one of {', '.join(PLOT_FORMATS)}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise InvalidInputError(f"{flag} needs matplotlib: pip install 'homog[plot]'") from exc
    return plt


def _figure_bytes(plt, fig, fmt: str) -> bytes:
    """The figure encoded as ``fmt`` (PNG without the software tag, so that bytes repeat)."""
    import io

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, metadata={"Software": None} if fmt == "png" else None)
    plt.close(fig)
    return buf.getvalue()


def calibration_table(ev: "Evaluation") -> str:
    """The calibration of every estimator as Markdown: coverage and tightness of the bounds, then
    the verdict-by-error table."""
    out = []
    f = (lambda v, spec=".2f": "n/a" if v is None else format(v, spec))  # noqa: E731
    out.append("| estimator | bound covers | median bound/error | overlap bound covers | median | "
               "bounded | no bound | ok under 3 px | under 1 px ok |")
    out.append("|---|---|---|---|---|---|---|---|---|")
    for name, scores in ev.scores.items():
        c = calibration(scores)
        out.append(f"| {name} | {f(c['coverage'])} | {f(c['median_ratio'])} | {f(c['overlap_coverage'])} | "
                   f"{f(c['overlap_median_ratio'])} | {c['n_bounded']} | {c['n_unbounded']} | "
                   f"{f(c['ok_under_3px'])} | {f(c['under_1px_ok'])} |")
    for name, scores in ev.scores.items():
        t = calibration(scores)["verdicts"]
        out.append("")
        out.append(f"| {name}: verdict | " + " | ".join(f"{b} px" if b != "none" else "no H" for b in _BIN_NAMES)
                   + " |")
        out.append("|---|" + "---|" * len(_BIN_NAMES))
        for v, row in t.items():
            out.append(f"| {v} | " + " | ".join(str(row[b]) for b in _BIN_NAMES) + " |")
    return "\n".join(out) + "\n"


def plot_reliability(ev: "Evaluation", fmt: str = "png", title: str = "homog eval") -> bytes:
    """Reliability of the error bound: each pair's true error against its 95% bound (log axes),
    coloured by verdict, with the diagonal (a calibrated bound keeps 95% of the points on or
    under it) and the coverage in the title. Needs matplotlib.

    Raises
    ------
    InvalidInputError
        matplotlib missing, or an unknown format.
    """
    plt = _pyplot(fmt, "--reliability")
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=100)
    colours = {"ok": "tab:green", "suspect": "tab:orange", "failed": "tab:red"}
    lo, hi = 1e-3, 1e3
    for name, scores in ev.scores.items():
        pts = [(s.error_bound, s.error, s.verdict) for s in scores if math.isfinite(s.error) and s.error_bound]
        for v, col in colours.items():
            xy = np.array([(b, max(e, lo)) for b, e, vv in pts if vv == v])
            if len(xy):
                ax.scatter(xy[:, 0], xy[:, 1], s=14, c=col, alpha=0.7, label=f"{name}: {v} ({len(xy)})")
    ax.plot([lo, hi], [lo, hi], color="0.3", lw=1, label="error = bound")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("95% error bound, error_bound_px (px)")
    ax.set_ylabel("true mean corner error (px)")
    c = calibration(next(iter(ev.scores.values()), []))
    cov = "n/a" if c["coverage"] is None else f"{100 * c['coverage']:.1f}%"
    ax.set_title(f"{title}: bound covers {cov} of {c['n_bounded']} pairs")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _figure_bytes(plt, fig, fmt)


def junit_xml(scores: list[PairScore], regressions: list[dict] | None, name: str = "homog eval",
              success_px: float = 3.0, baseline: dict | None = None, abs_tol: float = 0.1,
              rel_tol: float = 0.25) -> str:
    """JUnit XML, one testcase per pair: a failure when it regressed (or, without a baseline, when its
    error is not under ``success_px``). Each testcase carries its error (``error_px``), the limit
    it was judged by (``threshold_px``: ``success_px``, or with ``baseline`` its error times
    ``1 + rel_tol`` plus ``abs_tol``, as :func:`compare`) and the baseline's error, as properties."""
    from xml.sax.saxutils import quoteattr as _quote

    def quoteattr(text: str) -> str:  # XML 1.0 has no control characters, even escaped
        return _quote(re.sub(r"[\x00-\x08\x0b\x0c\x0e-\x1f\ufffe\uffff]", "\ufffd", str(text)))

    judge_by_baseline = regressions is not None
    regressed = {r["id"]: r for r in (regressions or [])}
    baselines = {k: v for k, v in ((baseline or {}).get("pairs") or {}).items() if v is not None}
    limits = {k: v * (1 + rel_tol) + abs_tol for k, v in baselines.items()}
    cases, failures = [], 0
    for s in scores:
        attrs = f'classname={quoteattr(name)} name={quoteattr(s.id)} time="{s.seconds:.3f}"'
        err = "failed" if not math.isfinite(s.error) else f"{s.error:.6f}"
        limit = success_px if not judge_by_baseline else limits.get(s.id)
        props = (f'<properties><property name="error_px" value="{err}"/>'
                 + f'<property name="verdict" value="{s.verdict}"/>'
                 + (f'<property name="error_bound_px" value="{s.error_bound:.6f}"/>' if s.error_bound is not None
                    else "")
                 + (f'<property name="overlap_error_bound_px" value="{s.overlap_error_bound:.6f}"/>'
                    if s.overlap_error_bound is not None else "")
                 + (f'<property name="threshold_px" value="{limit:.6f}"/>' if limit is not None else "")
                 + (f'<property name="baseline_px" value="{baselines[s.id]:.6f}"/>' if s.id in baselines else "")
                 + "</properties>")
        msg = None
        if s.id in regressed:
            msg = "regressed: " + regressed[s.id]["why"]
        elif not judge_by_baseline and not s.error < success_px:
            msg = f"error {s.error:.3f} px is not under {success_px} px"
        if msg:
            failures += 1
            cases.append(f"  <testcase {attrs}>{props}<failure message={quoteattr(msg)}/></testcase>")
        else:
            cases.append(f"  <testcase {attrs}>{props}</testcase>")
    total = sum(s.seconds for s in scores)
    return (f'<?xml version="1.0" encoding="utf-8"?>\n<testsuite name={quoteattr(name)} tests="{len(scores)}" '
            f'failures="{failures}" errors="0" time="{total:.3f}">\n' + "\n".join(cases) + "\n</testsuite>\n")


def markdown_table(ev: Evaluation) -> str:
    """The summary of every estimator as a Markdown table."""
    head = ("| estimator | " + " | ".join(f"@{t}px" for t in SUCCESS_PX) + " | " + " | ".join(f"AUC@{t}" for t in AUC_PX)
            + " | median err (px) | failures | median s |")
    sep = "|" + "---|" * (3 + len(SUCCESS_PX) + len(AUC_PX) + 1)
    rows = []
    for name, s in ev.summaries.items():
        med = "inf" if s["median_error"] is None or not math.isfinite(s["median_error"]) else f"{s['median_error']:.3f}"
        rows.append(f"| {name} | " + " | ".join(f"{s['success'][f'{t}px']:.2f}" for t in SUCCESS_PX) + " | "
                    + " | ".join(f"{s['auc'][f'{t}px']:.3f}" for t in AUC_PX)
                    + f" | {med} | {s['failures']} | {s['median_seconds']:.2f} |")
    ground = []
    for name, scores in ev.scores.items():
        g = [s.error * s.ground_per_px for s in scores if s.ground_per_px and math.isfinite(s.error)]
        if g:
            ground.append(f"{name}: median error {float(np.median(g)):.4g} ground units (m), max "
                          f"{max(g):.4g}, over the {len(g)} pair(s) whose truth is georeferenced")
    return "\n".join([head, sep, *rows]) + "\n" + "".join(f"\n{line}\n" for line in ground)


#: Figure formats of :func:`plot_curves`, by the extension of ``--plot``.
PLOT_FORMATS = (".png", ".svg", ".pdf")


def plot_curves(ev: Evaluation, fmt: str = "png", title: str = "homog eval") -> bytes:
    """Cumulative error curves (fraction of pairs whose mean corner error is at most x px), one per
    estimator with its AUC@3/5/10 in the legend, on a log error axis from 0.01 to 100 px (a linear
    0-10 px axis crushes the sub-pixel curves into its first tick); failures never reach 1.

    Returns the figure encoded as ``fmt`` (``png``, ``svg`` or ``pdf``); needs matplotlib (the
    ``plot`` extra).

    Raises
    ------
    InvalidInputError
        matplotlib missing, or an unknown format.
    """
    plt = _pyplot(fmt, "--plot")

    n = len(next(iter(ev.scores.values()), []))
    fig, ax = plt.subplots(figsize=(7.2, 4.8), dpi=100)
    xs = np.logspace(-2, 2, 400)
    for name, scores in ev.scores.items():
        e = np.sort(np.array([s.error for s in scores], float))
        frac = np.searchsorted(e, xs, side="right") / max(e.size, 1)
        s = ev.summaries[name]
        auc_txt = ", ".join(f"AUC@{t} {s['auc'][f'{t}px']:.3f}" for t in AUC_PX)
        ax.step(xs, frac, where="post", label=f"{name} ({auc_txt}; {s['failures']} failed)")
    ax.set_xscale("log")
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(0, 1.02)
    for t in SUCCESS_PX:
        ax.axvline(t, color="0.85", lw=0.8, zorder=0)
    ax.set_xlabel("mean corner error of image a (px, log scale)")
    ax.set_ylabel("fraction of pairs with error <= x")
    ax.set_title(f"{title}: cumulative error, {n} pair{'s' if n != 1 else ''}")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _figure_bytes(plt, fig, fmt)


def clip_phrase(text: str, limit: int = 120) -> str:
    """``text`` cut to about ``limit`` characters at the end of a phrase (``; `` or ``, ``), with
    an ellipsis: a table cell never ends mid-phrase or on a dangling separator."""
    if len(text) <= limit:
        return text
    head = text[:limit]
    for sep in ("; ", ", ", " ("):
        cut = head.rfind(sep)
        if cut > limit // 3:
            return head[:cut].rstrip(" ,;(") + " …"
    return head[:head.rfind(" ")].rstrip(" ,;(") + " …" if " " in head else head + "…"


def per_pair_table(ev: Evaluation, threshold: float = 3.0, all_pairs: bool = False) -> str:
    """Markdown rows of the pairs whose error is above ``threshold`` px or that failed (all pairs
    with ``all_pairs``), per estimator; an empty string when none is."""
    rows = []
    for name, scores in ev.scores.items():
        for s in scores:
            if all_pairs or not s.error <= threshold:
                err = "failed" if not math.isfinite(s.error) else f"{s.error:.3f}"
                ov = "" if s.overlap_error is None else f"{s.overlap_error:.3f}"
                bound = "" if s.error_bound is None else f"{s.error_bound:.3f}"
                msg = clip_phrase((s.message or "").replace("|", "/"))
                rows.append(f"| {name} | {s.id} | {err} | {ov} | {s.verdict} | {bound} | {s.seconds:.2f} | {msg} |")
    if not rows:
        return ""
    return ("| estimator | pair | error (px) | overlap (px) | verdict | bound (px) | s | message |\n"
            "|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")

