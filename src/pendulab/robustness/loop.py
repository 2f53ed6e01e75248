r"""The closed loop at upright, linearized and broken at the plant input (the voltage).

The plant is :func:`pendulab.models.linearize` at the origin, ``dz/dt = A z + B V``; the
controller is the policy's Jacobian at the origin by automatic differentiation,

.. math:: u = K_{pol} z, \qquad K_{pol} = \frac{\partial (s\,\mathrm{net}(z))}{\partial z}
    \Big|_{z = 0}

(``s`` the output scale; the saturation must be inactive there). Broken at the plant
input, the loop is a state-space system from the voltage ``V`` entering the plant to the
voltage ``r`` the controller returns, ``xi' = A_o xi + B_o V``, ``r = C_o xi``; closing it
with a gain ``k`` (``V = k r``) gives ``A_o + k B_o C_o``, and the loop transfer in the
negative-feedback convention is

.. math:: L(s) = -C_o (sI - A_o)^{-1} B_o \qquad (= -K_{pol} (sI - A)^{-1} B),

so the closed loop's characteristic polynomial is ``det(sI - A_o) (1 + k L(s))``.

Discrete time (:func:`discrete_loop`) mirrors one period of the virtual lab
(:mod:`pendulab.virtual_lab.kernel`): sample the positions ``y_k = (x, alpha)``,
estimate the velocities (exact, the rig's filter ``w_{k+1} = A_f w_k + B_f y_k``,
``v_k = C_f w_k + D_f y_k`` per channel, or the backward difference), ``u_k`` from the
policy, ``V_k = u_{k-N}`` through a FIFO of ``N`` samples, held over the period (ZOH).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.signal

from pendulab._internal.validate import check_choice, check_integer, check_positive, out_of_range
from pendulab.controllers import Policy
from pendulab.errors import PendulabError, warn
from pendulab.models import Model, get_model, linearize
from pendulab.params import Params, as_params
from pendulab.virtual_lab.sensors import DiscreteFilter

__all__ = ["KINK_TOL", "MAX_DELAY", "VELOCITIES", "Loop", "PolicyLinearization",
           "boundary_distance", "continuous_loop", "discrete_loop", "integrator_map",
           "linearize_policy"]

#: A hidden pre-activation closer to 0 than this at z = 0 puts the origin on a ReLU kink.
KINK_TOL = 1e-9
#: Most extra delay samples a discrete loop takes (the virtual lab's [loop] delay bound).
MAX_DELAY = 1000
#: Velocity estimators of the discrete loop, as the virtual lab's ``[sensors] velocity``.
VELOCITIES = ("exact", "filter", "difference")


@dataclass(frozen=True)
class PolicyLinearization:
    """The policy at the origin: ``u ~ V0 + K z``.

    ``K`` (4,) is the Jacobian (the mean of the one-sided ones on a kink), ``V0`` the
    output at 0, ``kink`` whether a hidden pre-activation is within :data:`KINK_TOL` of 0
    there (``kink_units``: ``(layer, unit)`` pairs), ``K_plus`` / ``K_minus`` the one-sided
    derivatives along each state axis (equal to ``K`` off a kink)."""

    K: np.ndarray
    V0: float
    kink: bool
    kink_units: tuple[tuple[int, int], ...]
    K_plus: np.ndarray
    K_minus: np.ndarray

    @property
    def kink_spread(self) -> float:
        """``max |K_plus - K_minus|``: 0 where the one-sided Jacobians agree."""
        return float(np.max(np.abs(self.K_plus - self.K_minus)))


def _pre_activations(policy: Policy, z: np.ndarray) -> list[np.ndarray]:
    """The pre-activations of every ReLU layer at ``z`` (one policy, no batch axes)."""
    out, h = [], np.asarray(z, dtype=float)
    for W, b, act in zip(policy.weights, policy.biases, policy.activations, strict=True):
        h = np.asarray(W, dtype=float) @ h + np.asarray(b, dtype=float)
        if act == "relu":
            out.append(h.copy())
            h = np.maximum(h, 0.0)
    return out


def linearize_policy(policy: Policy, *, tol: float = KINK_TOL, step: float = 1e-7,
                     name: str = "policy") -> PolicyLinearization:
    r"""The policy's Jacobian at the origin, ``K = d(s net(z))/dz`` at ``z = 0``, by AD.

    Parameters
    ----------
    policy
        One :class:`~pendulab.controllers.Policy` (no batch axes).
    tol
        Kink tolerance on the hidden pre-activations at 0.
    step
        The one-sided derivatives are the AD Jacobians at ``+/- step e_i`` (column ``i``).
    name
        The controller's name, for messages.

    Returns
    -------
    PolicyLinearization
        On a kink (warned) ``K = (K_plus + K_minus) / 2``, the central derivative.

    Raises
    ------
    PendulabError
        When ``|V(0)|`` reaches the voltage limit (saturated: no linear loop).
    """
    if not isinstance(policy, Policy) or any(np.ndim(W) != 2 for W in policy.weights):
        raise PendulabError(f"margins: controller {name}: expected one Policy")
    policy.require_state(f"margins: controller {name}")
    scale = policy.output_scale

    def u(z):
        return scale * policy.net(z)

    z0 = jnp.zeros(4)
    V0 = float(u(z0))
    if abs(V0) >= policy.voltage_limit:
        raise PendulabError(f"margins: controller {name}: V(0) = {V0:g} V is saturated "
                            f"(|V| >= {policy.voltage_limit:g} V): no linear loop at upright")
    jac = jax.jacobian(u)
    K0 = np.asarray(jac(z0), dtype=float)
    units = tuple((i, int(j)) for i, pre in enumerate(_pre_activations(policy, np.zeros(4)))
                  for j in np.flatnonzero(np.abs(pre) <= tol))
    eye = np.eye(4) * step
    K_plus = np.array([np.asarray(jac(jnp.asarray(eye[i])))[i] for i in range(4)])
    K_minus = np.array([np.asarray(jac(jnp.asarray(-eye[i])))[i] for i in range(4)])
    if not units:
        return PolicyLinearization(K0, V0, False, (), K0.copy(), K0.copy())
    K = 0.5 * (K_plus + K_minus)
    spread = float(np.max(np.abs(K_plus - K_minus)))
    warn(f"margins: controller {name}: the origin sits on a ReLU kink ({len(units)} hidden "
         f"unit(s) at 0 within {tol:g}); the Jacobian is one-sided, margins use the mean "
         f"of the one-sided ones (they differ by up to {spread:.3g} V per state unit)")
    return PolicyLinearization(K, V0, True, units, K_plus, K_minus)


def boundary_distance(Acl: np.ndarray, dt: float | None) -> float:
    """The stability boundary's distance of the eigenvalues: ``max Re lambda``
    (continuous) or ``max |lambda| - 1`` (discrete); < 0 is stable."""
    ev = np.linalg.eigvals(Acl)
    return float(np.max(ev.real) if dt is None else np.max(np.abs(ev)) - 1.0)



@dataclass(frozen=True)
class Loop:
    r"""The loop broken at the plant input: ``xi' = A xi + B V`` (continuous, ``dt`` None)
    or ``xi_{k+1} = A xi_k + B V_k`` (``dt = T``), returned voltage ``r = C xi``;
    ``L = -C (sI - A)^{-1} B`` (``s`` -> ``z``). ``variant`` names it (``continuous``,
    ``discrete``, ``discrete+delay2+filter``), ``delay`` the samples already in it."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    dt: float | None
    variant: str
    delay: int = 0

    def closed(self, k: float = 1.0) -> np.ndarray:
        """The closed loop with the plant input scaled by ``k``: ``A + k B C``."""
        return self.A + k * self.B @ self.C

    def with_delay(self, n: int) -> Loop:
        """This discrete loop with ``n`` more samples of delay at the plant input."""
        if self.dt is None:
            raise PendulabError("margins: a delay in samples needs a discrete loop")
        if n == 0:
            return self
        m = self.A.shape[0]
        A = np.zeros((m + n, m + n))
        A[:m, :m] = self.A
        A[:m, m] = self.B[:, 0]
        A[m:-1, m + 1:] = np.eye(n - 1)
        B = np.zeros((m + n, 1))
        B[-1, 0] = 1.0
        C = np.zeros((1, m + n))
        C[0, :m] = self.C[0]
        return Loop(A, B, C, self.dt, self.variant, self.delay + n)

    def response(self, omega: np.ndarray) -> np.ndarray:
        r"""``L(j omega)`` (continuous) or ``L(e^{j omega T})`` (discrete), omega in rad/s,
        from a Hessenberg form (one triangular-ish solve per frequency)."""
        H, Q = scipy.linalg.hessenberg(self.A, calc_q=True)
        b, c = Q.T @ self.B[:, 0], self.C[0] @ Q
        w = np.atleast_1d(np.asarray(omega, dtype=float))
        s = 1j * w if self.dt is None else np.exp(1j * w * self.dt)
        eye = np.eye(len(b))
        return np.array([-(c @ np.linalg.solve(si * eye - H, b)) for si in s])


