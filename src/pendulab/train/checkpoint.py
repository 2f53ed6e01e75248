"""``checkpoint.npz``: the complete training state of a run, format
``pendulab.train-checkpoint/2``.

One ``.npz`` holding the leaves of :class:`~pendulab.train.reinforce.TrainState`
(parameters, NAdam state, episode counters, the last ``window`` returns, convergence and
divergence flags) as ``leaf000``, ``leaf001``, ..., a zlib-compressed copy of the
``metrics.csv`` rows it covers (``metrics``), and a JSON header ``meta``: the format, a
digest of the configuration, the training time, the number of compiled calls so far and
a SHA-256 of everything else (the content checksum). The random stream is a pure
function of (seed, episode index), so the episode counters *are* the RNG state:
resuming from a checkpoint reaches the very same final policies as an uninterrupted
run (tested).

A run folder keeps two: ``checkpoint.npz`` and the one before it,
``checkpoint.prev.npz`` (:class:`CheckpointWriter`, both written atomically). A damaged
file (truncated, empty, a flipped bit: every member is read in full and the checksum
compared) raises :class:`CheckpointDamaged`; :func:`latest_checkpoint` then falls back
to the previous one, or to none. Format ``/1`` (no checksum, no rows) still loads.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pendulab._internal.io import atomic_write_bytes, npz_bytes, read_npz
from pendulab.errors import PendulabError
from pendulab.train import reinforce as R
from pendulab.train.chunks import initial_state
from pendulab.train.config import TrainConfig

__all__ = ["CHECKPOINT_FORMAT", "CURRENT", "PREVIOUS", "Checkpoint", "CheckpointDamaged",
           "CheckpointWriter", "RowsCopy", "config_digest", "encode_checkpoint",
           "latest_checkpoint", "load_checkpoint", "read_checkpoint", "save_checkpoint"]

CHECKPOINT_FORMAT = "pendulab.train-checkpoint/2"
_LEGACY_FORMAT = "pendulab.train-checkpoint/1"   # no checksum, no metrics rows
#: The checkpoint of a run folder, and the one before it.
CURRENT, PREVIOUS = "checkpoint.npz", "checkpoint.prev.npz"


class CheckpointDamaged(PendulabError):
    """A checkpoint file that cannot be read in full or fails its content checksum."""


@dataclass
class Checkpoint:
    """What a checkpoint file holds (:func:`read_checkpoint`)."""

    state: R.TrainState
    wall_time_s: float
    calls: int
    metrics: bytes | None   # the metrics.csv rows it covers (None: format /1, no copy)
    raw: bytes              # the file's bytes (kept as the previous checkpoint)
    path: Path


class RowsCopy:
    """The checkpoint's copy of the ``metrics.csv`` rows, compressed as they are added
    (a checkpoint then costs the compressed size, not a new pass over every row)."""

    def __init__(self, rows: bytes = b"") -> None:
        self._z = zlib.compressobj()
        self._parts = [self._z.compress(rows)]
        self.count = rows.count(b"\n")

    def add(self, rows: bytes) -> None:
        """Append rows (whole lines)."""
        self._parts.append(self._z.compress(rows))
        self.count += rows.count(b"\n")

    def compressed(self) -> bytes:
        """A complete zlib stream of every row so far (the copy keeps accepting rows)."""
        return b"".join(self._parts) + self._z.copy().flush()


def config_digest(cfg: TrainConfig) -> str:
    """The configuration's fingerprint a checkpoint carries (16 hex digits of SHA-256)."""
    return hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()
                          ).hexdigest()[:16]


def _content_digest(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256(json.dumps({k: v for k, v in meta.items() if k != "sha256"},
                                  sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name} {a.dtype.str} {a.shape}\n".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def encode_checkpoint(cfg: TrainConfig, state: R.TrainState, wall: float, calls: int,
                      metrics: RowsCopy | None) -> bytes:
    """The bytes of a checkpoint file (see :func:`save_checkpoint`)."""
    leaves = jax.tree.leaves(state)
    arrays = {f"leaf{i:03d}": np.asarray(x) for i, x in enumerate(leaves)}
    meta: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT, "config": config_digest(cfg),
        "max_episodes": cfg.max_episodes, "wall_time_s": wall, "calls": calls,
        "leaves": len(leaves), "metrics_rows": None}
    if metrics is not None:
        arrays["metrics"] = np.frombuffer(metrics.compressed(), np.uint8)
        meta["metrics_rows"] = metrics.count
    meta["sha256"] = _content_digest(meta, arrays)
    return npz_bytes(meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)


def save_checkpoint(path: Path, cfg: TrainConfig, state: R.TrainState, wall: float,
                    calls: int, metrics: bytes | None = None) -> None:
    """Atomically write the training state (npz: leaves, rows, a JSON header).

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
    metrics : bytes, optional
        The ``metrics.csv`` rows (without the header) the state covers, kept to restore
        a damaged ``metrics.csv``; None keeps no copy (then a resume can only refuse).
    """
    rows = None if metrics is None else RowsCopy(metrics)
    atomic_write_bytes(path, encode_checkpoint(cfg, state, wall, calls, rows))


