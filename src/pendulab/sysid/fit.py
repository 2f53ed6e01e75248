r"""The fit: Levenberg-Marquardt-type least squares with the exact block-sparse Jacobian,
then the noise scales, the Fisher intervals and a bootstrap check.

The objective is the weighted squared position error of every segment
(:mod:`pendulab.sysid.problem`), minimised over ``phi = log(p / p0)`` and the segments'
initial states by :func:`scipy.optimize.least_squares` (trust-region reflective, the
Jacobian supplied exactly by JAX). The steps:

1. the initial states alone, with the parameters at their starting values (each segment
   lands near its data, so the parameters' first step sees the right trajectories);
2. the identifiability analysis on the candidates (:mod:`pendulab.sysid.identifiability`),
   which picks the fitted set;
3. the fit of the chosen parameters and all initial states, with each channel weighted
   by its quantization scale ``q / sqrt(12)``;
4. the weights set to the residuals' own RMS per log and channel (an unknown noise
   level), and the fit repeated from there; the residuals are then of unit variance;
5. the covariance of ``phi`` from the Fisher information of the reduced sensitivity,
   ``Cov = s^2 (\tilde J^T \tilde J)^{-1}`` with ``s^2 = RSS / (N - n)``, and the
   cluster-robust one with the segments as clusters (:func:`covariance`); 95 % intervals
   ``p exp(+/- 1.96 sigma_phi)`` (positive, as the parameters);
6. optionally, refits on segments drawn with replacement (a block bootstrap: correlated
   errors within a segment stay together), whose spread checks the Fisher intervals.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from pendulab.errors import PendulabError
from pendulab.sysid.identifiability import reduced_sensitivity
from pendulab.sysid.problem import (
    Problem,
    jacobian_blocks,
    jacobian_matrix,
    residuals,
    sparsity,
    with_weights,
)

__all__ = ["DENSE_BYTES", "Z95", "Solution", "covariance", "fit_states", "least_squares",
           "noise_weights", "reweighted"]

#: The two-sided 95 % normal quantile.
Z95 = 1.959963984540054
#: Above this size the trust-region subproblem is solved iteratively (LSMR) on the sparse
#: Jacobian; below it, exactly on the dense one.
DENSE_BYTES = 4 * 2**20


@dataclass(frozen=True)
class Solution:
    """One least-squares solve: ``phi`` (P,), initial states ``z0`` (S, 4), the cost
    ``0.5 |r|^2``, iterations (Jacobian evaluations), evaluations, converged and the
    solver's message."""

    phi: np.ndarray
    z0: np.ndarray
    cost: float
    iterations: int
    evaluations: int
    converged: bool
    message: str


def _solver_options(prob: Problem, with_params: bool) -> dict:
    cols = (prob.n_params if with_params else 0) + 4 * prob.n_segments
    dense = prob.V.size * 2 * cols * 8 <= DENSE_BYTES
    return {"tr_solver": "exact" if dense else "lsmr", "dense": dense}


def least_squares(prob: Problem, phi0: np.ndarray, z0: np.ndarray, *,
                  with_params: bool = True, max_iterations: int = 100,
                  tol: float = 1e-8, callback: Callable[[int, float], None] | None = None,
                  jac: str = "exact") -> Solution:
    """Minimise the weighted squared residuals over ``phi`` (unless ``with_params`` is
    False) and every segment's initial state.

    ``jac="exact"`` uses the JAX Jacobian; ``"2-point"`` finite differences with the
    block-sparsity pattern (the benchmark's baseline). ``callback(iteration, cost)``
    is called once per iteration."""
    P, S = prob.n_params, prob.n_segments
    opts = _solver_options(prob, with_params)
    phi0 = np.asarray(phi0, float)

    def split(v):
        return (v[:P], v[P:].reshape(S, 4)) if with_params else (phi0, v.reshape(S, 4))

    def fun(v):
        return residuals(prob, *split(v)).ravel()

    def jacobian(v):
        j_phi, j_z = jacobian_blocks(prob, *split(v), with_params=with_params)
        m = jacobian_matrix(j_phi, j_z, with_params)
        return m.toarray() if opts["dense"] else m

    if jac == "exact":
        jac_arg, pattern = jacobian, None
    else:
        jac_arg, pattern = jac, sparsity(prob, with_params)
    count = [0]

    def report(intermediate_result):
        count[0] += 1
        if callback is not None:
            callback(count[0], float(intermediate_result.cost))

    v0 = np.concatenate([phi0, z0.ravel()]) if with_params else z0.ravel()
    res = scipy.optimize.least_squares(
        fun, v0, jac=jac_arg, jac_sparsity=pattern, method="trf",
        tr_solver="lsmr" if pattern is not None else opts["tr_solver"], x_scale="jac",
        ftol=tol, xtol=tol, gtol=tol, max_nfev=max_iterations, callback=report)
    phi, z = split(res.x)
    return Solution(np.array(phi, float), np.array(z, float), float(res.cost),
                    int(res.njev or count[0]), int(res.nfev), bool(res.status > 0),
                    str(res.message))


