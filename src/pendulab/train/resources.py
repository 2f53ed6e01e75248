"""The memory and disk a training run can need, estimated before it allocates anything.

:func:`estimate` adds up three parts (bytes), each the input that drives it:

* ``rollout``: the compiled chunk's episode buffers on every device at once (states,
  actions, noise, the gradient pass's copies: about 20 arrays of ``horizon x lanes``
  numbers, ``lanes = 8 x episodes_per_update``, and the network's weights per lane);
* ``network``: the per-seed state (parameters, NAdam's two moments, the last ``window``
  returns) in its host and device copies;
* ``log``: the rows of ``metrics.csv`` held in memory (the pending rows of a checkpoint
  interval, the checkpoint's copy of all rows, the rows read back for the curves), for
  a run that uses all of ``max_episodes``.

:func:`check_resources` refuses a run whose estimate exceeds what the machine has, in
one line naming the input that drives the largest part (``pendulab._internal.budget``;
``PENDULAB_MEMORY_BYTES`` stands in for the free memory in tests). The estimates are
meant to be right within a factor of a few: the runs they stop are off by orders of
magnitude.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from itertools import pairwise
from pathlib import Path

from pendulab._internal.budget import check_disk, check_memory
from pendulab.train.config import TrainConfig

__all__ = ["BYTES_PER_ROW", "check_resources", "estimate"]

#: Memory per metrics row: its text in the checkpoint's copy and in the file read back
#: on resume, and the typed arrays of the curves (disk: the row, and its compressed copy
#: in the two checkpoint files).
BYTES_PER_ROW = {"memory": 96, "disk": 48}
_LANES = 8                   # seeds per compiled group (reinforce.KernelSpec.lanes)
_ROLLOUT_ARRAYS = 20         # horizon x lanes arrays a chunk holds at its peak
_STATE_COPIES = 6            # host state, padded copy, device copy, result, gradients


def _params_per_seed(cfg: TrainConfig) -> int:
    sizes = (4, *cfg.hidden, 2)
    return sum(i * o + o for i, o in pairwise(sizes))


def estimate(cfg: TrainConfig, n_dev: int) -> dict[str, float]:
    """Bytes of memory per part (``rollout``, ``network``, ``log``) and of ``disk``.

    Parameters
    ----------
    cfg : TrainConfig
        A validated configuration.
    n_dev : int
        CPU devices the seeds are split over (each runs a chunk at the same time).
    """
    b = 8 if cfg.dtype == "float64" else 4
    P, S = _params_per_seed(cfg), len(cfg.seeds)
    lanes = _LANES * cfg.episodes_per_update
    s_pad = n_dev * _LANES * math.ceil(S / (n_dev * _LANES))
    rollout = n_dev * b * lanes * (_ROLLOUT_ARRAYS * cfg.horizon + 2 * P)
    metrics_per_call = 3 * cfg.updates_per_call * s_pad * (cfg.episodes_per_update * 9 + b)
    network = _STATE_COPIES * s_pad * b * (3 * P + cfg.window) + metrics_per_call
    rows = S * cfg.max_episodes
    pending = S * min(cfg.checkpoint_every, cfg.max_episodes) * 64
    log = rows * BYTES_PER_ROW["memory"] + pending
    disk = rows * BYTES_PER_ROW["disk"] + 2 * S * b * (3 * P + cfg.window)
    return {"rollout": float(rollout), "network": float(network), "log": float(log),
            "disk": float(disk)}


def check_resources(cfg: TrainConfig, n_dev: int, out: str | Path, where: str = "train",
                    fields: Mapping[str, str] | None = None) -> None:
    """Refuse, in one line, a run this machine cannot hold in memory or on disk.

    ``fields`` maps a configuration field to the name the user gave it (``--episodes``
    for ``max_episodes`` on the command line), as in :func:`~pendulab.train.validate`.
    """
    fields = fields or {}

    def name(f: str) -> str:
        return fields.get(f, f)

    need = estimate(cfg, n_dev)
    blame = {
        "rollout": (name("horizon"), cfg.horizon,
                    f"lower {name('horizon')} or {name('episodes_per_update')}"),
        "network": (f"len({name('seeds')})", len(cfg.seeds),
                    f"train fewer seeds or a smaller network ({name('hidden')} = "
                    f"{list(cfg.hidden)}, {name('window')} = {cfg.window})"),
        "log": (name("max_episodes"), cfg.max_episodes,
                f"lower {name('max_episodes')} or train fewer seeds"),
    }
    part = max(blame, key=lambda k: need[k])
    flag, value, remedy = blame[part]
    check_memory(where, flag, value, need["rollout"] + need["network"] + need["log"], remedy)
    check_disk(where, name("max_episodes"), cfg.max_episodes, need["disk"], out,
               f"lower {name('max_episodes')}, train fewer seeds or free disk space")
