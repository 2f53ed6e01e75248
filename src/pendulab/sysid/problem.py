r"""The identification problem: recorded runs cut into shooting segments, the model's
prediction of each, and its exact Jacobian.

Multiple shooting. Each log is cut into segments of ``L`` samples; segment ``s`` has its
own initial state ``z0_s`` (estimated with the parameters), so an unstable upright run,
whose free simulation leaves the data within a second, is fitted as well as a hanging one.
Within a segment the recorded voltage is held over each sample interval (the zero-order
hold of the rig's DAC), and the model predicts the positions at the sample times:

.. math::
    z_{k+1} = \Phi_T(z_k, V_k; p),\quad \hat y_k = (x_k, \alpha_k),\quad z_0 = z0_s

(``T / h`` steps of the integrator, the same :func:`pendulab.simulation.integrate_held` as
every closed loop). The residual is the weighted position error
``r_{s,k,c} = w_{s,c} (\hat y_{k,c} - y_{k,c})``: measured positions, never differentiated
velocities. Parameters are fitted as ``phi_i = log(p_i / p0_i)``: positive by construction,
and a tie such as ``K_t / R_m`` is then a straight line in ``phi`` that the singular value
decomposition of the sensitivity matrix shows exactly (:mod:`pendulab.sysid.identifiability`).

The Jacobian is exact: forward-mode JAX through the segment's simulation, ``P + 4``
tangents per segment (``P`` parameters, its own four initial states), vmapped over
segments. A segment's residuals depend on no other segment's state, so the Jacobian is
block sparse: :func:`jacobian_matrix` assembles it as a SciPy sparse matrix.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse

from pendulab._internal.validate import check_choice, check_number, out_of_range
from pendulab.errors import PendulabError
from pendulab.integrators import INTEGRATORS
from pendulab.models import Model, get_model, with_coulomb_friction
from pendulab.params import NAMES, SPECS, Params
from pendulab.runlog import RunLog
from pendulab.simulation import integrate_held

__all__ = ["DEFAULT_SEGMENT", "EXACT_MARKS", "EXTRAS", "FIT_NAMES", "FRICTION_SMOOTHING",
           "HAND_MARKS", "MARK_WINDOW", "MAX_PLANT_STEP", "Extra", "Problem", "Static",
           "applied", "build_problem", "effects_at", "extra_start", "jacobian_blocks",
           "jacobian_matrix", "marked_times", "params_at", "predict", "residuals",
           "sparsity", "with_weights"]

#: Default segment length (s) by mounting: upright runs diverge from the data with the
#: unstable pole's time constant (about 0.2 s), hanging ones only drift with the damping.
DEFAULT_SEGMENT = {"upright": 0.5, "hanging": 2.0}
#: The plant step of the prediction is at most this (s): the virtual lab's 1 ms.
MAX_PLANT_STEP = 1e-3
#: Around each sample the log marks as a push by hand (its ``mark`` column: 1 a scheduled
#: tap, announced to the operator, 2 the operator's key press), the seconds before and
#: after in which the pendulum may have been pushed: those samples are left out of the fit
#: (no model here has the push) and the segments start afresh after them. A simulated tap
#: (mark 3) lands exactly on its sample: the segments only start afresh there.
MARK_WINDOW = (0.25, 1.0)
#: The ``mark`` codes of a push by hand, and of a push exactly at the sample.
HAND_MARKS, EXACT_MARKS = (1, 2), (3,)
#: Fallback noise scales (m, rad) of a log without encoder resolutions.
_DEFAULT_SIGMA = (1e-4, 1e-3)


@dataclass(frozen=True)
class Extra:
    """An effect beyond the parameter table that identification can fit (fitted, as a
    table parameter, as a factor on a positive starting value)."""

    start: float
    unit: str
    description: str


#: The effects a fit can add to the model (``--fit B_c,K_t,F_c``): a real rig's cart has
#: Coulomb friction, ``F = -F_c tanh(x_dot / v_eps)``, entering as its equivalent voltage
#: (:func:`pendulab.models.with_coulomb_friction`).
EXTRAS = {"F_c": Extra(0.3, "N", "Coulomb friction on the cart")}
#: Every name a fit takes: the table's, then the extras.
FIT_NAMES = (*NAMES, *EXTRAS)
#: ``v_eps`` (m/s) of the fitted friction law: narrow enough that the friction is 96 % of
#: its level at 1 cm/s, wide enough for the prediction's 1 ms RK4 step.
FRICTION_SMOOTHING = 0.005


def extra_start(name: str, extras: dict[str, float] | None = None) -> float:
    """An extra's value in ``extras`` (a fixed or fitted one's starting value), else its
    default starting value."""
    return float((extras or {}).get(name, EXTRAS[name].start))


@dataclass(frozen=True)
class Static:
    """What changes the compiled program: the model, integrator, step and sizes."""

    model: Model
    integrator: str
    h: float
    substeps: int
    free: tuple[int, ...]  # indices into FIT_NAMES of the fitted parameters
    #: The model has the cart's Coulomb friction (the extra ``F_c``): ``model`` is then
    #: :func:`~pendulab.models.with_coulomb_friction` of the named one.
    friction: bool = False


@dataclass(frozen=True)
class Problem:
    """Segments of every log, stacked: ``S`` segments of ``L`` samples (the last of a log
    padded, ``mask`` 0 there).

    ``V`` (S, L) applied volts, ``y`` (S, L, 2) measured positions, ``weight`` (S, 2) the
    inverse noise scale of each channel, ``z0`` (S, 4) initial-state guesses, ``log`` and
    ``start`` (S,) each segment's log index and first sample, ``nominal`` the parameters
    that ``phi = 0`` means (and the value of every fixed one), ``extras`` the same for
    the effects of :data:`EXTRAS` the model has (name -> value)."""

    static: Static
    nominal: Params
    names: tuple[str, ...]
    V: np.ndarray
    y: np.ndarray
    mask: np.ndarray
    weight: np.ndarray
    z0: np.ndarray
    log: np.ndarray
    start: np.ndarray
    sources: tuple[str, ...]
    extras: dict = field(default_factory=dict)
    #: Per log, the times (s) of the pushes by hand whose windows were left out
    #: (:data:`MARK_WINDOW`), and of the exact pushes where the segments start afresh.
    left_out: tuple[tuple[float, ...], ...] = ()
    cut_at: tuple[tuple[float, ...], ...] = ()

    @property
    def n_params(self) -> int:
        return len(self.names)

    @property
    def n_segments(self) -> int:
        return self.V.shape[0]

    @property
    def n_residuals(self) -> int:
        """Residuals that carry data (padding excluded)."""
        return int(self.mask.sum()) * 2

    def subset(self, segments: Sequence[int]) -> Problem:
        """The problem on some segments (repeats allowed: a bootstrap resample)."""
        idx = np.asarray(segments, dtype=int)
        return replace(self, V=self.V[idx], y=self.y[idx], mask=self.mask[idx],
                       weight=self.weight[idx], z0=self.z0[idx], log=self.log[idx],
                       start=self.start[idx])

    def with_names(self, names: Sequence[str]) -> Problem:
        """The same data with another set of fitted parameters."""
        names = tuple(names)
        static = replace(self.static, free=tuple(FIT_NAMES.index(n) for n in names))
        return replace(self, names=names, static=static)


def with_weights(prob: Problem, weight: np.ndarray, z0: np.ndarray | None = None,
                 nominal: Params | None = None, extras: dict | None = None) -> Problem:
    """The problem with new channel weights (and initial states, nominal parameters and
    extras' values)."""
    return replace(prob, weight=np.asarray(weight, float),
                   z0=prob.z0 if z0 is None else np.asarray(z0, float),
                   nominal=prob.nominal if nominal is None else nominal,
                   extras=prob.extras if extras is None else dict(extras))


def _noise_scale(log: RunLog) -> np.ndarray:
    """A first noise scale per channel: the encoder's quantization ``q / sqrt(12)``."""
    out = []
    for key, fallback in zip(("x_resolution", "alpha_resolution"), _DEFAULT_SIGMA,
                             strict=True):
        q = log.meta.get(key)
        out.append(q / math.sqrt(12.0) if q else fallback)
    return np.asarray(out)


def _velocity_guess(t: np.ndarray, pos: np.ndarray, est: np.ndarray | None, k: int) -> float:
    """A velocity at sample ``k``: a central difference over +/- 5 samples (the rig's
    filtered estimate lags by about 1 / (2 pi 10 Hz)); the log's estimate if too short."""
    lo, hi = max(k - 5, 0), min(k + 5, len(t) - 1)
    if hi > lo:
        return float((pos[hi] - pos[lo]) / (t[hi] - t[lo]))
    return float(est[k]) if est is not None else 0.0


def _segments(log: RunLog, length: int, hand: Sequence[float] = (),
              exact: Sequence[float] = ()) -> list[tuple[int, int]]:
    """(first, end) sample indices of ``log``'s segments; a short tail joins the last.
    The samples within :data:`MARK_WINDOW` of a push by hand (times ``hand``) are in
    none, and segmenting starts afresh at each push, by hand or ``exact`` (a new segment,
    a new initial state: the push changed the state)."""
    n = len(log.t)
    t = np.asarray(log.t)
    before, after = MARK_WINDOW
    keep = np.ones(n, bool)
    for m in hand:
        keep[(t >= m - before) & (t < m + after)] = False
    edges = sorted({0, n, *np.searchsorted(t, [*hand, *exact]).tolist()})
    out = []
    for lo, hi in itertools.pairwise(edges):
        idx = np.flatnonzero(keep[lo:hi]) + lo
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if idx.size else ():
            a0, n_run = int(run[0]), len(run)
            if n_run < 2:
                continue
            cuts = list(range(0, n_run, length))
            if len(cuts) > 1 and n_run - cuts[-1] < length // 2:
                cuts.pop()
            out += [(a0 + a, a0 + (cuts[i + 1] if i + 1 < len(cuts) else n_run))
                    for i, a in enumerate(cuts)]
    return out


def marked_times(log: RunLog, codes: Sequence[int] = (*HAND_MARKS, *EXACT_MARKS),
                 ) -> np.ndarray:
    """The times (s) of the log's samples marked with one of ``codes`` (none without the
    ``mark`` column)."""
    mark = log.extra.get("mark")
    if mark is None:
        return np.zeros(0)
    return np.asarray(log.t)[np.isin(np.asarray(mark), codes)]


def _check_names(names: Sequence[str], where: str) -> tuple[str, ...]:
    out = []
    for n in names:
        check_choice(where, "--fit", n, FIT_NAMES)
        if n not in out:
            out.append(n)
    return tuple(out)


def build_problem(logs: Sequence[RunLog], names: Sequence[str], nominal: Params | None = None,
                  *, model: str = "lab", segment: float | None = None,
                  integrator: str = "rk4", max_step: float = MAX_PLANT_STEP,
                  extras: dict[str, float] | None = None) -> Problem:
    """Cut ``logs`` into shooting segments for fitting ``names``.

    Parameters
    ----------
    logs
        Recorded runs (:func:`pendulab.runlog.read_log`), all at one sample rate.
    names
        The parameters to fit (paper notation, or an effect of :data:`EXTRAS` such as
        ``F_c``); the others stay at ``nominal``.
    nominal
        The starting values (default: the paper's table). A fitted parameter must be > 0
        there (it is fitted as a factor on it).
    model
        The model to fit (``lab`` by default; ``simplified`` and ``lti`` too).
    segment
        Seconds per segment (default :data:`DEFAULT_SEGMENT` by each log's mounting:
        0.5 s upright, 2 s hanging).
    integrator, max_step
        The prediction: ``T / h`` steps of ``integrator`` per sample, ``h <= max_step``.
    extras
        Values of the effects of :data:`EXTRAS` (a fitted one's start; default: none
        but the fitted ones, each at its :attr:`Extra.start`).
    """
    where = "identify"
    if not logs:
        raise PendulabError(f"{where}: give at least one log")
    nominal = Params() if nominal is None else nominal
    names = _check_names(names, where)
    values = {n: extra_start(n, extras) for n in EXTRAS if n in names or n in (extras or {})}
    for n in names:
        start = values[n] if n in EXTRAS else float(getattr(nominal, n))
        if not start > 0:
            allowed = f"> 0 {EXTRAS[n].unit}" if n in EXTRAS else SPECS[n].allowed
            raise out_of_range(where, n, start, f"> 0 to be fitted (it is fitted as a "
                               f"factor on its starting value; allowed {allowed})")
    check_choice(where, "integrator", integrator, INTEGRATORS)
    hanging = [log.source or "a log" for log in logs if log.mounting == "hanging"]
    if get_model(model).name == "lti" and hanging:
        raise PendulabError(f"{where}: --model lti is linearised about upright and cannot "
                            f"predict a hanging run ({hanging[0]}); use lab or simplified")
    rates = [log.rate_hz for log in logs]
    if max(rates) > min(rates) * 1.001:
        raise PendulabError(f"{where}: the logs have different sample rates "
                            f"({', '.join(f'{r:g}' for r in rates)} Hz); fit them separately")
    T = 1.0 / rates[0]
    if segment is not None:
        # at most the longest log: a longer segment is that log in one piece
        longest = max(len(log.t) for log in logs) * T
        check_number(where, "--segment", segment, low=2 * T, high=max(longest, 2 * T),
                     unit="s")
        if not round(segment / T) >= 2:
            raise out_of_range(where, "--segment", segment, f">= {2 * T:g} s (two samples)")
    # each log's own length: short segments cost precision (more initial states to
    # estimate, and a bias of order 1 / length that more segments do not remove), so a
    # hanging log keeps its 2 s beside an upright one (stacked, the shorter are padded)
    length = [round((DEFAULT_SEGMENT[log.mounting] if segment is None else segment) / T)
              for log in logs]
    substeps = max(1, math.ceil(T / max_step - 1e-9))
    friction = "F_c" in values
    base = get_model(model)
    static = Static(with_coulomb_friction(base) if friction else base, integrator,
                    T / substeps, substeps, tuple(FIT_NAMES.index(n) for n in names),
                    friction)
    return replace(_stack(logs, length, static, nominal, names), extras=values)


def applied(log: RunLog) -> RunLog:
    """``log`` with each sample's voltage the one the motor had during its interval: with
    ``voltage_delay = d`` the first ``d`` samples go (what drove them is not in the log)
    and ``V`` moves ``d`` rows down."""
    d = log.voltage_delay
    if d == 0:
        return log
    if d >= len(log.t) - 1:
        raise out_of_range(f"identify: log {log.source}", "voltage_delay", d,
                           f"< {len(log.t) - 1} (the log's samples less one)")

    def cut(a):
        return None if a is None else a[d:]

    return replace(log, t=log.t[d:], x=log.x[d:], alpha=log.alpha[d:], V=log.V[:-d],
                   x_dot=cut(log.x_dot), alpha_dot=cut(log.alpha_dot),
                   extra={k: v[d:] for k, v in log.extra.items()})


def _stack(logs, length, static, nominal, names) -> Problem:
    V, y, mask, weight, z0, li, start = [], [], [], [], [], [], []
    logs = [applied(log) for log in logs]
    left_out, cut = [], []
    for i, log in enumerate(logs):
        sigma = _noise_scale(log)
        left_out.append(tuple(float(t) for t in marked_times(log, HAND_MARKS)))
        cut.append(tuple(float(t) for t in marked_times(log, EXACT_MARKS)))
        for a, b in _segments(log, length[i], left_out[-1], cut[-1]):
            n = b - a
            pad = max(length[i], n) - n
            V.append(np.pad(log.V[a:b], (0, pad)))
            y.append(np.pad(np.stack([log.x[a:b], log.alpha[a:b]], 1), ((0, pad), (0, 0))))
            mask.append(np.pad(np.ones(n), (0, pad)))
            weight.append(1.0 / sigma)
            z0.append([log.x[a], _velocity_guess(log.t, log.x, log.x_dot, a),
                       log.alpha[a], _velocity_guess(log.t, log.alpha, log.alpha_dot, a)])
            li.append(i)
            start.append(a)
    if not V:
        raise PendulabError("identify: every sample of the logs lies within "
                            f"{MARK_WINDOW[0]:g} s before to {MARK_WINDOW[1]:g} s after a "
                            "marked tap by hand: nothing is left to fit; record a run "
                            "without taps")
    width = max(len(v) for v in V)
    V = [np.pad(v, (0, width - len(v))) for v in V]
    y = [np.pad(v, ((0, width - len(v)), (0, 0))) for v in y]
    mask = [np.pad(v, (0, width - len(v))) for v in mask]
    return Problem(static, nominal, tuple(names), np.asarray(V), np.asarray(y),
                   np.asarray(mask), np.asarray(weight), np.asarray(z0, float),
                   np.asarray(li), np.asarray(start), tuple(log.source for log in logs),
                   left_out=tuple(left_out), cut_at=tuple(cut))


def params_at(phi: jax.Array, nominal: Params, free: Sequence[int]) -> Params:
    """The parameters at ``phi``: ``p_i = p0_i exp(phi_i)`` for the fitted ones (the
    extras among ``free`` are :func:`effects_at`'s)."""
    leaves, treedef = jax.tree_util.tree_flatten(nominal)
    leaves = [jnp.asarray(v, dtype=jnp.float64) for v in leaves]
    for j, i in enumerate(free):
        if i < len(NAMES):
            leaves[i] = leaves[i] * jnp.exp(phi[j])
    return jax.tree_util.tree_unflatten(treedef, leaves)


def effects_at(phi: jax.Array, extras: dict, free: Sequence[int]) -> dict:
    """The extras' values at ``phi``: ``e = e0 exp(phi_j)`` for the fitted ones."""
    out = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in extras.items()}
    for j, i in enumerate(free):
        if i >= len(NAMES):
            name = FIT_NAMES[i]
            out[name] = out[name] * jnp.exp(phi[j])
    return out


