"""Running a study: chunks, resume, the result.

The ``n`` samples are cut into chunks of ``chunk_size``. A chunk is a pure function of
``(config, seed, chunk_index)`` (:func:`~pendulab.roa.labels.run_chunk`): its samples come
from a random stream keyed by (seed, chunk index) (:mod:`pendulab.roa.sampling`), so
chunks can run in any order, on any machine. With an output folder, every finished chunk
is written atomically to ``chunks/`` (:mod:`pendulab.roa.outputs`); a rerun of the same
study (same :func:`~pendulab.roa.config.fingerprint`) loads them and computes only the
missing ones, so an interrupted run resumes and ends with exactly the uninterrupted
result. A stored chunk is used only when it reads in full, matches its checksum and holds
the chunk's seeded samples (regenerated, which is cheap); a damaged one is reported in one
line (:class:`~pendulab.roa.config.ROAWarning`) and recomputed. Before anything runs, the
memory and disk the study needs are checked against the machine
(:func:`~pendulab.roa.resources.check_resources`). Adaptive rounds are the chunks of the
adaptive method; round ``k`` also depends on the labels of the rounds before it, so those
are resumed in order.

With an ``executor`` other than ``local`` (:mod:`pendulab._internal.executor`), the
missing chunks of a uniform or sobol study run as units on its workers, each written as
soon as it arrives; the result is assembled in chunk order, so it is byte-identical to
the in-process run. A chunk that fails on every retry is reported, after the others have
finished and been written, by one line (:class:`~pendulab._internal.executor.
UnitsFailed`); a rerun computes only what is missing.
"""

from __future__ import annotations

import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pendulab._internal.executor import UnitExecutor, UnitsFailed, map_units
from pendulab._internal.lock import RunLock
from pendulab._internal.validate import check_integer, check_seed
from pendulab.errors import PendulabError
from pendulab.roa.config import ROAConfig, fingerprint, warn
from pendulab.roa.estimates import paired_differences, system_estimates
from pendulab.roa.labels import evaluate_samples, run_chunk
from pendulab.roa.outputs import load_chunk, prepare_out, save_chunk, write_outputs
from pendulab.roa.resources import check_resources
from pendulab.roa.result import ROAResult, StudyProgress
from pendulab.roa.sampling import adaptive_round_samples, chunk_samples

__all__ = ["run_study"]


@dataclass
class _Done:
    """The chunks done so far, in order, and where they came from."""

    n_sys: int
    z_parts: list[np.ndarray] = field(default_factory=list)
    lab_parts: list[np.ndarray] = field(default_factory=list)
    loaded: int = 0
    computed: int = 0
    new: int = 0  # samples computed in this call

    def add(self, z0: np.ndarray, labels: np.ndarray) -> None:
        self.z_parts.append(z0)
        self.lab_parts.append(labels)

    def z0(self) -> np.ndarray:
        return np.concatenate(self.z_parts) if self.z_parts else np.zeros((0, 4))

    def labels(self) -> np.ndarray:
        return (np.concatenate(self.lab_parts, axis=1) if self.lab_parts
                else np.zeros((self.n_sys, 0), bool))


def _chunk_z0(config: ROAConfig, seed: int, k: int, done: _Done) -> np.ndarray:
    """The samples of chunk ``k``: computed for a new chunk, and to check a stored one."""
    if config.method == "adaptive":
        validated = done.z0()[done.labels().any(axis=0)]
        return adaptive_round_samples(config, seed, k, validated)
    return chunk_samples(config, seed, k)


def _progress(config: ROAConfig, done: _Done, chunks_total: int, t0: float
              ) -> StudyProgress:
    return StudyProgress(
        chunks_done=len(done.z_parts), chunks_total=chunks_total,
        samples_done=sum(len(z) for z in done.z_parts), samples_total=config.samples,
        new_samples=done.new, elapsed_s=time.perf_counter() - t0,
        successes=tuple(int(lab.sum()) for lab in done.labels()),
        labels=tuple(s.label for s in config.systems))


