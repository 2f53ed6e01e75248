"""``identify``: the whole identification of a model's parameters from recorded runs.

The steps are those of :mod:`pendulab.sysid.fit`: initial states, identifiability and the
choice of the fitted set, the fit, the noise scales and the refit, the Fisher intervals,
a bootstrap check, and the prediction error on validation logs not used in the fit.
:class:`FitResult` holds everything the report (:mod:`pendulab.sysid.report`) writes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.validate import check_choice, check_integer, out_of_range
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.runlog import RunLog
from pendulab.sysid.fit import (
    Z95,
    Solution,
    covariance,
    fit_states,
    least_squares,
    reweighted,
)
from pendulab.sysid.identifiability import (
    PREFERENCE,
    Identifiability,
    Selection,
    analyse,
    combination,
    reduced_sensitivity,
    select,
)
from pendulab.sysid.problem import (
    Problem,
    build_problem,
    jacobian_blocks,
    params_at,
    residuals,
    with_weights,
)

__all__ = ["JACOBIAN_COPIES", "ChannelStats", "FitResult", "candidates", "fit_bytes", "identify",
           "prediction_error"]


@dataclass(frozen=True)
class ChannelStats:
    """A log's residuals in one channel (SI units): RMS, NRMSE (RMS over the measured
    signal's standard deviation) and the lag-one autocorrelation (near 0: white)."""

    log: str
    channel: str
    rms: float
    nrmse: float
    lag1: float


@dataclass(frozen=True)
class FitResult:
    """The identification: estimates with 95 % intervals, what is identifiable, the
    residuals, the solver's record, the bootstrap check and the validation errors."""

    model: str
    names: tuple[str, ...]
    nominal: Params
    estimate: Params
    phi: np.ndarray
    cov: np.ndarray
    cov_robust: np.ndarray
    s2: float
    analysis: Identifiability
    selection: Selection
    converged: bool
    message: str
    iterations: int
    evaluations: int
    cost: float
    residuals: tuple[ChannelStats, ...]
    problem: Problem
    z0: np.ndarray
    bootstrap_sigma: np.ndarray | None = None
    bootstrap_runs: int = 0
    validation: tuple[dict, ...] = field(default_factory=tuple)

    @property
    def sigma(self) -> np.ndarray:
        """Standard errors of ``log p`` (relative standard errors of ``p``)."""
        return np.sqrt(np.diag(self.cov))

    @property
    def value(self) -> np.ndarray:
        return np.array([float(getattr(self.estimate, n)) for n in self.names])

    @property
    def interval(self) -> np.ndarray:
        """(P, 2): the 95 % interval ``p exp(+/- 1.96 sigma)``."""
        v, s = self.value, self.sigma
        return np.stack([v * np.exp(-Z95 * s), v * np.exp(Z95 * s)], axis=1)

    @property
    def correlation(self) -> np.ndarray:
        s = self.sigma
        return self.cov / np.outer(s, s)

    def combinations(self) -> list[tuple[str, str, bool]]:
        """Per fitted parameter: (name, what it estimates, exact)."""
        return [(n, *combination(n, self.selection)[::2]) for n in self.names]


def candidates(fit: str | Sequence[str], fix: Sequence[str], nominal: Params
               ) -> tuple[str, ...]:
    """The candidate parameters in admission order: ``fit`` (a list, or ``all``: every
    parameter in :data:`PREFERENCE` order) less ``fix``; with ``all``, parameters that
    are 0 at the start (a removed effect, such as ``J_m = 0``) stay out."""
    for n in fix:
        check_choice("identify", "--fix", n, NAMES)
    if isinstance(fit, str) and fit == "all":
        names = [n for n in PREFERENCE if float(getattr(nominal, n)) > 0]
    else:
        names = [fit] if isinstance(fit, str) else list(fit)
        for n in names:
            check_choice("identify", "--fit", n, (*NAMES, "all"))
    out = tuple(dict.fromkeys(n for n in names if n not in fix))
    if not out:
        raise PendulabError("identify: --fit and --fix leave no parameter to fit")
    return out


#: Float64 copies of the Jacobian a solve holds at its peak: the JAX blocks, their NumPy
#: copy, the sparse matrix (values and column indices) and the solver's scaled copy.
JACOBIAN_COPIES = 6


def fit_bytes(prob: Problem) -> float:
    """The memory a fit of ``prob`` needs at its peak (bytes): the Jacobian's rows (every
    padded sample, two channels) times its ``P + 4`` nonzeros, :data:`JACOBIAN_COPIES`
    times."""
    return float(prob.V.size * 2 * (prob.n_params + 4) * 8 * JACOBIAN_COPIES)


def _channel_stats(prob: Problem, phi: np.ndarray, z0: np.ndarray) -> tuple[ChannelStats, ...]:
    r = residuals(prob, phi, z0) / prob.weight[:, None, :]
    out = []
    for i, source in enumerate(prob.sources):
        seg = prob.log == i
        m = prob.mask[seg].astype(bool)
        for c, name in enumerate(("x", "alpha")):
            e, y = r[seg][..., c][m], prob.y[seg][..., c][m]
            rms = float(np.sqrt(np.mean(e**2)))
            sd = float(np.std(y))
            lag = float(np.corrcoef(e[:-1], e[1:])[0, 1]) if e.std() > 0 else 0.0
            out.append(ChannelStats(source, name, rms, rms / sd if sd > 0 else float("inf"),
                                    lag))
    return tuple(out)


