"""Validation of the DGSM bounds by a second method: total Sobol indices from SALib's
Saltelli sampling and Jansen estimator, on the same quantities. The bound must lie above
them, up to the estimator's noise.

With an ``executor`` the closed-loop runs of SALib's sample (drawn once, here) are cut
into the same :data:`~pendulab.sensitivity.closed_loop.CHUNK`-point units as the DGSM's
(:func:`~pendulab.sensitivity.closed_loop.evaluate_on`); SALib's estimator then runs
here on the values put back in order, so the indices are those of the in-process run."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.executor import UnitExecutor
from pendulab._internal.validate import check_integer, check_number, check_seed, out_of_range
from pendulab.models import STATE_NAMES
from pendulab.params import NAMES
from pendulab.sensitivity.box import ParameterBox
from pendulab.sensitivity.closed_loop import ClosedLoop, evaluate_on
from pendulab.sensitivity.estimator import CONFIDENCE
from pendulab.sensitivity.limits import MAX_SOBOL_BASE, global_bytes

__all__ = ["SobolTotal", "check_base_sample", "sobol_total", "sobol_total_indices"]


@dataclass(frozen=True)
class SobolTotal:
    """Total Sobol indices ``total[j, k]`` and their ``conf`` half-widths from SALib."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    total: np.ndarray
    conf: np.ndarray
    evaluations: int


def check_base_sample(where: str, field: str, n_base: Any, *, allow_zero: bool = False
                      ) -> int:
    """Saltelli's base sample: a power of two in ``[2, MAX_SOBOL_BASE]`` (or 0 = skip,
    ``allow_zero``)."""
    allowed = (("0 (skip) or " if allow_zero else "")
               + f"a power of 2 in [2, {MAX_SOBOL_BASE}]")
    n = check_integer(where, field, n_base, low=0 if allow_zero else 2)
    if n == 1 or n & (n - 1) or n > MAX_SOBOL_BASE:
        raise out_of_range(where, field, n, allowed)
    return n


def _generator(seed: int) -> np.random.Generator:
    # SALib's analyze() seeds its bootstrap only `if seed:`, so seed 0 would draw from
    # NumPy's global state; a Generator is always truthy, and default_rng(seed) is the
    # stream SALib itself makes from a nonzero seed, so seeds >= 1 keep their numbers.
    # (Its sample() hands an int seed to scipy, which seeds 0 too: left as it is.)
    return np.random.default_rng(seed)


def sobol_total_indices(fun: Callable[[np.ndarray], np.ndarray], low: Any, high: Any,
                        n_base: int, *, inputs: Sequence[str] | None = None,
                        outputs: Sequence[str] | None = None, seed: int = 0,
                        confidence: float = CONFIDENCE) -> SobolTotal:
    """Total Sobol indices ``S_k^tot = E[Var(Y | p_~k)] / Var Y`` of ``fun``
    ((N, d) -> (N, m) or (N,)) for independent uniform inputs on ``[low, high]``.

    SALib's Saltelli sampling (``n_base * (d + 2)`` evaluations; ``n_base`` a power of
    two, at most :data:`~pendulab.sensitivity.limits.MAX_SOBOL_BASE`) and Jansen's
    estimator in ``SALib.analyze.sobol``; ``conf`` is its bootstrap half-width at
    ``confidence``. An input with ``low == high`` has index 0. Every ``seed``, 0
    included, gives the same sample and the same ``conf`` on every run.
    """
    from SALib.analyze import sobol as sobol_analyze
    from SALib.sample import sobol as sobol_sample

    where = "sobol_total_indices"
    low, high = np.asarray(low, float), np.asarray(high, float)
    d = low.shape[0]
    n_base = check_base_sample(where, "n_base", n_base)
    seed = check_seed(where, seed)
    check_number(where, "confidence", confidence, low=0.0, high=1.0, low_open=True,
                 high_open=True)
    names = list(inputs or (f"p{k}" for k in range(d)))
    # SALib rejects zero-width ranges; a fixed parameter has total index 0
    free = np.flatnonzero(high > low)
    problem = {"num_vars": len(free), "names": [names[k] for k in free],
               "bounds": [[low[k], high[k]] for k in free]}
    # the count as given: check_memory shows numbers as %g (4.1943e+06)
    check_memory(where, "n_base", str(n_base), global_bytes(0, n_base, 0),
                 "lower n_base (--sobol-samples)")
    X_free = sobol_sample.sample(problem, n_base, calc_second_order=False, seed=seed)
    X = np.broadcast_to(low, (X_free.shape[0], d)).copy()
    X[:, free] = X_free
    Y = np.asarray(fun(X), float)
    if Y.ndim == 1:
        Y = Y[:, None]
    m = Y.shape[1]
    total, conf = np.zeros((m, d)), np.zeros((m, d))
    for j in range(m):
        if np.var(Y[:, j]) == 0:
            continue
        res = sobol_analyze.analyze(problem, Y[:, j], calc_second_order=False,
                                    conf_level=confidence, seed=_generator(seed))
        total[j, free], conf[j, free] = res["ST"], res["ST_conf"]
    return SobolTotal(inputs=tuple(names), outputs=tuple(outputs or (f"y{j}" for j in range(m))),
                      total=total, conf=conf, evaluations=X.shape[0])


def sobol_total(system: ClosedLoop, box: ParameterBox, n_base: int = 256, *,
                seed: int = 0, progress: Callable[[int], None] | None = None,
                executor: UnitExecutor | None = None,
                store: str | Path | None = None) -> SobolTotal:
    """:func:`sobol_total_indices` of the four l2 norms of ``system`` over ``box``
    (``n_base * 14`` closed-loop runs); with an ``executor`` other than ``local``
    the runs are its units (the same indices, bit for bit), the finished ones kept in
    ``store`` if given (:func:`~pendulab.sensitivity.closed_loop.evaluate_on`)."""
    if executor is None or executor.spec.kind == "local":
        def fun(X: np.ndarray) -> np.ndarray:
            return system.evaluate(X, progress=progress)
    else:
        step = None if progress is None else lambda _j, k: progress(k)

        def fun(X: np.ndarray) -> np.ndarray:
            return evaluate_on(executor, [(system, X, False)], labels=["sobol"],
                               progress=step, where="sobol_total", store=store)[0]
    return sobol_total_indices(fun, box.low, box.high, n_base, inputs=NAMES,
                               outputs=STATE_NAMES, seed=seed)
