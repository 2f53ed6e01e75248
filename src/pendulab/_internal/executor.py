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
  minutes, ``mem`` in GB, ``cpus``, ``file`` a TOML file of these and more, see
  :mod:`pendulab._internal.slurm`) or ``slurm:local`` (submitit's local executor, the
  same code path without a cluster); extra ``slurm``. The units of one wave are
  submitted as one job array.

:func:`open_executor` gives a :class:`UnitExecutor` (a
:class:`concurrent.futures.Executor`) and closes the pool or cluster after it.
:func:`map_units` runs units on it and returns their results **in unit order**, whatever
the completion order. A unit that raises is resubmitted up to ``retries`` times; one
that still fails is reported, after every other unit has finished, by one
:class:`UnitsFailed` line that carries the results of the others (``.results``) and the
errors (``.failures``): a caller that stores results as they come (``on_done``) loses
none. A process pool whose worker died (it takes no more units) is replaced by a new
one, and the units it held are retried.

Each unit's result comes back with its run time, so :class:`UnitsProgress` gives the
rate per worker and the time left (``map_units(..., progress=...)``). Warnings a unit
raises in a worker are collected there and raised again here, each distinct one once.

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
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pendulab.errors import PendulabError

__all__ = ["FORMS", "ExecutorSpec", "InProcess", "UnitExecutor", "UnitsFailed",
           "UnitsProgress", "map_units", "open_executor", "parse_executor"]

#: The accepted ``--executor`` forms, as error messages list them.
FORMS = ("local, processes:N, dask:ADDRESS, dask:local[:N], slurm:local or "
         "slurm:KEY=VALUE,... (keys partition, time, mem, cpus, file)")
_MAX_WORKERS = 1024
_SLURM_KEYS = {"partition": str, "time": int, "mem": int, "cpus": int, "file": str}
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
class _Outcome:
    """A unit's result as it comes back: the value, its run time [s] where it ran, and
    the warnings it raised there (category, text) when that was a worker."""

    value: Any
    seconds: float
    warned: tuple[tuple[type[Warning], str], ...] = ()


@dataclass(frozen=True)
class _Unit:
    """``fn(*args)`` after the worker's setup: what is sent to a worker."""

    fn: Callable[..., Any]
    setup: _WorkerSetup | None

    def __call__(self, *args: Any) -> _Outcome:
        t0 = time.perf_counter()
        if self.setup is None:  # in this process: warnings reach the caller as usual
            value = self.fn(*args)
            return _Outcome(value, time.perf_counter() - t0)
        self.setup.apply()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            value = self.fn(*args)
        warned = tuple(dict.fromkeys((w.category, str(w.message)) for w in caught))
        return _Outcome(value, time.perf_counter() - t0, warned)


