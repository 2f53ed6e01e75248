"""The rig loop's timing record: the intervals between its samples (on the board's
clock), what each engaged period cost, and the samples it read behind the board's clock
(:func:`pendulab.rig.loop.run_rig` reports them in ``rig.json``)."""

from __future__ import annotations

import time

import numpy as np

__all__ = ["LATE", "LoopTiming"]

#: A period longer than this many T counts as a missed deadline.
LATE = 1.5


class LoopTiming:
    """Intervals between successive samples (wall clock), the first engaged one's index,
    and the samples read behind the board's clock."""

    def __init__(self) -> None:
        self.last: float | None = None
        self.periods: list[float] = []
        self.engaged: int | None = None
        self.late = 0
        self.behind_max = 0
        self.costs: list[float] = []

    def tick(self, paused: float = 0.0) -> float:
        """Count a sample; the seconds since the one before (0 for the first) on the
        board's clock: less the ``paused`` seconds of a clocked virtual board's own
        stall (:meth:`pendulab.rig.clocked.ClockedBackend.paused`)."""
        now = time.perf_counter()
        period = 0.0 if self.last is None else now - self.last - paused
        if self.last is not None:
            self.periods.append(period)
        self.last = now
        return period

    def wrote(self) -> None:
        """Count an engaged period's cost: from its sample to its voltage written."""
        self.costs.append(time.perf_counter() - self.last)

    def cost(self) -> tuple[float, float, float]:
        """The engaged periods' cost ``(median, p99, max)`` (s; 0 without any)."""
        c = np.asarray(self.costs) if self.costs else np.zeros(1)
        return float(np.median(c)), float(np.percentile(c, 99)), float(c.max())

    def behind(self, samples: int) -> None:
        """Count a sample read ``samples`` periods after its tick."""
        self.late += samples > 0
        self.behind_max = max(self.behind_max, samples)

    def stats(self, T: float) -> tuple[float, float, int, float]:
        """``(max, p99, periods over 1.5 T, max after engagement)`` (s)."""
        p = np.asarray(self.periods) if self.periods else np.zeros(1)
        # periods[k - 1] ends at sample k: those from the first engaged sample on
        after = p[self.engaged:] if self.engaged is not None and self.periods else p[:0]
        return (float(p.max()), float(np.percentile(p, 99)), int(np.sum(p > LATE * T)),
                float(after.max()) if after.size else 0.0)
