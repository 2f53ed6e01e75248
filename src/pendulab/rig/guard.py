"""The motor's guard: 0 V on every way out of a run on the board (the end, the watchdog,
an exception in the policy, Ctrl-C, SIGTERM), before the board is closed; used by the rig
loop (:mod:`pendulab.rig.loop`)."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from pendulab.rig.backend import Backend

__all__ = ["Terminated", "motor_guard"]


class Terminated(BaseException):
    """SIGTERM arrived (raised in the loop by :func:`motor_guard`'s handler; a
    BaseException so that no ``except Exception`` in a policy swallows it)."""


@contextmanager
def motor_guard(backend: Backend, *, handle_sigterm: bool = True) -> Iterator[Backend]:
    """Open ``backend``; on every exit write 0 V, then close it.

    SIGTERM (in the main thread) raises :class:`Terminated` inside the block, so it takes
    the same way out as Ctrl-C's KeyboardInterrupt; the previous handler is restored.
    A backend whose :meth:`~Backend.open` fails is closed without a write (nothing was
    driven)."""
    previous = None
    if handle_sigterm and threading.current_thread() is threading.main_thread():
        def _term(signum: int, frame: Any) -> None:
            raise Terminated

        previous = signal.signal(signal.SIGTERM, _term)
    try:
        try:
            backend.open()
        except BaseException:
            backend.close()
            raise
        try:
            yield backend
        finally:
            try:
                backend.write(0.0)
            finally:
                backend.close()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