def fit_states(prob: Problem, phi: np.ndarray, z0: np.ndarray | None = None, *,
               max_iterations: int = 50) -> Solution:
    """The segments' initial states at fixed ``phi`` (step 1, and a validation log's
    prediction)."""
    return least_squares(prob, phi, prob.z0 if z0 is None else z0, with_params=False,
                         max_iterations=max_iterations)


def noise_weights(prob: Problem, phi: np.ndarray, z0: np.ndarray) -> np.ndarray:
    """Per segment and channel, ``1 / RMS`` of the unweighted residuals of its log
    (step 4): the noise level each log and channel shows at the fit."""
    r = residuals(prob, phi, z0) / prob.weight[:, None, :]
    w = np.empty_like(prob.weight)
    for i in np.unique(prob.log):
        seg = prob.log == i
        n = prob.mask[seg].sum()
        rms = np.sqrt((r[seg] ** 2).sum(axis=(0, 1)) / n)
        # a channel fitted to rounding (clean data) keeps its quantization weight
        w[seg] = np.where(rms > 0, 1.0 / np.maximum(rms, 1e-300), prob.weight[seg])
    return w


def covariance(prob: Problem, phi: np.ndarray, z0: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """``(Fisher Cov(phi), cluster-robust Cov(phi), s^2)`` at the optimum (step 5).

    Fisher: ``s^2 (J~^T J~)^{-1}``, exact for independent errors of equal variance.
    Cluster-robust (the sandwich with the segments as clusters, Liang and Zeger 1986):
    ``A^{-1} (sum_s g_s g_s^T) A^{-1} S / (S - 1)`` with ``A = J~^T J~`` and ``g_s =
    J~_s^T r_s``, which stays honest when the errors are correlated within a segment, as
    an encoder's quantization error is while the signal moves by less than a count a
    sample."""
    j_phi, j_z = jacobian_blocks(prob, phi, z0)
    red = reduced_sensitivity(j_phi, j_z)
    r = residuals(prob, phi, z0)
    S = prob.n_segments
    dof = max(prob.n_residuals - prob.n_params - 4 * S, 1)
    s2 = float((r**2).sum() / dof)
    _, R = np.linalg.qr(red)
    try:
        Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
    except np.linalg.LinAlgError:
        raise PendulabError(f"identify: the fitted parameters ({', '.join(prob.names)}) are "
                            "not separable at the optimum (singular information): fit "
                            "fewer (--fix)") from None
    a_inv = Rinv @ Rinv.T
    g = np.einsum("snp,sn->sp", red.reshape(S, -1, red.shape[1]), r.reshape(S, -1))
    robust = a_inv @ (g.T @ g) @ a_inv * (S / max(S - 1, 1))
    return s2 * a_inv, robust, s2


def reweighted(prob: Problem, sol: Solution) -> Problem:
    """The problem with the noise weights of :func:`noise_weights` at ``sol``."""
    return with_weights(prob, noise_weights(prob, sol.phi, sol.z0), sol.z0)

