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

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pendulab._internal.io import atomic_write_text, read_toml
from pendulab._internal.lock import RunLock
from pendulab._internal.validate import check_integer
from pendulab.errors import PendulabError, warn
from pendulab.params import Params
from pendulab.train import reinforce as R
from pendulab.train.checkpoint import (
    Checkpoint,
    CheckpointWriter,
    RowsCopy,
    latest_checkpoint,
)
from pendulab.train.chunks import ChunkRunner, choose_devices, initial_state
from pendulab.train.config import TrainConfig, version_table
from pendulab.train.log import (
    TrainProgress,
    append_metrics,
    metrics_text,
    plot_curves,
    read_metrics,
    restore_metrics,
)
from pendulab.train.policy import balance_fraction, export_policy
from pendulab.train.resources import check_resources

__all__ = ["Callback", "ChunkInfo", "SeedResult", "TrainResult", "TrainingDiverged",
           "load_config", "resume", "train"]

#: ``callback(info)`` of :func:`train` and :func:`resume`; returning False stops the run.
Callback = Callable[["ChunkInfo"], "bool | None"]


class TrainingDiverged(PendulabError):
    """A parameter, gradient or state became NaN or inf; no policy was written."""


@dataclass
class SeedResult:
    """How one seed's training ended."""

    seed: int
    converged: bool
    episodes: int                    # episodes trained
    converged_at: int | None         # episodes when the threshold was reached
    running_mean: float | None       # mean return of the last `window` episodes
    wall_time_s: float | None        # training time when the seed finished
    policy: Path | None = None       # policy-seed<N>.json (converged seeds only)
    balance_fraction: float | None = None  # independent check, see balance_fraction()


@dataclass
class TrainResult:
    """What :func:`train` and :func:`resume` return (and ``summary.json`` records)."""

    out_dir: Path
    config: TrainConfig
    status: str                      # "complete" or "stopped" (callback / interrupt)
    wall_time_s: float
    seeds: list[SeedResult]
    notes: list[str] = dataclasses.field(default_factory=list)  # repairs made on resume

    @property
    def converged(self) -> list[SeedResult]:
        """The seeds that reached the threshold."""
        return [s for s in self.seeds if s.converged]

    @property
    def not_converged(self) -> list[SeedResult]:
        """The seeds that did not reach the threshold (within ``max_episodes``, or yet)."""
        return [s for s in self.seeds if not s.converged]


@dataclass
class ChunkInfo:
    """What a ``callback`` sees after every compiled call; return False to stop."""

    episodes: np.ndarray             # (S,) episodes done per seed
    running_mean: np.ndarray         # (S,) NaN until `window` episodes
    done: np.ndarray                 # (S,) bool
    wall_time_s: float
    calls: int


