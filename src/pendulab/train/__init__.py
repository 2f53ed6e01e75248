"""REINFORCE training of the paper's Gaussian ReLU policy (Algorithm 1).

* :mod:`~pendulab.train.config`: :class:`TrainConfig` (the algorithm and its settings),
  the ``paper`` preset, validation, ``--seeds`` lists;
* :mod:`~pendulab.train.run`: :func:`train` and :func:`resume` (the run folder);
* :mod:`~pendulab.train.checkpoint`: ``checkpoint.npz`` (the complete training state)
  and the one before it, ``checkpoint.prev.npz``;
* :mod:`~pendulab.train.resources`: the memory and disk a run needs, checked first;
* :mod:`~pendulab.train.chunks`: the compiled chunk run over seeds and CPU devices;
* :mod:`~pendulab.train.reinforce`: the compiled kernel (rollout, gradient, NAdam);
* :mod:`~pendulab.train.policy`: a trained seed as a policy file, checked by simulation;
* :mod:`~pendulab.train.log`: ``metrics.csv``, learning curves, progress bar.

>>> import pendulab.train as T
>>> cfg = T.preset("paper").replace(seeds=T.parse_seeds("0-3"))
>>> cfg.seeds, cfg.hidden, cfg.horizon
((0, 1, 2, 3), (36, 10), 2000)
"""

from pendulab.train.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointDamaged,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from pendulab.train.config import (
    DEFAULT_LR,
    LEARNING_RATES,
    MAX_EPISODES,
    MAX_HORIZON,
    MAX_LAYERS,
    MAX_SEEDS,
    MAX_WIDTH,
    PRESETS,
    SENSORS,
    TrainConfig,
    parse_seeds,
    preset,
    validate,
)
from pendulab.train.log import METRICS_HEADER, plot_curves, read_metrics
from pendulab.train.policy import balance_fraction, export_policy
from pendulab.train.resources import check_resources
from pendulab.train.run import (
    ChunkInfo,
    SeedResult,
    TrainingDiverged,
    TrainResult,
    load_config,
    resume,
    train,
)

__all__ = [
    "CHECKPOINT_FORMAT", "DEFAULT_LR", "LEARNING_RATES", "MAX_EPISODES", "MAX_HORIZON",
    "MAX_LAYERS", "MAX_SEEDS", "MAX_WIDTH", "METRICS_HEADER", "PRESETS", "SENSORS",
    "CheckpointDamaged", "ChunkInfo", "SeedResult", "TrainConfig", "TrainResult",
    "TrainingDiverged", "balance_fraction", "check_resources", "export_policy",
    "load_checkpoint", "load_config", "parse_seeds", "plot_curves", "preset",
    "read_checkpoint", "read_metrics", "resume", "save_checkpoint", "train", "validate",
]
