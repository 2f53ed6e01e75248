"""A safety filter that keeps any controller's cart inside the track.

A predictive safety filter with a backup controller (Wabersich and Zeilinger, "A
predictive safety filter for learning-based control of constrained nonlinear dynamical
systems", Automatica 2021, with the backup-controller continuation of Gurriet et al.,
"A scalable safety critical control framework for nonlinear systems", IEEE Access 2020):
at each sample the controller's voltage ``u_p`` passes unchanged if, after it, the
backup controller (the rig-rate LQR of :mod:`pendulab.mpc`) keeps the predicted cart,
pendulum and its own voltage inside their limits for the horizon; otherwise the filter
applies the voltage closest to ``u_p`` for which it does:

    min_u (u - u_p)^2   s.t.  |x_k(u)| <= x_max, |alpha_k(u)| <= alpha_max,
                              |K z_k(u)| <= voltage_limit,  k = 1..N,
    z_1 = A_d z + B_d u,  z_{k+1} = (A_d - B_d K) z_k,

on the model linearized upright and discretised at the loop's period. Every prediction
is affine in the one decision ``u``, so the constraints cut an interval ``[lo, hi]`` and
the solution is ``clip(u_p, lo, hi)``: exact, in closed form, pure JAX (it compiles into
the virtual lab's loop and the rig's period like any policy), and the identity wherever
``u_p`` is safe (its derivative there is the controller's). The interval is narrowed
to keep the largest share (:data:`GUARD_LEVELS`) of a tap of ``tap`` rad/s arriving now
survivable that can still be kept so (the cart's prediction shifted by the backup's
saturated reply to it, :func:`tap_travel`): after a tap has thrown the cart outside the
full tap's band, the filter steers it back in.

Why this form: a filter whose continuation is free (the full MPC's corrections) lets the
controller ride the edge of the safe set, and was measured to chatter between +/-10 V
there until the pendulum fell (the paper recipe's seed 0 after a 14 deg tap: the cart
held at 0.25 m, the watchdog's 20 deg reached in 0.5 s); a fixed backup that is known to
balance (the LQR survives the protocol) intervenes earlier, while a recovery exists. A
control barrier function on ``x`` would need a hand-made higher-order barrier for the
unstable pendulum; the prediction is the model's own.

Where the guarantee stops (docs/mpc.md): the prediction is linear and nominal (model
mismatch, the velocity filter's lag and the loop's delay are not in it, which is why
the limits sit inside the watchdog's); the tap's effect is added to the prediction as
if it superposed (it does not, exactly, once the backup saturates); there is no
invariant set beyond the horizon; where no voltage keeps the prediction
inside (the interval is empty) the filter applies the backup's own voltage ``clip(-K z)``
and says so (:meth:`SafetyFilter.feasible`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import check_number, check_positive
from pendulab.controllers import Metadata, saturate
from pendulab.errors import PendulabError
from pendulab.lqr import DEFAULT_Q, DEFAULT_R
from pendulab.models import Model, get_model, linearize
from pendulab.mpc import DEFAULT_ALPHA_MAX, DEFAULT_X_MAX, check_limits, discretize, dlqr
from pendulab.params import Params

__all__ = ["GUARD_LEVELS", "GUARD_TAP_DEG", "INTERVENTION_TOL", "MAX_SAMPLES", "SafetyFilter",
           "interventions", "safety_filter", "tap_travel"]

#: A filtered voltage this far from the controller's counts as an intervention (V).
INTERVENTION_TOL = 1e-6
#: The tap the command line's filter keeps survivable (deg, energy-calibrated): the
#: paper's protocol tap (+/-14 deg), a design requirement of the filter, not of a run.
GUARD_TAP_DEG = 14.0
#: The shares of the guarded tap the filter tries to keep survivable, largest first.
GUARD_LEVELS = (1.0, 0.75, 0.5, 0.25)
#: The longest horizon in samples (each is a row of the prediction).
MAX_SAMPLES = 20_000


@jax.tree_util.register_pytree_node_class
class SafetyFilter:
    """``controller``'s voltage through the safety filter (module docstring); build it
    with :func:`safety_filter`. A pytree whose leaves are the controller's and the
    prediction's arrays: ``M`` ``(N, 3, 4)`` and ``b`` ``(N, 3)`` give the predicted
    cart, angle and backup voltage ``M_k z + b_k u``; ``limits`` ``(3,)`` theirs; ``K``
    ``(4,)`` the backup; ``D`` ``(N,)`` the cart's travel after the guarded tap."""

    def __init__(self, controller: Any, M: Any, b: Any, limits: Any, K: Any, D: Any,
                 voltage_limit: float, metadata: Mapping[str, Any] | None = None) -> None:
        self.controller = controller
        self.M, self.b, self.limits, self.K, self.D = M, b, limits, K, D
        self.voltage_limit = float(voltage_limit)
        self.metadata = dict(metadata or {})

    def tree_flatten(self):
        return ((self.controller, self.M, self.b, self.limits, self.K, self.D),
                (self.voltage_limit, Metadata(self.metadata)))

    @classmethod
    def tree_unflatten(cls, aux, children):
        limit, meta = aux
        return cls(*children, limit, meta.value)

    def predicted(self, z: Any, xp=jnp) -> Any:
        """``(..., N, 3)``: the predicted cart, angle and backup voltage with ``u = 0``."""
        return xp.einsum("kij,...j->...ki", xp.asarray(self.M), z)

    def interval(self, z: Any, xp=jnp, shift: Any = 0.0, rows: int = 3, a: Any = None
                 ) -> tuple[Any, Any]:
        """``(lo, hi)``: the voltages after which the backup keeps the prediction inside
        the limits, for states ``(..., 4)`` (``lo > hi``: none); ``shift`` ``(N, rows)``
        moves the first ``rows`` predictions (a tap's effect); ``a``: :meth:`predicted`,
        where already computed."""
        a = (self.predicted(z, xp) if a is None else a)[..., :rows] + shift
        b, lim = xp.asarray(self.b)[:, :rows], xp.asarray(self.limits)[:rows]
        # -lim <= a + b u <= lim, one half-line per sign of b (b = 0: no bound on u)
        safe_b = xp.where(b == 0, 1.0, b)
        up, down = (lim - a) / safe_b, (-lim - a) / safe_b
        hi = xp.where(b > 0, up, xp.where(b < 0, down, xp.inf))
        lo = xp.where(b > 0, down, xp.where(b < 0, up, -xp.inf))
        return xp.max(lo, axis=(-2, -1)), xp.min(hi, axis=(-2, -1))

    def feasible(self, z: Any, xp=jnp) -> Any:
        """Whether some voltage keeps the prediction inside the limits at ``z``."""
        lo, hi = self.interval(z, xp)
        return lo <= hi

    def bounds(self, z: Any, xp=jnp) -> tuple[Any, Any]:
        """The interval the controller's voltage is clipped to: the nominal one, narrowed
        to keep the largest share of the guarded tap (:data:`GUARD_LEVELS`, +/-) arriving
        now survivable that can still be kept so (``lo > hi``: no voltage is safe). The
        shares nest (a larger tap's interval lies inside a smaller one's): a state outside
        the full tap's band keeps what it can (one sample's voltage cannot steer it back:
        docs/mpc.md)."""
        a = self.predicted(z, xp)
        lo, hi = self.interval(z, xp, a=a)
        out_lo, out_hi = lo, hi
        for level in GUARD_LEVELS[::-1]:          # the largest feasible share wins
            d = (xp.asarray(self.D) * level)[:, None]
            lo_p, hi_p = self.interval(z, xp, d, rows=1, a=a)
            lo_m, hi_m = self.interval(z, xp, -d, rows=1, a=a)
            lo_r = xp.maximum(lo, xp.maximum(lo_p, lo_m))
            hi_r = xp.minimum(hi, xp.minimum(hi_p, hi_m))
            ok = lo_r <= hi_r
            out_lo, out_hi = xp.where(ok, lo_r, out_lo), xp.where(ok, hi_r, out_hi)
        return out_lo, out_hi

    def __call__(self, z: Any, xp=jnp) -> Any:
        """The filtered voltage for states ``(..., 4)``."""
        z = xp.asarray(z, dtype=float)
        u_p = self.controller(z, xp) if xp is np else self.controller(z)
        lo, hi = self.bounds(z, xp)
        backup = saturate(-(z @ xp.asarray(self.K)), self.voltage_limit, xp)
        u = xp.where(lo <= hi, xp.clip(u_p, lo, hi), backup)
        return saturate(u, self.voltage_limit, xp)

    def scalar(self, z: Any) -> float:
        """The filtered voltage for one state on NumPy."""
        return float(self(np.asarray(z, dtype=float), np))


