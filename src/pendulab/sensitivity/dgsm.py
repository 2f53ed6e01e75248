"""Derivative-based global sensitivity (DGSM) of the closed loop, and its validation.

The paper's section 4.2 ("Connection with Global Sensitivity"). The 12 parameters are
independent and uniform in a box ``p_k ~ U[a_k, b_k]`` around their nominal values
(:class:`ParameterBox`, default +/-10 %). For a scalar quantity of interest ``Y(p)`` the
derivative-based measure of parameter ``k`` is

    nu_k = E[(dY/dp_k)^2],

and Sobol & Kucherenko (2009, Theorem 2; Kucherenko & Iooss 2016) bound the total Sobol
index of a uniform input by it:

    S_k^tot <= (b_k - a_k)^2 nu_k / (pi^2 Var[Y])          (the "bound" below).

The quantities of interest are one per state: the L2 norm over time of the state
trajectory of the closed loop from a fixed initial condition (the paper's "l2 cost"),

    Y_j(p) = ( int_0^T z_j(t; p)^2 dt )^(1/2),   trapezoidal rule on the simulation grid,

simulated exactly as :func:`pendulab.simulation.simulate` (same ``control_step``, integrator
and step). The derivatives are exact (forward-mode AD through the simulation, 12 tangents),
evaluated on a scrambled Sobol sample of the box. Confidence intervals come from a
bootstrap *of the bound itself* (nu and Var[Y] recomputed on each resample), unlike
SALib's ``dgsm_conf``, which is an interval for ``nu`` on a different scale from its
``dgsm``. The bootstrap treats the QMC points as i.i.d., which makes the intervals
conservative.

Validation (:func:`sobol_total`): total Sobol indices by SALib's Saltelli/Sobol estimator
on the same quantities; the bound must lie above them up to the estimator's noise.

Rankings (:func:`rank`): parameters ordered by the bound averaged over the four states
(or one state); two parameters tie when their bootstrap intervals overlap, or when they
enter the model only as a product or ratio (``K_t/R_m`` and ``K_g/r_mp`` in every model):
then ``p_k dY/dp_k = +/- p_l dY/dp_l`` at every sample, which :func:`structural_ties`
detects. Ties print as the positions they share, ``"3/4"``, like the paper's
Table ``tab:sensitivity_rankings``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import count as _check_count
from pendulab._internal.validate import seed as _check_seed
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import STATE_NAMES, Model, get_model
from pendulab.params import NAMES, SPECS, Params
from pendulab.simulation import DEFAULT_H, DEFAULT_VOLTAGE_LIMIT, check_timing, control_step

DEFAULT_RELATIVE = 0.10
CONFIDENCE = 0.95


# -- the parameter box --------------------------------------------------------------------
@dataclass(frozen=True)
class ParameterBox:
    """Independent uniform ranges ``[low_k, high_k]`` for the 12 parameters (NAMES order).

    Build it with :meth:`around`. Every bound must be in the parameter's allowed range
    (:data:`pendulab.params.PARAMETERS`): a mass, length, resistance, gear ratio or motor
    torque constant must stay > 0 on the whole box.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.low) != len(NAMES) or len(self.high) != len(NAMES):
            raise PendulabError(f"box: need {len(NAMES)} lower and upper bounds "
                                f"({', '.join(NAMES)})")
        for name, lo, hi in zip(NAMES, self.low, self.high, strict=True):
            spec = SPECS[name]
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise PendulabError(f"box for {name}: bounds must be finite, got "
                                    f"[{lo:g}, {hi:g}]")
            if lo > hi:
                raise PendulabError(f"box for {name}: empty range [{lo:g}, {hi:g}] "
                                    "(lower bound above upper bound)")
            if lo < 0 or (lo == 0 and not spec.allow_zero):
                raise PendulabError(f"box for {name}: lower bound {lo:g} {spec.unit} is "
                                    f"outside {name}'s allowed range {spec.allowed}")

    @classmethod
    def around(cls, params: Params | None = None, relative: float = DEFAULT_RELATIVE,
               overrides: Mapping[str, float | tuple[float, float]] | None = None
               ) -> ParameterBox:
        """``p*_k (1 +/- relative)`` for every parameter; ``overrides`` maps a name to
        its own relative half-width (a number) or to an absolute ``(low, high)`` range."""
        p = Params() if params is None else params
        if not isinstance(p, Params) or p.batch_shape != ():
            raise PendulabError("box: params must be one pendulab Params set (no batch)")
        _check_relative("box: relative half-width", relative)
        nominal = dict(zip(NAMES, np.asarray(p.as_array(), dtype=float), strict=True))
        lo = {k: v * (1 - relative) for k, v in nominal.items()}
        hi = {k: v * (1 + relative) for k, v in nominal.items()}
        for name, spec in (overrides or {}).items():
            if name not in NAMES:
                raise PendulabError(f"box: unknown parameter {name!r}; allowed "
                                    f"{', '.join(NAMES)}")
            if isinstance(spec, tuple | list):
                if len(spec) != 2:
                    raise PendulabError(f"box for {name}: an absolute range is (low, high)")
                lo[name], hi[name] = float(spec[0]), float(spec[1])
            else:
                r = _check_relative(f"box for {name}: relative half-width", spec)
                lo[name], hi[name] = nominal[name] * (1 - r), nominal[name] * (1 + r)
        return cls(tuple(lo[k] for k in NAMES), tuple(hi[k] for k in NAMES))

    @property
    def width(self) -> np.ndarray:
        return np.asarray(self.high) - np.asarray(self.low)

    def scale(self, unit: np.ndarray) -> np.ndarray:
        """Map points of the unit cube (N, 12) onto the box."""
        return np.asarray(self.low) + unit * self.width

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` points of a scrambled Sobol sequence in the box, (n, 12). Powers of two
        keep the sequence balanced; other sizes work (scipy warns about the balance)."""
        from scipy.stats import qmc

        _check_count("samples", n)
        sampler = qmc.Sobol(d=len(NAMES), scramble=True, seed=_check_seed(seed))
        m = math.ceil(math.log2(n))
        return self.scale(sampler.random_base2(m)[:n])

    def as_dict(self) -> dict[str, list[float]]:
        return {k: [lo, hi] for k, lo, hi in zip(NAMES, self.low, self.high, strict=True)}


def parse_box_overrides(items: Sequence[str]) -> dict[str, float | tuple[float, float]]:
    """CLI ``--box`` items: ``NAME=R`` (relative half-width, 0.2 = +/-20 %) or
    ``NAME=LOW:HIGH`` (an absolute range in SI units)."""
    out: dict[str, float | tuple[float, float]] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not value.strip():
            raise PendulabError(f"--box {item!r}: expected NAME=R or NAME=LOW:HIGH, "
                                f"e.g. B_c=0.2 or B_c=4:6")
        if name not in NAMES:
            raise PendulabError(f"--box {item!r}: unknown parameter {name!r}; allowed "
                                f"{', '.join(NAMES)}")
        try:
            if ":" in value:
                lo, hi = value.split(":")
                out[name] = (float(lo), float(hi))
            else:
                out[name] = float(value)
        except ValueError:
            raise PendulabError(f"--box {item!r}: not a number") from None
    return out


def _check_relative(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            math.isfinite(value) and 0 <= value < 1):
        raise PendulabError(f"{name} must be a number in [0, 1), got {value!r}")
    return float(value)






# -- the estimator (generic: values and gradients of any function) ---------------------------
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


def dgsm(values: Any, grads: Any, width: Any, *, inputs: Sequence[str] | None = None,
         outputs: Sequence[str] | None = None, n_bootstrap: int = 1000,
         confidence: float = CONFIDENCE, seed: int = 0) -> DGSM:
    """DGSM from samples: ``values`` (N, m) of ``Y`` and ``grads`` (N, m, d) of ``dY/dp``
    at N points drawn uniformly from a box of widths ``width`` (d,).

    The bound is ``(b - a)^2 E[(dY/dp)^2] / (pi^2 Var Y)``; its ``confidence`` interval is
    the percentile interval of ``n_bootstrap`` resamples of the N points (both ``nu`` and
    ``Var Y`` recomputed on each).
    """
    values, grads = np.asarray(values, float), np.asarray(grads, float)
    width = np.asarray(width, float)
    if values.ndim != 2 or grads.shape != (*values.shape, width.shape[0]):
        raise PendulabError(f"dgsm: values must be (N, m) and grads (N, m, d), got "
                            f"{values.shape} and {grads.shape} with d = {width.shape[0]}")
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(grads))):
        raise PendulabError("dgsm: non-finite values or derivatives in the sample")
    n = values.shape[0]
    if n < 2:
        raise PendulabError(f"dgsm: need at least 2 samples, got {n}")
    _check_count("n_bootstrap", n_bootstrap)
    if not (0 < confidence < 1):
        raise PendulabError(f"confidence must be in (0, 1), got {confidence!r}")
    nu, var, bound = _bound(grads, values, width)
    rng = np.random.default_rng(_check_seed(seed))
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


# -- the closed-loop quantities of interest -------------------------------------------------
def _l2_norms(model, controller, p_vec, z0, *, n, substeps, h, integrator, limit):
    """``Y_j = (int_0^T z_j^2 dt)^(1/2)`` by the trapezoidal rule on the plant steps."""
    params = Params.tree_unflatten(None, tuple(p_vec[k] for k in range(len(NAMES))))
    zc = tuple(z0[i].astype(p_vec.dtype) for i in range(4))

    def period(carry, _):
        z, acc = carry
        z_next, _, states = control_step(model, controller, params, z, h=h,
                                         substeps=substeps, integrator=integrator,
                                         voltage_limit=limit)
        acc = acc + sum(jnp.stack(s) ** 2 for s in states)
        return (z_next, acc), None

    (z_end, acc), _ = jax.lax.scan(period, (zc, jnp.zeros(4, p_vec.dtype)), None, length=n)
    first, last = jnp.stack(zc) ** 2, jnp.stack(z_end) ** 2
    return jnp.sqrt(h * (acc + 0.5 * first - 0.5 * last))


@lru_cache(maxsize=32)
def _qoi_kernel(model, n, substeps, h, integrator, limit, with_grad):
    kw = dict(n=n, substeps=substeps, h=h, integrator=integrator, limit=limit)

    def one(p_vec, z0, policy):
        y = _l2_norms(model, policy, p_vec, z0, **kw)
        return y

    if with_grad:
        def one_grad(p_vec, z0, policy):
            jac, y = jax.jacfwd(lambda p: (one(p, z0, policy),) * 2, has_aux=True)(p_vec)
            return y, jac
        return jax.jit(jax.vmap(one_grad, in_axes=(0, None, None)))
    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


@dataclass(frozen=True)
class ClosedLoop:
    """One closed-loop system and the run its quantities of interest are measured on."""

    model: Model
    controller: Policy
    z0: tuple[float, float, float, float]
    horizon: float
    h: float = DEFAULT_H
    integrator: str = "semi-implicit-euler"
    control_period: float | None = None
    voltage_limit: float = DEFAULT_VOLTAGE_LIMIT

    def _kernel(self, with_grad: bool):
        n, substeps = check_timing(self.horizon, self.h, self.control_period,
                                   name="horizon")
        return _qoi_kernel(self.model, n, substeps, float(self.h), self.integrator,
                           float(self.voltage_limit), with_grad)

    def evaluate(self, P: np.ndarray, *, with_grad: bool = False, chunk: int = 1024,
                 progress: Callable[[int], None] | None = None):
        """``Y`` (N, 4) at the parameter sets ``P`` (N, 12); with ``with_grad`` also
        ``dY/dp`` (N, 4, 12). ``progress(k)`` is called after each chunk of k points."""
        P = np.asarray(P, dtype=float)
        kernel = self._kernel(with_grad)
        z0 = jnp.asarray(self.z0, dtype=float)
        ys, gs = [], []
        for start in range(0, P.shape[0], chunk):
            block = P[start:start + chunk]
            pad = chunk - block.shape[0] if P.shape[0] > chunk else 0
            if pad:  # one compiled shape for every chunk
                block = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)])
            out = kernel(jnp.asarray(block), z0, self.controller)
            y, g = (out if with_grad else (out, None))
            keep = block.shape[0] - pad
            ys.append(np.asarray(y)[:keep])
            if with_grad:
                gs.append(np.asarray(g)[:keep])
            if progress is not None:
                progress(keep)
        Y = np.concatenate(ys)
        bad = ~np.all(np.isfinite(Y), axis=1)
        if with_grad:
            G = np.concatenate(gs)
            bad |= ~np.all(np.isfinite(G), axis=(1, 2))
        if np.any(bad):
            k = int(np.argmax(bad))
            shown = ", ".join(f"{nm}={v:.4g}" for nm, v in zip(NAMES, P[k], strict=True))
            raise PendulabError(f"the closed loop diverged (non-finite l2 norm) at "
                                f"parameter set {k}: {shown}")
        return (Y, G) if with_grad else Y


def closed_loop(model: str | Model, controller: Policy, z0: Any = (0.0, 0.0, 0.1, 0.0),
                horizon: float = 1.0, **kwargs: Any) -> ClosedLoop:
    """A validated :class:`ClosedLoop` (the keywords are those of :class:`ClosedLoop`)."""
    f = get_model(model)
    if not isinstance(controller, Policy):
        raise PendulabError("controller must be a pendulab Policy (e.g. controllers.zero(),"
                            f" a linear or MLP policy), got {type(controller).__name__}")
    if any(np.ndim(W) != 2 for W in controller.weights):
        raise PendulabError("controller: one policy at a time (got a batch of policies)")
    try:
        z = tuple(float(v) for v in z0)
    except (TypeError, ValueError):
        raise PendulabError("initial state must be 4 numbers (x, x_dot, alpha, "
                            "alpha_dot)") from None
    if len(z) != 4 or not all(map(math.isfinite, z)):
        raise PendulabError(f"initial state must be 4 finite numbers (x, x_dot, alpha, "
                            f"alpha_dot), got {z0!r}")
    get_integrator(kwargs.get("integrator", "semi-implicit-euler"))
    sys = ClosedLoop(model=f, controller=controller, z0=z, horizon=horizon, **kwargs)
    sys._kernel(False)  # validates horizon, h and the control period now
    limit = sys.voltage_limit
    if not (isinstance(limit, int | float) and math.isfinite(limit) and limit > 0):
        raise PendulabError(f"voltage_limit must be a finite number > 0 (volts), "
                            f"got {limit!r}")
    return sys


@dataclass(frozen=True)
class GlobalSensitivity:
    """The DGSM of one closed loop: ``measures`` (outputs = states), the samples and the
    pointwise scaled derivatives used for the structural ties."""

    label: str
    measures: DGSM
    box: ParameterBox
    samples: np.ndarray
    values: np.ndarray
    grads: np.ndarray
    ties: tuple[tuple[str, ...], ...]


def global_sensitivity(system: ClosedLoop, box: ParameterBox | None = None, *,
                       samples: int = 1024, seed: int = 0, n_bootstrap: int = 1000,
                       confidence: float = CONFIDENCE, label: str = "",
                       progress: Callable[[int], None] | None = None) -> GlobalSensitivity:
    """DGSM of the four l2 norms of ``system`` on ``samples`` scrambled-Sobol points of
    ``box`` (default +/-10 % around the paper's parameters)."""
    box = ParameterBox.around() if box is None else box
    P = box.sample(_check_count("samples", samples, minimum=2), seed)
    Y, G = system.evaluate(P, with_grad=True, progress=progress)
    measures = dgsm(Y, G, box.width, inputs=NAMES, outputs=STATE_NAMES,
                    n_bootstrap=n_bootstrap, confidence=confidence, seed=seed)
    return GlobalSensitivity(label=label, measures=measures, box=box, samples=P, values=Y,
                             grads=G, ties=structural_ties(P, G))


def structural_ties(P: np.ndarray, G: np.ndarray, rtol: float = 1e-8
                    ) -> tuple[tuple[str, ...], ...]:
    """Groups of parameters with ``|p_k dY_j/dp_k| = |p_l dY_j/dp_l|`` at every sample
    and output: they enter the system only as ``p_k p_l`` or ``p_k / p_l``, so no data
    can tell them apart. Parameters with all-zero derivatives are not grouped."""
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


# -- validation by SALib's total Sobol indices --------------------------------------------
@dataclass(frozen=True)
class SobolTotal:
    """Total Sobol indices ``total[j, k]`` and their ``conf`` half-widths from SALib."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    total: np.ndarray
    conf: np.ndarray
    evaluations: int


def sobol_total_indices(fun: Callable[[np.ndarray], np.ndarray], low: Any, high: Any,
                        n_base: int, *, inputs: Sequence[str] | None = None,
                        outputs: Sequence[str] | None = None, seed: int = 0,
                        confidence: float = CONFIDENCE) -> SobolTotal:
    """Total Sobol indices of ``fun`` ((N, d) -> (N, m)) for independent uniform inputs,
    by SALib's Saltelli sampling (``n_base * (d + 2)`` evaluations; ``n_base`` a power of
    two) and Jansen's estimator in ``SALib.analyze.sobol``."""
    from SALib.analyze import sobol as sobol_analyze
    from SALib.sample import sobol as sobol_sample

    low, high = np.asarray(low, float), np.asarray(high, float)
    d = low.shape[0]
    n_base = _check_count("sobol samples", n_base, minimum=2)
    if n_base & (n_base - 1):
        raise PendulabError(f"sobol samples must be a power of 2, got {n_base}")
    names = list(inputs or (f"p{k}" for k in range(d)))
    # SALib rejects zero-width ranges; a fixed parameter has total index 0
    free = np.flatnonzero(high > low)
    problem = {"num_vars": len(free), "names": [names[k] for k in free],
               "bounds": [[low[k], high[k]] for k in free]}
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
                                    conf_level=confidence, seed=seed)
        total[j, free], conf[j, free] = res["ST"], res["ST_conf"]
    return SobolTotal(inputs=tuple(names), outputs=tuple(outputs or (f"y{j}" for j in range(m))),
                      total=total, conf=conf, evaluations=X.shape[0])


def sobol_total(system: ClosedLoop, box: ParameterBox, n_base: int = 256, *,
                seed: int = 0, progress: Callable[[int], None] | None = None) -> SobolTotal:
    """:func:`sobol_total_indices` of the four l2 norms of ``system`` over ``box``."""
    return sobol_total_indices(lambda X: system.evaluate(X, progress=progress), box.low,
                               box.high, n_base, inputs=NAMES, outputs=STATE_NAMES,
                               seed=seed)


# -- rankings ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Ranking:
    """Parameters in decreasing order of ``measure`` with their rank labels (``"3/4"``
    for a tie over positions 3 and 4) and the interval each was compared with."""

    by: str
    order: tuple[str, ...]
    labels: dict[str, str]
    measure: dict[str, float]
    ci: dict[str, tuple[float, float]]


def rank(result: GlobalSensitivity, by: str = "mean") -> Ranking:
    """Rank the parameters by the bound of state ``by`` or its ``mean`` over the four
    states. Sorted neighbours tie when their bootstrap intervals overlap or they belong
    to one :func:`structural_ties` group; ties chain along the sorted order."""
    m = result.measures
    if by == "mean":
        value, reps = m.bound.mean(axis=0), m.replicates.mean(axis=1)
    elif by in m.outputs:
        j = m.outputs.index(by)
        value, reps = m.bound[j], m.replicates[:, j]
    else:
        raise PendulabError(f"rank by {by!r}: allowed mean, {', '.join(m.outputs)}")
    tail = (1 - m.confidence) / 2
    lo, hi = np.quantile(reps, [tail, 1 - tail], axis=0)
    names = list(m.inputs)
    order = sorted(range(len(names)), key=lambda k: -value[k])
    group_of = {n: i for i, g in enumerate(result.ties) for n in g}

    def tied(a: int, b: int) -> bool:
        same = names[a] in group_of and group_of.get(names[a]) == group_of.get(names[b])
        return same or (lo[a] <= hi[b] and lo[b] <= hi[a])

    labels: dict[str, str] = {}
    pos = 0
    while pos < len(order):
        end = pos + 1
        while end < len(order) and tied(order[end - 1], order[end]):
            end += 1
        label = "/".join(str(r + 1) for r in range(pos, end))
        for k in order[pos:end]:
            labels[names[k]] = label
        pos = end
    return Ranking(by=by, order=tuple(names[k] for k in order), labels=labels,
                   measure={names[k]: float(value[k]) for k in range(len(names))},
                   ci={names[k]: (float(lo[k]), float(hi[k])) for k in range(len(names))})


def ranking_table(rankings: Mapping[str, Ranking]) -> str:
    """Markdown table like the paper's Table ``tab:sensitivity_rankings``: one row per
    parameter (paper order), one column of rank labels per system."""
    cols = list(rankings)
    rows = ["| parameter | " + " | ".join(cols) + " |",
            "|---|" + "---:|" * len(cols)]
    for name in NAMES:
        rows.append(f"| {name} | " + " | ".join(rankings[c].labels[name] for c in cols)
                    + " |")
    return "\n".join(rows) + "\n"


# -- figures ------------------------------------------------------------------------------
def plot_bounds(results: Sequence[GlobalSensitivity], path: str | Path, *,
                sobol: Sequence[SobolTotal | None] | None = None) -> None:
    """The paper's Figure ``fig:sensitivity-l2-cost``: for each state's l2 norm, the
    DGSM bound of every parameter (bars, bootstrap interval as error bars), one colour per
    closed loop; SALib's total indices as black ticks where given. Log scale: the
    measures span many decades."""
    from pendulab._internal.figures import pyplot, save_figure

    if not results:
        raise PendulabError("plot_bounds: need at least one result")
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True)
    k = np.arange(len(NAMES))
    width = 0.8 / len(results)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    floor = 1e-12
    for i, r in enumerate(results):
        m = r.measures
        x = k - 0.4 + width * (i + 0.5)
        for j, ax in enumerate(axes):
            b = np.maximum(m.bound[j], floor)
            err = np.vstack([b - np.maximum(m.ci_low[j], floor),
                             np.maximum(m.ci_high[j], floor) - b])
            ax.bar(x, b, width, color=colours[i % len(colours)], label=r.label or f"#{i}",
                   yerr=np.maximum(err, 0), capsize=2, ecolor="0.3")
            st = None if sobol is None else sobol[i]
            if st is not None:
                ax.scatter(x, np.maximum(st.total[j], floor), marker="D", s=16,
                           facecolor="white", edgecolor="k", linewidth=0.8, zorder=3,
                           label="SALib total Sobol index" if (i == 0 and j == 0) else None)
    for j, ax in enumerate(axes):
        ax.set_yscale("log")
        ax.set_ylabel(f"bound on S_tot\nl2({STATE_NAMES[j]})")
        ax.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(k, NAMES)
    handles, names = axes[0].get_legend_handles_labels()
    fig.suptitle("DGSM: Sobol–Kucherenko bound (b-a)² E[(dY/dp)²] / (π² Var Y) of each "
                 "state's l2 norm, with 95 % bootstrap intervals")
    fig.legend(handles, names, ncol=min(5, len(handles)), fontsize=9, loc="upper center",
               bbox_to_anchor=(0.5, 0.965), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    save_figure(fig, path)
    plt.close(fig)


# -- outputs ------------------------------------------------------------------------------
def write_outputs(out: str | Path, results: Sequence[GlobalSensitivity],
                  sobol: Sequence[SobolTotal | None] | None = None, *, by: str = "mean",
                  settings: Mapping[str, Any] | None = None) -> dict[str, Ranking]:
    """Write ``measures.csv`` (every system x state x parameter: box, nu, bound and its
    interval, SALib's total index), ``ranking.csv`` / ``ranking.md`` (the paper's table),
    ``dgsm.png`` (the bar chart) and ``summary.json`` into ``out``; return the rankings."""
    import csv
    import io
    import json

    from pendulab._internal.io import atomic_write_text

    out = Path(out)
    labels = [r.label for r in results]
    if len(set(labels)) != len(labels):
        raise PendulabError(f"systems need distinct labels, got {labels}")
    sobol = list(sobol) if sobol is not None else [None] * len(results)
    rankings = {r.label: rank(r, by) for r in results}

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["system", "output", "parameter", "low", "high", "nu", "bound", "ci_low",
                "ci_high", "sobol_total", "sobol_total_conf", "rank"])
    for r, st in zip(results, sobol, strict=True):
        m = r.measures
        for j, output in enumerate(m.outputs):
            for k, name in enumerate(m.inputs):
                w.writerow([r.label, output, name, f"{r.box.low[k]:.6g}",
                            f"{r.box.high[k]:.6g}", f"{m.nu[j, k]:.6e}",
                            f"{m.bound[j, k]:.6e}", f"{m.ci_low[j, k]:.6e}",
                            f"{m.ci_high[j, k]:.6e}",
                            "" if st is None else f"{st.total[j, k]:.6e}",
                            "" if st is None else f"{st.conf[j, k]:.6e}",
                            rank(r, output).labels[name]])
    atomic_write_text(out / "measures.csv", buf.getvalue())

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["parameter", *(f"{c} {col}" for c in labels
                               for col in ("rank", "measure", "ci_low", "ci_high"))])
    for name in NAMES:
        row: list[str] = [name]
        for c in labels:
            rk = rankings[c]
            row += [rk.labels[name], f"{rk.measure[name]:.6e}", f"{rk.ci[name][0]:.6e}",
                    f"{rk.ci[name][1]:.6e}"]
        w.writerow(row)
    atomic_write_text(out / "ranking.csv", buf.getvalue())
    what = "the mean over the four states" if by == "mean" else f"l2({by})"
    atomic_write_text(out / "ranking.md",
                      f"Parameter ranking by the DGSM bound of {what} (1 = most "
                      "sensitive; a/b = tie).\n\n" + ranking_table(rankings))
    plot_bounds(results, out / "dgsm.png", sobol=sobol)
    summary = {
        "settings": dict(settings or {}), "rank_by": by,
        "systems": [{"label": r.label, "samples": r.measures.n,
                     "confidence": r.measures.confidence,
                     "variance": dict(zip(r.measures.outputs,
                                          map(float, r.measures.variance), strict=True)),
                     "structural_ties": [list(g) for g in r.ties],
                     "box": r.box.as_dict(),
                     "sobol_evaluations": None if st is None else st.evaluations,
                     "ranking": list(rankings[r.label].order)}
                    for r, st in zip(results, sobol, strict=True)]}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return rankings
