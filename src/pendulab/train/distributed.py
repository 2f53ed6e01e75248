"""Training on an executor (``pendulab train --executor``): the seeds cut into parts.

A seed's training does not depend on the other seeds, the devices or the batching
(``tests/test_train.py``), so a run's seeds are cut into *parts*, contiguous groups of
about ``len(seeds) / workers`` seeds (a device runs 8 lanes whatever the seeds, so
fewer, larger parts waste nothing). A part is one unit of
:mod:`pendulab._internal.executor`: :func:`train_part` trains its seeds from the run's
current state to the end, with one CPU device, in a temporary folder of the worker
(workers write nothing the submitter needs), and returns the bytes of its final
checkpoint: a ``pendulab.train-checkpoint/2`` of the part's own configuration (the run's
with ``seeds`` the part's), carrying the part's metrics rows.

The submitter stores each part as it arrives, ``parts/part-KKK.npz`` (atomically), so a
rerun (``resume`` with an executor; ``pendulab train --resume FOLDER --executor ...``)
trains only the missing parts; a damaged or foreign part file is reported in one line
and trained again. When all are in, :func:`train_parts` merges them into an ordinary
run folder: the states side by side in seed order, the rows appended to
``metrics.csv`` in the order a one-process run writes them (update, then seed, then
episode), one ``checkpoint.npz``, then the policies, curves and ``summary.json``
(:func:`pendulab.train.session.finish`), and removes ``parts/``. The policy files are
byte-identical to those of a one-process run; ``metrics.csv`` and ``summary.json``
differ only in the measured times (``wall_time_s``, each part's own clock), as two
one-process runs do.

A part that diverges stops the run after the others: ``summary.json`` says so, the
error names the seed and episode, and no policy is written (the good parts stay in
``parts/``).
"""

from __future__ import annotations

import itertools
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text
from pendulab._internal.progress import ProgressRows
from pendulab.errors import PendulabError, warn
from pendulab.train import reinforce as R
from pendulab.train.checkpoint import CURRENT, read_checkpoint
from pendulab.train.config import TrainConfig
from pendulab.train.log import append_metrics
from pendulab.train.session import Session, TrainingDiverged, TrainResult, finish

if TYPE_CHECKING:
    from pendulab._internal.executor import UnitExecutor, UnitsProgress

__all__ = ["PARTS", "check_executor", "part_slices", "train_part", "train_parts"]

#: The folder of a run that holds the finished parts until they are merged.
PARTS = "parts"


def check_executor(executor: UnitExecutor | None, devices: int | None, callback: Any,
                   where: str) -> UnitExecutor | None:
    """``executor``, or None for today's in-process path (``local`` or none given);
    ``devices`` and ``callback`` belong to that path only."""
    if executor is None or executor.spec.kind == "local":
        return None
    for name, value in (("devices", devices), ("callback", callback)):
        if value is not None:
            raise PendulabError(f"{where}: {name} = {value!r} is out of range with "
                                f"executor {executor.spec.text}: allowed None (each worker "
                                "trains its part on one CPU device, without callbacks)")
    return executor


def part_slices(n_seeds: int, workers: int) -> list[slice]:
    """Contiguous groups of the seed indices, one per worker at most, sizes differing
    by at most one (seeds ``[0, 16)`` on 2 workers: ``[0, 8), [8, 16)``)."""
    n = max(1, min(n_seeds, workers))
    size, extra = divmod(n_seeds, n)
    bounds = np.cumsum([0] + [size + (k < extra) for k in range(n)])
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def _part(cfg: TrainConfig, state: R.TrainState, part: slice
          ) -> tuple[TrainConfig, R.TrainState]:
    return (cfg.replace(seeds=tuple(cfg.seeds[part])),
            jax.tree.map(lambda x: np.asarray(x)[part], state))


def train_part(cfg: TrainConfig, state: R.TrainState) -> tuple[str, bytes | str]:
    """A worker's unit: train ``cfg``'s seeds from ``state`` to the end, on one device.

    Returns ``("done", checkpoint bytes)`` (the part's final checkpoint, with its rows)
    or ``("diverged", the error's text)``: a divergence is a result, not a failure to
    retry, since training it again diverges again.
    """
    with tempfile.TemporaryDirectory(prefix="pendulab-part-") as tmp:
        session = Session(cfg, Path(tmp), state, 1)
        try:
            session.train_to_end()
        except TrainingDiverged as err:
            return "diverged", str(err)
        return "done", (Path(tmp) / CURRENT).read_bytes()


