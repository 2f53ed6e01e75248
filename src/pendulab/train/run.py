r"""REINFORCE training runs (paper sections 2.3, 3.1): :func:`train` and :func:`resume`.

The algorithm and its settings are :class:`~pendulab.train.config.TrainConfig`; the
compiled kernel is :mod:`pendulab.train.reinforce`, run over seeds and devices by
:mod:`pendulab.train.chunks`. This module owns the run folder:

* ``config.toml``: the configuration (everything to rerun it), pendulab's version;
* ``metrics.csv``: ``seed, episode, return, length, wall_time_s`` per episode
  (:mod:`pendulab.train.log`);
* ``checkpoint.npz``: the complete training state, written atomically every
  ``checkpoint_every`` episodes (:mod:`pendulab.train.checkpoint`). :func:`resume`
  continues a run from it and reaches the very same final policies as an uninterrupted
  run (tested);
* ``policy-seed<N>.json`` per converged seed: the deterministic mean network, format
  ``pendulab.policy/1`` (``V = 10 clip(mu(s), -1, 1)``, eq. ``control_implemented``;
  :mod:`pendulab.train.policy`);
* ``curves.png`` (return per episode, running mean, threshold) and ``summary.json``.

Non-finite parameters, gradients or states stop the run with :class:`TrainingDiverged`
(naming seed and episode); no policy is written then.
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
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.train import reinforce as R
from pendulab.train.checkpoint import load_checkpoint, save_checkpoint
from pendulab.train.chunks import ChunkRunner, choose_devices, initial_state
from pendulab.train.config import TrainConfig, version_table
from pendulab.train.log import (
    TrainProgress,
    append_metrics,
    plot_curves,
    read_metrics,
    truncate_metrics,
)
from pendulab.train.policy import balance_fraction, export_policy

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

    @property
    def converged(self) -> list[SeedResult]:
        """The seeds that reached the threshold."""
        return [s for s in self.seeds if s.converged]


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
    with RunLock(out, "training run"):
        if (out / "config.toml").exists():
            raise PendulabError(f"output folder {out} already holds a training run; resume "
                                "it (--resume) or choose another --out")
        atomic_write_text(out / "config.toml", cfg.to_toml())
        return _Session(cfg, out, initial_state(cfg), 0.0, 0, n_dev).run(progress, callback)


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
    """
    out = Path(out_dir)
    load_config(out)                      # not a run folder: say so before locking it
    with RunLock(out, "training run"):    # another run on it would duplicate rows
        return _resume_locked(out, max_episodes, progress, devices, callback)


def _resume_locked(out: Path, max_episodes: int | None, progress: bool,
                   devices: int | None, callback: Callback | None) -> TrainResult:
    cfg = load_config(out)
    n_dev = choose_devices(len(cfg.seeds), devices, "resume")
    ckpt = out / "checkpoint.npz"
    if ckpt.exists():
        state, wall, calls = load_checkpoint(ckpt, cfg)
    else:  # killed before the first checkpoint
        state, wall, calls = initial_state(cfg), 0.0, 0
    if max_episodes is not None:
        check_integer("resume", "max_episodes", max_episodes, low=cfg.max_episodes)
    if max_episodes is not None and max_episodes != cfg.max_episodes:
        cfg = cfg.replace(max_episodes=max_episodes).resolved()
        atomic_write_text(out / "config.toml", cfg.to_toml())
        save_checkpoint(ckpt, cfg, state, wall, calls)
    truncate_metrics(out / "metrics.csv", dict(zip(cfg.seeds, state.episode.tolist(),
                                                   strict=True)))
    return _Session(cfg, out, state, wall, calls, n_dev).run(progress, callback)


# -- one session on a run folder ----------------------------------------------------------------
class _Session:
    """Compiled calls until every seed is done, with the metrics and checkpoints they
    owe the run folder. ``wall0`` and ``calls`` continue those of a checkpoint."""

    def __init__(self, cfg: TrainConfig, out: Path, state: R.TrainState, wall0: float,
                 calls: int, n_dev: int) -> None:
        self.cfg, self.out, self.state, self.calls = cfg, out, state, calls
        self.chunk = ChunkRunner(cfg, n_dev)
        self.calls_per_ckpt = cfg.checkpoint_every // cfg.episodes_per_call
        self.pending: list[tuple] = []   # metrics rows not yet in metrics.csv
        self.t_start = time.perf_counter() - wall0

    def done(self) -> np.ndarray:
        st = self.state
        return ((st.converged_at >= 0) | (st.diverged_at >= 0) |
                (st.episode >= self.cfg.max_episodes))

    def checkpoint(self, wall: float) -> None:
        # rows first: a checkpoint never covers episodes metrics.csv lacks
        if self.pending:
            append_metrics(self.out / "metrics.csv", self.pending)
            self.pending.clear()
        save_checkpoint(self.out / "checkpoint.npz", self.cfg, self.state, wall, self.calls)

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
        for k, i in zip(*np.nonzero(m["trained"]), strict=True):
            for e in range(E):
                self.pending.append((int(seeds[i]), int(ep0[i]) + k * E + e,
                                     float(m["return"][k, i, e]),
                                     int(m["length"][k, i, e]), round(wall, 4)))


def _raise_diverged(cfg: TrainConfig, out: Path, state: R.TrainState,
                    pending: list[tuple]) -> None:
    i = int(np.argmax(state.diverged_at >= 0))
    what = R.DIVERGED[int(state.diverged_what[i])]
    if pending:
        append_metrics(out / "metrics.csv", pending)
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
    summary = {"status": status, "wall_time_s": wall, "seeds": [
        {**dataclasses.asdict(r), "policy": r.policy.name if r.policy else None}
        for r in results]}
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
