"""Where independent units of work run: in this process, a process pool, Dask or SLURM.

A *unit* is a pure function call ``fn(*args)`` (a ROA chunk ``run_chunk(config, seed,
k)``, ...) whose randomness comes from its arguments (its index), so its result does not
depend on where or when it runs. :func:`parse_executor` reads the ``--executor`` forms:

* ``local``: in this process, one unit after the other (today's path);
* ``processes:N``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``N`` workers,
  started with *spawn* (a forked child would inherit JAX's threads and hang);
* ``dask:ADDRESS`` (a running scheduler, ``tcp://host:8786``) or ``dask:local[:N]``
  (a ``LocalCluster`` of ``N`` = 2 single-threaded worker processes); extra ``dask``;
* ``slurm:KEY=VALUE,...`` (submitit job arrays; keys ``partition``, ``time`` in
  minutes, ``mem`` in GB, ``cpus``) or ``slurm:local`` (submitit's local executor, the
  same code path without a cluster); extra ``slurm``.

:func:`open_executor` gives a :class:`UnitExecutor` (a
:class:`concurrent.futures.Executor`) and closes the pool or cluster after it.
:func:`map_units` runs units on it and returns their results **in unit order**, whatever
the completion order. A unit that raises is resubmitted up to ``retries`` times; one
that still fails is reported, after every other unit has finished, by one
:class:`UnitsFailed` line (so is a process pool whose worker died, which takes no more
units) that carries the results of the others (``.results``) and the
errors (``.failures``): a caller that stores results as they come (``on_done``) loses
none.

In a worker process (not ``local``) each unit runs after a one-time setup: ``XLA_FLAGS``
of the submitting process (its device-count flag removed) and ``cpu_devices`` CPU devices
(1: the engine gives parallelism across workers, so each worker runs one XLA thread
pool). Importing pendulab in the worker, which unpickling the unit does, enables float64
exactly as here. A worker process lives for many units, so its compiled kernels are
reused.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import re
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pendulab.errors import PendulabError

__all__ = ["FORMS", "ExecutorSpec", "UnitExecutor", "UnitsFailed", "map_units",
           "open_executor", "parse_executor"]

#: The accepted ``--executor`` forms, as error messages list them.
FORMS = ("local, processes:N, dask:ADDRESS, dask:local[:N], slurm:local or "
         "slurm:KEY=VALUE,... (keys partition, time, mem, cpus)")
_MAX_WORKERS = 1024
_SLURM_KEYS = {"partition": str, "time": int, "mem": int, "cpus": int}
_DEVICE_FLAG = re.compile(r"--xla_force_host_platform_device_count=\S*")


@dataclass(frozen=True)
class ExecutorSpec:
    """A parsed ``--executor``: ``kind`` local | processes | dask | slurm; ``workers``
    (processes, dask:local); ``address`` (dask: a scheduler address or ``local``;
    slurm: ``local`` or None); ``slurm``: the (key, value) settings; ``text``: as given."""

    kind: str
    workers: int | None = None
    address: str | None = None
    slurm: tuple[tuple[str, Any], ...] = ()
    text: str = "local"


def _bad(text: str, why: str = "") -> PendulabError:
    return PendulabError(f"--executor = {text!r} is out of range{why}: allowed {FORMS}")


def _count(text: str, value: str) -> int:
    if not value.isdigit() or not 1 <= int(value) <= _MAX_WORKERS:
        raise _bad(text, f" (N must be an integer in [1, {_MAX_WORKERS}])")
    return int(value)


def _slurm_settings(text: str, rest: str) -> tuple[tuple[str, Any], ...]:
    out = []
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or key not in _SLURM_KEYS or not value:
            raise _bad(text, f" (slurm setting {item.strip()!r}: use KEY=VALUE with KEY "
                             f"one of {', '.join(_SLURM_KEYS)})")
        if _SLURM_KEYS[key] is int:
            value = value.upper().removesuffix("G") if key == "mem" else value
            if not value.isdigit() or int(value) < 1:
                raise _bad(text, f" (slurm {key} must be a whole number >= 1)")
            value = int(value)
        out.append((key, value))
    return tuple(out)


def parse_executor(text: str) -> ExecutorSpec:
    """The :class:`ExecutorSpec` of an ``--executor`` value; anything else is one
    :class:`~pendulab.errors.PendulabError` line listing :data:`FORMS`."""
    if not isinstance(text, str):
        raise _bad(str(text))
    s = text.strip()
    kind, _, rest = s.partition(":")
    if s == "local":
        return ExecutorSpec("local", 1, text=s)
    if kind == "processes" and rest:
        return ExecutorSpec("processes", _count(s, rest), text=s)
    if kind == "dask" and rest:
        if rest == "local" or rest.startswith("local:"):
            n = _count(s, rest[6:]) if rest.startswith("local:") else 2
            return ExecutorSpec("dask", n, address="local", text=s)
        return ExecutorSpec("dask", None, address=rest, text=s)
    if kind == "slurm" and rest:
        if rest == "local":
            return ExecutorSpec("slurm", None, address="local", text=s)
        return ExecutorSpec("slurm", None, slurm=_slurm_settings(s, rest), text=s)
    raise _bad(s)


@dataclass(frozen=True)
class _WorkerSetup:
    """What a worker process sets once, before its first JAX operation."""

    xla_flags: str
    cpu_devices: int = 1

    def apply(self) -> None:
        from pendulab._internal.devices import configure_cpu_devices

        # read when the backend starts; a worker that has already run JAX keeps its own
        os.environ["XLA_FLAGS"] = self.xla_flags
        configure_cpu_devices(self.cpu_devices, quiet=True)


@dataclass(frozen=True)
class _Unit:
    """``fn(*args)`` after the worker's setup: what is sent to a worker."""

    fn: Callable[..., Any]
    setup: _WorkerSetup | None

    def __call__(self, *args: Any) -> Any:
        if self.setup is not None:
            self.setup.apply()
        return self.fn(*args)