def _segment_positions(phi, z0, V, nominal, extras, s: Static):
    """Predicted (x, alpha) at each sample of one segment."""
    p = params_at(phi, nominal, s.free)
    e = effects_at(phi, extras, s.free)

    def plant_step(z, v):
        if s.friction:
            v = (v, e["F_c"], FRICTION_SMOOTHING)
        return integrate_held(s.model, p, z, v, h=s.h, integrator=s.integrator)[0], None

    def step(z, v):
        # the period's plant steps as an inner scan, not unrolled: the compile time of the
        # forward-mode Jacobian would grow with T / h
        held = jnp.broadcast_to(v, (s.substeps,))
        return jax.lax.scan(plant_step, z, held)[0], jnp.stack([z[0], z[2]])

    return jax.lax.scan(step, tuple(z0[i] for i in range(4)), V)[1]


@partial(jax.jit, static_argnames=("s",))
def _predict(phi, z0, V, nominal, extras, *, s: Static):
    return jax.vmap(_segment_positions, (None, 0, 0, None, None, None))(phi, z0, V, nominal,
                                                                        extras, s)


def _segment_residuals(phi, z0, V, y, mask, w, nominal, extras, s: Static):
    pos = _segment_positions(phi, z0, V, nominal, extras, s)
    return (pos - y) * w * mask[:, None]


