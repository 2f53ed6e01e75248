"""``identify``: the whole identification of a model's parameters from recorded runs.

The steps are those of :mod:`pendulab.sysid.fit`: initial states, identifiability and the
choice of the fitted set, the fit, the noise scales and the refit, the Fisher intervals,
a bootstrap check, and the prediction error on validation logs not used in the fit.
:class:`FitResult` holds everything the report (:mod:`pendulab.sysid.report`) writes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.validate import check_choice, check_integer, check_seed, out_of_range
from pendulab.errors import PendulabError, warn
from pendulab.params import NAMES, Params, as_params
from pendulab.runlog import RunLog
from pendulab.sysid.adequacy import Adequacy, judge
from pendulab.sysid.fit import (
    Z95,
    Solution,
    covariance,
    fit_states,
    least_squares,
    reweighted,
)
from pendulab.sysid.flags import data_flags, outlier_segments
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
    EXTRAS,
    FIT_NAMES,
    Problem,
    build_problem,
    effects_at,
    jacobian_blocks,
    params_at,
    residuals,
    with_weights,
)

__all__ = ["JACOBIAN_COPIES", "ChannelStats", "FitResult", "RunOffError", "candidates",
           "fit_bytes", "identify", "prediction_error"]


@dataclass(frozen=True)
class ChannelStats:
    """A log's residuals in one channel (SI units): RMS, NRMSE (RMS over the measured
    signal's standard deviation) and the lag-one autocorrelation (near 0: white)."""

    log: str
    channel: str
    rms: float
    nrmse: float
    lag1: float


def _correlation(cov: np.ndarray) -> np.ndarray:
    s = np.sqrt(np.diag(cov))
    return cov / np.outer(s, s)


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
    #: The effects of :data:`~pendulab.sysid.problem.EXTRAS` the model has (fitted or
    #: fixed), name -> value, and their starting values.
    extras: dict = field(default_factory=dict)
    extras_start: dict = field(default_factory=dict)
    #: Whether the model explains the data (:mod:`pendulab.sysid.adequacy`).
    adequacy: Adequacy | None = None
    #: What in the logs the model cannot explain (:mod:`pendulab.sysid.flags`).
    flags: tuple[str, ...] = ()

    @property
    def sigma(self) -> np.ndarray:
        """Standard errors of ``log p`` (relative standard errors of ``p``)."""
        return np.sqrt(np.diag(self.cov))

    @property
    def sigma_widened(self) -> np.ndarray:
        """:attr:`sigma` times the adequacy's inflation (itself where none was judged)."""
        return self.sigma * (1.0 if self.adequacy is None else self.adequacy.inflation)

    @property
    def sigma_robust(self) -> np.ndarray:
        """Cluster-robust standard errors of ``log p`` (the segments as clusters)."""
        return np.sqrt(np.diag(self.cov_robust))

    @property
    def interval_robust(self) -> np.ndarray:
        """(P, 2): the cluster-robust 95 % interval ``p exp(+/- 1.96 sigma_robust)``."""
        v, s = self.value, self.sigma_robust
        return _interval(v, s)

    @property
    def interval_widened(self) -> np.ndarray:
        """(P, 2): the 95 % interval ``p exp(+/- 1.96 sigma_widened)``."""
        v, s = self.value, self.sigma_widened
        return _interval(v, s)

    def get(self, name: str) -> float:
        """A fitted or fixed parameter's (or extra's) estimate."""
        return float(self.extras[name] if name in EXTRAS else getattr(self.estimate, name))

    def start(self, name: str) -> float:
        """Its starting value."""
        return float(self.extras_start[name] if name in EXTRAS
                     else getattr(self.nominal, name))

    @property
    def value(self) -> np.ndarray:
        return np.array([self.get(n) for n in self.names])

    @property
    def interval(self) -> np.ndarray:
        """(P, 2): the 95 % interval ``p exp(+/- 1.96 sigma)``."""
        v, s = self.value, self.sigma
        return _interval(v, s)

    @property
    def correlation(self) -> np.ndarray:
        return _correlation(self.cov)

    @property
    def correlation_robust(self) -> np.ndarray:
        """The cluster-robust correlation of ``log p`` (:attr:`cov_robust` normalized)."""
        return _correlation(self.cov_robust)

    def combinations(self) -> list[tuple[str, str, bool]]:
        """Per fitted parameter: (name, what it estimates, exact)."""
        return [(n, *combination(n, self.selection)[::2]) for n in self.names]


def candidates(fit: str | Sequence[str], fix: Sequence[str], nominal: Params
               ) -> tuple[str, ...]:
    """The candidate parameters in admission order: ``fit`` (a list, or ``all``: every
    parameter of the table in :data:`PREFERENCE` order) less ``fix``; with ``all``,
    parameters that are 0 at the start (a removed effect, such as ``J_m = 0``) stay out.
    A list may name the effects of :data:`~pendulab.sysid.problem.EXTRAS` (``F_c``)."""
    for n in fix:
        check_choice("identify", "--fix", n, NAMES)
    if isinstance(fit, str) and fit == "all":
        names = [n for n in PREFERENCE if float(getattr(nominal, n)) > 0]
    else:
        names = [fit] if isinstance(fit, str) else list(fit)
        for n in names:
            check_choice("identify", "--fit", n, (*FIT_NAMES, "all"))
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
                     model: str, segment: float | None, extras: dict | None = None,
                     extras_start: dict | None = None) -> tuple[dict, ...]:
    """Per validation log and channel, the NRMSE of the prediction with the fitted and
    with the starting parameters (and extras). Each segment's initial state is estimated
    from the segment (four numbers against hundreds of samples), the parameters are not."""
    out = []
    for log in logs:
        row = {"log": log.source}
        for label, p, e in (("fitted", estimate, extras), ("nominal", nominal, extras_start)):
            prob = build_problem([log], (), p, model=model, segment=segment, extras=e)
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


