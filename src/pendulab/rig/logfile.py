"""The rig's log, written as it runs: a ``pendulab.log/1`` file (:mod:`pendulab.runlog`)
whose header goes out first and whose rows are appended and flushed to disk at least once
a second (by a writer thread, off the loop's periods), so a crash or a pulled plug loses
at most the last second.

Columns: ``t, x, alpha, V, x_dot, alpha_dot, V_cmd, watchdog, period, mark`` (measured
positions, the voltage written, the filter's velocity estimates, the controller's output
before the clamp, the watchdog's state, the measured period and the marks: the meaning of
each in :data:`pendulab.runlog.EXTRA_COLUMNS`),
every number as :func:`pendulab.runlog.format_log` writes it (``repr``: the shortest text
that reads back as the same double).
"""

from __future__ import annotations

import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from pendulab.runlog import RunLog, format_log

__all__ = ["COLUMNS", "LogWriter"]

#: The columns, in order.
COLUMNS = ("t", "x", "alpha", "V", "x_dot", "alpha_dot", "V_cmd", "watchdog", "period",
           "mark")


class LogWriter:
    """Append-only ``pendulab.log/1`` writer; a context manager that closes the file.

    The loop thread only formats its rows; writing them out and ``fsync`` (milliseconds
    on some disks, and a whole period of a 500 Hz loop: measured up to 4 ms in a VM) run
    in a writer thread, handed a second's rows at a time. An error there (a full disk)
    is raised in the loop at its next row, naming the file.

    Parameters
    ----------
    path
        The CSV file (replaced if it exists).
    meta
        The metadata (``rate_hz``, ``mounting``, resolutions, ``notes``).
    flush_every
        Seconds of wall time between flushes to disk (at most 1).
    """

    def __init__(self, path: str | Path, meta: dict[str, Any], flush_every: float = 1.0):
        self.path = Path(path)
        self.rows = 0
        self._every = min(float(flush_every), 1.0)
        self._pending: list[str] = []
        self._error: OSError | None = None
        self._queue: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        empty = np.zeros(0)
        header = format_log(RunLog(empty, empty, empty, empty, empty, empty, dict(meta), "",
                                   {n: empty for n in COLUMNS[6:]}))
        self._file = open(self.path, "w", encoding="utf-8", newline="\n")
        try:
            self._write(header)
        except OSError as err:
            # a log without even its header (a full disk) is no log: leave nothing
            self._file.close()
            self.path.unlink(missing_ok=True)
            raise self._named(err) from None
        self._flushed = time.monotonic()
        self._thread = threading.Thread(target=self._drain, daemon=True,
                                        name="pendulab-rig-log")
        self._thread.start()

    def _named(self, err: OSError) -> OSError:
        """The error with this log's path (a full disk names the file that failed)."""
        return OSError(err.errno, err.strerror or str(err), str(self.path))

    def _write(self, text: str) -> None:
        self._file.write(text)
        self._file.flush()
        os.fsync(self._file.fileno())

    def _drain(self) -> None:
        """The writer thread: write and sync each batch until told to stop (None)."""
        while (text := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._write(text)
                except OSError as err:
                    self._error = self._named(err)

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def append(self, *values: float) -> None:
        """One row, in :data:`COLUMNS` order; integers (the watchdog's code, the mark)
        as integers, every other value as the shortest repr of its double."""
        self._pending.append(",".join(str(v) if isinstance(v, int) else repr(float(v))
                                      for v in values) + "\n")
        self.rows += 1
        if time.monotonic() - self._flushed >= self._every:
            self.flush()

    def flush(self) -> None:
        """Hand the rows so far to the writer thread (it syncs them to disk); raise what
        it failed with since."""
        self._raise()
        if self._pending:
            self._queue.put("".join(self._pending))
            self._pending = []
        self._flushed = time.monotonic()

    def close(self) -> None:
        """Write out and close (again: nothing); the rows a full disk refused are lost,
        the ones before it stay."""
        if self._file.closed:
            return
        try:
            if self._pending and self._error is None:
                self._queue.put("".join(self._pending))
                self._pending = []
            self._queue.put(None)
            self._thread.join()
            self._raise()
        finally:
            try:
                self._file.close()
            except OSError:
                pass

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