class InProcess(cf.Executor):
    """``local``: each unit runs when it is submitted, in this process."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:  # the unit's error is its result; map_units reports it
            future.set_exception(err)
        return future


class UnitExecutor(cf.Executor):
    """An executor of units: ``inner`` (any :class:`concurrent.futures.Executor`), the
    ``spec`` it came from, ``slots`` (how many units to keep in flight) and ``setup``
    (the worker setup sent with every unit; None in this process)."""

    def __init__(self, inner: cf.Executor, spec: ExecutorSpec, slots: int,
                 setup: _WorkerSetup | None = None,
                 renew: Callable[[], cf.Executor] | None = None) -> None:
        self.inner, self.spec, self.slots, self.setup = inner, spec, max(1, slots), setup
        self._renew = renew
        #: The run time [s] of every unit finished so far, on its worker's clock (what a
        #: scaling model needs: the time a unit costs a worker, queueing left out).
        self.timings: list[float] = []

    def renew(self) -> bool:
        """Replace a broken pool (a worker died: it takes no more units) by a new one;
        False where the engine replaces its own workers (Dask, SLURM) or cannot."""
        if self._renew is None:
            return False
        self.inner.shutdown(wait=False, cancel_futures=True)
        self.inner = self._renew()
        return True

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        """``fn(*args)`` as a unit: its future's result is an outcome (value, run time,
        warnings), which :func:`map_units` unpacks."""
        return self.inner.submit(_Unit(fn, self.setup), *args, **kwargs)

    def submit_many(self, fn: Callable[..., Any], arg_lists: Sequence[tuple]
                    ) -> list[cf.Future]:
        """:meth:`submit` of each argument tuple; on SLURM one job array for them all."""
        unit = _Unit(fn, self.setup)
        if hasattr(self.inner, "submit_many"):  # submitit: one job array
            return self.inner.submit_many(unit, arg_lists)
        return [self.inner.submit(unit, *args) for args in arg_lists]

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


def die_with_parent(parent: int) -> None:
    """A pool worker's initializer: end when ``parent`` ends, however it ends.

    ``kill -9`` of the parent leaves a ProcessPoolExecutor's workers running (issue 26:
    two 330 MB workers minutes later). On Linux the kernel sends the worker SIGKILL when
    its parent dies (``prctl(PR_SET_PDEATHSIG)``); everywhere, a daemon thread checks once
    a second that the parent is still its parent and ends the worker otherwise."""
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)          # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:                     # it died before the prctl took hold
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="pendulab-parent-watch").start()


@contextlib.contextmanager
def open_executor(spec: ExecutorSpec | str, *, log_dir: str | Path = "submitit-logs"
                  ) -> Iterator[UnitExecutor]:
    """A :class:`UnitExecutor` for ``spec`` (a spec or its ``--executor`` text); the
    pool or cluster it started is closed on exit. ``log_dir``: submitit's job files
    (on SLURM, a folder every node can see)."""
    if isinstance(spec, str):
        spec = parse_executor(spec)
    if spec.kind == "local":
        yield UnitExecutor(InProcess(), spec, 1)
        return
    setup = _worker_setup()
    if spec.kind == "processes":
        def pool() -> cf.Executor:
            return cf.ProcessPoolExecutor(spec.workers,
                                          mp_context=multiprocessing.get_context("spawn"),
                                          initializer=die_with_parent,
                                          initargs=(os.getpid(),))

        ex = UnitExecutor(pool(), spec, spec.workers, setup, renew=pool)
        try:
            yield ex
        finally:
            ex.shutdown()
        return
    if spec.kind == "dask":
        engine = _dask(spec)
    else:
        from pendulab._internal.slurm import open_slurm

        engine = open_slurm(spec, Path(log_dir), _need("submitit", "slurm", spec))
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


@dataclass(frozen=True)
class UnitsProgress:
    """Where a :func:`map_units` run stands, after each finished unit: ``done`` of
    ``total`` units, ``running`` in flight, ``elapsed`` [s] since the first submission,
    ``unit_seconds`` the mean run time of a unit where it ran (the workers' own clocks,
    so queueing and transfer are not in it) and ``workers`` (the executor's slots)."""

    done: int
    total: int
    running: int
    elapsed: float
    unit_seconds: float
    workers: int

    @property
    def rate(self) -> float:
        """Units finished per second so far, across all workers."""
        return self.done / self.elapsed if self.elapsed > 0 else 0.0

    @property
    def eta(self) -> float | None:
        """Seconds left at the rate so far (None before the first unit)."""
        return (self.total - self.done) / self.rate if self.rate > 0 else None

    def text(self) -> str:
        """``"2 running · 3.1 s/unit · 0.6 units/s"``: a progress row's info field."""
        return (f"{self.running} running · {self.unit_seconds:.3g} s/unit · "
                f"{self.rate:.3g} units/s")


def _rewarn(warned: dict[tuple[type[Warning], str], None]) -> None:
    for category, text in warned:
        warnings.warn(text, category, stacklevel=3)


class _Run:
    """One :func:`map_units` call: the units' attempts, results and failures."""

    def __init__(self, executor: UnitExecutor, fn: Callable[..., Any],
                 units: Sequence[tuple], retries: int,
                 on_done: Callable[[int, Any], None] | None,
                 progress: Callable[[UnitsProgress], None] | None) -> None:
        self.ex, self.fn, self.units, self.retries = executor, fn, units, retries
        self.on_done, self.on_progress = on_done, progress
        self.results: dict[int, Any] = {}
        self.failures: dict[int, str] = {}
        self.warned: dict[tuple[type[Warning], str], None] = {}
        self.attempts = [0] * len(units)
        self.todo = list(range(len(units)))[::-1]  # popped from the end: unit order
        self.running: dict[cf.Future, int] = {}
        self.t0, self.busy, self.broken = time.perf_counter(), 0.0, False

    def fill(self) -> None:
        """Submit the next wave: as many units as there are free slots."""
        if self.broken:  # a dead worker broke the pool: drain it, then start a new one
            for future in cf.wait(self.running).done:
                self.finish(future)
            if not self.ex.renew():
                self.fail_all()
            self.broken = False
        free = self.ex.slots - len(self.running)
        batch = [self.todo.pop() for _ in range(min(len(self.todo), free))]
        if not batch:
            return
        for i in batch:
            self.attempts[i] += 1
        try:
            futures = self.ex.submit_many(self.fn, [self.units[i] for i in batch])
        except cf.BrokenExecutor as err:
            self.todo.extend(batch[::-1])
            self.fail_all(err)
        self.running.update(zip(futures, batch, strict=True))

    def finish(self, future: cf.Future) -> None:
        """Take a finished future's result (``on_done``, ``progress``) or error."""
        i = self.running.pop(future)
        err = future.exception()
        if err is None:
            outcome = future.result()
            self.results[i], self.busy = outcome.value, self.busy + outcome.seconds
            self.ex.timings.append(outcome.seconds)
            self.warned.update(dict.fromkeys(outcome.warned))
            if self.on_done is not None:
                self.on_done(i, outcome.value)
            if self.on_progress is not None:
                self.on_progress(self.progress())
            return
        self.broken |= isinstance(err, cf.BrokenExecutor)
        if self.attempts[i] <= self.retries:
            self.todo.append(i)
        else:
            self.failures[i] = _one_line(err)

    def fail_all(self, err: BaseException | None = None) -> None:
        """The engine cannot run more units: every unfinished one is reported."""
        why = f" ({_one_line(err)})" if err is not None else ""
        left = {j: _one_line(err) if err else "the pool broke"
                for j in range(len(self.units)) if j not in self.results}
        raise UnitsFailed(f"{self.ex.spec.text}: the executor broke{why} with {len(left)} "
                          f"of {len(self.units)} units unfinished", self.results, left)

    def progress(self) -> UnitsProgress:
        return UnitsProgress(len(self.results), len(self.units), len(self.running),
                             time.perf_counter() - self.t0,
                             self.busy / max(len(self.results), 1), self.ex.slots)


def map_units(executor: UnitExecutor, fn: Callable[..., Any], units: Sequence[tuple],
              *, retries: int = 2, on_done: Callable[[int, Any], None] | None = None,
              name: Callable[[int], str] = lambda i: f"unit {i}",
              progress: Callable[[UnitsProgress], None] | None = None) -> list[Any]:
    """``[fn(*units[0]), fn(*units[1]), ...]`` run on ``executor``, in unit order.

    At most ``executor.slots`` units are in flight at once; each wave of submissions is
    one call (one job array on SLURM). ``on_done(i, result)`` runs here, in completion
    order, as each unit finishes (to store it at once); so does ``progress`` (a
    :class:`UnitsProgress`). A unit that raises is resubmitted up to ``retries`` times.
    A unit whose worker process died counts an attempt too (so does every unit in
    flight on a process pool at that moment), and the pool is replaced by a new one.
    If any unit still fails, every other unit is finished first and then
    :class:`UnitsFailed` is raised: one line naming the failed units (``name(i)``) with
    their last error. Warnings raised in workers are raised here, each distinct one
    once, after the units are done.
    """
    run = _Run(executor, fn, units, retries, on_done, progress)
    while run.todo or run.running:
        run.fill()
        finished, _ = cf.wait(run.running, return_when=cf.FIRST_COMPLETED)
        for future in finished:
            run.finish(future)
    _rewarn(run.warned)
    if run.failures:
        listed = "; ".join(f"{name(i)} ({run.failures[i]})" for i in sorted(run.failures))
        raise UnitsFailed(f"{len(run.failures)} of {len(units)} units failed after "
                          f"{retries + 1} attempts: {listed}", run.results, run.failures)
    return [run.results[i] for i in range(len(units))]
