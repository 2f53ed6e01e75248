"""Statistics shared by the studies: binomial confidence intervals (Clopper-Pearson,
Wilson), Newcombe's paired difference, summaries over seeds, and the reliable-RL
aggregates over seeds (interquartile mean, stratified bootstrap, probability of
improvement; below).

>>> lo, hi = clopper_pearson(0, 20)
>>> (lo, round(hi, 3))
(0.0, 0.168)
>>> over_seeds([0.9, 1.0, None])["n"]
2
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import scipy.stats

from pendulab._internal.validate import check_integer, check_number, out_of_range

__all__ = ["CONFIDENCE", "INTERVALS", "clopper_pearson", "interval", "interval_estimate",
           "iqm", "newcombe_paired", "over_seeds", "probability_of_improvement",
           "stratified_bootstrap", "wilson"]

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


# -- aggregates over seeds (reliable RL) ----------------------------------------
# Statistics over seeds as reliable-RL practice does them (Agarwal et al. 2021, *Deep RL
# at the edge of the statistical precipice*, the ``rliable`` library): the interquartile
# mean with stratified bootstrap intervals, and the probability of improvement.
#
# ``rliable`` is not a dependency: its two estimators are a few lines on SciPy.
#
# A *stratum* is one task, here the model a recipe was trained on; the runs of a stratum
# are its seeds. With ``S`` strata of scores :math:`x_{s,1..n_s}`:
#
# * **IQM**: the mean of the middle half of all scores pooled,
#   :math:`\mathrm{IQM} = \mathrm{trim\_mean}(\{x_{s,i}\}, 0.25)` (the lowest and highest
#   :math:`\lfloor N/4 \rfloor` of the :math:`N` scores cut), robust to one outlying seed
#   and less noisy than the median.
# * **Stratified bootstrap**: each resample draws :math:`n_s` scores with replacement
#   *within* every stratum (so every task keeps its number of runs), the statistic is
#   recomputed, and the 95 % interval is the 2.5-97.5 % percentile of ``resamples``
#   statistics (:func:`scipy.stats.bootstrap` with one sample per stratum, method
#   ``percentile``: it resamples each sample independently). A stratum of one score
#   (a deterministic recipe) resamples to itself.
# * **Probability of improvement** of X over Y:
#   :math:`P(X > Y) = \frac{1}{S}\sum_s \frac{1}{n_s m_s}\sum_{i,j}
#   \big([x_{s,i} > y_{s,j}] + \tfrac12 [x_{s,i} = y_{s,j}]\big)`, the Mann-Whitney
#   statistic per task averaged over tasks; for a metric where lower is better the
#   inequality is reversed. Its interval: the stratified bootstrap over the runs of both.
#
# Non-finite scores (a recovery time of a tap never recovered) are left out and counted.

#: Confidence of every interval.
CONFIDENCE = 0.95

Statistic = Callable[..., np.ndarray]


def _finite(strata: Sequence[Any]) -> tuple[list[np.ndarray], int]:
    """Each stratum's finite scores (empty strata dropped) and how many were left out."""
    out, missing = [], 0
    for s in strata:
        x = np.asarray(s, dtype=float).ravel()
        keep = np.isfinite(x)
        missing += int((~keep).sum())
        if keep.any():
            out.append(x[keep])
    return out, missing


def iqm(scores: Any, axis: int | None = None) -> Any:
    """Interquartile mean, ``scipy.stats.trim_mean(scores, 0.25)`` (module docstring).

    >>> float(iqm([1, 2, 3, 4, 5, 6, 7, 100]))
    4.5
    """
    return scipy.stats.trim_mean(np.asarray(scores, dtype=float), 0.25, axis=axis)