def _parse(raw: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Every member read in full: a cut or flipped byte fails here (zip CRC-32) or in the
    checksum. Any exception means unreadable bytes: zipfile, zlib, numpy and json each
    raise their own kinds (BadZipFile, EOFError, error, ValueError, ...)."""
    arrays = read_npz(raw)
    meta = json.loads(bytes(arrays.pop("meta")).decode())
    if not isinstance(meta, dict):
        raise ValueError("header is not a table")
    return meta, arrays


def _check_meta(path: Path, cfg: TrainConfig, meta: dict[str, Any],
                arrays: dict[str, np.ndarray]) -> None:
    fmt = meta.get("format")
    if fmt == CHECKPOINT_FORMAT and meta.get("sha256") != _content_digest(meta, arrays):
        raise CheckpointDamaged(f"checkpoint {path}: damaged (content checksum mismatch)")
    # a checkpoint from before --episodes was raised still belongs (crash between the
    # config.toml and the next checkpoint): the state does not depend on the limit
    written = meta.get("max_episodes", cfg.max_episodes) if fmt == CHECKPOINT_FORMAT \
        else cfg.max_episodes
    if fmt not in (CHECKPOINT_FORMAT, _LEGACY_FORMAT) or not isinstance(written, int) or \
            written > cfg.max_episodes or \
            meta.get("config") != config_digest(cfg.replace(max_episodes=written)):
        raise PendulabError(f"checkpoint {path}: does not belong to this config.toml")


def _rows(path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray],
          state: R.TrainState) -> bytes | None:
    if "metrics" not in arrays:
        return None
    try:
        rows = zlib.decompress(arrays["metrics"].tobytes())
    except zlib.error as err:
        raise CheckpointDamaged(f"checkpoint {path}: damaged (metrics rows: {err})") from None
    if rows.count(b"\n") != meta.get("metrics_rows") or \
            meta.get("metrics_rows") != int(np.sum(state.episode)):
        raise CheckpointDamaged(f"checkpoint {path}: damaged (metrics rows do not match "
                                "the episode counters)")
    return rows


def read_checkpoint(path: Path, cfg: TrainConfig) -> Checkpoint:
    """Read and check a checkpoint file against the config.

    Raises
    ------
    CheckpointDamaged
        Missing, empty, truncated, not a checkpoint, or failing its content checksum.
    PendulabError
        It belongs to another configuration, or its state does not fit this one.
    """
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise CheckpointDamaged(f"checkpoint {path}: not found") from None
    except OSError as err:
        raise CheckpointDamaged(f"checkpoint {path}: unreadable ({err.strerror})") from None
    if not raw:
        raise CheckpointDamaged(f"checkpoint {path}: unreadable (empty file)")
    try:
        meta, arrays = _parse(raw)
        leaves = [arrays[f"leaf{i:03d}"] for i in range(int(meta["leaves"]))]
        wall, calls = float(meta["wall_time_s"]), int(meta["calls"])
    except Exception as err:  # see _parse: any failure here is a damaged file
        raise CheckpointDamaged(f"checkpoint {path}: unreadable ({type(err).__name__}: "
                                f"{err})") from None
    _check_meta(path, cfg, meta, arrays)
    t_leaves, treedef = jax.tree.flatten(initial_state(cfg))
    if len(leaves) != len(t_leaves) or any(a.shape != b.shape or a.dtype != b.dtype
                                           for a, b in zip(leaves, t_leaves, strict=False)):
        raise PendulabError(f"checkpoint {path}: state does not match the configuration")
    state = jax.tree.unflatten(treedef, leaves)
    return Checkpoint(state, wall, calls, _rows(path, meta, arrays, state), raw, Path(path))


def load_checkpoint(path: Path, cfg: TrainConfig) -> tuple[R.TrainState, float, int]:
    """:func:`read_checkpoint`'s ``(state, wall, calls)``.

    Raises :class:`~pendulab.errors.PendulabError` if the file is missing, damaged, or
    belongs to another configuration.
    """
    ck = read_checkpoint(path, cfg)
    return ck.state, ck.wall_time_s, ck.calls


def latest_checkpoint(folder: Path, cfg: TrainConfig,
                      warn: Callable[[str], None]) -> Checkpoint | None:
    """The newest good checkpoint of a run folder (:data:`CURRENT`, else
    :data:`PREVIOUS`), or None: none written yet (silently), or none good (``warn``-ed).

    A damaged file is reported through ``warn`` in one line; a checkpoint of another
    configuration is an error (another run's state is never silently replaced).
    """
    folder = Path(folder)
    if not (folder / CURRENT).exists() and not (folder / PREVIOUS).exists():
        return None  # killed before the first checkpoint
    damaged = []
    for name in (CURRENT, PREVIOUS):
        try:
            ck = read_checkpoint(folder / name, cfg)
        except CheckpointDamaged as err:
            damaged.append(str(err))
            continue
        if damaged:
            warn(f"{damaged[0]}; resuming from {name}, the checkpoint before it")
        return ck
    warn(f"{'; '.join(damaged)}: no good checkpoint, training starts again from episode 0")
    return None


class CheckpointWriter:
    """Writes :data:`CURRENT` of ``folder``, keeping the last good one as
    :data:`PREVIOUS` (both atomically). ``last``: the bytes of the good checkpoint the
    run continues from (None for a new run)."""

    def __init__(self, folder: Path, cfg: TrainConfig, last: bytes | None = None) -> None:
        self.folder, self.cfg, self.last = Path(folder), cfg, last

    def save(self, state: R.TrainState, wall: float, calls: int, metrics: RowsCopy) -> None:
        """Write a checkpoint of ``state`` with the ``metrics`` rows it covers."""
        data = encode_checkpoint(self.cfg, state, wall, calls, metrics)
        # the previous one from memory, not a rename: the file on disk may be the damaged
        # one this run fell back from, and a rename would leave a moment with no current
        if self.last is not None:
            atomic_write_bytes(self.folder / PREVIOUS, self.last)
        atomic_write_bytes(self.folder / CURRENT, data)
        self.last = data
