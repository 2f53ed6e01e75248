r"""Statistics over seeds as reliable-RL practice does them (Agarwal et al. 2021, *Deep RL
at the edge of the statistical precipice*, the ``rliable`` library): the interquartile
mean with stratified bootstrap intervals, and the probability of improvement.

(These belong in :mod:`pendulab.stats`, the one home of statistics; they live here until
they move.) ``rliable`` is not a dependency: its two estimators are a few lines on SciPy.

A *stratum* is one task, here the model a recipe was trained on; the runs of a stratum
are its seeds. With ``S`` strata of scores :math:`x_{s,1..n_s}`:

* **IQM**: the mean of the middle half of all scores pooled,
  :math:`\mathrm{IQM} = \mathrm{trim\_mean}(\{x_{s,i}\}, 0.25)` (the lowest and highest
  :math:`\lfloor N/4 \rfloor` of the :math:`N` scores cut), robust to one outlying seed
  and less noisy than the median.
* **Stratified bootstrap**: each resample draws :math:`n_s` scores with replacement
  *within* every stratum (so every task keeps its number of runs), the statistic is
  recomputed, and the 95 % interval is the 2.5-97.5 % percentile of ``resamples``
  statistics (:func:`scipy.stats.bootstrap` with one sample per stratum, method
  ``percentile``: it resamples each sample independently). A stratum of one score
  (a deterministic recipe) resamples to itself.
* **Probability of improvement** of X over Y:
  :math:`P(X > Y) = \frac{1}{S}\sum_s \frac{1}{n_s m_s}\sum_{i,j}
  \big([x_{s,i} > y_{s,j}] + \tfrac12 [x_{s,i} = y_{s,j}]\big)`, the Mann-Whitney
  statistic per task averaged over tasks; for a metric where lower is better the
  inequality is reversed. Its interval: the stratified bootstrap over the runs of both.

Non-finite scores (a recovery time of a tap never recovered) are left out and counted.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import scipy.stats

from pendulab._internal.validate import check_integer, check_number

__all__ = ["CONFIDENCE", "interval_estimate", "iqm", "probability_of_improvement",
           "stratified_bootstrap"]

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
