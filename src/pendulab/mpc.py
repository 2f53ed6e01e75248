"""A linear model-predictive controller for balance that knows the track.

The prediction is the *closed-loop paradigm* (Rossiter; Kouvaritakis and Cannon): the
model linearized upright and discretised at the loop's period ``T`` (zero-order hold),

    z_{i+1} = A_d z_i + B_d V_i,       V_i = -K z_i + c_i,

with ``K`` the discrete LQR of ``(A_d, B_d)`` for the weights ``Q T, R T`` and ``P`` its
Riccati solution. The decision variables are the corrections ``c``, held over blocks of
samples (move blocking: the first block is one sample, the others ``block`` samples, so a
horizon of about a second costs ``blocks`` variables, not 500), and ``c = 0`` after the
horizon. The infinite-horizon cost ``sum z'QTz + V'RTV`` is then exactly

    J = z_0' P z_0 + (R T + B_d' P B_d) sum_j L_j c_j^2          (L_j: block j's length)

so the QP's Hessian is diagonal and, with no constraint active, the optimum is ``c = 0``:
**the MPC is the LQR wherever the constraints are inactive** (its margins are the LQR's).
The constraints, at block boundaries: hard ``|V| <= voltage_limit`` at each block's first
sample, soft ``|x| <= x_max`` and ``|alpha| <= alpha_max`` (allowed to be violated where
nothing else is possible, at a price far above any voltage's). With box inputs the hard
constraints are always feasible (``c_j`` can cancel ``-K z``), so a QP fails only
numerically.

The QP is small and dense, so it is solved by DAQP (Arnstrom, Bemporad and Axehill, "A
dual active-set solver for embedded quadratic programming using recursive LDL' updates",
IEEE TAC 2022), an exact active-set method with native soft constraints, warm-started from
the previous solve's multipliers. OSQP was measured on the same QPs first (ADMM: median
0.5 ms, p99 16-65 ms, hundreds to thousands of iterations on the soft constraints) and
DAQP took 38 us median (see docs/mpc.md). An exact solver also makes the solution the same
whatever the warm start, so a run is reproducible.

A controller here is a JAX pytree callable on states ``(..., 4)`` as a :class:`Policy`
is, so ``simulate``, the virtual lab and the rig loop run it; the QP is solved on the host
(``jax.pure_callback``). Its derivative is the unconstrained law's (``jax.custom_jvp``),
exact wherever no constraint is active, as at the operating point margins linearize about.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import daqp
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from pendulab._internal.validate import check_integer, check_number, check_positive, out_of_range
from pendulab.errors import PendulabError
from pendulab.lqr import DEFAULT_Q, DEFAULT_R
from pendulab.models import Model, get_model, linearize
from pendulab.params import Params

__all__ = ["DEFAULT_ALPHA_MAX", "DEFAULT_X_MAX", "MPC", "HorizonQP", "HostController",
           "Prediction", "QPStats", "check_limits", "design", "design_for_loop", "discretize",
           "dlqr", "horizon_qp",
           "host_call", "prediction", "soft_limits"]

#: Default soft limits: 5 cm and 2 deg inside the IP02's watchdog (0.3 m, 20 deg), the
#: room the linear prediction leaves for the nonlinear plant and the velocity filter.
DEFAULT_X_MAX = 0.25
DEFAULT_ALPHA_MAX = math.radians(18.0)
#: DAQP's exit flags that carry a solution: optimal, optimal with a soft limit violated.
_SOLVED = (1, 2)
#: The largest horizon in blocks (a dense QP of that many variables).
MAX_BLOCKS = 400
#: Soft constraints are scaled to 1 at their limit, the Hessian to 1 / voltage_limit^2 for
#: a volt held one sample; DAQP lets a soft limit go about rho_soft x its multiplier past.
_RHO_SOFT = 1e-4


def soft_limits(x_limit: float, alpha_limit: float) -> tuple[float, float]:
    """The soft limits inside a watchdog's: ``(5/6 x_limit, 0.9 alpha_limit)``, so the
    IP02's 0.3 m and 20 deg give 0.25 m and 18 deg (:data:`DEFAULT_X_MAX`, ...); capped
    at the MPC's allowed ranges."""
    return min(5.0 / 6.0 * float(x_limit), 1.0), min(0.9 * float(alpha_limit), math.pi / 2)


