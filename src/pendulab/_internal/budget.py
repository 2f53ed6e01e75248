"""The one home of resource checks: a run that would exhaust this machine's memory or
disk is refused before it allocates, in one line that gives the estimate, what the
machine has, and the flag that changes it::

    roa: --samples = 1e+14 needs about 5.6 TB of memory, this machine has 21 GB free:
    lower --samples or --chunk-size

Estimates are deliberately simple (bytes per sample times samples, with the
compiled program's own working arrays); they need to be right within a factor of a
few, since the runs they stop are off by orders of magnitude. The available amounts
come from the kernel (``/proc/meminfo``'s ``MemAvailable``, a cgroup limit when one is
set, ``RLIMIT_AS`` when set) and ``shutil.disk_usage``; ``PENDULAB_MEMORY_BYTES``
overrides the memory figure (the tests use it to stand in for a small machine).

>>> human_bytes(3.2e12)
'3.2 TB'
>>> check_memory("simulate", "--duration", 1e9, 3.2e12, "lower --duration",
...              available=8e9)
Traceback (most recent call last):
...
pendulab.errors.PendulabError: simulate: --duration = 1e+09 needs about 3.2 TB of memory, \
this machine has 8 GB free: lower --duration
"""

from __future__ import annotations

import os
import resource
import shutil
from pathlib import Path
from typing import Any

from pendulab.errors import PendulabError

__all__ = ["MEMORY_FRACTION", "available_disk", "available_memory", "check_disk",
           "check_memory", "human_bytes", "human_seconds"]

#: A run may plan to use at most this share of the free memory: the rest is for the
#: interpreter, JAX's compiler and whatever else the machine runs.
MEMORY_FRACTION = 0.5


def human_bytes(n: float) -> str:
    """``3.2 TB``, ``540 MB``: decimal units, two significant figures (whole numbers from
    100 up, never ``5.4e+02``)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            v = n / size
            return f"{float(f'{v:.2g}'):.0f} {unit}" if v >= 100 else f"{v:.2g} {unit}"
    return f"{int(n)} B"


def human_seconds(s: float) -> str:
    """``40 s``, ``12 min``, ``3.1 h``, ``2.5 days``."""
    if s < 120:
        return f"{s:.2g} s"
    if s < 7200:
        return f"{s / 60:.2g} min"
    if s < 172800:
        return f"{s / 3600:.2g} h"
    return f"{s / 86400:.2g} days"


def _cgroup_limit() -> float | None:
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:
            return float(text)
    return None


def available_memory() -> float:
    """Bytes this process may still allocate (an estimate; ``inf`` when unknown)."""
    override = os.environ.get("PENDULAB_MEMORY_BYTES")
    if override:
        return float(override)
    free = float("inf")
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                free = float(line.split()[1]) * 1024
    except OSError:
        pass
    limit = _cgroup_limit()
    if limit is not None:
        free = min(free, limit)
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        free = min(free, float(soft))
    return free


def available_disk(path: str | os.PathLike[str]) -> float:
    """Free bytes on the file system that holds ``path`` (or its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return float(shutil.disk_usage(p).free)
    except OSError:
        return float("inf")


def _refuse(where: str, flag: str, value: Any, need: float, kind: str, have: float,
            remedy: str) -> PendulabError:
    # integers exactly (a sample count), other numbers as %g (a duration)
    shown = (str(value) if isinstance(value, int) else
             f"{value:g}" if isinstance(value, float) else str(value))
    head = f"{where}: " if where else ""
    return PendulabError(f"{head}{flag} = {shown} needs about {human_bytes(need)} of "
                         f"{kind}, this machine has {human_bytes(have)} free: {remedy}")


def check_memory(where: str, flag: str, value: Any, need: float, remedy: str, *,
                 available: float | None = None) -> None:
    """Refuse (one line) a run whose estimated memory ``need`` (bytes) exceeds
    :data:`MEMORY_FRACTION` of the free memory. ``flag = value`` is the input to blame,
    ``remedy`` what to change (``"lower --samples"``)."""
    have = available_memory() if available is None else available
    if need > MEMORY_FRACTION * have:
        raise _refuse(where, flag, value, need, "memory", have, remedy)


def check_disk(where: str, flag: str, value: Any, need: float, path: str | os.PathLike[str],
               remedy: str) -> None:
    """Refuse (one line) a run whose outputs (``need`` bytes) would not fit on the disk
    that holds ``path``."""
    have = available_disk(path)
    if need > have:
        raise _refuse(where, flag, value, need, f"disk at {path}", have, remedy)