def safety_filter(controller: Any, model: str | Model = "lab", params: Params | None = None,
                  *, period: float = 0.002, horizon: float = 1.0,
                  x_max: float = DEFAULT_X_MAX, alpha_max: float = DEFAULT_ALPHA_MAX,
                  Q: Any = DEFAULT_Q, R: Any = DEFAULT_R, voltage_limit: float = 10.0,
                  tap: float = 0.0) -> SafetyFilter:
    """``controller`` behind the safety filter, predicted on ``model`` linearized upright
    with ``params`` (default: the paper's table), at the loop's ``period`` (s) for
    ``horizon`` s, with the limits ``x_max`` (m) and ``alpha_max`` (rad) and the backup
    LQR of weights ``Q, R`` (as :func:`pendulab.mpc.design`).

    Examples
    --------
    >>> from pendulab import lqr
    >>> f = safety_filter(lqr.design("lab"))
    >>> round(f.scalar([0.0, 0.0, 0.01, 0.0]), 4) == round(lqr.design("lab").scalar(
    ...     [0.0, 0.0, 0.01, 0.0]), 4)
    True
    """
    where = "safety filter"
    if not callable(controller):
        raise PendulabError(f"{where}: controller: expected a Policy or a controller, got "
                            f"{type(controller).__name__}")
    if isinstance(controller, SafetyFilter):
        raise PendulabError(f"{where}: the controller is already filtered")
    T = check_positive(where, "period", period, "s")
    horizon = check_positive(where, "horizon", horizon, "s")
    N = max(1, round(horizon / T))
    if N > MAX_SAMPLES:
        raise PendulabError(f"{where}: horizon = {horizon:g} is out of range: allowed at "
                            f"most {MAX_SAMPLES} samples ({MAX_SAMPLES * T:g} s at this "
                            "period)")
    x_max, alpha_max = check_limits(where, x_max, alpha_max)
    V = check_positive(where, "voltage_limit", voltage_limit, "V")
    tap = check_number(where, "tap", tap, low=0.0, high=100.0, unit="rad/s")
    f = get_model(model)
    A, B = (np.asarray(a) for a in linearize(f, 0.0, 0.0, params))
    Ad, Bd = discretize(A, B, T)
    K, _ = dlqr(Ad, Bd, np.asarray(Q, float) * T, float(np.asarray(R, float)) * T)
    Acl = Ad - Bd @ K
    M, b = np.zeros((N, 3, 4)), np.zeros((N, 3))
    power = np.eye(4)                      # Acl^(k-1)
    # predicted x, alpha and the backup's own voltage -K z_k, each within its limit
    rows = np.vstack([[1.0, 0, 0, 0], [0, 0, 1.0, 0], -K])
    for k in range(N):
        M[k], b[k] = rows @ power @ Ad, (rows @ power @ Bd)[:, 0]
        power = Acl @ power
    D = tap_travel(Ad, Bd, K[0], tap, V, N)
    inner = dict(getattr(controller, "metadata", {}) or {})
    meta = {"kind": "safety_filter", "model": f.name, "period": T, "horizon": N * T,
            "x_max": x_max, "alpha_max": alpha_max, "backup_K": K[0].tolist(),
            "controller": inner}
    return SafetyFilter(controller, jnp.asarray(M), jnp.asarray(b),
                        jnp.asarray([x_max, alpha_max, V]), jnp.asarray(K[0]),
                        jnp.asarray(D), V, {**meta, "tap": tap,
                                            "tap_travel": float(np.abs(D).max())})


def tap_travel(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, tap: float, V: float,
               N: int) -> np.ndarray:
    """``(N,)`` the cart's travel after a tap of ``tap`` rad/s from rest under the backup,
    its voltage saturated at ``V`` (the linear model, sample by sample): what a tap adds
    to the predicted cart. Saturated, because the backup's unsaturated reply to a protocol
    tap asks for 30 V, and travels less than the real one."""
    z, D = np.array([0.0, 0.0, 0.0, tap]), np.zeros(N)
    for k in range(N):
        z = Ad @ z + Bd[:, 0] * float(np.clip(-K @ z, -V, V))
        D[k] = z[0]
    return D


def interventions(filtered: Any, raw: Any) -> np.ndarray:
    """Where a filter changed the controller's voltage: ``|filtered - raw| > tol``."""
    return np.abs(np.asarray(filtered, float) - np.asarray(raw, float)) > INTERVENTION_TOL
