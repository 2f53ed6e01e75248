"""Statistics shared by the studies: binomial confidence intervals (Clopper-Pearson,
Wilson), Newcombe's paired difference, and summaries over seeds.

>>> lo, hi = clopper_pearson(0, 20)
>>> (lo, round(hi, 3))
(0.0, 0.168)
>>> over_seeds([0.9, 1.0, None])["n"]
2
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.stats

from pendulab._internal.validate import check_integer, out_of_range

__all__ = ["INTERVALS", "clopper_pearson", "interval", "newcombe_paired", "over_seeds",
           "wilson"]

#: The binomial intervals :func:`interval` offers.
INTERVALS = ("clopper-pearson", "wilson")


def clopper_pearson(successes: int, n: int, confidence: float = 0.95,
                    ) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval for a binomial proportion, via SciPy.

    Exact rather than Wald: the interesting rates here are 0 % and 100 %, where the
    normal approximation collapses to a zero-width interval.
    """
    ci = scipy.stats.binomtest(int(successes), int(n)).proportion_ci(
        confidence_level=confidence, method="exact")
    return float(ci.low), float(ci.high)


def _z(confidence: float) -> float:
    return float(scipy.stats.norm.ppf(0.5 + confidence / 2))


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion.

    With ``p = k / n`` and ``z`` the ``(1 + confidence) / 2`` normal quantile:

        centre = (k + z^2 / 2) / (n + z^2)
        half   = z / (n + z^2) * sqrt(k (n - k) / n + z^2 / 4)

    the interval is ``[centre - half, centre + half]`` (exactly 0 at k = 0 and 1 at
    k = n): the set of p that a two-sided score test does not reject.
    """
    k, n = _binomial(successes, n)
    z = _z(confidence)
    centre = (k + z * z / 2) / (n + z * z)
    half = z / (n + z * z) * math.sqrt(k * (n - k) / n + z * z / 4)
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def _binomial(successes: Any, n: Any) -> tuple[int, int]:
    n = check_integer("binomial", "n", n, low=1)
    return check_integer("binomial", "successes", successes, low=0, high=n), n


def interval(successes: int, n: int, method: str = "clopper-pearson",
             confidence: float = 0.95) -> tuple[float, float]:
    """A confidence interval for ``successes / n``: clopper-pearson (exact, the default:
    coverage >= confidence for every p) or wilson (closer to nominal on average)."""
    k, n = _binomial(successes, n)
    if method == "clopper-pearson":
        return clopper_pearson(k, n, confidence)
    if method == "wilson":
        return wilson(k, n, confidence)
    raise out_of_range("interval", "method", method, "one of " + ", ".join(INTERVALS))


def newcombe_paired(both: int, first_only: int, second_only: int, neither: int,
                    confidence: float = 0.95) -> tuple[float, float, float]:
    """Newcombe's square-and-add interval for ``p1 - p2`` from paired binary data
    (Newcombe 1998, Stat. Med. 17:2635, method 10; as in Fagerland, Lydersen & Laake,
    *Statistical Analysis of Contingency Tables*, ch. 8).

    The 2x2 table of the two systems on the same samples: ``a = both`` succeed,
    ``b = first_only``, ``c = second_only``, ``d = neither``, ``n = a + b + c + d``;
    ``p1 = (a + b) / n``, ``p2 = (a + c) / n``, ``D = p1 - p2``. With the Wilson
    intervals ``[l1, u1]`` of ``p1`` and ``[l2, u2]`` of ``p2`` and the continuity-
    corrected correlation estimate ``psi`` (``A = a d - b c``; ``psi = (A - n/2) /
    sqrt((a+b)(c+d)(a+c)(b+d))`` if ``A > n/2``, 0 if ``0 <= A <= n/2``, ``A / sqrt(...)``
    if ``A < 0``, 0 if a margin is empty):

        L = D - sqrt((p1 - l1)^2 - 2 psi (p1 - l1)(u2 - p2) + (u2 - p2)^2)
        U = D + sqrt((p2 - l2)^2 - 2 psi (p2 - l2)(u1 - p1) + (u1 - p1)^2)

    Returns ``(D, L, U)``. The pairing matters: two systems that fail on the same samples
    have a positive correlation and a much narrower interval than independent samples
    would give.
    """
    cells = [both, first_only, second_only, neither]
    names = ("both", "first_only", "second_only", "neither")
    a, b, c, d = (check_integer("newcombe_paired", k, v, low=0)
                  for k, v in zip(names, cells, strict=True))
    n = a + b + c + d
    if n == 0:
        raise out_of_range("newcombe_paired", "n", n, "an integer >= 1 (a non-empty table)")
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson(a + b, n, confidence)
    l2, u2 = wilson(a + c, n, confidence)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    A = a * d - b * c
    if margins == 0 or 0 <= A <= n / 2:
        psi = 0.0
    elif A > n / 2:
        psi = (A - n / 2) / math.sqrt(margins)
    else:
        psi = A / math.sqrt(margins)
    diff = p1 - p2
    lo = diff - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * psi * (p1 - l1) * (u2 - p2)
                              + (u2 - p2) ** 2))
    hi = diff + math.sqrt(max(0.0, (p2 - l2) ** 2 - 2 * psi * (p2 - l2) * (u1 - p1)
                              + (u1 - p1) ** 2))
    return diff, max(-1.0, lo), min(1.0, hi)


def over_seeds(values: Sequence[float | None]) -> dict[str, Any]:
    """Median and the 2.5-97.5 % range of per-seed values (None values are left out and
    counted)."""
    xs = np.asarray([v for v in values if v is not None], dtype=float)
    missing = sum(v is None for v in values)
    if xs.size == 0:
        return {"n": 0, "missing": missing, "median": None, "low": None, "high": None,
                "values": list(values)}
    lo, med, hi = np.quantile(xs, [0.025, 0.5, 0.975])
    return {"n": int(xs.size), "missing": missing, "median": float(med), "low": float(lo),
            "high": float(hi), "values": list(values)}
