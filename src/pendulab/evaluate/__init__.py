"""Cross-evaluation: every controller on every model, on the same seeded starts."""

from pendulab.evaluate.core import (
    EpisodeMetrics,
    EvalSettings,
    PairMetrics,
    episode_metrics,
    eval_settings,
    evaluate,
    write_report,
)

__all__ = ["EpisodeMetrics", "EvalSettings", "PairMetrics", "episode_metrics",
           "eval_settings", "evaluate", "write_report"]
