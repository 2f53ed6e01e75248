"""The training run's log: ``metrics.csv`` (written durably, read back, made to hold
exactly the rows of the checkpoint a resume continues from), the learning-curve figure
and the live progress bar.

``metrics.csv`` has one row per episode: ``seed, episode, return, length, wall_time_s``
(episodes counted from 0; ``wall_time_s`` is the training time when the compiled call
holding that episode returned). Each checkpoint keeps a compressed copy of the rows it
covers, so a resume restores a ``metrics.csv`` that was cut, emptied or damaged
(:func:`restore_metrics`).
"""

from __future__ import annotations

import csv
import io
import os
from array import array
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes
from pendulab._internal.progress import ProgressRows
from pendulab.errors import PendulabError

__all__ = ["HEADER", "METRICS_HEADER", "TrainProgress", "append_metrics", "metrics_text",
           "plot_curves", "read_metrics", "restore_metrics"]

METRICS_HEADER = ["seed", "episode", "return", "length", "wall_time_s"]


def metrics_text(rows: Iterable[tuple]) -> str:
    """Rows ``(seed, episode, return, length, wall_time_s)`` as metrics.csv lines (the
    ``csv`` module's format, ``\\r\\n`` line ends, as in every metrics.csv so far)."""
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


#: The first line of metrics.csv, as bytes.
HEADER = metrics_text([METRICS_HEADER]).encode()


def append_metrics(path: Path, text: str) -> None:
    """Append rows (:func:`metrics_text`) durably (flush + fsync) before the checkpoint
    that covers them."""
    new = not path.exists()
    with open(path, "ab") as fh:
        if new:
            fh.write(HEADER)
        fh.write(text.encode())
        fh.flush()
        os.fsync(fh.fileno())


def read_metrics(path: str | Path) -> dict[int, dict[str, np.ndarray]]:
    """metrics.csv as ``{seed: {"episode", "return", "length", "wall_time_s"}}``."""
    out: dict[int, dict[str, array]] = {}
    kinds = dict(zip(METRICS_HEADER[1:], "qdqd", strict=True))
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
            # typed arrays: a long run's rows as Python lists would take 5x the memory
            d = out.setdefault(s, {k: array(t) for k, t in kinds.items()})
            for k, v in zip(METRICS_HEADER[1:], (e, ret, n, w), strict=True):
                d[k].append(v)
    return {s: {k: np.asarray(v) for k, v in d.items()} for s, d in out.items()}


def _first_difference(a: bytes, b: bytes) -> int:
    n = min(len(a), len(b))
    diff = np.flatnonzero(np.frombuffer(a, np.uint8, n) != np.frombuffer(b, np.uint8, n))
    return int(diff[0]) if diff.size else n


def restore_metrics(path: Path, rows: bytes | None, episodes: dict[int, int]
                    ) -> tuple[bytes, str | None]:
    """Make ``metrics.csv`` hold exactly the rows a checkpoint covers, before a resume.

    Parameters
    ----------
    path : Path
        The run's ``metrics.csv``.
    rows : bytes or None
        The checkpoint's copy of its rows (without the header); None for a checkpoint
        without one (format ``/1``).
    episodes : dict
        Seed -> the checkpoint's episode counter.

    Returns
    -------
    (rows, note) : bytes, str or None
        The rows now in the file, and a one-line note when rows had to be restored
        (missing, cut, damaged). Rows past the checkpoint (a crash between the append
        and the checkpoint) are cut silently: that is an ordinary resume.

    Raises
    ------
    PendulabError
        Rows are missing and the checkpoint holds no copy of them.
    """
    if rows is None:
        return _cut_to_counters(path, episodes), None
    want = HEADER + rows
    have = path.read_bytes() if path.exists() else None
    if have == want or (have is None and not rows):
        return rows, None
    n = rows.count(b"\n")
    note = None
    if have is None:
        note = f"{path}: missing; rewritten from the checkpoint's copy of its {n} rows"
    elif not have.startswith(want) and n:
        good = max(HEADER.count(b"\n"), want.count(b"\n", 0, _first_difference(have, want)))
        first = good - HEADER.count(b"\n") + 1
        note = (f"{path}: cut or damaged from row {first} of the {n} rows the checkpoint "
                f"covers; rows {first}-{n} restored from the checkpoint's copy")
    atomic_write_bytes(path, want)
    return rows, note


def _cut_to_counters(path: Path, episodes: dict[int, int]) -> bytes:
    """Without the checkpoint's copy: keep the rows it covers (episode < its counter),
    refusing when some are missing."""
    if not path.exists() and not any(episodes.values()):
        return b""
    keep, seen = [], set()
    with open(path, newline="") if path.exists() else io.StringIO() as fh:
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
    need = sum(episodes.values())
    if len(keep) < need:
        raise PendulabError(
            f"{path}: holds {len(keep)} of the {need} rows the checkpoint covers, and the "
            "checkpoint (written by an older pendulab) keeps no copy to restore them: "
            "restore metrics.csv from a backup, or train again into a new folder")
    text = metrics_text(keep).encode()
    atomic_write_bytes(path, HEADER + text)
    return text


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
    shaped = any(getattr(cfg, w, 0.0) for w in ("reward_x", "reward_alpha", "reward_voltage"))
    ax.set_ylabel("return (shaped reward)" if shaped else "return (steps balanced)")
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