class _InProcess(cf.Executor):
    """``local``: each unit runs when it is submitted, in this process."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:  # the unit's error is its result; map_units reports it
            future.set_exception(err)
        return future


def _job_error(job: Any, err: Exception) -> Exception:
    """submitit's error carries the job's whole traceback; its last line is the job's
    own error (``ValueError: ...``), which is what a report of the unit should show."""
    # "... with trace:\n-----\n<traceback>\n-----\nYou can check full logs ..."
    blocks = re.split(r"^-{5,}$", str(err), flags=re.M)
    lines = [line.strip() for line in blocks[1].splitlines() if line.strip()] \
        if len(blocks) >= 3 else []
    if not lines:
        return err
    return RuntimeError(f"job {getattr(job, 'job_id', '?')}: {lines[-1]}")


class _Submitit(cf.Executor):
    """submitit's executor behind ``submit``: one poller thread turns its jobs into
    :class:`concurrent.futures.Future` objects."""

    def __init__(self, executor: Any, poll_s: float = 0.5) -> None:
        self._ex, self._poll_s = executor, poll_s
        self._jobs: list[tuple[Any, cf.Future]] = []
        self._lock, self._stop = threading.Lock(), threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        job = self._ex.submit(fn, *args, **kwargs)
        with self._lock:
            self._jobs.append((job, future))
        return future

    def _poll(self) -> None:
        while not self._stop.wait(self._poll_s):
            with self._lock:
                finished = [(j, f) for j, f in self._jobs if j.done()]
                self._jobs = [(j, f) for j, f in self._jobs if not j.done()]
            for job, future in finished:
                try:
                    future.set_result(job.result())
                except Exception as err:  # submitit re-raises the job's error
                    future.set_exception(_job_error(job, err))

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._stop.set()
        self._thread.join()


class UnitExecutor(cf.Executor):
    """An executor of units: ``inner`` (any :class:`concurrent.futures.Executor`), the
    ``spec`` it came from, ``slots`` (how many units to keep in flight) and ``setup``
    (the worker setup sent with every unit; None in this process)."""

    def __init__(self, inner: cf.Executor, spec: ExecutorSpec, slots: int,
                 setup: _WorkerSetup | None = None) -> None:
        self.inner, self.spec, self.slots, self.setup = inner, spec, max(1, slots), setup

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        return self.inner.submit(_Unit(fn, self.setup), *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self.inner.shutdown(wait, cancel_futures=cancel_futures)


def _need(module: str, extra: str, spec: ExecutorSpec) -> Any:
    try:
        return __import__(module, fromlist=["_"])
    except ImportError:
        raise PendulabError(f"--executor {spec.text}: needs {module}, which is not "
                            f"installed: pip install -e \".[{extra}]\"") from None


def _worker_setup() -> _WorkerSetup:
    flags = _DEVICE_FLAG.sub("", os.environ.get("XLA_FLAGS", ""))
    return _WorkerSetup(" ".join(flags.split()))


@contextlib.contextmanager
def _dask(spec: ExecutorSpec) -> Iterator[tuple[cf.Executor, int]]:
    distributed = _need("distributed", "dask", spec)
    with contextlib.ExitStack() as stack:
        if spec.address == "local":
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=spec.workers, threads_per_worker=1, processes=True,
                dashboard_address=":0"))  # any free port: never clash with a running one
            client = stack.enter_context(distributed.Client(cluster))
        else:
            try:
                client = stack.enter_context(distributed.Client(spec.address, timeout=30))
            except OSError as err:
                raise PendulabError(f"--executor {spec.text}: cannot reach the Dask "
                                    f"scheduler at {spec.address} ({err})") from None
        slots = sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values())
        # pure=False: a retried unit is a new task, not the cached failed one
        yield client.get_executor(pure=False), max(slots, 1)


@contextlib.contextmanager
def _slurm(spec: ExecutorSpec, log_dir: Path) -> Iterator[tuple[cf.Executor, int]]:
    submitit = _need("submitit", "slurm", spec)
    if spec.address == "local":
        ex = submitit.AutoExecutor(folder=str(log_dir), cluster="local")
    else:
        ex = submitit.AutoExecutor(folder=str(log_dir), cluster="slurm")
        names = {"partition": "slurm_partition", "time": "timeout_min", "mem": "mem_gb",
                 "cpus": "cpus_per_task"}
        ex.update_parameters(**{names[k]: v for k, v in spec.slurm})
    inner = _Submitit(ex)
    try:
        yield inner, 64  # the queue decides; bounded so a huge study is not one burst
    finally:
        inner.shutdown()


@contextlib.contextmanager
def open_executor(spec: ExecutorSpec | str, *, log_dir: str | Path = "submitit-logs"
                  ) -> Iterator[UnitExecutor]:
    """A :class:`UnitExecutor` for ``spec`` (a spec or its ``--executor`` text); the
    pool or cluster it started is closed on exit. ``log_dir``: submitit's job files
    (on SLURM, a folder every node can see)."""
    if isinstance(spec, str):
        spec = parse_executor(spec)
    if spec.kind == "local":
        yield UnitExecutor(_InProcess(), spec, 1)
        return
    setup = _worker_setup()
    if spec.kind == "processes":
        with cf.ProcessPoolExecutor(spec.workers,
                                    mp_context=multiprocessing.get_context("spawn")) as pool:
            yield UnitExecutor(pool, spec, spec.workers, setup)
        return
    engine = _dask(spec) if spec.kind == "dask" else _slurm(spec, Path(log_dir))
    with engine as (inner, slots):
        yield UnitExecutor(inner, spec, slots, setup)


class UnitsFailed(PendulabError):
    """Some units failed ``retries + 1`` times; ``results`` holds the others' (unit
    index -> result) and ``failures`` the errors (unit index -> one-line text)."""

    def __init__(self, message: str, results: dict[int, Any], failures: dict[int, str]):
        super().__init__(message)
        self.results, self.failures = results, failures


def _one_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {' '.join(str(err).split()) or 'no detail'}"


def _submit(executor: UnitExecutor, fn: Callable[..., Any], units: Sequence[tuple], i: int,
            results: dict[int, Any]) -> cf.Future:
    try:
        return executor.submit(fn, *units[i])
    except cf.BrokenExecutor as err:  # a pool whose worker died takes no more units
        left = {j: _one_line(err) for j in range(len(units)) if j not in results}
        raise UnitsFailed(f"{executor.spec.text}: the executor broke ({_one_line(err)}) "
                          f"with {len(left)} of {len(units)} units unfinished", results,
                          left) from None


def map_units(executor: UnitExecutor, fn: Callable[..., Any], units: Sequence[tuple],
              *, retries: int = 2, on_done: Callable[[int, Any], None] | None = None,
              name: Callable[[int], str] = lambda i: f"unit {i}") -> list[Any]:
    """``[fn(*units[0]), fn(*units[1]), ...]`` run on ``executor``, in unit order.

    At most ``executor.slots`` units are in flight at once. ``on_done(i, result)`` runs
    here, in completion order, as each unit finishes (to store it at once). A unit that
    raises is resubmitted up to ``retries`` times; if any still fails, every other unit
    is finished first and then :class:`UnitsFailed` is raised: one line naming the
    failed units (``name(i)``) with their last error.
    """
    results: dict[int, Any] = {}
    failures: dict[int, str] = {}
    attempts = [0] * len(units)
    todo = list(range(len(units)))[::-1]  # popped from the end: unit order
    running: dict[cf.Future, int] = {}
    while todo or running:
        while todo and len(running) < executor.slots:
            i = todo.pop()
            attempts[i] += 1
            running[_submit(executor, fn, units, i, results)] = i
        finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
        for future in finished:
            i = running.pop(future)
            err = future.exception()
            if err is None:
                results[i] = future.result()
                if on_done is not None:
                    on_done(i, results[i])
            elif attempts[i] <= retries:
                todo.append(i)
            else:
                failures[i] = _one_line(err)
    if failures:
        listed = "; ".join(f"{name(i)} ({failures[i]})" for i in sorted(failures))
        raise UnitsFailed(f"{len(failures)} of {len(units)} units failed after "
                          f"{retries + 1} attempts: {listed}", results, failures)
    return [results[i] for i in range(len(units))]
