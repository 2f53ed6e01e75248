"""SLURM through submitit, for :mod:`pendulab._internal.executor`: the settings of a
``slurm:`` executor (inline ``KEY=VALUE`` and a TOML file) and submitit's jobs behind the
``concurrent.futures`` interface, a wave of units submitted as one job array.

A settings file (``--executor slurm:file=cluster.toml``; inline keys override it)::

    [slurm]
    partition = "cpu"
    time = 60                 # minutes per job
    mem = 8                   # GB per job
    cpus = 1
    account = "my-lab"
    array_parallelism = 64    # jobs of one array running at once
    setup = ["module load python/3.12", "source ~/venvs/pendulab/bin/activate"]
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
import re
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pendulab.errors import PendulabError

if TYPE_CHECKING:
    from pendulab._internal.executor import ExecutorSpec

__all__ = ["SLURM_FILE_KEYS", "Submitit", "job_error", "open_slurm", "slurm_settings"]

#: The keys of a ``slurm:file=F`` TOML table ``[slurm]``, and submitit's name of each.
SLURM_FILE_KEYS = {"partition": "slurm_partition", "time": "timeout_min", "mem": "mem_gb",
                   "cpus": "cpus_per_task", "account": "slurm_account",
                   "qos": "slurm_qos", "constraint": "slurm_constraint",
                   "array_parallelism": "slurm_array_parallelism",
                   "setup": "slurm_setup", "job_name": "name"}
#: Units submitted at once to SLURM: one job array (the scheduler queues the rest).
_SLURM_WAVE = 1000


def job_error(job: Any, err: Exception) -> Exception:
    """submitit's error carries the job's whole traceback; its last line is the job's
    own error (``ValueError: ...``), which is what a report of the unit should show."""
    # "... with trace:\n-----\n<traceback>\n-----\nYou can check full logs ..."
    blocks = re.split(r"^-{5,}$", str(err), flags=re.M)
    lines = [line.strip() for line in blocks[1].splitlines() if line.strip()] \
        if len(blocks) >= 3 else []
    if not lines:
        return err
    return RuntimeError(f"job {getattr(job, 'job_id', '?')}: {lines[-1]}")


class Submitit(cf.Executor):
    """submitit's executor behind ``submit``: one poller thread turns its jobs into
    :class:`concurrent.futures.Future` objects."""

    def __init__(self, executor: Any, poll_s: float = 0.5) -> None:
        self._ex, self._poll_s = executor, poll_s
        self._jobs: list[tuple[Any, cf.Future]] = []
        self._lock, self._stop = threading.Lock(), threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        return self.submit_many(fn, [args])[0]

    def submit_many(self, fn: Callable[..., Any], arg_lists: Sequence[tuple]
                    ) -> list[cf.Future]:
        """Every ``fn(*args)`` of ``arg_lists`` as one job array (one ``sbatch``)."""
        with self._ex.batch():
            jobs = [self._ex.submit(fn, *args) for args in arg_lists]
        futures = [cf.Future() for _ in jobs]
        with self._lock:
            self._jobs.extend(zip(jobs, futures, strict=True))
        return futures

    def _poll(self) -> None:
        while not self._stop.wait(self._poll_s):
            with self._lock:
                finished = [(j, f) for j, f in self._jobs if j.done()]
                self._jobs = [(j, f) for j, f in self._jobs if not j.done()]
            for job, future in finished:
                try:
                    future.set_result(job.result())
                except Exception as err:  # submitit re-raises the job's error
                    future.set_exception(job_error(job, err))

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._stop.set()
        self._thread.join()


def _slurm_file(spec: ExecutorSpec, path: str) -> dict[str, Any]:
    from pendulab._internal.io import read_toml

    where = f"--executor {spec.text}: {path}"
    table = read_toml(Path(path), where).get("slurm")
    if not isinstance(table, dict):
        raise PendulabError(f"{where}: needs a [slurm] table")
    return {f"[slurm] {k}": v for k, v in table.items()}


def _slurm_value(where: str, key: str, value: Any) -> Any:
    """A checked value of one SLURM setting (``key`` a :data:`SLURM_FILE_KEYS` key)."""
    if key in ("time", "mem", "cpus", "array_parallelism"):
        if key == "mem" and isinstance(value, str):
            value = value.strip().upper().removesuffix("G")
            value = int(value) if value.isdigit() else value
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise PendulabError(f"{where}: {key} = {value!r} is out of range: allowed a "
                                "whole number >= 1" + (" (GB)" if key == "mem" else ""))
        return value
    if key == "setup":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise PendulabError(f"{where}: setup = {value!r} is out of range: allowed a "
                                "list of shell lines")
        return value
    if not isinstance(value, str) or not value.strip():
        raise PendulabError(f"{where}: {key} = {value!r} is out of range: allowed a "
                            "non-empty string")
    return value.strip()


def slurm_settings(spec: ExecutorSpec) -> dict[str, Any]:
    """submitit's parameters for a ``slurm:`` spec: those of its ``file`` (a TOML table
    ``[slurm]`` with the keys of :data:`SLURM_FILE_KEYS`), then its inline settings,
    which win. Unknown keys and bad values are one line naming the key."""
    given: dict[str, Any] = {}
    inline = dict(spec.slurm)
    if "file" in inline:
        for label, value in _slurm_file(spec, inline.pop("file")).items():
            key = label.removeprefix("[slurm] ")
            if key not in SLURM_FILE_KEYS:
                raise PendulabError(f"--executor {spec.text}: {label} is not a setting: "
                                    f"allowed {', '.join(SLURM_FILE_KEYS)}")
            given[key] = _slurm_value(f"--executor {spec.text}: [slurm]", key, value)
    given.update(inline)  # parse_executor checked them
    return {SLURM_FILE_KEYS[k]: v for k, v in given.items()}


@contextlib.contextmanager
def open_slurm(spec: ExecutorSpec, log_dir: Path, submitit: Any
               ) -> Iterator[tuple[cf.Executor, int]]:
    """submitit's executor for ``spec`` behind the ``concurrent.futures`` interface, and
    how many units to keep in flight (``submitit``: the imported module)."""
    if spec.address == "local":
        ex = submitit.AutoExecutor(folder=str(log_dir), cluster="local")
        slots = os.cpu_count() or 1  # a local job is a process started at once
    else:
        settings = slurm_settings(spec)
        ex = submitit.AutoExecutor(folder=str(log_dir), cluster="slurm")
        ex.update_parameters(**settings)
        slots = _SLURM_WAVE  # one wave is one job array; the queue decides what runs
    inner = Submitit(ex)
    try:
        yield inner, slots
    finally:
        inner.shutdown()
