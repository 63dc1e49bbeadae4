"""Evaluation: metrics against ground truth, the paper's tables and figures, reports."""