def check_limits(where: str, x_max: Any, alpha_max: Any) -> tuple[float, float]:
    """The limits on the cart (m, in (0, 1]) and the pendulum (rad, in (0, pi/2])."""
    return (check_number(where, "x_max", x_max, low=0.0, low_open=True, high=1.0, unit="m"),
            check_number(where, "alpha_max", alpha_max, low=0.0, low_open=True,
                         high=math.pi / 2, unit="rad"))


def discretize(A: Any, B: Any, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation, ``[A_d B_d; 0 I] = expm([A B; 0 0] T)``."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, m = B.shape
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * T)
    return M[:n, :n], M[:n, n:]


def dlqr(Ad: Any, Bd: Any, Q: Any, R: Any) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR: ``(K, P)``, ``K = (R + B'PB)^-1 B'PA`` with ``P`` the stabilising
    solution of the discrete algebraic Riccati equation."""
    Q = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
    R = np.atleast_2d(np.asarray(R, float))
    try:
        P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise PendulabError(f"mpc: no stabilising discrete Riccati solution "
                            f"({' '.join(str(err).split())})") from None
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    if not (np.all(np.isfinite(K)) and np.all(np.abs(np.linalg.eigvals(Ad - Bd @ K)) < 1)):
        raise PendulabError("mpc: the discrete LQR is not finite and stabilising")
    return K, P


@dataclass(frozen=True, eq=False)
class Prediction:
    """Block-boundary predictions of the closed-loop paradigm: with ``c`` the ``(N,)``
    corrections, block ``j``'s first voltage is ``Du[j] @ z0 + Cu[j] @ c`` and the state
    at its end ``Phi[j] @ z0 + G[j] @ c`` (``Phi, G``: ``(N, 4, 4)``, ``(N, 4, N)``)."""

    K: np.ndarray
    P: np.ndarray
    lengths: np.ndarray
    Du: np.ndarray
    Cu: np.ndarray
    Phi: np.ndarray
    G: np.ndarray
    #: ``R T + B_d' P B_d``: the cost of one volt of correction for one sample.
    weight: float


def prediction(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, P: np.ndarray, R_T: float,
               blocks: int, block: int) -> Prediction:
    """The blocks' predictions (first block one sample, then ``blocks - 1`` of ``block``)."""
    lengths = np.r_[1, np.full(blocks - 1, block)].astype(int)
    Acl = Ad - Bd @ K
    N = blocks
    Phi, G = np.zeros((N, 4, 4)), np.zeros((N, 4, N))
    Du, Cu = np.zeros((N, 4)), np.zeros((N, N))
    phi, g = np.eye(4), np.zeros((4, N))
    for j, L in enumerate(lengths):
        Du[j], Cu[j] = -K[0] @ phi, -K[0] @ g
        Cu[j, j] += 1.0
        power = np.linalg.matrix_power(Acl, int(L))
        drive = sum(np.linalg.matrix_power(Acl, i) for i in range(int(L))) @ Bd
        phi, g = power @ phi, power @ g
        g[:, j] += drive[:, 0]
        Phi[j], G[j] = phi, g
    weight = float(R_T + (Bd.T @ P @ Bd)[0, 0])
    return Prediction(K[0], P, lengths, Du, Cu, Phi, G, weight)


@dataclass
class QPStats:
    """What the solver did over a run: solves, failures (the fallback's voltage used
    instead), solves with a soft limit violated, iterations and the largest count."""

    solves: int = 0
    failures: int = 0
    soft_violations: int = 0
    iterations: int = 0
    max_iterations: int = 0

    def add(self, flag: int, iterations: int) -> None:
        self.solves += 1
        self.failures += flag not in _SOLVED
        self.soft_violations += flag == 2
        self.iterations += iterations
        self.max_iterations = max(self.max_iterations, iterations)


@dataclass(eq=False)
class HorizonQP:
    """The constraint rows of the horizon's QP in the corrections ``c`` (volts), scaled
    to 1 at their limits (hard inputs first, then soft positions and angles), and each
    run's warm start (``run``: a row of a batch, or the rig's one state)."""

    pred: Prediction
    voltage_limit: float
    x_max: float
    alpha_max: float
    iter_limit: int = 1000
    stats: QPStats = field(default_factory=QPStats)
    metadata: dict = field(default_factory=dict)
    _duals: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        p, V = self.pred, self.voltage_limit
        self.A = np.ascontiguousarray(np.vstack(
            [p.Cu / V, p.G[:, 0, :] / self.x_max, p.G[:, 2, :] / self.alpha_max]))
        self.Z = np.vstack([p.Du / V, p.Phi[:, 0, :] / self.x_max,
                            p.Phi[:, 2, :] / self.alpha_max])
        N = len(p.lengths)
        self.sense = np.r_[np.zeros(N), np.full(2 * N, 8)].astype(np.int32)

    def forget(self, run: Any) -> None:
        """Drop ``run``'s warm start."""
        self._duals.pop(run, None)

    def solve(self, H: np.ndarray, f: np.ndarray, z: np.ndarray, run: Any = 0
              ) -> tuple[np.ndarray | None, int]:
        """``(c, flag)``: the minimiser of ``c'Hc/2 + f'c`` within the limits from state
        ``z``, warm-started from ``run``'s last multipliers; ``c`` None on a failure."""
        offset = self.Z @ z
        upper, lower = 1.0 - offset, -1.0 - offset
        warm = self._duals.get(run)
        kw = {} if warm is None else {"dual_start": warm}
        c, _, flag, info = daqp.solve(H, f, self.A, upper, lower, self.sense,
                                      rho_soft=_RHO_SOFT, iter_limit=self.iter_limit, **kw)
        self.stats.add(int(flag), int(info["iterations"]))
        if flag not in _SOLVED or not np.all(np.isfinite(c)):
            self._duals.pop(run, None)
            return None, int(flag)
        self._duals[run] = np.asarray(info["lam"], dtype=float)
        return np.asarray(c, dtype=float), int(flag)


class HostController:
    """A controller whose voltage a solver on the host computes: a JAX pytree (each
    subclass registered as one by ``flatten``/``unflatten``) called through
    ``jax.pure_callback`` (:func:`host_call`), so compiled loops run it as a policy;
    ``scalar(z)`` is its NumPy call for one state (the rig loop's), ``stats`` its
    solver's counts (:class:`QPStats`)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        jax.tree_util.register_pytree_node(cls, cls.flatten, cls.unflatten)

    def flatten(self) -> tuple[tuple, Any]:
        raise NotImplementedError

    @classmethod
    def unflatten(cls, aux: Any, children: tuple) -> HostController:
        raise NotImplementedError


def host_call(solver: Any, z: jax.Array, *extra: jax.Array) -> jax.Array:
    """``solver.host_batch(z (n, 4), *extra (n,))`` for ``z`` of any batch shape, through
    ``jax.pure_callback`` (batched by ``vmap`` as one call with a leading axis)."""
    shape = z.shape[:-1]

    def call(z_, *ex):
        zz = np.asarray(z_, dtype=float)
        lead = zz.shape[:-1]
        flat = [np.broadcast_to(np.asarray(e, float), lead).reshape(-1) for e in ex]
        return np.asarray(solver.host_batch(zz.reshape(-1, 4), *flat),
                          dtype=z.dtype).reshape(lead)

    return jax.pure_callback(call, jax.ShapeDtypeStruct(shape, z.dtype), z, *extra,
                             vmap_method="expand_dims")


class MPC(HostController):
    """The track-aware linear MPC (module docstring); build it with :func:`design`.

    ``mpc(z)`` on states ``(..., 4)``: volts (JAX, through the host); ``mpc.scalar(z)``:
    one state on NumPy, warm-started, as the rig loop calls it each period.
    ``mpc.stats``: the solver's counts (:class:`QPStats`); a failed solve gives the LQR's
    saturated voltage, ``clip(-K z)``, and is counted there.
    """

    def __init__(self, qp: HorizonQP, metadata: Mapping[str, Any]) -> None:
        self._qp = qp
        self.metadata = dict(metadata)
        self.voltage_limit = qp.voltage_limit
        N = len(qp.pred.lengths)
        # a volt of correction held one sample costs 1 / V^2: the soft limits' price
        # (1 / rho_soft per unit of violation) is then far above any voltage's
        self._H = np.diag(qp.pred.lengths.astype(float)) / qp.voltage_limit ** 2
        self._f = np.zeros(N)

    # -- pytree: no leaves; the solver is compiled in, hashed by identity ----------
    def flatten(self) -> tuple[tuple, Any]:
        return (), self

    @classmethod
    def unflatten(cls, aux: Any, children: tuple) -> MPC:
        return aux

    @property
    def stats(self) -> QPStats:
        return self._qp.stats

    @property
    def K(self) -> np.ndarray:
        return self._qp.pred.K

    def host_batch(self, z: np.ndarray) -> np.ndarray:
        """Volts for states ``(n, 4)``, row ``i`` warm-started from row ``i``'s last."""
        return np.array([self._solve(row, i) for i, row in enumerate(z)])

    def _solve(self, z: np.ndarray, run: Any) -> float:
        if not np.all(np.isfinite(z)):      # a diverged state: NaN out, no solve, no warning
            return math.nan
        u_lqr = -float(self.K @ z)
        c, _ = self._qp.solve(self._H, self._f, z, run)
        V = self.voltage_limit
        if c is None:
            return float(np.clip(u_lqr, -V, V))
        return float(np.clip(u_lqr + c[0], -V, V))

    def plan(self, z: Any) -> np.ndarray | None:
        """The corrections ``c`` (V, one per block) the QP chooses at state ``z`` (None:
        the solve failed): the whole predicted plan, of which the loop applies the first
        voltage ``-K z + c_0``. Not warm-started."""
        c = self._qp.solve(self._H, self._f, np.asarray(z, dtype=float).reshape(4),
                           "plan")[0]
        self._qp.forget("plan")
        return c

    def scalar(self, z: Any) -> float:
        """Volts for one state (plain floats/NumPy), warm-started (the rig's call)."""
        return self._solve(np.asarray(z, dtype=float).reshape(4), "scalar")

    def __call__(self, z: Any, xp=jnp) -> Any:
        if xp is np:
            zz = np.asarray(z, dtype=float)
            return self.host_batch(zz.reshape(-1, 4)).reshape(zz.shape[:-1])
        return _mpc_call(self, jnp.asarray(z, dtype=float))

    def linear(self, z: jax.Array) -> jax.Array:
        """The unconstrained law, ``-K z`` (the MPC wherever no constraint is active)."""
        return -(z @ jnp.asarray(self.K))


@jax.custom_jvp
def _mpc_call(mpc: MPC, z: jax.Array) -> jax.Array:
    return host_call(mpc, z)


@_mpc_call.defjvp
def _mpc_jvp(primals, tangents):
    mpc, z = primals
    _, dz = tangents
    return _mpc_call(mpc, z), mpc.linear(dz)


def horizon_qp(model: str | Model = "lab", params: Params | None = None, *,
               period: float = 0.002, horizon: float = 1.0, block: int = 10,
               x_max: float = DEFAULT_X_MAX, alpha_max: float = DEFAULT_ALPHA_MAX,
               Q: Any = DEFAULT_Q, R: Any = DEFAULT_R, voltage_limit: float = 10.0,
               iter_limit: int = 1000, where: str = "mpc") -> HorizonQP:
    """The horizon's QP for ``model`` linearized upright with ``params`` (default: the
    paper's), shared by the MPC and the safety filter (arguments: :func:`design`)."""
    T = check_positive(where, "period", period, "s")
    horizon = check_positive(where, "horizon", horizon, "s")
    block = check_integer(where, "block", block, low=1, high=1000)
    x_max, alpha_max = check_limits(where, x_max, alpha_max)
    V = check_positive(where, "voltage_limit", voltage_limit, "V")
    blocks = 1 + max(1, round((horizon / T - 1) / block))
    if blocks > MAX_BLOCKS:
        raise out_of_range(where, "horizon", horizon,
                           f"at most {MAX_BLOCKS * block * T:g} s at this period and block "
                           f"({MAX_BLOCKS} blocks)")
    iter_limit = check_integer(where, "iter_limit", iter_limit, low=0, high=100_000)
    f = get_model(model)
    A, B = (np.asarray(a) for a in linearize(f, 0.0, 0.0, params))
    Ad, Bd = discretize(A, B, T)
    R_T = float(np.asarray(R, float)) * T
    K, P = dlqr(Ad, Bd, np.asarray(Q, float) * T, R_T)
    pred = prediction(Ad, Bd, K, P, R_T, blocks, block)
    qp = HorizonQP(pred, V, x_max, alpha_max, iter_limit)
    qp.metadata = {"model": f.name, "period": T, "horizon": float(pred.lengths.sum() * T),
                   "blocks": blocks, "block": block, "x_max": x_max, "alpha_max": alpha_max,
                   "Q": np.asarray(Q, float).tolist(), "R": float(np.asarray(R, float)),
                   "K": pred.K.tolist(), "solver": "daqp"}
    return qp


def design(model: str | Model = "lab", params: Params | None = None, *,
           period: float = 0.002, horizon: float = 1.0, block: int = 10,
           x_max: float = DEFAULT_X_MAX, alpha_max: float = DEFAULT_ALPHA_MAX,
           Q: Any = DEFAULT_Q, R: Any = DEFAULT_R, voltage_limit: float = 10.0,
           iter_limit: int = 1000) -> MPC:
    """The MPC for ``model`` linearized upright with ``params`` (default: the paper's).

    Parameters
    ----------
    period
        The loop's period (s): the rig's 500 Hz by default; the MPC must run at it.
    horizon
        Seconds predicted (rounded to whole blocks after the first sample).
    block
        Samples a correction is held for (move blocking), after the first sample.
    x_max, alpha_max
        The soft limits (m, rad), inside the watchdog's.
    Q, R
        The LQR weights (continuous-time, as :func:`pendulab.lqr.design`), times ``T``.
    voltage_limit
        The hard input limit (V).
    iter_limit
        DAQP's iteration limit per solve (a solve past it is a failure: the LQR's
        voltage is used, and counted).

    Examples
    --------
    >>> m = design("lab")
    >>> m.metadata["blocks"], round(m.metadata["horizon"], 3)
    (51, 1.002)
    >>> round(m.scalar([0.01, 0.0, 0.01, 0.0]), 4) == round(-float(m.K @ [0.01, 0, 0.01, 0]), 4)
    True
    """
    qp = horizon_qp(model, params, period=period, horizon=horizon, block=block, x_max=x_max,
                    alpha_max=alpha_max, Q=Q, R=R, voltage_limit=voltage_limit,
                    iter_limit=iter_limit)
    return MPC(qp, {"kind": "mpc", **qp.metadata})


def design_for_loop(model: str | Model, params: Params | None, period: float,
                    x_limit: float, alpha_limit: float, voltage_limit: float = 10.0) -> MPC:
    """The MPC of a loop of ``period`` s inside a watchdog of ``x_limit`` m and
    ``alpha_limit`` rad (its soft limits inside them, :func:`soft_limits`): the one MPC of
    ``--policy mpc`` and of the comparison's ``mpc`` recipe."""
    x_max, alpha_max = soft_limits(x_limit, alpha_limit)
    return design(model, params, period=period, x_max=x_max, alpha_max=alpha_max,
                  voltage_limit=voltage_limit)