def _stored(path: Path, cfg: TrainConfig, start: R.TrainState) -> Any:
    """The part file's checkpoint, or None: missing, or (warned) damaged, of another
    configuration, or not a continuation of ``start`` (the run's state of its seeds)."""
    if not path.exists():
        return None
    try:
        ck = read_checkpoint(path, cfg)
        if (np.asarray(ck.state.episode) < np.asarray(start.episode)).any():
            raise PendulabError(f"part {path}: older than the run's checkpoint")
        return ck
    except PendulabError as err:  # CheckpointDamaged is one
        warn(f"{err}; training that part again")
        return None


def _ordered_rows(parts: list[bytes], cfg: TrainConfig) -> str:
    """The parts' rows in a one-process run's order: update, then seed, then episode
    (every seed starts at episode 0 and trains in lockstep until it is done)."""
    index = {seed: i for i, seed in enumerate(cfg.seeds)}
    E = cfg.episodes_per_update
    lines = [line for rows in parts for line in rows.decode().splitlines(keepends=True)]

    def key(line: str) -> tuple[int, int, int]:
        seed, episode = (int(v) for v in line.split(",", 2)[:2])
        return episode // E, index[seed], episode % E

    return "".join(sorted(lines, key=key))


def _bar(enabled: bool, total: int, workers: int) -> tuple[ProgressRows, Any]:
    rows = ProgressRows(enabled, label_width=12)
    task = rows.add(f"parts ({workers} w)", total=total)

    def show(p: UnitsProgress) -> None:
        rows.update(task, p.done, p.text())

    return rows, show


def train_parts(executor: UnitExecutor, session: Session, *, progress: bool = False
                ) -> TrainResult:
    """Train ``session``'s run (its folder, configuration and current state) as parts
    on ``executor``, merge them into the folder, and finish it (see the module)."""
    from pendulab._internal.executor import map_units

    cfg, out, state = session.cfg, session.out, session.state
    slices = part_slices(len(cfg.seeds), executor.slots)
    parts = [_part(cfg, state, sl) for sl in slices]
    folder = out / PARTS
    open_parts = [k for k in range(len(parts)) if not session.done()[slices[k]].all()]
    done = {k: ck for k in open_parts
            if (ck := _stored(folder / f"part-{k:03d}.npz", *parts[k])) is not None}
    todo = [k for k in open_parts if k not in done]
    diverged: dict[int, str] = {}

    def keep(j: int, result: tuple[str, bytes | str]) -> None:
        k, (status, data) = todo[j], result
        if status == "diverged":
            diverged[k] = str(data)
            return
        atomic_write_bytes(folder / f"part-{k:03d}.npz", bytes(data))
        done[k] = read_checkpoint(folder / f"part-{k:03d}.npz", parts[k][0])

    folder.mkdir(exist_ok=True)
    rows, show = _bar(progress, len(todo), executor.slots)
    with rows:
        map_units(executor, train_part, [parts[k] for k in todo], on_done=keep,
                  progress=show, name=lambda j: f"seeds {_seeds(parts[todo[j]][0])}")
    if diverged:
        msg = diverged[min(diverged)]
        atomic_write_text(out / "summary.json", json.dumps({"status": "diverged",
                                                            "error": msg}, indent=1) + "\n")
        raise TrainingDiverged(msg)
    return _merge(session, [st for _, st in parts], done, folder)


def _seeds(cfg: TrainConfig) -> str:
    s = cfg.seeds
    return f"{s[0]}-{s[-1]}" if len(s) > 1 else str(s[0])


def _merge(session: Session, starts: list[R.TrainState], done: dict[int, Any], folder: Path
           ) -> TrainResult:
    """``starts``: each part's state when this session began (kept where it was done)."""
    cfg, out = session.cfg, session.out
    pieces = [done[k].state if k in done else start for k, start in enumerate(starts)]
    state = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *pieces)
    text = _ordered_rows([done[k].metrics or b"" for k in sorted(done)], cfg)
    if text:
        append_metrics(out / "metrics.csv", text)
        session.rows.add(text.encode())
    wall = time.perf_counter() - session.t_start
    calls = session.calls + max((done[k].calls for k in done), default=0)
    session.writer.save(state, wall, calls, session.rows)
    shutil.rmtree(folder, ignore_errors=True)
    return finish(cfg, out, state, "complete", wall)

