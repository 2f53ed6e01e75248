r"""The swing-up bound: the least time from hanging at rest to upright at rest that any
voltage sequence within the limits achieves inside the track (issue 29's "bound", as
:mod:`pendulab.robustness.tap_bound` is for taps).

The minimum-time problem, by direct multiple shooting on the nonlinear model
(:func:`pendulab.models.get_model`'s accelerations, the one dynamics function, evaluated
on CasADi symbols; two RK4 steps per interval, the voltage held):

.. math::

    \min_{T, Z, U}\ T \quad\text{s.t.}\quad Z_0 = (0, 0, \pi, 0),\quad
    Z_N = (0, 0, 0, 0),\quad Z_{i+1} = F(Z_i, U_i, T / N),\quad
    |U_i| \le V_{max},\quad |x_i| \le x_{max}

(``alpha = pi`` hanging, ``0`` upright; the end is upright *at rest*, the cart back at
the centre, so that the balance controller takes over from its equilibrium). The cart's
limit holds at the ``N + 1`` nodes, not between them (the intervals are ``T / N``, about
10 ms at the defaults: the cart moves at most ``|x_dot| T / N`` between two).

The problem is non-convex: IPOPT is started from several guesses of ``T`` (the pendulum
angle interpolated from hanging to upright, everything else zero) and the fastest
solution that IPOPT calls solved is kept; a guess that fails counts for nothing. So the
answer is the least time *found*, an upper bound on the true least time (a smaller one
may exist that no start reached), and a lower bound on any controller's time only where
the search is trusted: where several starts agree on it (:attr:`SwingupBound.agreeing`).

Checked by a second method (:func:`replay`): the optimal voltages replayed open loop
through :func:`pendulab.simulation.simulate` (its own RK4, a finer step) reach upright.

Needs the ``nmpc`` extra (CasADi, with IPOPT).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from pendulab._internal.optional import require_package
from pendulab._internal.validate import check_integer, check_number
from pendulab.errors import PendulabError
from pendulab.models import get_model
from pendulab.nmpc import casadi_step, float_params
from pendulab.params import Params
from pendulab.simulation import integrate_held

__all__ = ["SwingupBound", "SwingupSettings", "min_time_swingup", "replay"]

#: The ``T`` guesses (s) IPOPT starts from.
GUESSES = (3.0, 4.0, 5.0, 6.0)
#: Two starts agree when their times differ by less than this (s).
AGREE_S = 0.01


@dataclass(frozen=True)
class SwingupSettings:
    """``x_limit`` (m: the track's usable half length, 0.35 m of the IP02's 0.407 m),
    ``voltage_limit`` (V), ``samples`` ``N`` (intervals), ``max_iter`` (IPOPT's, per
    start), ``model`` and ``params`` (the nominal plant)."""

    x_limit: float = 0.35
    voltage_limit: float = 10.0
    samples: int = 200
    max_iter: int = 3000
    model: str = "lab"
    params: Params = field(default_factory=Params)

    def __post_init__(self) -> None:
        w = "swing-up bound"
        check_number(w, "x_limit", self.x_limit, low=0.0, high=10.0, low_open=True, unit="m")
        check_number(w, "voltage_limit", self.voltage_limit, low=0.0, high=1000.0,
                     low_open=True, unit="V")
        check_integer(w, "samples", self.samples, low=10, high=2000)
        check_integer(w, "max_iter", self.max_iter, low=1, high=100_000)
        get_model(self.model)


@dataclass(frozen=True)
class SwingupBound:
    """The fastest swing-up found: ``T`` (s), the nodes ``t`` (N+1,), states ``z``
    (N+1, 4) and voltages ``V`` (N,) held between them; ``starts`` the time each guess
    reached (NaN: IPOPT did not solve it); ``agreeing`` how many starts found ``T``
    within :data:`AGREE_S`; ``wall_s`` the search's time."""

    T: float
    t: np.ndarray = field(repr=False)
    z: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    starts: dict[float, float]
    agreeing: int
    settings: SwingupSettings = field(repr=False)
    wall_s: float = 0.0

    @property
    def max_travel(self) -> float:
        """The largest ``|x|`` at the nodes (m)."""
        return float(np.max(np.abs(self.z[:, 0])))

    @property
    def saturated(self) -> float:
        """Share of the intervals at the voltage limit (bang-bang: near 1)."""
        return float(np.mean(np.abs(self.V) >= self.settings.voltage_limit * (1 - 1e-3)))


