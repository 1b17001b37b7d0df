"""What a batch did and the state of its results: the summary the exit code reports, and its
failures grouped by kind."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

__all__ = ["BatchSummary", "failure_reason", "failure_label"]


@dataclass
class BatchSummary:
    """What :func:`run_batch` did, and the state of the results file it leaves.

    Attributes
    ----------
    total : int
        Pairs in the manifest.
    done, skipped, failed : int
        Pairs run by this call, reused from the results file, and failed among those run.
    seconds : float
    signal : int or None
        The signal that interrupted the run (SIGINT for Ctrl-C, SIGTERM, SIGHUP), None when it
        ran to its end.
    failed_ids : list of str
        Every pair of the manifest whose record in the results file is failed, whichever run wrote
        it: the state of the results, which the exit code reports.
    missing_ids : list of str
        Pairs of the manifest with no record (only after an interruption).
    suspect_ids : list of str
        Pairs whose record is solved with the verdict ``suspect`` (``--fail-on suspect`` fails on them).
    failure_groups : dict
        The failed pairs grouped by reason (:func:`failure_reason`): ``{reason: [ids]}``, the most
        frequent first.
    retryable_ids : list of str
        Failed pairs that a rerun with the same inputs and config can change (the worker died,
        out of memory, an internal error); a retry cannot change the others.
    """

    total: int
    done: int
    skipped: int
    failed: int
    seconds: float
    signal: int | None = None  # the signal that interrupted the run, None when none did
    failed_ids: list = field(default_factory=list)
    missing_ids: list = field(default_factory=list)
    suspect_ids: list = field(default_factory=list)
    failure_groups: dict = field(default_factory=dict)
    retryable_ids: list = field(default_factory=list)


def _headline(error: str | None) -> str:
    """A failure's message without the file it names and its details (after `` (`` or ``; ``)."""
    text = (error or "no error recorded").strip()
    if text.startswith("estimation failed: "):
        text = text[len("estimation failed: "):]
    text = re.sub(r"^\S*[/\\.]\S*: ", "", text)  # a leading path: 'x/a.png: corrupt JPEG data'
    return re.split(r" \(|; ", text, maxsplit=1)[0][:100]


_NUMBER = re.compile(r"\d+(?:\.\d+)?")


def failure_reason(error: str | None) -> str:
    """The kind of a failure, for grouping: its headline with its numbers as N (``"no overlap
    found between a and b"``, ``"only N inliers"``)."""
    return _NUMBER.sub("N", _headline(error))


def failure_label(errors: list) -> str:
    """What a group of failures of one kind is called: their headline when they share it, else
    the headline with each number as the range the group holds (``only 5-9 inliers``)."""
    heads = [_headline(e) for e in errors]
    if len(set(heads)) == 1:
        return heads[0]
    numbers = [[float(x) for x in _NUMBER.findall(h)] for h in heads]
    if len({len(n) for n in numbers}) != 1 or len({_NUMBER.sub("N", h) for h in heads}) != 1:
        return failure_reason(errors[0])
    it = iter(zip(*numbers))

    def span(_):
        lo_hi = next(it)
        lo, hi = min(lo_hi), max(lo_hi)
        return f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"

    return _NUMBER.sub(span, heads[0])


class _Ledger:
    """The state of each pair as the results file holds it (what the exit code reports, not this
    run alone): status, verdict and error of the lines kept, then of every line appended."""

    def __init__(self):
        self.status, self.verdicts, self.errors = {}, {}, {}

    def add(self, rec) -> None:
        self.status[rec["id"]] = rec.get("status")
        self.verdicts[rec["id"]] = rec.get("verdict")
        self.errors[rec["id"]] = (rec.get("error"), bool(rec.get("retryable")))

    def summarise(self, summary: "BatchSummary", rows) -> "BatchSummary":
        status, verdicts, errors = self.status, self.verdicts, self.errors
        summary.failed_ids = [r["id"] for r in rows if r["id"] in status and status[r["id"]] != "ok"]
        summary.missing_ids = [r["id"] for r in rows if r["id"] not in status]
        summary.suspect_ids = [r["id"] for r in rows if status.get(r["id"]) == "ok"
                               and verdicts.get(r["id"]) == "suspect"]
        groups = {}
        for i in summary.failed_ids:
            groups.setdefault(failure_reason(errors.get(i, (None, False))[0]), []).append(i)
        labelled = {failure_label([errors.get(i, (None, False))[0] for i in ids]): ids for ids in groups.values()}
        summary.failure_groups = dict(sorted(labelled.items(), key=lambda kv: (-len(kv[1]), kv[0])))
        summary.retryable_ids = [i for i in summary.failed_ids if errors.get(i, (None, False))[1]]
        return summary
