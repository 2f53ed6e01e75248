"""One run per folder: an exclusive lock on a run folder while a run writes into it.

Two ``pendulab train --resume R`` (or two ``pendulab reproduce``, two ``pendulab roa``)
on one folder would interleave their writes (duplicated metrics rows, chunks written
twice). :class:`RunLock` takes an exclusive ``flock`` on ``<folder>/.pendulab.lock``; a
second run is refused in one line naming the holder. The kernel releases the lock when
its process ends, however it ends (``kill -9`` included), so a stale lock from a dead
run never blocks the next one; the pid in the file is only for the message.
"""

from __future__ import annotations

import fcntl
import os
import socket
import time
from pathlib import Path
from typing import Any, ClassVar

from pendulab.errors import PendulabError

__all__ = ["LOCK_NAME", "OTHER_RUNS", "RunLock", "refuse_other_runs"]

#: The lock file inside a run folder.
LOCK_NAME = ".pendulab.lock"


#: Files that mark a folder as a command's run (a training run, a lab report, a
#: comparison, an atlas, margins, a commissioning step).
OTHER_RUNS = ("metrics.csv", "checkpoint.npz", "summary.md", "compare.json", "atlas.json",
              "margins.json", "step.json")


def refuse_other_runs(folder: Path, where: str, what: str) -> None:
    """Refuse, in one line, a ``folder`` that holds another command's run (its files
    would be mixed with ``what``'s)."""
    folder = Path(folder)
    if folder.is_dir():
        found = sorted(n for n in OTHER_RUNS if (folder / n).exists())
        if found:
            raise PendulabError(f"{where} {folder}: holds another run ({', '.join(found)}); "
                                f"give {what} a folder of its own")


class RunLock:
    """``with RunLock(folder, "training run"):`` hold the folder for this process.

    The folder is created if needed. Re-entrant within one process: an inner lock on a
    folder this object already holds is a no-op (a stage resuming its own run).
    """

    _held: ClassVar[dict[Path, int]] = {}

    def __init__(self, folder: str | Path, what: str = "run") -> None:
        self.folder = Path(folder)
        self.what = what
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        if self.folder.exists() and not self.folder.is_dir():
            raise PendulabError(f"{self.folder}: exists and is not a folder")
        self.folder.mkdir(parents=True, exist_ok=True)
        key = self.folder.resolve()
        if key in RunLock._held:           # this process holds it already
            return self
        path = self.folder / LOCK_NAME
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise PendulabError(f"{self.folder}: another pendulab {self.what} is using this "
                                f"folder ({holder}); wait for it to finish or use another "
                                "folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}, since "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
        RunLock._held[key] = fd
        self._fd = fd
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._fd is None:
            return
        RunLock._held.pop(self.folder.resolve(), None)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None