@partial(jax.jit, static_argnames=("s",))
def _residuals(phi, z0, V, y, mask, w, nominal, extras, *, s: Static):
    return jax.vmap(_segment_residuals, (None, 0, 0, 0, 0, 0, None, None, None))(
        phi, z0, V, y, mask, w, nominal, extras, s)


@partial(jax.jit, static_argnames=("s", "argnums"))
def _jacobians(phi, z0, V, y, mask, w, nominal, extras, *, s: Static,
               argnums: tuple[int, ...]):
    jac = jax.jacfwd(_segment_residuals, argnums=argnums)
    return jax.vmap(jac, (None, 0, 0, 0, 0, 0, None, None, None))(phi, z0, V, y, mask, w,
                                                                   nominal, extras, s)


def predict(prob: Problem, phi: np.ndarray, z0: np.ndarray) -> np.ndarray:
    """Predicted positions (S, L, 2) at ``phi`` from the segments' initial states."""
    return np.asarray(_predict(jnp.asarray(phi, float), jnp.asarray(z0), jnp.asarray(prob.V),
                               prob.nominal, prob.extras, s=prob.static))


def residuals(prob: Problem, phi: np.ndarray, z0: np.ndarray) -> np.ndarray:
    """Weighted residuals (S, L, 2); zero on padding."""
    return np.asarray(_residuals(jnp.asarray(phi, float), jnp.asarray(z0),
                                 jnp.asarray(prob.V), jnp.asarray(prob.y),
                                 jnp.asarray(prob.mask), jnp.asarray(prob.weight),
                                 prob.nominal, prob.extras, s=prob.static))