def continuous_loop(model: str | Model, params: Params | None, K: np.ndarray) -> Loop:
    """The continuous loop: ``A, B`` of :func:`~pendulab.models.linearize` at the origin,
    ``C = K_pol``."""
    A, B = linearize(get_model(model), 0.0, 0.0, as_params(params, "margins"))
    return Loop(np.asarray(A, float), np.asarray(B, float), _gain("continuous_loop", K),
                None, "continuous")


def _gain(where: str, K: Any) -> np.ndarray:
    """``K`` as the (1, 4) gain of a loop, or a one-line error."""
    try:
        k = np.asarray(K, dtype=float)
    except (TypeError, ValueError):
        raise out_of_range(where, "K", type(K).__name__, "4 gains (x, x_dot, alpha, "
                           "alpha_dot)") from None
    if k.size != 4 or k.ndim > 2 or not np.all(np.isfinite(k)):
        raise out_of_range(where, "K.shape", k.shape, "(4,) or (1, 4) finite gains")
    return k.reshape(1, 4)


def integrator_map(model: str | Model, params: Params | None, T: float, h: float,
                   integrator: str) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)``: the Jacobians at the origin of one controller period of
    :func:`pendulab.simulation.integrate_held` (``T / h`` steps of ``integrator``), the
    discrete plant the virtual lab actually integrates (exact ZOH as ``h -> 0``)."""
    from pendulab.simulation import integrate_held, steps_in

    f, p = get_model(model), as_params(params, "margins")
    n = steps_in(T, h)

    def period(z, V):
        return jnp.stack(integrate_held(f, p, tuple(z), V, h=h, substeps=n,
                                        integrator=integrator)[0])

    Phi = jax.jacfwd(period, 0)(jnp.zeros(4), jnp.asarray(0.0))
    Gam = jax.jacfwd(period, 1)(jnp.zeros(4), jnp.asarray(0.0))
    return np.asarray(Phi, float), np.asarray(Gam, float).reshape(4, 1)


def discrete_loop(A: np.ndarray, B: np.ndarray, K: np.ndarray, T: float, *, delay: int = 0,
                  velocity: str = "exact", filt: DiscreteFilter | None = None,
                  plant: tuple[np.ndarray, np.ndarray] | None = None) -> Loop:
    r"""The sampled loop at period ``T``: ZOH plant, velocity estimator, ``delay`` samples.

    State ``xi = (z, w_x, w_alpha, [y_{k-1}], [V_{k-N} .. V_{k-1}])``: the plant's
    ``Phi = e^{AT}``, ``Gamma = int_0^T e^{As} ds B`` (SciPy ``cont2discrete``, or
    ``plant`` given), the filter of each position channel (``velocity = "filter"``) or the
    last positions (``"difference"``), and the FIFO. The controller output is

    .. math:: u_k = K_y y_k + K_v \hat v_k, \qquad y_k = (x_k, \alpha_k),

    ``K_y = (K_0, K_2)``, ``K_v = (K_1, K_3)``; returned ``r_k = u_{k-N}``.
    """
    T = check_positive("margins", "T", T, "s")
    delay = check_integer("margins", "delay", delay, low=0, high=MAX_DELAY)
    velocity = check_choice("margins", "velocity", velocity, VELOCITIES)
    if plant is None:
        Phi, Gam, *_ = scipy.signal.cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), T,
                                                  method="zoh")
    else:
        Phi, Gam = plant
    K = np.asarray(K, float).reshape(4)
    Cy = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    Ky, Kv = K[[0, 2]], K[[1, 3]]
    if velocity == "exact":
        Aw, Bw, Cw, Dw = np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((2, 0)), np.zeros((2, 2))
    elif velocity == "filter":
        if filt is None:
            raise PendulabError("margins: velocity = 'filter' needs the filter")
        Aw, Bw = np.kron(np.eye(2), filt.A), np.kron(np.eye(2), filt.B[:, None])
        Cw, Dw = np.kron(np.eye(2), filt.C[None, :]), filt.D * np.eye(2)
    else:   # backward difference: w = y_{k-1}, v = (y - w) / T
        Aw, Bw, Cw, Dw = np.zeros((2, 2)), np.eye(2), -np.eye(2) / T, np.eye(2) / T
    n_w = Aw.shape[0]
    # u = K_y y + K_v (C_w w + D_w y) with y = C_y z; exact: u = K z
    Cz = K if velocity == "exact" else Ky @ Cy + Kv @ Dw @ Cy
    Cu = np.concatenate([Cz, Kv @ Cw])
    Ao = np.zeros((4 + n_w, 4 + n_w))
    Ao[:4, :4] = Phi
    Ao[4:, :4] = Bw @ Cy
    Ao[4:, 4:] = Aw
    Bo = np.zeros((4 + n_w, 1))
    Bo[:4] = np.asarray(Gam).reshape(4, 1)
    name = "discrete" + (f"+delay{delay}" if delay else "") + (
        f"+{velocity}" if velocity != "exact" else "")
    base = Loop(Ao, Bo, Cu[None, :], T, name)
    out = base.with_delay(delay)
    return Loop(out.A, out.B, out.C, T, name, delay)