def _result(config: ROAConfig, seed: int, fp: str, done: _Done, chunks_total: int,
            out: Path | None) -> ROAResult:
    labels = done.labels()
    chunk_index = np.repeat(np.arange(len(done.z_parts)), [len(z) for z in done.z_parts])
    return ROAResult(config=config, seed=seed, z0=done.z0(), labels=labels,
                     chunk_index=chunk_index, estimates=system_estimates(config, labels),
                     paired=paired_differences(config, labels),
                     complete=len(done.z_parts) == chunks_total,
                     chunks_done=len(done.z_parts), chunks_total=chunks_total,
                     chunks_loaded=done.loaded, fingerprint=fp, out_dir=out)


def run_study(config: ROAConfig, seed: int = 0, out_dir: str | Path | None = None, *,
              callback: Callable[[StudyProgress], None] | None = None,
              max_chunks: int | None = None, plot: bool = True,
              executor: UnitExecutor | None = None, retries: int = 2) -> ROAResult:
    """Run (or resume) a study.

    Parameters
    ----------
    config : ROAConfig
        The study.
    seed : int
        Of the samples (>= 0).
    out_dir : path, optional
        With it, chunks are written there and loaded on a rerun (resume) and, when the
        study is complete, ``summary.json``, ``samples.npz`` and (``plot``) ``roa.png``.
    callback : callable, optional
        Gets a :class:`~pendulab.roa.result.StudyProgress` after every chunk.
    max_chunks : int, optional
        Compute at most this many chunks in this call, then return an incomplete result
        (the way tests and schedulers stop a run early).
    executor : UnitExecutor, optional
        Where the chunks run (:func:`pendulab._internal.executor.open_executor`);
        default: here, in order. Not for ``method = "adaptive"``, whose rounds depend on
        the rounds before them. The result is the same whatever the executor.
    retries : int
        Resubmissions of a chunk that raised on a worker before it is reported (>= 0).

    Returns
    -------
    ROAResult
        Samples, labels and estimates (``k / n`` with its interval per system, paired
        differences per pair; see :mod:`pendulab.roa.estimates`).
    """
    seed = check_seed("run_study", seed)
    if max_chunks is not None:
        check_integer("run_study", "max_chunks", max_chunks, low=0)
    fp = fingerprint(config, seed)
    out = None if out_dir is None else Path(out_dir)
    check_resources(config, out)
    if executor is not None and executor.spec.kind == "local":
        executor = None  # today's in-process path, chunk by chunk
    _check_executor(config, executor, retries)
    _warn_without_rounds(config)
    run = _run if executor is None else _Parallel(executor, retries).run
    if out is None:
        return run(config, seed, fp, None, callback, max_chunks, plot)
    with RunLock(out, "region-of-attraction study"):   # two runs would write chunks twice
        return run(config, seed, fp, out, callback, max_chunks, plot)


def _check_executor(config: ROAConfig, executor: UnitExecutor | None, retries: int) -> None:
    check_integer("run_study", "retries", retries, low=0)
    if executor is None:
        return
    if config.method == "adaptive":
        raise PendulabError(f"roa: executor {executor.spec.text} needs independent chunks, "
                            "but method adaptive runs its rounds in order (each depends on "
                            "the rounds before it): use the local executor")
    for s in config.systems:
        try:
            pickle.dumps(s)
        except Exception as err:  # what a lambda, a local function or a device raises
            raise PendulabError(f"roa: system {s.label!r} cannot be sent to the workers of "
                                f"{executor.spec.text} ({type(err).__name__}); give a Policy "
                                "or a module-level controller") from None


def _warn_without_rounds(config: ROAConfig) -> None:
    a = config.adaptive
    if config.method == "adaptive" and config.samples <= a.initial:
        warn(f"roa: method adaptive with samples = {config.samples} <= its first round "
             f"(initial = {a.initial}, --adaptive-initial) runs no adaptive round: the "
             "result is plain uniform sampling, not comparable with the paper's adaptive "
             "numbers")