#: ``|log(p / p0)|`` beyond which a fitted parameter has run off (a factor of 1e6 on its
#: start: toward 0, or away): the optimum is at the domain's edge, not a plant.
RUN_OFF = math.log(1e6)


class RunOffError(PendulabError):
    """A fitted parameter ran off toward 0 or infinity (:attr:`name`): the logs do not
    determine it within the model, so it has no value and no interval."""

    def __init__(self, message: str, name: str) -> None:
        super().__init__(message)
        self.name = name

    def __reduce__(self) -> tuple[type, tuple[str, str]]:      # across processes, too
        return (type(self), (str(self), self.name))


def _interval(v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(P, 2): ``v exp(+/- 1.96 s)``; a sigma past exp's range is an infinite bound (the
    report refuses it in one line), not an overflow warning."""
    with np.errstate(over="ignore"):
        return np.stack([v * np.exp(-Z95 * s), v * np.exp(Z95 * s)], axis=1)


#: The most bootstrap refits ``identify`` takes (each is a whole solve).
MAX_BOOTSTRAP = 1000


def _check_run_off(names: Sequence[str], phi: np.ndarray) -> None:
    """A parameter that ran off toward 0 or infinity has no interval: one line saying so."""
    for name, v in zip(names, phi, strict=True):
        if not abs(v) <= RUN_OFF:
            way = "0" if v < 0 else "infinity"
            raise RunOffError(
                f"identify: {name} ran off toward {way} (a factor exp({v:.3g}) on its start): "
                "the model does not explain the logs; fix it (--fix), add the cart's Coulomb "
                "friction (F_c), or record an experiment that moves the cart more", name)


def _estimate(p: Params) -> Params:
    """The fitted parameters checked into their domains: a fit that leaves one has not
    found a plant (the model does not explain the logs)."""
    try:
        return Params(**{n: float(getattr(p, n)) for n in NAMES})
    except PendulabError as err:
        raise PendulabError(f"identify: the fit diverged ({str(err).removeprefix('Params: ')}"
                            "): the model does not explain the logs; fit fewer parameters "
                            "(--fix), or add the cart's Coulomb friction (F_c)") from None


def _flags(logs: Sequence[RunLog], prob_c: Problem, prob: Problem, sol: Solution,
           ) -> tuple[str, ...]:
    """What in the logs the fitted model cannot explain (:mod:`pendulab.sysid.flags`),
    the residuals measured in the encoders' noise scales (``prob_c``'s weights, before the
    refit's)."""
    r_fit = residuals(prob, sol.phi, sol.z0) / prob.weight[:, None, :]
    return (*data_flags(logs, prob_c),
            *outlier_segments(prob, r_fit * prob_c.weight[:, None, :]))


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
        Per least-squares solve; a fit whose final solve needs more has not converged.
    callback
        ``callback(stage, iteration, cost)`` once per solver iteration (progress).

    Returns
    -------
    FitResult
        ``converged`` False when the final solve (the refit) stopped at
        ``max_iterations``. The first solve only sets the weights: where it stopped at its
        limit, the refit goes on from there and decides.
    """
    nominal = as_params(nominal, "identify")
    for role, given in (("logs", logs), ("validation", validation)):
        if isinstance(given, RunLog | str) or not isinstance(given, Sequence):
            raise PendulabError(f"identify: {role}: expected a list of RunLogs "
                                f"(pendulab.runlog.read_log), got {type(given).__name__}")
        for i, log in enumerate(given):
            if not isinstance(log, RunLog):
                raise out_of_range("identify", f"{role}[{i}]", type(log).__name__,
                                   "a RunLog (pendulab.runlog.read_log)")
    max_iterations = check_integer("identify", "--max-iterations", max_iterations, low=1)
    # each refit is a whole solve (a second or more): a thousand is a long afternoon
    bootstrap = check_integer("identify", "--bootstrap", bootstrap, low=0, high=MAX_BOOTSTRAP)
    seed = check_seed("identify", seed, "--seed")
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
    _check_run_off(sel.fitted, sol.phi)
    cov, robust, s2 = covariance(prob, sol.phi, sol.z0)
    estimate = _estimate(params_at(sol.phi, nominal, prob.static.free))
    extras = {k: float(v) for k, v in effects_at(sol.phi, prob.extras, prob.static.free).items()}
    at_opt = with_weights(prob_c, prob.weight, sol.z0, nominal=estimate, extras=extras)
    analysis = analyse(reduced_sensitivity(*jacobian_blocks(at_opt, zeros, sol.z0)), names)
    boot = _bootstrap(prob, sol, bootstrap, seed) if bootstrap else None
    stats = _channel_stats(prob, sol.phi, sol.z0)
    checked = prediction_error(validation, estimate, nominal, model=model, segment=segment,
                               extras=extras, extras_start=prob_c.extras)
    adequacy = judge(stats, checked)
    flags = _flags(logs, prob_c, prob, sol)
    for text in (*flags, *adequacy.warnings):
        warn(f"identify: {text}")
    return FitResult(
        model, sel.fitted, nominal, estimate, sol.phi, cov, robust, s2, analysis, sel,
        sol.converged, sol.message, first.iterations + sol.iterations,
        first.evaluations + sol.evaluations, sol.cost, stats, prob, sol.z0, boot,
        bootstrap if boot is not None else 0, checked, extras, dict(prob_c.extras),
        adequacy, flags)
