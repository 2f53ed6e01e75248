r"""REINFORCE training runs (paper sections 2.3, 3.1): :func:`train` and :func:`resume`.

The algorithm and its settings are :class:`~pendulab.train.config.TrainConfig`; the
compiled kernel is :mod:`pendulab.train.reinforce`, run over seeds and devices by
:mod:`pendulab.train.chunks`. This module owns the run folder:

* ``config.toml``: the configuration (everything to rerun it), pendulab's version;
* ``metrics.csv``: ``seed, episode, return, length, wall_time_s`` per episode
  (:mod:`pendulab.train.log`);
* ``checkpoint.npz``: the complete training state and a copy of the rows of
  ``metrics.csv`` it covers, written atomically every ``checkpoint_every`` episodes, and
  the one before it, ``checkpoint.prev.npz`` (:mod:`pendulab.train.checkpoint`).
  :func:`resume` continues a run from the newest good one (a damaged file is reported
  in one line and skipped) and reaches the very same final policies as an uninterrupted
  run (tested); it first makes ``metrics.csv`` hold exactly the checkpoint's rows
  (restoring missing or damaged rows from the copy);
* ``policy-seed<N>.json`` per converged seed: the deterministic mean network, format
  ``pendulab.policy/1`` (``V = 10 clip(mu(s), -1, 1)``, eq. ``control_implemented``;
  :mod:`pendulab.train.policy`);
* ``curves.png`` (return per episode, running mean, threshold) and ``summary.json``.

Non-finite parameters, gradients or states stop the run with :class:`TrainingDiverged`
(naming seed and episode); no policy is written then. Before anything is allocated, the
memory and disk a run can need are estimated (:mod:`pendulab.train.resources`) and an
impossible run is refused in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pendulab._internal.io import atomic_write_text, read_toml
from pendulab._internal.lock import RunLock
from pendulab._internal.validate import check_integer
from pendulab.errors import PendulabError, warn
from pendulab.train.checkpoint import latest_checkpoint
from pendulab.train.chunks import choose_devices, initial_state
from pendulab.train.config import TrainConfig
from pendulab.train.distributed import check_executor, train_parts
from pendulab.train.log import restore_metrics
from pendulab.train.resources import check_resources
from pendulab.train.session import (
    Callback,
    ChunkInfo,
    SeedResult,
    Session,
    TrainingDiverged,
    TrainResult,
)

if TYPE_CHECKING:
    from pendulab._internal.executor import UnitExecutor

__all__ = ["Callback", "ChunkInfo", "SeedResult", "TrainResult", "TrainingDiverged",
           "load_config", "resume", "train"]


# -- the API ----------------------------------------------------------------------------------
def train(config: TrainConfig, out_dir: str | Path, *, progress: bool = False,
          devices: int | None = None, callback: Callback | None = None,
          executor: UnitExecutor | None = None) -> TrainResult:
    """Train one controller per seed of ``config`` into the new run folder ``out_dir``.

    Parameters
    ----------
    config : TrainConfig
        The algorithm and its settings (validated here).
    out_dir : str or Path
        A folder that holds no training run yet; created if missing.
    progress : bool
        Show a live progress bar per seed.
    devices : int, optional
        CPU devices to split the seeds over (default: one per 4 seeds, at most all;
        results do not depend on it).
    callback : callable, optional
        ``callback(info: ChunkInfo)`` after every compiled call; returning False stops
        the run after a checkpoint (status ``"stopped"``; :func:`resume` continues).
    executor : UnitExecutor, optional
        Where the seeds train (:func:`pendulab._internal.executor.open_executor`): other
        than ``local``, the seeds are cut into parts trained on its workers
        (:mod:`pendulab.train.distributed`); the policies are the same. Not with
        ``devices`` or ``callback``.

    Returns
    -------
    TrainResult
    """
    cfg = config.resolved()
    executor = check_executor(executor, devices, callback, "train")
    n_dev = choose_devices(len(cfg.seeds), devices, "train") if executor is None else 1
    out = Path(out_dir)
    check_resources(cfg, n_dev, out, "train")
    with RunLock(out, "training run"):
        if (out / "config.toml").exists():
            raise PendulabError(f"output folder {out} already holds a training run; resume "
                                "it (--resume) or choose another --out")
        atomic_write_text(out / "config.toml", cfg.to_toml())
        session = Session(cfg, out, initial_state(cfg), n_dev)
        if executor is not None:
            return train_parts(executor, session, progress=progress)
        return session.run(progress, callback)


def load_config(out_dir: str | Path) -> TrainConfig:
    """The resolved configuration of the run folder ``out_dir`` (its ``config.toml``)."""
    path = Path(out_dir) / "config.toml"
    data = read_toml(path, str(path), missing_hint=" (not a training run folder)")
    if not isinstance(data.get("train"), dict):
        raise PendulabError(f"{path}: missing the [train] table")
    return TrainConfig.from_mapping(data["train"], source=str(path)).resolved()


def resume(out_dir: str | Path, *, max_episodes: int | None = None, progress: bool = False,
           devices: int | None = None, callback: Callback | None = None,
           executor: UnitExecutor | None = None) -> TrainResult:
    """Continue the run in ``out_dir`` from its last checkpoint (after a crash, kill -9,
    a stop, or to raise ``max_episodes``).

    At most one checkpoint interval is redone; the result is identical to an
    uninterrupted run. ``max_episodes`` may only raise the run's episode limit; the
    other arguments are those of :func:`train`.

    A damaged ``checkpoint.npz`` falls back to ``checkpoint.prev.npz`` (or, if neither
    is good, to a new start); rows missing from ``metrics.csv`` are restored from the
    checkpoint's copy. Each repair is a :class:`~pendulab.errors.PendulabWarning` (one line,
    ``pendulab: warning: ...`` from the CLI) and a line of :attr:`TrainResult.notes`.
    With an ``executor``, the parts already stored in the folder's ``parts/`` are kept.
    """
    out = Path(out_dir)
    load_config(out)                      # not a run folder: say so before locking it
    with RunLock(out, "training run"):    # another run on it would duplicate rows
        return _resume_locked(out, max_episodes, progress, devices, callback,
                              check_executor(executor, devices, callback, "resume"))


def _warn(notes: list[str], message: str) -> None:
    notes.append(message)
    warn(message, stacklevel=4)


def _resume_locked(out: Path, max_episodes: int | None, progress: bool,
                   devices: int | None, callback: Callback | None,
                   executor: UnitExecutor | None) -> TrainResult:
    cfg = stored = load_config(out)
    n_dev = choose_devices(len(cfg.seeds), devices, "resume") if executor is None else 1
    if max_episodes is not None:
        check_integer("resume", "max_episodes", max_episodes, low=cfg.max_episodes)
        cfg = cfg.replace(max_episodes=max_episodes).resolved()
    check_resources(cfg, n_dev, out, "resume")
    notes: list[str] = []
    ck = latest_checkpoint(out, stored, lambda m: _warn(notes, m))
    state = initial_state(cfg) if ck is None else ck.state
    rows, note = restore_metrics(out / "metrics.csv", b"" if ck is None else ck.metrics,
                                 dict(zip(cfg.seeds, state.episode.tolist(), strict=True)))
    if note:
        _warn(notes, note)
    session = Session(cfg, out, state, n_dev, ck, rows)
    if cfg != stored:
        # config.toml first: a checkpoint of a lower limit still belongs (it records its
        # limit), one of a higher limit would not
        atomic_write_text(out / "config.toml", cfg.to_toml())
        if ck is not None:
            session.checkpoint(ck.wall_time_s)
    if executor is not None:
        result = train_parts(executor, session, progress=progress)
    else:
        result = session.run(progress, callback)
    result.notes[:0] = notes
    return result


