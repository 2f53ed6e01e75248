"""The size limits of a cross-evaluation, and what it will cost before it starts.

Every size-like input has a hard upper bound (one line above it, however big the
machine): a run lasts at most :data:`MAX_DURATION` seconds and :data:`MAX_STEPS` plant
steps (``duration / h``, whatever ``h``), a pair runs at most :data:`MAX_EPISODES`
initial states. The memory is estimated and checked with
:func:`pendulab._internal.budget.check_memory` before anything is allocated: the
rollouts keep no trajectories (a reducer per run), so it is the per-run metrics,
:data:`BYTES_PER_RUN` a run, and the figures' full trajectories. The time is a cost
model, runs x steps x :data:`SECONDS_PER_RUN_STEP` (measured on 2 shared CPU cores with
the paper's 4-36-10-1 network, compilation excluded).

>>> from pendulab._internal.budget import human_seconds
>>> human_seconds(evaluate_seconds(200, 2000, pairs=4))       # the paper's table
'0.16 s'
"""

from __future__ import annotations

from typing import Any

from pendulab._internal.validate import check_integer, check_number
from pendulab.simulation import whole_steps

__all__ = ["BYTES_PER_RUN", "BYTES_PER_TRAJECTORY_STEP", "LONG_RUN_SECONDS",
           "MAX_DURATION", "MAX_EPISODES", "MAX_STEPS", "SECONDS_PER_RUN_STEP",
           "check_duration", "evaluate_bytes", "evaluate_seconds", "figure_bytes"]

#: Longest run [s]: one hour of the rig.
MAX_DURATION = 3600.0
#: Most plant steps of one run (``duration / h``).
MAX_STEPS = 1_000_000
#: Most initial states per controller x model pair.
MAX_EPISODES = 10_000_000
#: Per-run metrics kept for every pair (a dozen arrays of one number a run), and the
#: shared initial state, in bytes.
BYTES_PER_RUN = 256
#: One step of a figure's trajectory (time, state, voltage, with the copies the
#: simulation and the plot make), in bytes.
BYTES_PER_TRAJECTORY_STEP = 200
#: Seconds per plant step of one run in the batched rollout.
SECONDS_PER_RUN_STEP = 1e-7
#: Evaluations estimated to take longer than this [s] announce it first (the CLI).
LONG_RUN_SECONDS = 30.0


def check_duration(where: str, field: str, duration: Any, h: float) -> int:
    """``duration`` in ``(0, MAX_DURATION]`` s, a whole number of steps ``h``, at most
    :data:`MAX_STEPS` of them; returns the number of steps."""
    span = check_number(where, field, duration, low=0.0, low_open=True, high=MAX_DURATION,
                        unit="s")
    n = whole_steps(where, field, span, h)
    return check_integer(where, f"{field} / h (steps)", n, low=1, high=MAX_STEPS)


def evaluate_bytes(episodes: int, pairs: int) -> float:
    """Estimated peak bytes of an evaluation: the per-run metrics of every pair."""
    return float(episodes) * BYTES_PER_RUN * (pairs + 1)


def figure_bytes(steps: int, pairs: int) -> float:
    """Estimated peak bytes of the figures: one full trajectory per pair."""
    return float(steps + 1) * BYTES_PER_TRAJECTORY_STEP * pairs


def evaluate_seconds(episodes: int, steps: int, pairs: int) -> float:
    """Estimated seconds of the rollouts: ``pairs x episodes x steps`` run steps."""
    return float(pairs) * episodes * steps * SECONDS_PER_RUN_STEP
