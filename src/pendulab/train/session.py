"""One training session on a run folder, and how a run ends: :class:`Session` (compiled
calls until every seed is done, with the metrics rows and checkpoints it owes the
folder) and :func:`finish` (policies, curves, ``summary.json``), with the result types
of :mod:`pendulab.train.run`, which re-exports them.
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

from pendulab._internal.io import atomic_write_text
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.train import reinforce as R
from pendulab.train.checkpoint import Checkpoint, CheckpointWriter, RowsCopy
from pendulab.train.chunks import ChunkRunner
from pendulab.train.config import TrainConfig, version_table
from pendulab.train.log import (
    TrainProgress,
    append_metrics,
    metrics_text,
    plot_curves,
    read_metrics,
)
from pendulab.train.policy import balance_fraction, export_policy

__all__ = ["Callback", "ChunkInfo", "SeedResult", "Session", "TrainResult",
           "TrainingDiverged", "finish"]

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


# -- one session on a run folder ----------------------------------------------------------------
class Session:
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
        return finish(self.cfg, self.out, self.state, status, wall)

    def train_to_end(self) -> None:
        """Compiled calls until every seed is done, without progress or callbacks (a
        part of :mod:`pendulab.train.distributed`); the last call checkpoints."""
        while not self.done().all():
            self.step()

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


def finish(cfg: TrainConfig, out: Path, state: R.TrainState, status: str,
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
