"""Cross-evaluation: every controller on every model, on the same seeded starts.

:mod:`~pendulab.evaluate.metrics` the per-run metrics (a rollout reducer),
:mod:`~pendulab.evaluate.core` the settings and the evaluation of every pair,
:mod:`~pendulab.evaluate.report` the table and the figures.
"""

from pendulab.evaluate.core import (
    CSV_COLUMNS,
    DEFAULT_BOX,
    EvalSettings,
    PairMetrics,
    eval_settings,
    evaluate,
    initial_states,
    pair_metrics,
)
from pendulab.evaluate.metrics import EpisodeMetrics, episode_metrics
from pendulab.evaluate.report import DEFAULT_X0, metrics_csv, metrics_markdown, write_report

__all__ = ["CSV_COLUMNS", "DEFAULT_BOX", "DEFAULT_X0", "EpisodeMetrics", "EvalSettings",
           "PairMetrics", "episode_metrics", "eval_settings", "evaluate", "initial_states",
           "metrics_csv", "metrics_markdown", "pair_metrics", "write_report"]
