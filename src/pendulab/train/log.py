"""The training run's log: ``metrics.csv`` (written durably, read back, cut back to the
last checkpoint on resume), the learning-curve figure and the live progress bar.

``metrics.csv`` has one row per episode: ``seed, episode, return, length, wall_time_s``
(episodes counted from 0; ``wall_time_s`` is the training time when the compiled call
holding that episode returned).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab._internal.progress import ProgressRows

__all__ = ["METRICS_HEADER", "TrainProgress", "append_metrics", "plot_curves",
           "read_metrics", "truncate_metrics"]

METRICS_HEADER = ["seed", "episode", "return", "length", "wall_time_s"]


def append_metrics(path: Path, rows: list[tuple]) -> None:
    """Append rows durably (flush + fsync) before the checkpoint that covers them."""
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.writer(fh)
        if new:
            w.writerow(METRICS_HEADER)
        w.writerows(rows)
        fh.flush()
        os.fsync(fh.fileno())


def read_metrics(path: str | Path) -> dict[int, dict[str, np.ndarray]]:
    """metrics.csv as ``{seed: {"episode", "return", "length", "wall_time_s"}}``."""
    out: dict[int, dict[str, list]] = {}
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        next(r, None)
        for row in r:
            if len(row) != len(METRICS_HEADER):
                continue  # a line cut by a crash
            try:
                s, e, ret, n, w = int(row[0]), int(row[1]), float(row[2]), int(row[3]), \
                    float(row[4])
            except ValueError:
                continue
            d = out.setdefault(s, {k: [] for k in METRICS_HEADER[1:]})
            for k, v in zip(METRICS_HEADER[1:], (e, ret, n, w), strict=True):
                d[k].append(v)
    return {s: {k: np.asarray(v) for k, v in d.items()} for s, d in out.items()}


def truncate_metrics(path: Path, episodes: dict[int, int]) -> None:
    """Keep only rows the checkpoint covers (episode < its counter), atomically."""
    if not path.exists():
        return
    keep, seen = [METRICS_HEADER], set()
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        next(r, None)
        for row in r:
            try:
                key = (int(row[0]), int(row[1]))
                if len(row) == len(METRICS_HEADER) and key not in seen and \
                        key[1] < episodes.get(key[0], 0):
                    float(row[2]), float(row[4])
                    keep.append(row)
                    seen.add(key)  # a row written twice (interrupted while writing)
            except (ValueError, IndexError):
                continue
    buf = io.StringIO()
    csv.writer(buf).writerows(keep)
    atomic_write_text(path, buf.getvalue())


def plot_curves(metrics: dict[int, dict[str, np.ndarray]], cfg: Any, path: Path,
                converged_at: dict[int, int | None] | None = None) -> None:
    """Return per episode (thin) and its running mean over ``window`` (thick) per seed,
    with the threshold as a dashed line."""
    converged_at = converged_at or {}
    from pendulab._internal.figures import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, seed in enumerate(sorted(metrics)):
        d, c = metrics[seed], colors[k % len(colors)]
        ep, ret = d["episode"], d["return"]
        ax.plot(ep, ret, color=c, lw=0.4, alpha=0.25)
        if len(ret) >= cfg.window:
            run = np.convolve(ret, np.ones(cfg.window) / cfg.window, mode="valid")
            done = converged_at.get(seed)
            label = f"seed {seed}: " + (f"done at {done}" if done else "not converged")
            ax.plot(ep[cfg.window - 1:], run, color=c, lw=1.6, label=label)
    ax.axhline(cfg.threshold, color="tab:red", ls="--", lw=1.0,
               label=f"threshold {cfg.threshold:g}")
    ax.set_xlabel("episode")
    ax.set_ylabel("return (steps balanced)")
    ax.set_ylim(0, cfg.horizon * 1.05)
    ax.set_title(f"REINFORCE on the {cfg.model} model: return per episode (thin) and mean "
                 f"of the last {cfg.window} (thick); lr {cfg.learning_rate:g}", fontsize=10)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    save_figure(fig, path)
    plt.close(fig)


class TrainProgress:
    """A progress row per seed: episodes done, the running mean return, and the episode
    at which the seed converged.

    A context manager; :meth:`update` after every compiled call. ``enabled=False`` makes
    every method a no-op.
    """

    def __init__(self, cfg: Any, enabled: bool) -> None:
        self.cfg, self.tasks = cfg, []
        self.rows = ProgressRows(enabled, label_width=8, bar_width=24, remaining=False)

    def __enter__(self) -> TrainProgress:
        self.rows.__enter__()
        self.tasks = [self.rows.add(f"seed {s:>3}", self.cfg.max_episodes,
                                    self._info("-", ""))
                      for s in self.cfg.seeds]
        return self

    def __exit__(self, *exc: Any) -> None:
        self.rows.__exit__(*exc)

    @staticmethod
    def _info(mean: str, status: str) -> str:
        return f"mean return {mean:>6} {status:<13}"

    def update(self, state: Any, running: np.ndarray) -> None:
        """Show ``state``'s episode counters and ``running`` means (one per seed)."""
        for i, task in enumerate(self.tasks):
            mean = f"{running[i]:.0f}" if np.isfinite(running[i]) else "-"
            conv = int(state.converged_at[i])
            self.rows.update(task, int(state.episode[i]),
                             self._info(mean, f"done at {conv}" if conv >= 0 else ""))