def prediction_error(logs: Sequence[RunLog], estimate: Params, nominal: Params, *,
                     model: str, segment: float | None) -> tuple[dict, ...]:
    """Per validation log and channel, the NRMSE of the prediction with the fitted and
    with the starting parameters. Each segment's initial state is estimated from the
    segment (four numbers against hundreds of samples), the parameters are not."""
    out = []
    for log in logs:
        row = {"log": log.source}
        for label, p in (("fitted", estimate), ("nominal", nominal)):
            prob = build_problem([log], (), p, model=model, segment=segment)
            sol = fit_states(prob, np.zeros(0))
            for st in _channel_stats(prob, sol.phi, sol.z0):
                row[f"nrmse_{st.channel}_{label}"] = st.nrmse
        out.append(row)
    return tuple(out)


def _bootstrap(prob: Problem, sol: Solution, runs: int, seed: int) -> np.ndarray:
    """Refits on segments drawn with replacement; the spread of ``phi`` (P,)."""
    rng = np.random.default_rng(seed)
    phis = []
    for _ in range(runs):
        idx = rng.integers(0, prob.n_segments, prob.n_segments)
        sub = prob.subset(idx)
        phis.append(least_squares(sub, sol.phi, sol.z0[idx], max_iterations=50).phi)
    return np.std(np.asarray(phis), axis=0, ddof=1)


def identify(logs: Sequence[RunLog], fit: str | Sequence[str] = "all",
             fix: Sequence[str] = (), nominal: Params | None = None, *, model: str = "lab",
             segment: float | None = None, bootstrap: int = 0, seed: int = 0,
             validation: Sequence[RunLog] = (), max_iterations: int = 100,
             callback: Callable[[str, int, float], None] | None = None) -> FitResult:
    """Fit the parameters of ``model`` to ``logs`` (the module docstring's steps).

    Parameters
    ----------
    logs
        The recorded runs to fit (:func:`pendulab.runlog.read_log`).
    fit, fix
        The candidates (names, or ``"all"``) and the parameters kept at ``nominal``.
    nominal
        The starting values (default: the paper's table).
    model, segment
        The model, and the shooting segments' length in seconds
        (:func:`pendulab.sysid.problem.build_problem`).
    bootstrap, seed
        Refits on resampled segments for the check of the intervals (0: none).
    validation
        Logs not fitted, whose prediction error is reported.
    max_iterations
        Per least-squares solve; a fit that needs more has not converged.
    callback
        ``callback(stage, iteration, cost)`` once per solver iteration (progress).

    Returns
    -------
    FitResult
        ``converged`` False when a solve stopped at ``max_iterations``.
    """
    nominal = Params() if nominal is None else nominal
    max_iterations = check_integer("identify", "--max-iterations", max_iterations, low=1)
    bootstrap = check_integer("identify", "--bootstrap", bootstrap, low=0)
    if bootstrap == 1:  # one refit has no spread
        raise out_of_range("identify", "--bootstrap", 1, "0 (none) or >= 2 refits")
    names = candidates(fit, fix, nominal)
    prob_c = build_problem(logs, names, nominal, model=model, segment=segment)
    check_memory("identify", "--log", f"{len(logs)} logs", fit_bytes(prob_c),
                 "fit fewer or shorter logs (or several fits of a few logs each)")
    zeros = np.zeros(len(names))
    states = fit_states(prob_c, zeros)
    sel = select(reduced_sensitivity(*jacobian_blocks(prob_c, zeros, states.z0)), names)
    if not sel.fitted:
        raise PendulabError(f"identify: the logs do not identify any of {', '.join(names)} "
                            "(no parameter changes the predicted positions)")
    prob = with_weights(prob_c.with_names(sel.fitted), prob_c.weight, states.z0)

    def progress(stage):
        return None if callback is None else (lambda k, c: callback(stage, k, c))

    first = least_squares(prob, np.zeros(len(sel.fitted)), states.z0,
                          max_iterations=max_iterations, callback=progress("fit"))
    prob = reweighted(prob, first)
    sol = least_squares(prob, first.phi, first.z0, max_iterations=max_iterations,
                        callback=progress("refit"))
    cov, robust, s2 = covariance(prob, sol.phi, sol.z0)
    estimate = params_at(sol.phi, nominal, prob.static.free)
    estimate = Params(**{n: float(getattr(estimate, n)) for n in NAMES})
    at_opt = with_weights(prob_c, prob.weight, sol.z0, nominal=estimate)
    analysis = analyse(reduced_sensitivity(*jacobian_blocks(at_opt, zeros, sol.z0)), names)
    boot = _bootstrap(prob, sol, bootstrap, seed) if bootstrap else None
    return FitResult(
        model, sel.fitted, nominal, estimate, sol.phi, cov, robust, s2, analysis, sel,
        first.converged and sol.converged, sol.message, first.iterations + sol.iterations,
        first.evaluations + sol.evaluations, sol.cost, _channel_stats(prob, sol.phi, sol.z0),
        prob, sol.z0, boot, bootstrap if boot is not None else 0,
        prediction_error(validation, estimate, nominal, model=model, segment=segment))
