"""One HTML page per batch or evaluation, to look at rather than read: counts, curves, a table of
every pair (sortable, filterable, worst first) with a thumbnail of each result drawn from its
recorded H. By job: ``model`` (rows and the header's numbers from records and scores),
``thumbnails`` (the pictures), ``page`` (the HTML, CSS and script, self-contained and offline).
"""

from __future__ import annotations

from .model import ReportData, report_data
from .page import write_report

__all__ = ["ReportData", "report_data", "write_report"]