def stratified_bootstrap(strata: Sequence[np.ndarray], statistic: Statistic, *,
                         resamples: int = 2000, confidence: float = CONFIDENCE,
                         seed: int = 0) -> tuple[float, float]:
    """The percentile interval of ``statistic(*strata)`` under the stratified bootstrap.

    ``statistic(*samples, axis=-1)`` must be vectorized: each sample has the resamples
    along the leading axes. Strata of one score are held fixed (they resample to
    themselves); with none of two or more the interval is the point itself.
    """
    check_integer("stratified_bootstrap", "resamples", resamples, low=10)
    check_number("stratified_bootstrap", "confidence", confidence, low=0.0, high=1.0,
                 low_open=True, high_open=True)
    strata = [np.asarray(s, dtype=float) for s in strata]
    free = [i for i, s in enumerate(strata) if s.size >= 2]
    if not free:
        v = float(statistic(*strata, axis=-1))
        return v, v

    def stat(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        full = list(strata)
        shape = samples[0].shape[:-1]
        for i, s in zip(free, samples, strict=True):
            full[i] = s
        full = [s if i in free else np.broadcast_to(s, (*shape, s.size))
                for i, s in enumerate(full)]
        return statistic(*full, axis=axis)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # degenerate data: the interval is the point
        res = scipy.stats.bootstrap(tuple(strata[i] for i in free), stat, vectorized=True,
                                    method="percentile", n_resamples=resamples,
                                    confidence_level=confidence, axis=-1,
                                    rng=np.random.default_rng(seed))
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    point = float(statistic(*strata, axis=-1))
    # a percentile interval of degenerate data can come back NaN: it is the point
    return (point if math.isnan(lo) else lo), (point if math.isnan(hi) else hi)


def _pooled_iqm(*strata: np.ndarray, axis: int = -1) -> np.ndarray:
    return iqm(np.concatenate(strata, axis=axis), axis=axis)


def interval_estimate(strata: Sequence[Any], *, resamples: int = 2000, seed: int = 0,
                      confidence: float = CONFIDENCE) -> dict[str, Any]:
    """IQM of the pooled finite scores of ``strata`` with its stratified-bootstrap
    interval: ``{"iqm", "low", "high", "n", "missing"}`` (NaN and ``n = 0`` when no
    score is finite)."""
    kept, missing = _finite(strata)
    n = int(sum(s.size for s in kept))
    if n == 0:
        return {"iqm": math.nan, "low": math.nan, "high": math.nan, "n": 0,
                "missing": missing}
    point = float(_pooled_iqm(*kept))
    lo, hi = stratified_bootstrap(kept, _pooled_iqm, resamples=resamples, seed=seed,
                                  confidence=confidence)
    return {"iqm": point, "low": lo, "high": hi, "n": n, "missing": missing}


def _poi(n_x: int) -> Statistic:
    """P(X > Y) of ``n_x`` X strata followed by as many Y strata (vectorized)."""

    def stat(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        xs, ys = samples[:n_x], samples[n_x:]
        per = [np.mean((x[..., :, None] > y[..., None, :]) +
                       0.5 * (x[..., :, None] == y[..., None, :]), axis=(-2, -1))
               for x, y in zip(xs, ys, strict=True)]
        return np.mean(per, axis=0)

    return stat


def probability_of_improvement(x: Mapping[str, Any], y: Mapping[str, Any], *,
                               higher_is_better: bool = True, resamples: int = 2000,
                               seed: int = 0, confidence: float = CONFIDENCE
                               ) -> dict[str, Any]:
    """P(X better than Y) over the strata both have finite scores in (module docstring).

    Parameters
    ----------
    x, y
        Stratum (model) -> scores (one per seed) of the two recipes.
    higher_is_better
        False: "better" is lower (a recovery time).

    Returns
    -------
    dict
        ``{"p", "low", "high", "strata"}``; NaN and no strata when no stratum has
        finite scores of both.

    >>> probability_of_improvement({"lab": [3, 4]}, {"lab": [1, 2]})["p"]
    1.0
    """
    sign = 1.0 if higher_is_better else -1.0
    xs, ys, names = [], [], []
    for name in x:
        if name not in y:
            continue
        a, b = _finite([x[name]])[0], _finite([y[name]])[0]
        if not a or not b:
            continue
        xs.append(sign * a[0])
        ys.append(sign * b[0])
        names.append(name)
    if not names:
        return {"p": math.nan, "low": math.nan, "high": math.nan, "strata": []}
    stat = _poi(len(xs))
    p = float(stat(*xs, *ys))
    lo, hi = stratified_bootstrap([*xs, *ys], stat, resamples=resamples, seed=seed,
                                  confidence=confidence)
    return {"p": p, "low": lo, "high": hi, "strata": names}
