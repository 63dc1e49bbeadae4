"""Evaluation: metrics against ground truth, the paper's tables and figures, reports.

Public API::

    evaluate_sequence(log_dir, run_dir) -> SequenceResult     # eval.sequence
    write_report(results, out_dir, video=True, validation_name="validation") -> ReportPaths
    validate_summary(obj)                                      # summary.json contract
    print_tables(results, console)                             # rich tables for the terminal

Metric functions live in :mod:`eval.metrics`.
"""

from . import metrics
from .report import ReportPaths, write_report
from .sequence import BACKENDS, DETECTORS, SequenceResult, evaluate_sequence
from .summary import build_summary, validate_summary
from .tables import build_tables, print_tables

__all__ = [
    "metrics", "evaluate_sequence", "SequenceResult", "write_report", "ReportPaths", "validate_summary",
    "build_summary", "build_tables", "print_tables", "DETECTORS", "BACKENDS",
]
