r"""A nonlinear MPC on the lab model, solved by IPOPT through CasADi: the offline
reference for the linear MPC of :mod:`pendulab.mpc` (not for the rig's loop).

At each control sample ``t_k`` (period ``dt``, 50 Hz by default) the controller solves,
from the measured state ``z``, the multiple-shooting problem

.. math::

    \min_{Z, U, s}\ \sum_{i=0}^{N-1} (Z_i^\top Q Z_i + R U_i^2)\,dt + Z_N^\top P Z_N
        + \rho \sum_{i=1}^{N} (s^x_i + s^\alpha_i)

    \text{s.t.}\ Z_0 = z,\quad Z_{i+1} = F(Z_i, U_i),\quad |U_i| \le V_{max},\quad
    |x_i| \le x_{max} + s^x_i,\quad |\alpha_i| \le \alpha_{max} + s^\alpha_i,\quad s \ge 0

with ``F`` the nonlinear model (:func:`pendulab.models.get_model`'s accelerations, the
same function every other part of pendulab integrates, evaluated on CasADi symbols)
integrated by ``substeps`` RK4 steps over ``dt`` with the voltage held; ``P`` the
discrete LQR's Riccati solution at ``dt`` (the terminal cost of the linear MPC, so the two
agree near upright where no limit is active). The state limits are soft with an exact
(L1) penalty ``rho``: a problem after a tap too large to keep inside stays feasible, and
any violation is the smallest the horizon allows. Warm-started from the previous
solution shifted by one sample.

What it is for: the linear MPC predicts with the model linearized upright; this one with
the whole nonlinear model, so it shows what the linearization costs (``pendulab.mpc``'s
largest survivable tap against this one's, in the same simulation: exact state, no delay,
``benchmarks/bench_nmpc.py``). A solve takes tens of milliseconds, a hundred times the
rig's 2 ms period: it is run in simulation (:func:`pendulab.simulation.simulate` with
``control_period = dt``), never on the rig. Where IPOPT fails (its status is not
``Solve_Succeeded`` or ``Solved_To_Acceptable_Level``), the controller applies the LQR's
saturated voltage and counts the failure (:attr:`NMPC.failures`).

Needs the ``nmpc`` extra (``pip install pendulab[nmpc]``: CasADi, which brings IPOPT).
"""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab._internal.optional import require_package
from pendulab._internal.validate import check_integer, check_positive
from pendulab.errors import PendulabError
from pendulab.lqr import DEFAULT_Q, DEFAULT_R
from pendulab.models import Model, get_model, linearize
from pendulab.mpc import (
    DEFAULT_ALPHA_MAX,
    DEFAULT_X_MAX,
    HostController,
    check_limits,
    discretize,
    dlqr,
    host_call,
)
from pendulab.params import NAMES, Params

__all__ = ["NMPC", "casadi_step", "design_nmpc", "float_params"]

#: IPOPT's statuses that carry a solution.
_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: The exact penalty per metre (radian) of a soft limit's violation, per sample.
_RHO = 1e4
#: The longest horizon in samples (an NLP of 7 N variables).
MAX_SAMPLES = 1000


def _casadi() -> Any:
    return require_package("casadi", "nmpc", "CasADi",
                           'pip install -e ".[nmpc]" (CasADi, with IPOPT)')


def float_params(p: Params) -> Params:
    """``p`` with plain float leaves (CasADi's symbols do not mix with JAX arrays)."""
    return Params.tree_unflatten(None, [float(np.asarray(getattr(p, n))) for n in NAMES])


def casadi_step(ca: Any, f: Model, p: Params, substeps: int) -> Any:
    """``F(z, V, h)``: ``substeps`` RK4 steps of ``f``'s accelerations (pendulab's one
    dynamics function, on CasADi symbols) over ``h`` seconds, ``V`` held; ``p`` with float
    leaves (:func:`float_params`). A CasADi function; ``h`` may be a decision variable."""
    z, V, h = ca.SX.sym("z", 4), ca.SX.sym("V"), ca.SX.sym("h")

    def rhs(s):
        xdd, add = f.accelerations(s[0], s[1], s[2], s[3], V, p, xp=ca)
        return ca.vertcat(s[1], xdd, s[3], add)

    dt, s = h / substeps, z
    for _ in range(substeps):
        k1 = rhs(s)
        k2 = rhs(s + 0.5 * dt * k1)
        k3 = rhs(s + 0.5 * dt * k2)
        k4 = rhs(s + dt * k3)
        s = s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [z, V, h], [s])