def jacobian_blocks(prob: Problem, phi: np.ndarray, z0: np.ndarray, with_params: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``(J_phi, J_z)``: (S, L, 2, P) and (S, L, 2, 4), the exact derivatives of the
    residuals with respect to the fitted ``phi`` and each segment's own initial state
    (``with_params`` False: ``J_phi`` is (S, L, 2, 0), and only ``P = 0`` tangents are
    propagated, for fitting the initial states alone)."""
    args = (jnp.asarray(phi, float), jnp.asarray(z0), jnp.asarray(prob.V),
            jnp.asarray(prob.y), jnp.asarray(prob.mask), jnp.asarray(prob.weight))
    if not with_params:
        j_z = _jacobians(*args, prob.nominal, prob.extras, s=prob.static, argnums=(1,))[0]
        return np.zeros((*j_z.shape[:3], 0)), np.asarray(j_z)
    j_phi, j_z = _jacobians(*args, prob.nominal, prob.extras, s=prob.static, argnums=(0, 1))
    return np.asarray(j_phi), np.asarray(j_z)


def _block_csr(data: np.ndarray, S: int, L: int, P: int) -> scipy.sparse.csr_matrix:
    """Rows ``(segment, sample, channel)`` with ``data`` (rows, P + 4) in the columns of
    the ``P`` parameters and of the row's segment's four initial states."""
    rows = S * L * 2
    seg = np.repeat(np.arange(S), L * 2)
    cols = np.concatenate([np.tile(np.arange(P), (rows, 1)),
                           P + 4 * seg[:, None] + np.arange(4)], axis=1)
    indptr = np.arange(0, cols.size + 1, P + 4)
    return scipy.sparse.csr_matrix((data.ravel(), cols.ravel(), indptr),
                                   shape=(rows, P + 4 * S))


def sparsity(prob: Problem, with_params: bool = True) -> scipy.sparse.csr_matrix:
    """The Jacobian's pattern: each residual row depends on the parameters and on its
    segment's four initial states (for a finite-difference fit's column grouping)."""
    S, L = prob.V.shape
    P = prob.n_params if with_params else 0
    return _block_csr(np.ones((S * L * 2, P + 4)), S, L, P)


def jacobian_matrix(j_phi: np.ndarray, j_z: np.ndarray, with_params: bool = True
                    ) -> scipy.sparse.csr_matrix:
    """The block-sparse Jacobian with columns ``[phi, z0_0, ..., z0_{S-1}]`` and rows in
    the order of ``residuals(...).ravel()``."""
    S, L, _, P = j_phi.shape
    P = P if with_params else 0
    rows = S * L * 2
    blocks = [j_phi.reshape(rows, -1)] if P else []
    return _block_csr(np.concatenate([*blocks, j_z.reshape(rows, 4)], axis=1), S, L, P)
