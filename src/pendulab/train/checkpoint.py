"""``checkpoint.npz``: the complete training state of a run, format
``pendulab.train-checkpoint/1``.

One ``.npz`` holding the leaves of :class:`~pendulab.train.reinforce.TrainState`
(parameters, NAdam state, episode counters, the last ``window`` returns, convergence and
divergence flags) as ``leaf000``, ``leaf001``, ... and a JSON header ``meta``: the
format, a digest of the configuration, the training time and the number of compiled
calls so far. The random stream is a pure function of (seed, episode index), so the
episode counters *are* the RNG state: resuming from a checkpoint reaches the very same
final policies as an uninterrupted run (tested).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from pathlib import Path

import jax
import numpy as np

from pendulab._internal.io import atomic_write_bytes
from pendulab.errors import PendulabError
from pendulab.train import reinforce as R
from pendulab.train.chunks import initial_state
from pendulab.train.config import TrainConfig

__all__ = ["CHECKPOINT_FORMAT", "config_digest", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FORMAT = "pendulab.train-checkpoint/1"


def config_digest(cfg: TrainConfig) -> str:
    """The configuration's fingerprint a checkpoint carries (16 hex digits of SHA-256)."""
    return hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()
                          ).hexdigest()[:16]


def save_checkpoint(path: Path, cfg: TrainConfig, state: R.TrainState, wall: float,
                    calls: int) -> None:
    """Atomically write the training state (npz: leaves + a JSON header).

    Parameters
    ----------
    path : Path
        The file (``checkpoint.npz`` of the run folder).
    cfg : TrainConfig
        The resolved configuration the state belongs to (its digest is stored).
    state : TrainState
        The state after ``calls`` compiled calls.
    wall, calls : float, int
        Training time so far [s] and compiled calls so far.
    """
    leaves = jax.tree.leaves(state)
    meta = {"format": CHECKPOINT_FORMAT, "config": config_digest(cfg), "wall_time_s": wall,
            "calls": calls, "leaves": len(leaves)}
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
             **{f"leaf{i:03d}": np.asarray(x) for i, x in enumerate(leaves)})
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, cfg: TrainConfig) -> tuple[R.TrainState, float, int]:
    """Inverse of :func:`save_checkpoint`, checked against the config.

    Returns
    -------
    (state, wall, calls) : TrainState, float, int
        Raises :class:`~pendulab.errors.PendulabError` if the file is missing or
        unreadable, or belongs to another configuration.
    """
    t_leaves, treedef = jax.tree.flatten(initial_state(cfg))
    try:
        with np.load(path) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            leaves = [data[f"leaf{i:03d}"] for i in range(meta["leaves"])]
    except FileNotFoundError:
        raise PendulabError(f"checkpoint {path}: not found") from None
    except (OSError, ValueError, KeyError) as err:
        raise PendulabError(f"checkpoint {path}: unreadable ({err})") from None
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("config") != config_digest(cfg):
        raise PendulabError(f"checkpoint {path}: does not belong to this config.toml")
    if len(leaves) != len(t_leaves) or any(a.shape != b.shape or a.dtype != b.dtype
                                           for a, b in zip(leaves, t_leaves, strict=False)):
        raise PendulabError(f"checkpoint {path}: state does not match the configuration")
    return jax.tree.unflatten(treedef, leaves), float(meta["wall_time_s"]), int(meta["calls"])
