"""The rig log's ``mark`` column: the scheduled taps (announced to the operator on a real
board) and the operator's own Enter presses (:func:`pendulab.rig.loop.run_rig`)."""

from __future__ import annotations

import math
import sys
import threading
from collections.abc import Sequence

__all__ = ["Marks"]


class Marks:
    """The log's ``mark`` column: 1 at the first engaged sample at or after each
    scheduled tap (``times``, s after engagement; on a real board the loop also announces
    it on stderr, the operator taps), 2 at the sample after the operator pressed Enter
    (``keys``: a reader thread on a terminal's stdin)."""

    def __init__(self, times: Sequence[float], T: float, keys: bool = False) -> None:
        self._due = sorted(math.ceil(t / T - 1e-9) for t in times)
        self._pressed = threading.Event()
        if keys and sys.stdin is not None and sys.stdin.isatty():
            threading.Thread(target=self._read_keys, daemon=True).start()

    def _read_keys(self) -> None:
        for _ in sys.stdin:
            self._pressed.set()

    def at(self, j: int) -> tuple[int, bool]:
        """``(mark, scheduled)`` of engaged sample ``j`` (a key press wins the column)."""
        scheduled = bool(self._due) and j >= self._due[0]
        if scheduled:
            self._due.pop(0)
        if self._pressed.is_set():
            self._pressed.clear()
            return 2, scheduled
        return (1 if scheduled else 0), scheduled