# -- the API ----------------------------------------------------------------------------------
def train(config: TrainConfig, out_dir: str | Path, *, progress: bool = False,
          devices: int | None = None, callback: Callback | None = None) -> TrainResult:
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

    Returns
    -------
    TrainResult
    """
    cfg = config.resolved()
    n_dev = choose_devices(len(cfg.seeds), devices, "train")
    out = Path(out_dir)
    check_resources(cfg, n_dev, out, "train")
    with RunLock(out, "training run"):
        if (out / "config.toml").exists():
            raise PendulabError(f"output folder {out} already holds a training run; resume "
                                "it (--resume) or choose another --out")
        atomic_write_text(out / "config.toml", cfg.to_toml())
        return _Session(cfg, out, initial_state(cfg), n_dev).run(progress, callback)


def load_config(out_dir: str | Path) -> TrainConfig:
    """The resolved configuration of the run folder ``out_dir`` (its ``config.toml``)."""
    path = Path(out_dir) / "config.toml"
    data = read_toml(path, str(path), missing_hint=" (not a training run folder)")
    if not isinstance(data.get("train"), dict):
        raise PendulabError(f"{path}: missing the [train] table")
    return TrainConfig.from_mapping(data["train"], source=str(path)).resolved()


def resume(out_dir: str | Path, *, max_episodes: int | None = None, progress: bool = False,
           devices: int | None = None, callback: Callback | None = None) -> TrainResult:
    """Continue the run in ``out_dir`` from its last checkpoint (after a crash, kill -9,
    a stop, or to raise ``max_episodes``).

    At most one checkpoint interval is redone; the result is identical to an
    uninterrupted run. ``max_episodes`` may only raise the run's episode limit; the
    other arguments are those of :func:`train`.

    A damaged ``checkpoint.npz`` falls back to ``checkpoint.prev.npz`` (or, if neither
    is good, to a new start); rows missing from ``metrics.csv`` are restored from the
    checkpoint's copy. Each repair is a :class:`~pendulab.errors.PendulabWarning` (one line,
    ``pendulab: warning: ...`` from the CLI) and a line of :attr:`TrainResult.notes`.
    """
    out = Path(out_dir)
    load_config(out)                      # not a run folder: say so before locking it
    with RunLock(out, "training run"):    # another run on it would duplicate rows
        return _resume_locked(out, max_episodes, progress, devices, callback)


def _warn(notes: list[str], message: str) -> None:
    notes.append(message)
    warn(message, stacklevel=4)


def _resume_locked(out: Path, max_episodes: int | None, progress: bool,
                   devices: int | None, callback: Callback | None) -> TrainResult:
    cfg = stored = load_config(out)
    n_dev = choose_devices(len(cfg.seeds), devices, "resume")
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
    session = _Session(cfg, out, state, n_dev, ck, rows)
    if cfg != stored:
        # config.toml first: a checkpoint of a lower limit still belongs (it records its
        # limit), one of a higher limit would not
        atomic_write_text(out / "config.toml", cfg.to_toml())
        if ck is not None:
            session.checkpoint(ck.wall_time_s)
    result = session.run(progress, callback)
    result.notes[:0] = notes
    return result


# -- one session on a run folder ----------------------------------------------------------------
class _Session:
    """Compiled calls until every seed is done, with the metrics and checkpoints they
    owe the run folder; continuing the checkpoint ``ck`` (its time and calls), whose
    rows are ``rows``, if given."""

    def __init__(self, cfg: TrainConfig, out: Path, state: R.TrainState, n_dev: int,
                 ck: Checkpoint | None = None, rows: bytes = b"") -> None:
        self.cfg, self.out, self.state = cfg, out, state
        self.calls = 0 if ck is None else ck.calls
        self.chunk = ChunkRunner(cfg, n_dev)
        self.calls_per_ckpt = cfg.checkpoint_every // cfg.episodes_per_call
        self.pending: list[str] = []     # metrics rows not yet in metrics.csv
        self.rows = RowsCopy(rows)       # the rows in metrics.csv (the checkpoint's copy)
        self.writer = CheckpointWriter(out, cfg, None if ck is None else ck.raw)
        self.t_start = time.perf_counter() - (0.0 if ck is None else ck.wall_time_s)

    def done(self) -> np.ndarray:
        st = self.state
        return ((st.converged_at >= 0) | (st.diverged_at >= 0) |
                (st.episode >= self.cfg.max_episodes))

    def checkpoint(self, wall: float) -> None:
        # rows first: a checkpoint never covers episodes metrics.csv lacks
        if self.pending:
            text = "".join(self.pending)
            append_metrics(self.out / "metrics.csv", text)
            self.rows.add(text.encode())
            self.pending.clear()
        self.writer.save(self.state, wall, self.calls, self.rows)

    def run(self, progress: bool, callback: Callback | None) -> TrainResult:
        status = "complete"
        try:
            with TrainProgress(self.cfg, progress) as bar:
                while not self.done().all():
                    info = self.step()
                    bar.update(self.state, info.running_mean)
                    if callback is not None and callback(info) is False:
                        if not info.done.all():
                            self.checkpoint(info.wall_time_s)
                            status = "stopped"
                        break
        except KeyboardInterrupt:
            self.checkpoint(time.perf_counter() - self.t_start)
            raise
        wall = time.perf_counter() - self.t_start
        return _finish(self.cfg, self.out, self.state, status, wall)

    def step(self) -> ChunkInfo:
        """One compiled call, its metrics rows, and a checkpoint when one is due."""
        new, m = self.chunk(self.state)
        self.calls += 1
        wall = time.perf_counter() - self.t_start
        self._rows(m, wall)
        self.state = new
        if (new.diverged_at >= 0).any():
            _raise_diverged(self.cfg, self.out, new, self.pending)
        done = self.done()
        if self.calls % self.calls_per_ckpt == 0 or done.all():
            self.checkpoint(wall)
        return ChunkInfo(new.episode.copy(), m["running"][-1].copy(), done, wall, self.calls)

    def _rows(self, m: dict[str, np.ndarray], wall: float) -> None:
        # a seed trains in a prefix of the call's updates (then it is done), so update k
        # of the call holds its episodes ep0 + k E ... ep0 + k E + E - 1
        E, ep0, seeds = self.cfg.episodes_per_update, self.state.episode, self.cfg.seeds
        self.pending.append(metrics_text(
            (int(seeds[i]), int(ep0[i]) + k * E + e, float(m["return"][k, i, e]),
             int(m["length"][k, i, e]), round(wall, 4))
            for k, i in zip(*np.nonzero(m["trained"]), strict=True) for e in range(E)))


def _raise_diverged(cfg: TrainConfig, out: Path, state: R.TrainState,
                    pending: list[str]) -> None:
    i = int(np.argmax(state.diverged_at >= 0))
    what = R.DIVERGED[int(state.diverged_what[i])]
    if pending:
        append_metrics(out / "metrics.csv", "".join(pending))
    msg = (f"training diverged: non-finite {what} in seed {cfg.seeds[i]} at episode "
           f"{int(state.diverged_at[i])} (lr {cfg.learning_rate:g}); no policy written; "
           f"lower the learning rate (--lr)")
    atomic_write_text(out / "summary.json", json.dumps({"status": "diverged",
                                                        "error": msg}, indent=1) + "\n")
    raise TrainingDiverged(msg)


def _finish(cfg: TrainConfig, out: Path, state: R.TrainState, status: str,
            wall: float) -> TrainResult:
    """The results per seed, their policy files (complete runs), curves, summary.json."""
    metrics = read_metrics(out / "metrics.csv") if (out / "metrics.csv").exists() else {}
    results = [_seed_result(cfg, out, state, i, metrics, status)
               for i in range(len(cfg.seeds))]
    if metrics:
        plot_curves(metrics, cfg, out / "curves.png",
                    {r.seed: r.converged_at for r in results})
    summary = {"status": status, "wall_time_s": wall,
               "converged": [r.seed for r in results if r.converged],
               "not_converged": [r.seed for r in results if not r.converged],
               "seeds": [{**dataclasses.asdict(r), "policy": r.policy.name if r.policy
                          else None} for r in results]}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    return TrainResult(out, cfg, status, wall, results)


def _seed_result(cfg: TrainConfig, out: Path, state: R.TrainState, i: int,
                 metrics: dict[int, Any], status: str) -> SeedResult:
    seed, conv, ep = cfg.seeds[i], int(state.converged_at[i]), int(state.episode[i])
    running = float(state.recent[i].mean()) if ep >= cfg.window else None
    # training time when the seed finished: its last episode's row (also after resumes)
    done_at = float(metrics[seed]["wall_time_s"][-1]) if seed in metrics else None
    res = SeedResult(seed, conv >= 0, ep, conv if conv >= 0 else None, running, done_at)
    if status == "complete" and conv >= 0:
        params = jax.tree.map(lambda x: x[i], state.params)
        meta = {"trained_by": "pendulab.train.run (REINFORCE, NAdam)", "model": cfg.model,
                "seed": seed, "episodes": ep, "converged": True,
                "running_mean_return": running, "threshold": cfg.threshold,
                "window": cfg.window, "lr": cfg.learning_rate, "gamma": cfg.gamma,
                "params": dict(cfg.params), **{f"pendulab_{k}": v
                                               for k, v in version_table().items()}}
        policy = export_policy(cfg, params, meta)
        res.policy = out / f"policy-seed{seed}.json"
        policy.save(res.policy)
        res.balance_fraction = balance_fraction(
            policy, cfg.model, params=Params(**cfg.params), duration=cfg.horizon * cfg.h,
            low=cfg.init_low, high=cfg.init_high, x_limit=cfg.x_threshold,
            alpha_limit=cfg.alpha_threshold)
    return res
