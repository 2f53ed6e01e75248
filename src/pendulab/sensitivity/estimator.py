"""The DGSM estimator, generic: values and gradients of any function on a uniform sample.

For inputs ``p_k ~ U[a_k, b_k]`` and an output ``Y(p)``, the derivative-based measure
``nu_k = E[(dY/dp_k)^2]`` bounds the total Sobol index (Sobol & Kucherenko 2009,
Theorem 2; Kucherenko & Iooss 2016)::

    S_k^tot <= (b_k - a_k)^2 nu_k / (pi^2 Var[Y]).

Confidence intervals come from a bootstrap *of the bound itself* (``nu`` and ``Var[Y]``
recomputed on each resample), unlike SALib's ``dgsm_conf``, which is an interval for
``nu`` on a different scale from its ``dgsm``. The bootstrap treats QMC points as
i.i.d., which makes the intervals conservative.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pendulab._internal.validate import check_integer, check_number, check_seed, out_of_range
from pendulab.errors import PendulabError
from pendulab.params import NAMES
from pendulab.sensitivity.limits import MAX_BOOTSTRAP

__all__ = ["CONFIDENCE", "DGSM", "check_bootstrap", "dgsm", "structural_ties"]

CONFIDENCE = 0.95


@dataclass(frozen=True)
class DGSM:
    """DGSM of outputs ``Y_j`` (rows) with respect to inputs ``p_k`` (columns).

    ``nu[j, k] = E[(dY_j/dp_k)^2]``, ``variance[j] = Var[Y_j]``, ``bound[j, k] =
    (b_k - a_k)^2 nu[j, k] / (pi^2 Var[Y_j])`` with its bootstrap interval ``[ci_low,
    ci_high]``. ``replicates`` (B, m, d) holds the bootstrap bounds (for aggregates).
    An output that is constant over the box (Var = 0, every derivative 0) has bound 0.
    """

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    nu: np.ndarray
    variance: np.ndarray
    bound: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    n: int
    confidence: float
    replicates: np.ndarray = field(repr=False)


def _bound(grads: np.ndarray, values: np.ndarray, width: np.ndarray):
    nu = np.mean(grads**2, axis=-3)                      # (..., m, d)
    var = np.var(values, axis=-2)                        # (..., m)
    scale = np.divide(width**2 / np.pi**2, var[..., None],
                      out=np.zeros_like(nu), where=var[..., None] > 0)
    return nu, var, nu * scale


def check_bootstrap(where: str, n_bootstrap: Any, confidence: Any, seed: Any
                    ) -> tuple[int, float, int]:
    """``n_bootstrap`` resamples in ``[1, MAX_BOOTSTRAP]``, ``confidence`` in (0, 1), a
    seed ``>= 0``: checked before the (costly) sample is drawn."""
    return (check_integer(where, "n_bootstrap", n_bootstrap, low=1, high=MAX_BOOTSTRAP),
            check_number(where, "confidence", confidence, low=0.0, high=1.0, low_open=True,
                         high_open=True),
            check_seed(where, seed))


def _samples(values: Any, grads: Any, width: Any) -> tuple[np.ndarray, ...]:
    values, grads = np.asarray(values, float), np.asarray(grads, float)
    width = np.asarray(width, float)
    if values.ndim != 2 or grads.shape != (*values.shape, width.shape[0]):
        raise PendulabError(f"dgsm: values must be (N, m) and grads (N, m, d), got "
                            f"{values.shape} and {grads.shape} with d = {width.shape[0]}")
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(grads))):
        raise PendulabError("dgsm: non-finite values or derivatives in the sample")
    if values.shape[0] < 2:
        raise out_of_range("dgsm", "samples", values.shape[0], "an integer >= 2")
    return values, grads, width


def dgsm(values: Any, grads: Any, width: Any, *, inputs: Sequence[str] | None = None,
         outputs: Sequence[str] | None = None, n_bootstrap: int = 1000,
         confidence: float = CONFIDENCE, seed: int = 0) -> DGSM:
    """DGSM bounds on the total Sobol indices, from a sample.

    Parameters
    ----------
    values : array (N, m)
        ``Y_j`` at N points drawn uniformly from a box.
    grads : array (N, m, d)
        ``dY_j/dp_k`` at the same points.
    width : array (d,)
        ``b_k - a_k``, the widths of the box.
    inputs, outputs : sequences of str, optional
        Names of the ``d`` inputs and ``m`` outputs.
    n_bootstrap, confidence, seed
        The percentile bootstrap of the bound: resamples of the N points, level, seed.

    Returns
    -------
    DGSM
        ``nu_k = E[(dY/dp_k)^2]`` and the bound
        ``S_k^tot <= (b_k - a_k)^2 nu_k / (pi^2 Var Y)``, with its interval (both ``nu``
        and ``Var Y`` recomputed on each resample).

    ``Y = p_0`` on ``[0, 1]^2``: ``S_tot = (1, 0)``, and the bound is ``12 / pi^2 = 1.22``
    times it (a linear function is the worst case of the inequality):

    >>> import numpy as np
    >>> p0 = (np.arange(1000) + 0.5) / 1000
    >>> res = dgsm(p0[:, None], np.broadcast_to([1.0, 0.0], (1000, 1, 2)), [1.0, 1.0],
    ...            n_bootstrap=10)
    >>> [round(float(b), 2) for b in res.bound[0]]
    [1.22, 0.0]
    """
    values, grads, width = _samples(values, grads, width)
    n_bootstrap, confidence, seed = check_bootstrap("dgsm", n_bootstrap, confidence, seed)
    n = values.shape[0]
    nu, var, bound = _bound(grads, values, width)
    rng = np.random.default_rng(seed)
    reps = np.empty((n_bootstrap, *bound.shape))
    for b in range(n_bootstrap):  # a loop keeps memory at one resample
        idx = rng.integers(0, n, size=n)
        reps[b] = _bound(grads[idx], values[idx], width)[2]
    tail = (1 - confidence) / 2
    lo, hi = np.quantile(reps, [tail, 1 - tail], axis=0)
    m, d = bound.shape
    return DGSM(inputs=tuple(inputs or (f"p{k}" for k in range(d))),
                outputs=tuple(outputs or (f"y{j}" for j in range(m))),
                nu=nu, variance=var, bound=bound, ci_low=lo, ci_high=hi, n=n,
                confidence=confidence, replicates=reps)


def structural_ties(P: np.ndarray, G: np.ndarray, rtol: float = 1e-8
                    ) -> tuple[tuple[str, ...], ...]:
    """Groups of parameters that no data can tell apart.

    ``|p_k dY_j/dp_k| = |p_l dY_j/dp_l|`` at every sample of ``P`` (N, 12) and output of
    ``G`` (N, m, 12): the parameters enter the system only as ``p_k p_l`` or
    ``p_k / p_l`` (``K_t/R_m`` and ``K_g/r_mp`` in every model). Parameters with all-zero
    derivatives are not grouped. Names are :data:`pendulab.params.NAMES`.
    """
    S = np.abs(np.asarray(G) * np.asarray(P)[:, None, :])     # (N, m, d)
    scale = np.max(S, axis=(0, 2), keepdims=True)
    S = S / np.where(scale > 0, scale, 1.0)
    groups: list[list[int]] = []
    for k in range(S.shape[-1]):
        if not np.any(S[..., k] > rtol):
            continue
        for g in groups:
            if np.allclose(S[..., g[0]], S[..., k], rtol=rtol, atol=rtol):
                g.append(k)
                break
        else:
            groups.append([k])
    return tuple(tuple(NAMES[k] for k in g) for g in groups if len(g) > 1)
