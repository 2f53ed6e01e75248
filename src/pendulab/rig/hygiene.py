"""Process hygiene for the rig loop: what a desktop OS lets a process do to keep its
periods on time, each step applied where allowed and reported (``rig.json``'s
``hygiene``) where refused.

Always, for the run's duration:

* **the garbage collector paused** (``gc.collect``, ``gc.freeze``, ``gc.disable``;
  restored after): a full collection of a process that holds JAX is tens of milliseconds
  (measured: 72 ms), which on a board that keeps the clock is a missed deadline of tens
  of periods. The loop's own allocations are freed by reference counting; a run of hours
  grows by what little cyclic garbage it makes.

With ``realtime`` (``pendulab rig --realtime``), the steps that need a permission or
change the machine's scheduling:

* **CPU affinity** (``os.sched_setaffinity``) to one core, the last one allowed (the
  one least likely to take the machine's interrupts), so the loop is not migrated;
* **SCHED_FIFO** (``os.sched_setscheduler``) at priority :data:`FIFO_PRIORITY`: the loop
  preempts every normal process (needs root or ``CAP_SYS_NICE``, or an ``rtprio`` limit
  in ``/etc/security/limits.conf``); the kernel's real-time throttling still leaves
  normal processes 5 % of each second, so a loop that spins cannot lock the machine;
* **memory locked** (``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``): no page the
  loop has touched is swapped out mid-run (needs ``CAP_IPC_LOCK`` or a large enough
  ``RLIMIT_MEMLOCK``).

Everything is undone when the run ends (the affinity, the scheduler and the lock too).
"""

from __future__ import annotations

import ctypes
import gc
import os
import sys
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

__all__ = ["FIFO_PRIORITY", "hygiene"]

#: SCHED_FIFO priority of the loop: above the kernel's default threaded interrupt
#: handlers' 50 would starve the USB board's own interrupts; below is safe.
FIFO_PRIORITY = 40
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


@contextmanager
def hygiene(realtime: bool = False, *, core: str = "last", priority: int = FIFO_PRIORITY,
            gc_pause: bool = True) -> Iterator[dict[str, str]]:
    """Apply the steps (module docstring) for the ``with`` block; yields the report,
    ``{step: "applied ..." or "refused: why"}``. ``core``: ``last`` or ``first`` of the
    allowed cores (the clocked board's process takes the first, the loop the last);
    ``priority``: SCHED_FIFO's."""
    report: dict[str, str] = {}
    with ExitStack() as undo:
        if gc_pause:
            undo.enter_context(_gc_paused(report))
        if realtime:
            undo.enter_context(_affinity(report, core))
            undo.enter_context(_fifo(report, priority))
            undo.enter_context(_mlock(report))
        yield report


@contextmanager
def _gc_paused(report: dict[str, str]) -> Iterator[None]:
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    report["gc"] = "paused"
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()


@contextmanager
def _affinity(report: dict[str, str], which: str) -> Iterator[None]:
    if not hasattr(os, "sched_setaffinity"):
        report["affinity"] = f"refused: not available on {sys.platform}"
        yield
        return
    before = os.sched_getaffinity(0)
    core = max(before) if which == "last" or len(before) == 1 else min(before)
    try:
        os.sched_setaffinity(0, {core})
    except OSError as err:
        report["affinity"] = f"refused: {err.strerror or err}"
        yield
        return
    report["affinity"] = f"applied: cpu {core}"
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


@contextmanager
def _fifo(report: dict[str, str], priority: int) -> Iterator[None]:
    if not hasattr(os, "sched_setscheduler"):
        report["sched_fifo"] = f"refused: not available on {sys.platform}"
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        report["sched_fifo"] = (f"refused: {err.strerror or err} (needs root, "
                                "CAP_SYS_NICE or an rtprio limit)")
        yield
        return
    report["sched_fifo"] = f"applied: priority {priority}"
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)


@contextmanager
def _mlock(report: dict[str, str]) -> Iterator[None]:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        lock, unlock = libc.mlockall, libc.munlockall
    except (OSError, AttributeError):
        report["mlock"] = f"refused: no mlockall on {sys.platform}"
        yield
        return
    # MCL_ONFAULT (Linux 4.4): pages are locked as they are touched, not all faulted in
    # now (JAX reserves gigabytes of address space it never touches)
    if lock(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
        report["mlock"] = (f"refused: {os.strerror(ctypes.get_errno())} (needs "
                           "CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK)")
        yield
        return
    report["mlock"] = "applied: every page, as it is touched"
    try:
        yield
    finally:
        unlock()
