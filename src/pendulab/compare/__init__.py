"""The comparison of training recipes (issue 14): every recipe trained on every model
for every seed, each controller judged on the rig's protocol, aggregated over seeds.

* :mod:`~pendulab.compare.config`: :class:`CompareConfig`, :class:`JudgeSettings`;
* :mod:`~pendulab.compare.recipes`: the controllers of each recipe (REINFORCE presets,
  PPO, LQR, the tap-tuned LQR), with their training wall time;
* :mod:`~pendulab.compare.judge`: the judgements of one controller;
* the aggregates over seeds (IQM, stratified bootstrap, probability of improvement):
  :mod:`pendulab.stats`, re-exported here;
* :mod:`~pendulab.compare.run`: :func:`compare`, the resumable run folder;
* :mod:`~pendulab.compare.report`: results.json, results.csv, report.md, figures.

``docs/compare.md`` describes the command, ``pendulab compare``.
"""

from pendulab.compare.config import CompareConfig, JudgeSettings, quick_settings, recipe_names
from pendulab.compare.result import CompareResult
from pendulab.compare.run import compare
from pendulab.stats import interval_estimate, iqm, probability_of_improvement

__all__ = ["CompareConfig", "CompareResult", "JudgeSettings", "compare",
           "interval_estimate", "iqm", "probability_of_improvement",
           "quick_settings", "recipe_names"]
