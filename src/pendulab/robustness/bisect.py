r"""Lock-step bisection: the smallest change of many knobs at which success breaks, every
knob's midpoint evaluated in one batched call per iteration.

For one knob, success ``s(v) = k(v) / n`` (successes of ``n`` runs) is assumed to fall
as the change ``v`` grows from its start ``v_0`` (no change) to the search end ``v_1``.
"Broken" is a predicate on ``(k, n)``, e.g. ``k / n < level``. With the bracket
``[lo, hi]`` (``lo`` not broken, ``hi`` broken), each iteration evaluates the midpoint

.. math:: m = (lo + hi) / 2, \qquad [lo, hi] \leftarrow
    \begin{cases} [lo, m] & \text{broken}(k(v(m)), n) \\ [m, hi] & \text{otherwise,}
    \end{cases}

in the knob's search coordinate ``t`` in ``[0, 1]``
(:meth:`pendulab.robustness.knobs.Knob.value_at`), ``iterations`` times (the bracket is
``2^-iterations`` wide in ``t``); integer knobs are bisected over whole numbers until
``|hi - lo| = 1``. The reported breaking value is ``v(hi)``, the smallest change
*evaluated* broken, with the successes counted there (for the binomial interval); the
largest evaluated not broken is ``v(lo)``. A knob not broken at its search end is
"not broken within the range" (evaluated first, so it costs one call).

The runs at every point are the same runs (paired), so ``k(v)`` is monotone wherever the
closed loop is; where it is not (noise near the threshold), bisection still returns a
bracket whose ends satisfy the predicate as evaluated.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pendulab.robustness.knobs import Knob

__all__ = ["BisectResult", "bisect_lockstep"]

#: ``evaluate([(search index, value), ...]) -> successes per point`` (one batched call).
Evaluate = Callable[[list[tuple[int, float]]], Sequence[int]]


@dataclass(frozen=True)
class BisectResult:
    """One knob's outcome: ``broken`` False means not broken within the range (then
    ``value`` is the search end and ``successes`` its count)."""

    broken: bool
    value: float
    successes: int
    last_ok: float
    last_ok_successes: int
    evaluations: int


@dataclass
class _State:
    knob: Knob
    lo: float
    hi: float
    k_lo: int
    k_hi: int
    evals: int = 1
    done: bool = False

    def point(self) -> float:
        if self.knob.integer:
            return self.lo + (self.hi - self.lo) // 2
        return 0.5 * (self.lo + self.hi)

    def value(self, x: float) -> float:
        return x if self.knob.integer else self.knob.value_at(x)


def _finished(st: _State, iterations: int) -> bool:
    if st.knob.integer:
        return abs(st.hi - st.lo) <= 1
    return st.evals > iterations


def bisect_lockstep(knobs: Sequence[Knob], evaluate: Evaluate, runs: int,
                    broken: Callable[[int, int], bool], *, iterations: int = 8,
                    start_successes: Sequence[int] | None = None,
                    on_iteration: Callable[[int, int], None] | None = None,
                    ) -> list[BisectResult]:
    """Bisect every knob at once.

    Parameters
    ----------
    knobs
        The searches (a knob may appear several times, e.g. once per controller: the
        caller's ``evaluate`` knows which is which by the index).
    evaluate
        ``[(index into knobs, value), ...] -> successes`` for all points, one call.
    runs
        ``n``, the runs per point.
    broken
        ``broken(k, n)``: success at this point has fallen below the level.
    iterations
        Bisection steps of a continuous knob (integer knobs: until adjacent).
    start_successes
        Successes at each knob's start (no change), for the report; default ``runs``.
    on_iteration
        Called as ``on_iteration(done, total)`` after each batched call (progress).

    Returns
    -------
    list of BisectResult
        In the order of ``knobs``.
    """
    starts = list(start_successes) if start_successes is not None else [runs] * len(knobs)
    ends = list(evaluate([(i, k.end) for i, k in enumerate(knobs)]))
    states = []
    for k, s0, k_end in zip(knobs, starts, ends, strict=True):
        lo, hi = (k.start, k.end) if k.integer else (0.0, 1.0)
        st = _State(k, lo, hi, int(s0), int(k_end))
        st.done = not broken(int(k_end), runs) or _finished(st, iterations)
        states.append(st)
    step, total = 1, 1 + iterations
    if on_iteration:
        on_iteration(step, total)
    while True:
        active = [i for i, st in enumerate(states) if not st.done]
        if not active:
            break
        mids = {i: states[i].point() for i in active}
        counts = evaluate([(i, states[i].value(mids[i])) for i in active])
        for i, k in zip(active, counts, strict=True):
            st = states[i]
            st.evals += 1
            if broken(int(k), runs):
                st.hi, st.k_hi = mids[i], int(k)
            else:
                st.lo, st.k_lo = mids[i], int(k)
            st.done = _finished(st, iterations)
        step += 1
        if on_iteration:
            on_iteration(min(step, total), total)
    return [BisectResult(broken(st.k_hi, runs), st.value(st.hi), st.k_hi, st.value(st.lo),
                         st.k_lo, st.evals) for st in states]