def _problem(ca, s: SwingupSettings):
    F = casadi_step(ca, get_model(s.model), float_params(s.params), 2)
    N = s.samples
    opti = ca.Opti()
    Z, U, T = opti.variable(4, N + 1), opti.variable(1, N), opti.variable()
    opti.subject_to(Z[:, 1:] == F.map(N)(Z[:, :N], U, ca.repmat(T / N, 1, N)))
    opti.subject_to(Z[:, 0] == ca.DM([0.0, 0.0, math.pi, 0.0]))
    opti.subject_to(Z[:, N] == ca.DM([0.0, 0.0, 0.0, 0.0]))
    opti.subject_to(opti.bounded(-s.voltage_limit, U, s.voltage_limit))
    opti.subject_to(opti.bounded(-s.x_limit, Z[0, :], s.x_limit))
    opti.subject_to(opti.bounded(0.1, T, 60.0))
    opti.minimize(T)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "max_iter": s.max_iter, "sb": "yes"})
    return opti, Z, U, T


def min_time_swingup(settings: SwingupSettings | None = None,
                     guesses: tuple[float, ...] = GUESSES) -> SwingupBound:
    """The least swing-up time found (module docstring); raises where no start solves."""
    ca = require_package("casadi", "swing-up bound", "CasADi",
                         'pip install -e ".[nmpc]" (CasADi, with IPOPT)')
    s = settings or SwingupSettings()
    t0 = time.perf_counter()
    N = s.samples
    frac = np.linspace(0.0, 1.0, N + 1)
    starts: dict[float, float] = {}
    best = None
    for guess in guesses:
        opti, Z, U, T = _problem(ca, s)
        opti.set_initial(T, guess)
        opti.set_initial(Z[2, :], math.pi * (1.0 - frac))
        try:
            sol = opti.solve()
        except RuntimeError:        # IPOPT's failure to converge from this start
            starts[guess] = math.nan
            continue
        Tv = float(sol.value(T))
        starts[guess] = Tv
        if best is None or Tv < best[0]:
            best = (Tv, np.asarray(sol.value(Z)).T, np.asarray(sol.value(U)).ravel())
    if best is None:
        raise PendulabError(f"swing-up bound: IPOPT solved none of the {len(guesses)} "
                            f"starts (T = {', '.join(f'{g:g}' for g in guesses)} s)")
    Tv, z, V = best
    agreeing = sum(1 for v in starts.values() if math.isfinite(v) and abs(v - Tv) < AGREE_S)
    return SwingupBound(Tv, np.linspace(0.0, Tv, N + 1), z, V, starts, agreeing, s,
                        time.perf_counter() - t0)


def replay(bound: SwingupBound, substeps: int = 8) -> np.ndarray:
    """The optimal voltages replayed open loop from hanging at rest with pendulab's own
    zero-order hold (:func:`pendulab.simulation.integrate_held`, RK4, ``substeps`` steps
    per interval, NumPy): the states at the nodes ``(N+1, 4)``, to compare with
    ``bound.z``."""
    s = bound.settings
    dt = bound.T / s.samples
    model = get_model(s.model)
    z: tuple = (0.0, 0.0, math.pi, 0.0)
    out = [z]
    for v in np.asarray(bound.V, dtype=float):
        z, _ = integrate_held(model, s.params, z, float(v), h=dt / substeps,
                              substeps=substeps, integrator="rk4", xp=np)
        out.append(tuple(float(c) for c in z))
    return np.asarray(out)
