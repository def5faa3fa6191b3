"""Evaluation with the BOP toolkit's rules: pose errors (metrics), BOP19 matching/recalls/AR (bop19),
ADD(-S) accuracies, AUC, tables and plots (report), and `evaluate(...)` (api) used by `scflow eval`."""

from scflow.eval.api import EvalResult, evaluate, evaluate_detailed

__all__ = ["EvalResult", "evaluate", "evaluate_detailed"]
