r"""What ANY controller could do against a tap: trajectory optimisation over admissible
voltages (issue 14, "Targets"; ``docs/robustness.md``, "The tap bound").

The plant: ``pendulab.models.lab``, nominal parameters, upright at rest at ``x = 0`` when
the tap adds ``alpha_dot = dv >= 0`` (counter-clockwise; clockwise is the mirror image).
The voltage: any sequence held over periods ``T`` (``|V_k| <= V_max``; every lab
controller produces one), RK4 with step ``h``. *Recovered*: ``|x_k| <= X`` (0.3 m) and
``|alpha_k| <= A`` (20 deg) at every node and, at the horizon, upright at rest
(``|x_dot|, |alpha|, |alpha_dot| <= tol``, the cart anywhere on the track). Problems:
:func:`min_peak_travel` (``min max|x|`` for a given ``dv``), :func:`largest_survivable_kick`
(``max dv``: the energy calibration, :func:`energy_angle`),
:func:`largest_recoverable_deflection` (``max alpha_{k*}``) and
:func:`min_travel_for_deflection` (``min max|x|`` with ``alpha_{k*} >= theta``): the
closed-loop calibration, whose deflection is the tap's own swing: ``alpha_dot_k >= 0`` for
``k <= k*``, ``t_{k*} <= window`` (2 s, :data:`pendulab.virtual_lab.taps.
CALIBRATION_WINDOW`; else an optimum swings the pendulum the other way first and reaches
``theta`` on the back swing). A closed-loop ``theta`` tap is survivable by some controller
iff the least travel is ``<= X`` (a feedback law can track any recovered trajectory).
Every objective carries ``w_TV sum_k |V_k - V_(k-1)|`` (``BoundSettings.tv_weight``): it
picks the least chattering of the tied optima where no constraint binds.

Solved first on the linearisation at upright, where each problem is one linear program
(HiGHS) with a *global* optimum, then on the nonlinear plant by sequential linear
programming on a multiple-shooting transcription started there:

.. math::
    \min_{\delta} J + w_{TV} \sum_k w_k + M\sigma \quad\text{s.t.}\quad
    \delta z_{k+1} = A_k \delta z_k + B_k \delta u_k + F(\bar z_k, \bar u_k) - \bar z_{k+1},
    \quad g(\bar z + \delta z) \le \sigma,\quad \pm(u_k - u_{k-1}) \le w_k,
    \quad |\delta u_k| \le \rho,

``A_k, B_k`` the JAX Jacobians of the RK4 period map ``F`` (the core's model and
integrator), ``u_k = ubar_k + delta u_k``, a step accepted when the merit
``J + w_TV TV(u) + M (violation + defect)`` falls by a tenth of the predicted fall, ``rho``
(V) cut otherwise: a local optimum of the nonlinear plant.
Checks: :func:`pendulab.robustness.tap_lqr.verify` (diffrax replay, LQR hand-over),
:func:`null_controllable_kick`; figure: :func:`pendulab.robustness.tap_lqr.plot_tap_trajectory`.
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass, field, replace
from functools import cache

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.sparse

from pendulab._internal.validate import check_integer, check_number, out_of_range
from pendulab.errors import PendulabError
from pendulab.models import get_model, linearize
from pendulab.params import NAMES, Params
from pendulab.simulation import integrate_held, whole_steps
from pendulab.virtual_lab.sensors import pendulum_rate

__all__ = [
    "BoundSettings", "TapTrajectory", "energy_angle",
    "largest_recoverable_deflection", "largest_survivable_kick", "min_peak_travel",
    "min_travel_for_deflection", "null_controllable_kick", "period_maps", "total_variation",
]

#: Penalty of the exact-penalty merit: above every constraint's multiplier here.
PENALTY = 100.0
#: Trust region of the kick per volt of the voltages' (rad/s per V).
KICK_PER_VOLT = 0.2
#: A recovered trajectory violates no constraint by more than this (m, rad, rad/s).
FEASIBLE_TOL = 1e-6


@dataclass(frozen=True)
class BoundSettings:
    """The problem's limits and discretisation (defaults: the ``quanser-ip02`` watchdog).

    ``x_limit`` (m), ``alpha_limit`` (rad), ``voltage_limit`` (V), ``control_period`` (s,
    a whole number of plant steps ``h``), ``horizon`` (s, whole periods), ``window`` (s,
    the peak's latest time), ``terminal_tol`` (rest at the horizon), ``iterations`` (SLP),
    ``tv_weight`` (objective units per volt of the total variation added to every
    objective: the least chattering of tied optima, the value moved by << 1 %; 0: none).
    """

    x_limit: float = 0.3
    alpha_limit: float = math.radians(20.0)
    voltage_limit: float = 10.0
    control_period: float = 0.01
    h: float = 0.001
    horizon: float = 3.0
    window: float = 2.0
    terminal_tol: float = 1e-3
    iterations: int = 150
    tv_weight: float = 1e-5
    model: str = "lab"
    params: Params = field(default_factory=Params)

    def __post_init__(self) -> None:
        w = "tap bound"
        check_number(w, "x_limit", self.x_limit, low=0.0, low_open=True, unit="m")
        check_number(w, "alpha_limit", self.alpha_limit, low=0.0, high=math.pi,
                     low_open=True, unit="rad")
        check_number(w, "voltage_limit", self.voltage_limit, low=0.0, low_open=True, unit="V")
        check_number(w, "h", self.h, low=0.0, high=0.01, low_open=True, unit="s")
        whole_steps(w, "control_period", self.control_period, self.h)
        n = whole_steps(w, "horizon", self.horizon, self.control_period, "control_period")
        if n > 5000:
            raise out_of_range(w, "horizon", self.horizon, f"at most 5000 control periods "
                               f"({5000 * self.control_period:g} s)")
        check_number(w, "window", self.window, low=0.0, high=self.horizon, low_open=True,
                     unit="s")
        check_number(w, "terminal_tol", self.terminal_tol, low=0.0, low_open=True)
        check_integer(w, "iterations", self.iterations, low=0, high=10_000)
        check_number(w, "tv_weight", self.tv_weight, low=0.0, high=1.0)
        get_model(self.model)

    @property
    def n(self) -> int:
        """Control periods in the horizon."""
        return round(self.horizon / self.control_period)

    @property
    def substeps(self) -> int:
        """Plant steps per control period."""
        return round(self.control_period / self.h)


@dataclass(frozen=True)
class TapTrajectory:
    """One problem's optimum: the nominal plant's trajectory under the optimal voltages.

    ``t`` (N+1,), ``z`` (N+1, 4) at the nodes, ``V`` (N,) held on ``[t_k, t_{k+1})``;
    ``kick`` the alpha_dot jump (rad/s); ``value`` the objective (m for travel, rad/s for
    the kick, rad for the deflection); ``linear_value`` the same problem's global optimum
    on the linearised plant; ``violation`` the largest constraint violation (0: recovered);
    ``defect`` the largest multiple-shooting defect; ``peak_index`` ``k*`` (deflection
    problems, else the node of the largest alpha)."""

    problem: str
    settings: BoundSettings = field(repr=False)
    t: np.ndarray = field(repr=False)
    z: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    kick: float
    value: float
    linear_value: float
    violation: float
    defect: float
    peak_index: int
    iterations: int

    @property
    def recovered(self) -> bool:
        """Every constraint holds (to :data:`FEASIBLE_TOL`; NaN: the search left the
        plant's finite range, not recovered)."""
        return bool(self.violation <= FEASIBLE_TOL and self.defect <= FEASIBLE_TOL)

    @property
    def peak_x(self) -> float:
        """max |x| (m)."""
        return float(np.max(np.abs(self.z[:, 0])))

    @property
    def peak_alpha(self) -> float:
        """max alpha, in the tap's direction (rad)."""
        return float(np.max(self.z[:, 2]))

    @property
    def total_variation(self) -> float:
        """``sum_k |V_k - V_(k-1)|`` (V), :func:`total_variation`."""
        return total_variation(self.V)


@dataclass(frozen=True)
class _Problem:
    kind: str                 # travel | kick | deflection
    dv: float | None          # fixed kick, or None (free, >= 0)
    peak: int | None = None   # k* of the deflection constraint / objective
    theta: float | None = None  # travel with alpha_{k*} >= theta


def energy_angle(dv: float, p: Params | None = None) -> float:
    r"""The energy-calibrated angle of a kick, the inverse of
    :func:`pendulab.virtual_lab.sensors.tap_velocity`:
    ``theta = 2 asin(dv / (2 lambda))``, ``lambda = sqrt(3 g / (4 l_p))`` (rad)."""
    lam = float(pendulum_rate(Params() if p is None else p))
    dv = check_number("energy_angle", "dv", dv, low=-2 * lam, high=2 * lam, unit="rad/s")
    return 2.0 * math.asin(dv / (2.0 * lam))


def null_controllable_kick(settings: BoundSettings | None = None) -> float:
    r"""Analytic bound: no voltage ``|V| <= V_max`` recovers the *linearised* plant from
    a kick ``dv >= |w'B| V_max / (mu |w_4|)`` (rad/s), on any track.

    ``A`` has one unstable eigenvalue ``mu``; with ``w`` its left eigenvector
    (``w'A = mu w'``) the mode ``xi = w'z`` obeys ``xi' = mu xi + (w'B) V``. From
    ``|xi| >= |w'B| V_max / mu``, ``|xi|`` never decreases whatever ``V`` does, so ``xi``
    never returns to 0 (upright at rest). The kick sets ``xi(0) = w_4 dv``.
    """
    s = settings or BoundSettings()
    A, B = (np.asarray(m, float) for m in linearize(s.model, 0.0, 0.0, s.params))
    ev, W = np.linalg.eig(A.T)
    i = int(np.argmax(ev.real))
    mu, w = float(ev[i].real), W[:, i].real
    return abs(float(w @ B[:, 0])) * s.voltage_limit / (mu * abs(float(w[3])))


def period_maps(settings: BoundSettings):
    """Compiled ``(rollout(z0, V), jacobians(Z, V), step(Z, V))`` of the RK4 period map."""
    key = tuple(float(getattr(settings.params, n)) for n in NAMES)
    return _compiled(settings.model, settings.h, settings.substeps, key)


@cache
def _compiled(model_name: str, h: float, substeps: int, key: tuple[float, ...]):
    """:func:`period_maps`, cached by value (a Params is not hashable)."""
    model, p = get_model(model_name), Params(**dict(zip(NAMES, key, strict=True)))

    def step(z, u):
        # one plant step is the core's hold-and-integrate; scanned, not unrolled, because
        # XLA compiles ten unrolled RK4 steps under vmap(jacfwd) for minutes
        def plant(zc, _):
            zn, _ = integrate_held(model, p, zc, u, h=h, substeps=1, integrator="rk4")
            return zn, None
        zn, _ = jax.lax.scan(plant, tuple(z[i] for i in range(4)), None, length=substeps)
        return jnp.stack(zn)

    def rollout(z0, U):
        def body(z, u):
            zn = step(z, u)
            return zn, zn
        return jnp.concatenate([z0[None], jax.lax.scan(body, z0, U)[1]])

    jac = jax.vmap(jax.jacfwd(step, argnums=(0, 1)))
    return jax.jit(rollout), jax.jit(jac), jax.jit(jax.vmap(step))


def _violation(pr: _Problem, s: BoundSettings, Z: np.ndarray) -> float:
    """Largest violation of the soft constraints (the travel bound only without ``s``)."""
    v = [np.max(np.abs(Z[:, 2])) - s.alpha_limit,
         np.max(np.abs(Z[-1, 1:])) - s.terminal_tol]
    if pr.kind != "travel":
        v.append(np.max(np.abs(Z[:, 0])) - s.x_limit)
    if pr.theta is not None:
        v.append(pr.theta - Z[pr.peak, 2])
    if pr.peak is not None:  # the tap's own swing: alpha rises up to the peak
        v.append(np.max(-Z[:pr.peak + 1, 3]))
    worst = float(max(v))
    return max(0.0, worst) if math.isfinite(worst) else math.inf  # max(0, nan) is 0


def _objective(pr: _Problem, Z: np.ndarray, dv: float) -> float:
    """``J`` (minimised): travel, minus the kick, or minus the deflection at ``k*``."""
    if pr.kind == "travel":
        return float(np.max(np.abs(Z[:, 0])))
    return -dv if pr.kind == "kick" else -float(Z[pr.peak, 2])


def total_variation(V: np.ndarray) -> float:
    r"""``sum_k |V_k - V_(k-1)|`` (V): how much a voltage sequence chatters."""
    return float(np.sum(np.abs(np.diff(np.asarray(V, float)))))


def _merit(pr: _Problem, s: BoundSettings, Z, U, dv, dmax: float) -> float:
    """The exact-penalty merit ``J + w_TV TV(U) + M (violation + defect)``."""
    return (_objective(pr, Z, dv) + s.tv_weight * total_variation(U)
            + PENALTY * (_violation(pr, s, Z) + dmax))


def _defect(step, Z: np.ndarray, U: np.ndarray, dv: float) -> tuple[np.ndarray, float]:
    d = np.asarray(step(jnp.asarray(Z[:-1]), jnp.asarray(U))) - Z[1:]
    return d, max(float(np.max(np.abs(d))), abs(Z[0, 3] - dv), float(np.max(np.abs(Z[0, :3]))))


def _rows(n_var: int, entries: list[tuple[np.ndarray, np.ndarray, np.ndarray]], n_rows: int):
    r, c, v = (np.concatenate([e[i] for e in entries]) for i in range(3))
    return scipy.sparse.csr_matrix((v, (r, c)), shape=(n_rows, n_var))


#: Offsets of ``dz`` ((N+1) x 4), ``du`` (N), ``ddv``, ``s`` (travel), ``sigma`` (violation)
#: and ``w`` (``nw`` of them, ``w_k >= |V_k - V_(k-1)|``) in the LP's variables.
_Layout = namedtuple("_Layout", "N nw iz iu idv i_s isg iw n_var")


def _layout(s: BoundSettings) -> _Layout:
    N, nw, idv = s.n, (s.n - 1 if s.tv_weight > 0 else 0), 5 * s.n + 4
    return _Layout(N, nw, 0, 4 * (N + 1), idv, idv + 1, idv + 2, idv + 3, idv + 3 + nw)


def _equalities(L: _Layout, Z, dv, A, B, d):
    """``zbar_0 + dz_0 = e_4 (dv + ddv)`` and ``dz_{k+1} - A_k dz_k - B_k du_k = d_k``."""
    N, iz, iu = L.N, L.iz, L.iu
    k, i = np.repeat(np.arange(N), 4), np.tile(np.arange(4), N)
    rows = 4 + 4 * k + i
    eq = [(np.arange(4), iz + np.arange(4), np.ones(4)),
          (np.array([3]), np.array([L.idv]), -np.ones(1)),
          (rows, iz + 4 * (k + 1) + i, np.ones(4 * N)), (rows, iu + k, -B.reshape(-1))]
    eq += [(rows, iz + 4 * k + j, -A[:, :, j].reshape(-1)) for j in range(4)]
    b = np.concatenate([np.array([0.0, 0.0, 0.0, dv]) - Z[0], d.reshape(-1)])
    return _rows(L.n_var, eq, 4 * (N + 1)), b


def _inequalities(pr: _Problem, s: BoundSettings, L: _Layout, Z, U):
    """``+-x_k <= X + sigma`` (``<= s`` for travel), ``+-alpha_k <= A + sigma``,
    ``+-z_{N,i} <= tol + sigma`` (i = 1..3), ``-alpha_{k*} <= -theta + sigma``,
    ``-alpha_dot_k <= sigma`` (k <= k*: the tap's own swing) and
    ``+-(V_k - V_(k-1)) <= w_k``."""
    N, iz, isg = L.N, L.iz, L.isg
    nodes = np.arange(N + 1)
    ub, b, r0 = [], [], 0

    def add(cols, coef, slack_cols, rhs):
        nonlocal r0
        rr = r0 + np.arange(len(cols))
        ub.extend([(rr, cols, coef), (rr, np.broadcast_to(slack_cols, rr.shape),
                                      -np.ones(len(cols)))])
        b.append(rhs)
        r0 += len(cols)

    travel = pr.kind == "travel"
    for sign in (1.0, -1.0):
        add(iz + 4 * nodes, np.full(N + 1, sign), L.i_s if travel else isg,
            (0.0 if travel else s.x_limit) - sign * Z[:, 0])
        add(iz + 4 * nodes + 2, np.full(N + 1, sign), isg, s.alpha_limit - sign * Z[:, 2])
        add(iz + 4 * N + np.arange(1, 4), np.full(3, sign), isg,
            s.terminal_tol - sign * Z[-1, 1:])
    if pr.theta is not None:
        add(np.array([iz + 4 * pr.peak + 2]), -np.ones(1), isg,
            np.array([Z[pr.peak, 2] - pr.theta]))
    if pr.peak is not None:
        k = np.arange(pr.peak + 1)
        add(iz + 4 * k + 3, -np.ones(len(k)), isg, Z[k, 3])
    if L.nw:
        # sign (du_k - du_{k-1}) - w_k <= -sign (U_k - U_{k-1}); two columns per row
        k = np.arange(1, N)
        for sign in (1.0, -1.0):
            add(L.iu + k, np.full(N - 1, sign), L.iw + k - 1, -sign * np.diff(U))
            rr = r0 - (N - 1) + np.arange(N - 1)
            ub.append((rr, L.iu + k - 1, np.full(N - 1, -sign)))
    return _rows(L.n_var, ub, r0), np.concatenate(b)


def _lp(pr: _Problem, s: BoundSettings, Z, U, dv, A, B, d, rho: float):
    r"""One linear program in ``y = (dz (N+1)x4, du N, ddv, s, sigma, w)``: minimise
    ``J + w_TV sum w + M sigma`` subject to :func:`_equalities`, :func:`_inequalities` and
    the trust region ``|du| <= rho``, ``|ddv| <= KICK_PER_VOLT rho``. Returns the stepped
    ``(Z, U, dv)`` and the predicted merit."""
    L = _layout(s)
    N, iz, iu, idv, i_s, isg = L.N, L.iz, L.iu, L.idv, L.i_s, L.isg
    travel = pr.kind == "travel"
    c = np.zeros(L.n_var)
    c[isg] = PENALTY
    c[L.iw:] = s.tv_weight
    c[i_s if travel else (idv if pr.kind == "kick" else iz + 4 * pr.peak + 2)] = (
        1.0 if travel else -1.0)
    vl = s.voltage_limit
    bounds = [(None, None)] * (4 * (N + 1))
    bounds += list(zip(np.maximum(-vl - U, -rho), np.minimum(vl - U, rho), strict=True))
    rdv = KICK_PER_VOLT * rho  # the kick's trust region, inf for the linear LP
    bounds.append((0.0, 0.0) if pr.dv is not None else
                  (max(-dv, -rdv), rdv if math.isfinite(rdv) else None))
    bounds += [(0.0, None) if travel else (0.0, 0.0), (0.0, None)]
    bounds += [(0.0, None)] * L.nw
    A_eq, b_eq = _equalities(L, Z, dv, A, B, d)
    A_ub, b_ub = _inequalities(pr, s, L, Z, U)
    # HiGHS's simplex occasionally stalls on these (badly scaled: the unstable mode grows
    # ~e^(4.8 t)); its interior-point method then solves them
    for method in ("highs", "highs-ipm"):
        res = scipy.optimize.linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
                                     bounds=bounds, method=method)
        if res.status == 0:
            break
    if res.status != 0:
        raise PendulabError(f"tap bound: the linear program failed ({res.message})")
    y = res.x
    Zn, dvn = Z + y[:iu].reshape(N + 1, 4), dv + y[idv]
    pred = y[i_s] if travel else _objective(pr, Zn, dvn)
    return (Zn, U + y[iu:idv], dvn,
            pred + s.tv_weight * float(np.sum(y[L.iw:])) + PENALTY * y[isg])


def _slp(pr: _Problem, s: BoundSettings, Z, U, dv, rho0: float = 1.0):
    """Sequential linear programming with a trust region; returns (Z, U, dv, iterations)."""
    _, jac, step = period_maps(s)
    d, dmax = _defect(step, Z, U, dv)
    phi = _merit(pr, s, Z, U, dv, dmax)
    rho, it = rho0, 0
    while it < s.iterations and rho > 1e-7 and math.isfinite(phi):
        it += 1
        A, B = (np.asarray(a) for a in jac(jnp.asarray(Z[:-1]), jnp.asarray(U)))
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            break  # a start far outside the plant's range (an absurd kick): no recovery
        try:
            Zn, Un, dvn, pred = _lp(pr, s, Z, U, dv, A, B, d, rho)
        except PendulabError:
            break  # HiGHS gave up on a refinement: the iterate so far stands
        if phi - pred <= 1e-10 * max(1.0, abs(phi)):
            break
        dn, dnmax = _defect(step, Zn, Un, dvn)
        phin = _merit(pr, s, Zn, Un, dvn, dnmax)
        ratio = (phi - phin) / (phi - pred)
        if math.isfinite(phin) and ratio > 0.1:
            Z, U, dv, d, phi = Zn, Un, dvn, dn, phin
            if ratio > 0.75:
                rho = min(2.0 * rho, s.voltage_limit)
        else:
            rho *= 0.25
    return Z, U, dv, it


def _linear(pr: _Problem, s: BoundSettings):
    """The global optimum on the linearised plant (Jacobians at upright), one LP."""
    _, jac, _ = period_maps(s)
    N = s.n
    A, B = (np.asarray(a) for a in jac(jnp.zeros((N, 4)), jnp.zeros(N)))
    Z0, U0 = np.zeros((N + 1, 4)), np.zeros(N)
    dv0 = pr.dv if pr.dv is not None else 0.0
    return _lp(pr, s, Z0, U0, dv0, A, B, np.zeros((N, 4)), math.inf)


def _result(name: str, pr: _Problem, s: BoundSettings, Z, U, dv, lin_value: float,
            it: int) -> TapTrajectory:
    _, _, step = period_maps(s)
    _, dmax = _defect(step, Z, U, dv)
    J = _objective(pr, Z, dv)
    value = J if pr.kind == "travel" else -J
    peak = pr.peak if pr.peak is not None else int(np.argmax(Z[:, 2]))
    return TapTrajectory(name, s, np.arange(s.n + 1) * s.control_period, Z, U, float(dv),
                         float(value), float(lin_value), _violation(pr, s, Z), dmax, peak, it)


def _solve(pr: _Problem, s: BoundSettings, name: str) -> TapTrajectory:
    """The linear LP, then SLP on the nonlinear plant from it."""
    Z, U, dv, _ = _linear(pr, s)
    lin = _objective(pr, Z, dv)
    lin_value = lin if pr.kind == "travel" else -lin
    if _violation(pr, s, Z) > FEASIBLE_TOL:
        lin_value = math.nan  # the linearised plant cannot recover either
    Z, U, dv, it = _slp(pr, s, Z, U, dv)
    return _result(name, pr, s, Z, U, dv, lin_value, it)


def min_peak_travel(dv: float, settings: BoundSettings | None = None) -> TapTrajectory:
    r"""The least peak cart travel ``min max_k |x_k|`` with which any voltage sequence
    recovers the kick ``dv`` (rad/s): ``value`` (m). Survivable iff ``recovered`` and
    ``value <= x_limit``. See the module docstring for the problem."""
    s = (settings or BoundSettings())
    dv = check_number("min_peak_travel", "dv", dv, low=0.0, high=100.0, unit="rad/s")
    return _solve(_Problem("travel", dv), s, "min-travel")


def largest_survivable_kick(settings: BoundSettings | None = None) -> TapTrajectory:
    r"""``max dv`` over recovered trajectories (``value``, rad/s): the largest tap any
    controller survives, energy calibration; :func:`energy_angle` of it is the angle."""
    return _solve(_Problem("kick", None), (settings or BoundSettings()), "max-kick")


def _scan_peaks(pr: _Problem, s: BoundSettings) -> int:
    """``k*`` of the best linear optimum on a grid of peak times within the window, the
    earliest of ties (with no kick, waiting at rest first ties: leave time to recover)."""
    last = round(s.window / s.control_period)
    grid = np.unique(np.linspace(1, last, min(last, 21)).round().astype(int))
    best, best_k = None, int(grid[-1])
    for k in grid:
        q = replace(pr, peak=int(k))
        Z, _, dv, _ = _linear(q, s)
        if _violation(q, s, Z) > FEASIBLE_TOL:
            continue
        v = _objective(q, Z, dv)
        if best is None or v < best - 1e-7 * max(1.0, abs(best)):
            best, best_k = v, int(k)
    return best_k


def _kick(where: str, dv: float | None) -> float | None:
    return None if dv is None else check_number(where, "dv", dv, low=0.0, high=1e2, unit="rad/s")


def largest_recoverable_deflection(settings: BoundSettings | None = None,
                                   dv: float | None = None) -> TapTrajectory:
    r"""``max alpha_{k*}`` (``value``, rad) over recovered trajectories whose ``alpha``
    rises from the kick ``dv`` (rad/s; None: any ``dv >= 0``) to the peak node ``k*``
    within ``window``: the largest closed-loop deflection some controller recovers."""
    s = (settings or BoundSettings())
    pr = _Problem("deflection", _kick("largest_recoverable_deflection", dv))
    return _solve(replace(pr, peak=_scan_peaks(pr, s)), s, "max-deflection")


def min_travel_for_deflection(theta: float, dv: float | None = None,
                              settings: BoundSettings | None = None) -> TapTrajectory:
    r"""The least peak travel (``value``, m) of a recovered trajectory whose ``alpha``
    rises from the kick ``dv`` (None: any ``dv >= 0``) to ``theta`` (rad) at a node
    ``k*`` within ``window``: a closed-loop ``theta`` tap is survivable by some
    controller iff ``recovered`` and ``value <= x_limit``."""
    s = (settings or BoundSettings())
    theta = check_number("min_travel_for_deflection", "theta", theta, low=0.0,
                         high=math.pi, low_open=True, unit="rad")
    pr = _Problem("travel", _kick("min_travel_for_deflection", dv), theta=theta)
    return _solve(replace(pr, peak=_scan_peaks(pr, s)), s, "min-travel-deflection")
