"""Process hygiene for the rig loop: what a desktop OS lets a process do to keep its
periods on time, each step applied where allowed and reported (``rig.json``'s
``hygiene``) where refused.

Always, for the run's duration:

* **the garbage collector paused** (``gc.collect``, ``gc.freeze``, ``gc.disable``;
  restored after): a full collection of a process that holds JAX is tens of milliseconds
  (measured: 72 ms), which on a board that keeps the clock is a missed deadline of tens
  of periods. The loop's own allocations are freed by reference counting; a run of hours
  grows by what little cyclic garbage it makes.

The steps that need a permission or change the machine's scheduling, each asked for by
name (``pendulab rig --realtime affinity,fifo,mlock`` or ``all``; :data:`STEPS`):

* ``affinity``: **CPU affinity** (``os.sched_setaffinity``) to one core, the last one
  allowed (the one least likely to take the machine's interrupts), so the loop is not
  migrated;
* ``fifo``: **SCHED_FIFO** (``os.sched_setscheduler``) at priority
  :data:`FIFO_PRIORITY`: the loop preempts every normal process (needs root or
  ``CAP_SYS_NICE``, or an ``rtprio`` limit in ``/etc/security/limits.conf``);
* ``mlock``: **memory locked** (``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``):
  no page the loop has touched is swapped out mid-run (needs ``CAP_IPC_LOCK`` or a
  large enough ``RLIMIT_MEMLOCK``).

Everything is undone when the run ends (the affinity, the scheduler and the lock too).

**A hazard measured here, not a theory.** All three at once, as root in this project's
2-core VM (a stock 6.18 kernel, not PREEMPT_RT): 16 s into a 40 s run the loop's process
went into the kernel and stayed there, one core at 95 % for 15 minutes, SIGKILL pending
and not delivered; it ended only when demoted with ``chrt -i -p 0 PID``. A SCHED_FIFO
task can starve the per-CPU kernel work it is itself waiting for. On a desktop kernel
take ``fifo`` only where you can watch it (``chrt -i -p 0 PID`` is the way out), and
prefer a PREEMPT_RT kernel for the rig's computer.
"""

from __future__ import annotations

import ctypes
import gc
import os
import sys
from collections.abc import Collection, Iterator
from contextlib import ExitStack, contextmanager

from pendulab._internal.validate import out_of_range

__all__ = ["FIFO_PRIORITY", "STEPS", "hygiene", "parse_steps"]

#: The steps that need a permission, in the order they are applied.
STEPS = ("affinity", "fifo", "mlock")

#: SCHED_FIFO priority of the loop: above the kernel's default threaded interrupt
#: handlers' 50 would starve the USB board's own interrupts; below is safe.
FIFO_PRIORITY = 40
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def parse_steps(steps: str | Collection[str] | None) -> tuple[str, ...]:
    """``--realtime``: ``all``, a comma-separated list or a collection of :data:`STEPS`
    (None or empty: none)."""
    if steps is None:
        return ()
    items = steps.split(",") if isinstance(steps, str) else list(steps)
    out: list[str] = []
    for item in (str(i).strip().lower() for i in items):
        if not item:
            continue
        for step in (STEPS if item == "all" else (item,)):
            if step not in STEPS:
                raise out_of_range("rig", "--realtime", item,
                                   f"all or a comma-separated list of {', '.join(STEPS)}")
            if step not in out:
                out.append(step)
    return tuple(out)


@contextmanager
def hygiene(steps: str | Collection[str] | None = (), *, core: str = "last",
            priority: int = FIFO_PRIORITY, gc_pause: bool = True
            ) -> Iterator[dict[str, str]]:
    """Apply the ``steps`` (:func:`parse_steps`; the module docstring) for the ``with``
    block, the garbage collector's pause too (``gc_pause``); yields the report,
    ``{step: "applied ..." or "refused: why"}``. ``core``: ``last`` or ``first`` of the
    allowed cores (the clocked board's process takes the first, the loop the last);
    ``priority``: SCHED_FIFO's."""
    chosen = parse_steps(steps)
    report: dict[str, str] = {}
    with ExitStack() as undo:
        if gc_pause:
            undo.enter_context(_gc_paused(report))
        if "affinity" in chosen:
            undo.enter_context(_affinity(report, core))
        if "fifo" in chosen:
            undo.enter_context(_fifo(report, priority))
        if "mlock" in chosen:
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