class NMPC(HostController):
    """The nonlinear MPC (module docstring); build it with :func:`design_nmpc`.

    ``nmpc(z)`` on states ``(..., 4)``: volts (JAX, through the host, as the linear MPC);
    ``nmpc.scalar(z)``: one state, warm-started; ``nmpc.plan(z)``: the whole optimal
    trajectory. ``solves``/``failures``: IPOPT's counts (a failure applies the LQR's
    saturated voltage)."""

    def __init__(self, solver: Any, bounds: dict[str, np.ndarray], K: np.ndarray, N: int,
                 metadata: dict[str, Any]) -> None:
        self._solver, self._bounds, self.K, self.N = solver, bounds, K, N
        self.metadata = metadata
        self.voltage_limit = float(metadata["voltage_limit"])
        self.solves = self.failures = 0
        self._warm: dict[Any, np.ndarray] = {}

    def flatten(self) -> tuple[tuple, Any]:
        return (), self

    @classmethod
    def unflatten(cls, aux: Any, children: tuple) -> NMPC:
        return aux

    # -- the NLP's layout: w = [Z_0..Z_N (4 each), U_0..U_{N-1}, s^x_1..N, s^a_1..N] -----
    def _split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = self.N
        return w[:4 * (N + 1)].reshape(N + 1, 4), w[4 * (N + 1):4 * (N + 1) + N]

    def _guess(self, z: np.ndarray, run: Any) -> np.ndarray:
        """The previous solution shifted one sample, or the LQR's rollout-free guess
        (every state ``z``, every voltage the LQR's) for a first solve."""
        N = self.N
        prev = self._warm.get(run)
        if prev is None:
            u = float(np.clip(-self.K @ z, -self.voltage_limit, self.voltage_limit))
            return np.concatenate([np.tile(z, N + 1), np.full(N, u), np.zeros(2 * N)])
        Z, U = self._split(prev)
        Z = np.vstack([z, Z[2:], Z[-1:]])
        U = np.concatenate([U[1:], U[-1:]])
        return np.concatenate([Z.ravel(), U, np.zeros(2 * N)])

    def solve(self, z: Any, run: Any = "plan") -> tuple[np.ndarray, np.ndarray, bool]:
        """``(Z (N+1, 4), U (N,), solved)`` from state ``z``, warm-started from ``run``'s
        last solution; on a failure, the solver's last iterate and ``solved = False``."""
        z = np.asarray(z, dtype=float).reshape(4)
        b = self._bounds
        lbw, ubw = b["lbw"].copy(), b["ubw"].copy()
        lbw[:4] = ubw[:4] = z                      # Z_0 = z as bounds: no extra rows
        sol = self._solver(x0=self._guess(z, run), lbx=lbw, ubx=ubw, lbg=b["lbg"],
                           ubg=b["ubg"])
        status = self._solver.stats()["return_status"]
        self.solves += 1
        w = np.asarray(sol["x"], dtype=float).ravel()
        ok = status in _SOLVED and bool(np.all(np.isfinite(w)))
        if ok:
            self._warm[run] = w
        else:
            self.failures += 1
            self._warm.pop(run, None)
        Z, U = self._split(w)
        return Z, U, ok

    def plan(self, z: Any) -> tuple[np.ndarray, np.ndarray]:
        """The optimal trajectory from ``z``: states ``(N+1, 4)`` at the samples and the
        voltages ``(N,)`` held between them; raises where IPOPT fails."""
        Z, U, ok = self.solve(z, run="plan")
        self._warm.pop("plan", None)
        if not ok:
            raise PendulabError(f"nmpc: IPOPT found no solution from the state "
                                f"{np.round(np.asarray(z, float), 4).tolist()}")
        return Z, U

    def _voltage(self, z: np.ndarray, run: Any) -> float:
        if not np.all(np.isfinite(z)):
            return math.nan
        V = self.voltage_limit
        _, U, ok = self.solve(z, run)
        if not ok:
            return float(np.clip(-self.K @ z, -V, V))
        return float(np.clip(U[0], -V, V))

    def host_batch(self, z: np.ndarray) -> np.ndarray:
        """Volts for states ``(n, 4)``, row ``i`` warm-started from row ``i``'s last."""
        return np.array([self._voltage(row, i) for i, row in enumerate(z)])

    def scalar(self, z: Any) -> float:
        return self._voltage(np.asarray(z, dtype=float).reshape(4), "scalar")

    def reset(self) -> None:
        """Forget the warm starts (a new run)."""
        self._warm.clear()

    def __call__(self, z: Any, xp=jnp) -> Any:
        if xp is np:
            zz = np.asarray(z, dtype=float)
            return self.host_batch(zz.reshape(-1, 4)).reshape(zz.shape[:-1])
        return host_call(self, jnp.asarray(z, dtype=float))