def _run(config: ROAConfig, seed: int, fp: str, out: Path | None,
         callback: Callable[[StudyProgress], None] | None, max_chunks: int | None,
         plot: bool) -> ROAResult:
    if out is not None:
        prepare_out(out, config, seed, fp)
    sizes = config.chunk_sizes()
    done = _Done(len(config.systems))
    t0 = time.perf_counter()
    for k, size in enumerate(sizes):
        z0 = _chunk_z0(config, seed, k, done)
        labels = None if out is None else load_chunk(out, fp, k, z0, done.n_sys)
        if labels is not None:
            done.loaded += 1
        elif max_chunks is not None and done.computed >= max_chunks:
            break
        else:
            labels = evaluate_samples(config, z0)
            done.computed += 1
            done.new += size
            if out is not None:
                save_chunk(out, k, z0, labels, fp)
        done.add(z0, labels)
        if callback is not None:
            callback(_progress(config, done, len(sizes), t0))
    result = _result(config, seed, fp, done, len(sizes), out)
    if out is not None and result.complete:
        result.written = write_outputs(result, out, plot=plot)
    return result


@dataclass
class _Parallel:
    """The missing chunks of a uniform or sobol study as units of ``executor``."""

    executor: UnitExecutor
    retries: int

    def run(self, config: ROAConfig, seed: int, fp: str, out: Path | None,
            callback: Callable[[StudyProgress], None] | None, max_chunks: int | None,
            plot: bool) -> ROAResult:
        if out is not None:
            prepare_out(out, config, seed, fp)
        sizes, n_sys, t0 = config.chunk_sizes(), len(config.systems), time.perf_counter()
        z0 = [chunk_samples(config, seed, k) for k in range(len(sizes))]
        labels = [None if out is None else load_chunk(out, fp, k, z0[k], n_sys)
                  for k in range(len(sizes))]
        loaded = sum(lab is not None for lab in labels)
        todo = [k for k, lab in enumerate(labels) if lab is None][:max_chunks]
        new = [0]

        def done(i: int, lab: np.ndarray) -> None:
            k = todo[i]
            labels[k], new[0] = lab, new[0] + sizes[k]
            if out is not None:
                save_chunk(out, k, z0[k], lab, fp)
            if callback is not None:
                callback(_unordered_progress(config, z0, labels, new[0], t0))

        if callback is not None and loaded:
            callback(_unordered_progress(config, z0, labels, 0, t0))
        try:
            map_units(self.executor, run_chunk, [(config, seed, k) for k in todo],
                      retries=self.retries, on_done=done, name=lambda i: f"chunk {todo[i]}")
        except UnitsFailed as err:
            kept = f"; the others are in {out / 'chunks'}: rerun to resume" if out else ""
            raise UnitsFailed(f"roa: {err}{kept}", err.results, err.failures) from None
        return self._assemble(config, seed, fp, out, z0, labels, loaded, new[0], plot)

    @staticmethod
    def _assemble(config: ROAConfig, seed: int, fp: str, out: Path | None,
                  z0: list[np.ndarray], labels: list, loaded: int, new: int, plot: bool
                  ) -> ROAResult:
        done = _Done(len(config.systems), loaded=loaded, new=new)
        for z, lab in zip(z0, labels, strict=True):
            if lab is None:  # max_chunks: the result is the complete prefix, as in order
                break
            done.add(z, lab)
        result = _result(config, seed, fp, done, len(z0), out)
        if out is not None and result.complete:
            result.written = write_outputs(result, out, plot=plot)
        return result


def _unordered_progress(config: ROAConfig, z0: list[np.ndarray], labels: list, new: int,
                        t0: float) -> StudyProgress:
    """Progress over the chunks finished so far, in whatever order they finished."""
    have = [k for k, lab in enumerate(labels) if lab is not None]
    return StudyProgress(
        chunks_done=len(have), chunks_total=len(z0),
        samples_done=sum(len(z0[k]) for k in have), samples_total=config.samples,
        new_samples=new, elapsed_s=time.perf_counter() - t0,
        successes=tuple(int(sum(labels[k][i].sum() for k in have))
                        for i in range(len(config.systems))),
        labels=tuple(s.label for s in config.systems))
