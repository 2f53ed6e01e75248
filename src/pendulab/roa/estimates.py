"""What the labels estimate, with intervals, and the paired comparison of two systems.

* ``uniform``: with ``n`` i.i.d. uniform samples of the box D and ``k`` successes,
  ``p_hat = k / n`` is an unbiased estimate of the *volume fraction*
  ``p = |ROA ∩ D| / |D|``; the interval is exact (Clopper-Pearson, the default) or
  Wilson's score interval (:func:`pendulab.stats.interval`). The headline number.
* ``sobol``: each scrambled Sobol' point is uniform on D, so ``k / n`` is unbiased as
  well, usually with smaller error; the binomial interval then treats the points as
  independent (an approximation: for a rigorous QMC interval repeat with several seeds,
  i.e. independent scramblings, and use their spread).
* ``adaptive``: the samples concentrate around earlier successes, so the fraction of
  successes among them is *not* a volume fraction: it is biased upwards and depends on
  the schedule. It is reported with ``biased: true`` and no interval.

Paired comparison: all systems of a study run from the same samples, so two systems
form a paired 2x2 table (``a`` both succeed, ``b`` only the first, ``c`` only the
second, ``d`` neither) and the difference of their fractions,
``p_1 - p_2 = (b - c) / n``, gets Newcombe's square-and-add interval for paired
proportions (:func:`pendulab.stats.newcombe_paired`).

>>> import numpy as np
>>> d = paired_difference(np.array([1, 1, 1, 0], bool), np.array([1, 0, 0, 0], bool),
...                       names=("A", "B"))
>>> (d.both, d.first_only, d.second_only, d.neither), d.difference
((1, 2, 0, 1), 0.5)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pendulab.errors import PendulabError
from pendulab.roa.config import ROAConfig
from pendulab.stats import interval, newcombe_paired

__all__ = ["PairedDifference", "SystemEstimate", "paired_difference", "paired_differences",
           "system_estimates"]


@dataclass(frozen=True)
class SystemEstimate:
    """One system's result. ``biased``: the adaptive method's fraction of its own
    samples, not a volume fraction (then ``ci_low``/``ci_high`` are None)."""

    label: str
    model: str
    controller: str
    n: int
    successes: int
    fraction: float
    ci_low: float | None
    ci_high: float | None
    interval: str | None
    biased: bool


@dataclass(frozen=True)
class PairedDifference:
    """``fraction(first) - fraction(second)`` on the same samples, Newcombe's paired
    interval (None for the adaptive method), and which is larger with confidence
    (``larger``: a label, or None when the interval contains 0)."""

    first: str
    second: str
    n: int
    both: int
    first_only: int
    second_only: int
    neither: int
    difference: float
    ci_low: float | None
    ci_high: float | None
    larger: str | None


def paired_difference(first: np.ndarray, second: np.ndarray, *, names: tuple[str, str] = (
        "first", "second"), confidence: float = 0.95, with_interval: bool = True,
                      ) -> PairedDifference:
    """The paired comparison of two label vectors over the same samples.

    Parameters
    ----------
    first, second : boolean arrays (n,)
        The labels of two systems on the same ``n`` samples.
    names : (str, str)
        Their labels, for ``larger``.
    confidence : float
        Of Newcombe's interval.
    with_interval : bool
        False (the adaptive method): only the counts and ``(b - c) / n``.

    Returns
    -------
    PairedDifference
        The 2x2 counts ``a, b, c, d``, ``difference = (b - c) / n``, the interval, and
        ``larger``: the first name when the interval lies above 0, the second when it
        lies below, else None.
    """
    x, y = np.asarray(first, bool), np.asarray(second, bool)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise PendulabError(f"paired_difference: labels must be two non-empty vectors of the "
                            f"same length, got shapes {x.shape} and {y.shape}")
    a, b = int(np.sum(x & y)), int(np.sum(x & ~y))
    c, d = int(np.sum(~x & y)), int(np.sum(~x & ~y))
    diff, lo, hi = newcombe_paired(a, b, c, d, confidence)
    if not with_interval:
        return PairedDifference(names[0], names[1], x.size, a, b, c, d, diff, None, None, None)
    larger = names[0] if lo > 0 else names[1] if hi < 0 else None
    return PairedDifference(names[0], names[1], x.size, a, b, c, d, diff, lo, hi, larger)


def system_estimates(config: ROAConfig, labels: np.ndarray) -> list[SystemEstimate]:
    """Per system: ``k`` successes of ``n`` samples, ``k / n`` and its interval (none
    for the adaptive method, whose fraction is biased)."""
    out = []
    biased = config.method == "adaptive"
    n = labels.shape[1]
    for s, lab in zip(config.systems, labels, strict=True):
        k = int(lab.sum())
        lo, hi = (None, None) if biased or n == 0 else interval(k, n, config.interval,
                                                                config.confidence)
        out.append(SystemEstimate(s.label, s.model, s.source, n, k, k / n if n else math.nan,
                                  lo, hi, None if biased else config.interval, biased))
    return out


def paired_differences(config: ROAConfig, labels: np.ndarray) -> list[PairedDifference]:
    """:func:`paired_difference` of every pair of systems (i < j), in system order."""
    if labels.shape[1] == 0:
        return []
    out = []
    for i in range(len(config.systems)):
        for j in range(i + 1, len(config.systems)):
            out.append(paired_difference(
                labels[i], labels[j], names=(config.systems[i].label, config.systems[j].label),
                confidence=config.confidence, with_interval=config.method != "adaptive"))
    return out