def design_nmpc(model: str | Model = "lab", params: Params | None = None, *,
                dt: float = 0.02, horizon: float = 1.5, substeps: int = 2,
                x_max: float = DEFAULT_X_MAX, alpha_max: float = DEFAULT_ALPHA_MAX,
                Q: Any = DEFAULT_Q, R: Any = DEFAULT_R, voltage_limit: float = 10.0,
                max_iter: int = 200) -> NMPC:
    """The nonlinear MPC of ``model`` with ``params`` (default: the paper's table).

    Parameters
    ----------
    dt
        The control period (s); simulate it with ``control_period = dt``.
    horizon
        Seconds predicted (``N = round(horizon / dt)`` samples).
    substeps
        RK4 steps per sample in the prediction.
    x_max, alpha_max
        The soft limits (m, rad), as the linear MPC's.
    Q, R
        The weights (continuous-time, as :func:`pendulab.lqr.design`), times ``dt``.
    voltage_limit
        The hard input limit (V).
    max_iter
        IPOPT's iteration limit per solve (past it: a failure, the LQR's voltage).
    """
    ca = _casadi()
    where = "nmpc"
    dt = check_positive(where, "dt", dt, "s")
    horizon = check_positive(where, "horizon", horizon, "s")
    substeps = check_integer(where, "substeps", substeps, low=1, high=100)
    x_max, alpha_max = check_limits(where, x_max, alpha_max)
    Vmax = check_positive(where, "voltage_limit", voltage_limit, "V")
    max_iter = check_integer(where, "max_iter", max_iter, low=1, high=100_000)
    N = max(1, round(horizon / dt))
    if N > MAX_SAMPLES:
        raise PendulabError(f"nmpc: horizon = {horizon:g} s is {N} samples at dt = {dt:g} s; "
                            f"allowed: at most {MAX_SAMPLES} samples")
    f = get_model(model)
    p = float_params(params if params is not None else Params())
    A, B = (np.asarray(a) for a in linearize(f, 0.0, 0.0, p))
    Ad, Bd = discretize(A, B, dt)
    Qd = (np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)) * dt
    Rd = float(np.asarray(R, float)) * dt
    K, P = dlqr(Ad, Bd, Qd, Rd)
    K = K.reshape(4)
    F = casadi_step(ca, f, p, substeps)

    Z = ca.MX.sym("Z", 4, N + 1)
    U = ca.MX.sym("U", 1, N)
    sx, sa = ca.MX.sym("sx", 1, N), ca.MX.sym("sa", 1, N)
    # the N steps as one mapped function: derivatives per step, not of one inlined graph
    g = [ca.reshape(Z[:, 1:] - F.map(N)(Z[:, :N], U, ca.repmat(dt, 1, N)), -1, 1)]
    Zs = Z[:, :N]
    cost = ca.sum2(ca.sum1(Zs * ca.mtimes(ca.DM(Qd), Zs))) + Rd * ca.sumsqr(U)
    zN = Z[:, N]
    cost += ca.mtimes([zN.T, P, zN]) + _RHO * dt * (ca.sum2(sx) + ca.sum2(sa))
    # |x_i| <= x_max + s, |alpha_i| <= alpha_max + s (i = 1..N) as two rows each
    xs, als = Z[0, 1:], Z[2, 1:]
    g += [(xs - sx).T, (xs + sx).T, (als - sa).T, (als + sa).T]
    w = ca.vertcat(ca.reshape(Z, -1, 1), U.T, sx.T, sa.T)
    nlp = {"x": w, "f": cost, "g": ca.vertcat(*g)}
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-8, "ipopt.sb": "yes", "error_on_fail": False, "expand": True}
    solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
    inf = np.inf
    n_w = 4 * (N + 1) + 3 * N
    lbw, ubw = np.full(n_w, -inf), np.full(n_w, inf)
    u0 = 4 * (N + 1)
    lbw[u0:u0 + N], ubw[u0:u0 + N] = -Vmax, Vmax
    lbw[u0 + N:] = 0.0                                      # slacks >= 0
    lbg = np.concatenate([np.zeros(4 * N), np.full(N, -inf), np.full(N, -x_max),
                          np.full(N, -inf), np.full(N, -alpha_max)])
    ubg = np.concatenate([np.zeros(4 * N), np.full(N, x_max), np.full(N, inf),
                          np.full(N, alpha_max), np.full(N, inf)])
    meta = {"kind": "nmpc", "model": f.name, "dt": dt, "horizon": N * dt, "samples": N,
            "substeps": substeps, "x_max": x_max, "alpha_max": alpha_max,
            "Q": np.asarray(Q, float).tolist(), "R": float(np.asarray(R, float)),
            "K": K.tolist(), "voltage_limit": Vmax, "solver": "ipopt (casadi)",
            "casadi": ca.__version__}
    return NMPC(solver, {"lbw": lbw, "ubw": ubw, "lbg": lbg, "ubg": ubg}, K, N, meta)
