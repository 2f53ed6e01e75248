"""REINFORCE training of the paper's Gaussian ReLU policy (Algorithm 1).

:mod:`~pendulab.train.run` (configuration, run folders, checkpoints, resume),
:mod:`~pendulab.train.reinforce` (the compiled multi-seed kernel),
:mod:`~pendulab.train.log` (metrics.csv, learning curves, progress bar).
"""

from pendulab.train.run import (
    PRESETS,
    TrainConfig,
    TrainingDiverged,
    TrainResult,
    parse_seeds,
    preset,
    resume,
    train,
)

__all__ = ["PRESETS", "TrainConfig", "TrainResult", "TrainingDiverged", "parse_seeds",
           "preset", "resume", "train"]
