"""Timing helpers shared by the benchmarks.

The machines these run on are small and shared (2 cores here, other people's tests
running beside): a single timing means little. So every benchmark measures its baseline
in the same run, alternates the cases repeat by repeat (load from other processes then
hits all of them alike), and reports medians, with the load average next to them.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable


def load_note() -> str:
    """One line about the machine: usable cores and load average."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    try:
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load = "n/a"
    return f"{cores} usable cores, load average {load}"


def timed(fn: Callable[[], object]) -> float:
    """Seconds one call of ``fn`` takes (``fn`` must block until its work is done)."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def interleaved(cases: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Time every case ``repeats`` times, alternating cases within each round."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            times[name].append(timed(fn))
    return times


def rate(work: float, seconds: list[float]) -> float:
    """``work`` per second at the median of ``seconds``."""
    return work / statistics.median(seconds)


def fmt_rate(x: float) -> str:
    return f"{x:.3e}"


def spread(seconds: list[float]) -> str:
    """min/median/max of a list of timings, for the report."""
    return (f"min {min(seconds):.3f} s, median {statistics.median(seconds):.3f} s, "
            f"max {max(seconds):.3f} s")
