"""Evaluation against ground truth, by job: ``scores`` (errors against the true mapping, summaries,
calibration, baselines, the runs) and ``reports`` (tables, JUnit, figures)."""

from __future__ import annotations

from .reports import (PLOT_FORMATS, calibration_table, junit_xml, markdown_table, per_pair_table, plot_curves,
                      plot_reliability)
from .scores import (AUC_PX, OVERLAP_GRID, SUCCESS_PX, VERDICT_BINS, Evaluation, PairScore, auc, calibration, compare,
                     evaluate_manifest, same_inputs, score_record, some_ids, summarise, true_errors, view_errors)

__all__ = ["PairScore", "Evaluation", "summarise", "auc", "compare", "junit_xml", "markdown_table", "plot_curves",
           "per_pair_table", "evaluate_manifest", "same_inputs", "score_record", "some_ids", "true_errors", "calibration", "calibration_table",
           "plot_reliability", "view_errors", "PLOT_FORMATS", "SUCCESS_PX", "AUC_PX", "OVERLAP_GRID", "VERDICT_BINS"]
