r"""The virtual lab's sensor, actuator and disturbance pieces, each a small pure function.

* :func:`quantize` - an encoder or a DAC, ``q round(y / q)`` (error at most ``q / 2``).
* :func:`velocity_filter` - the rig's velocity estimator, the differentiating low-pass

  .. math:: H(s) = \frac{\omega_c^2 s}{s^2 + 2\zeta\omega_c s + \omega_c^2},

  discretised once on the host at the controller period ``T`` (SciPy ``cont2discrete``,
  bilinear/Tustin by default, or zero-order hold) into a state-space recursion
  ``w_{k+1} = A w_k + B y_k``, ``v_k = C w_k + D y_k`` that :func:`filter_step` runs inside
  the compiled loop. At low frequency ``H(s) ~ s (1 - 2 zeta s / w_c)``: a derivative
  delayed by ``2 zeta / w_c`` (29 ms for the rig's 10 Hz, 0.9).
* :func:`difference_step` - plain backward difference ``(y_k - y_{k-1}) / T``.
* :func:`tap_velocity` - the alpha_dot impulse of a tap that deflects the pendulum by a
  given angle.
* :func:`friction_voltage` - unmodelled Coulomb friction on the cart, expressed as the
  equivalent voltage so that it enters through the model's own motor-force relation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import jax.numpy as jnp
import numpy as np
import scipy.signal

from pendulab.models import Model, motor_force
from pendulab.params import Params

__all__ = [
    "DiscreteFilter", "analytic_response", "difference_step", "filter_rest_state",
    "filter_step", "friction_voltage", "pendulum_rate", "quantize", "tap_velocity",
    "velocity_filter", "with_coulomb_friction",
]


def quantize(y: Any, q: Any, xp=jnp) -> Any:
    r"""An encoder or a DAC of resolution ``q``:

    .. math:: Q_q(y) = q \,\mathrm{round}(y / q), \qquad |Q_q(y) - y| \le q / 2,

    rounding half to even; ``y`` unchanged where ``q == 0`` (an exact sensor).

    Parameters
    ----------
    y
        The signal (any shape).
    q
        The resolution (units of ``y`` per count), broadcast against ``y``; ``0``: exact.
    xp
        The array namespace (``jax.numpy`` in the compiled loop, or ``numpy``).

    Returns
    -------
    array
        ``y`` on the grid of whole counts.

    >>> float(quantize(0.0123, 0.01))
    0.01
    """
    safe = xp.where(q > 0, q, 1.0)
    return xp.where(q > 0, safe * xp.round(y / safe), y)


@dataclass(frozen=True)
class DiscreteFilter:
    """State-space recursion of a SISO filter at period ``T``: ``A (2, 2)``, ``B (2,)``,
    ``C (2,)``, ``D`` scalar."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    T: float

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)``, ``D`` as a 0-d array, as :func:`filter_step` takes them."""
        return self.A, self.B, self.C, np.asarray(self.D)

    def frequency_response(self, omega: Any) -> np.ndarray:
        """``C (zI - A)^{-1} B + D`` at ``z = exp(j omega T)``, omega in rad/s."""
        out = []
        for w in np.atleast_1d(np.asarray(omega, dtype=float)):
            z = np.exp(1j * w * self.T)
            out.append(self.C @ np.linalg.solve(z * np.eye(2) - self.A, self.B) + self.D)
        return np.asarray(out)


def analytic_response(omega: Any, cutoff: float, damping: float) -> np.ndarray:
    r"""The continuous filter's frequency response,

    .. math:: H(j\omega) = \frac{\omega_c^2\, j\omega}
        {-\omega^2 + 2\zeta\omega_c\, j\omega + \omega_c^2},

    at ``omega`` (rad/s), for cut-off ``cutoff = omega_c`` (rad/s) and ``damping = zeta``.
    """
    s = 1j * np.asarray(omega, dtype=float)
    return cutoff**2 * s / (s * s + 2 * damping * cutoff * s + cutoff**2)


def velocity_filter(cutoff: float, damping: float, T: float, method: str = "bilinear"
                    ) -> DiscreteFilter:
    r"""The rig's velocity estimator, discretised at the controller period ``T``.

    The differentiating low-pass

    .. math:: H(s) = \frac{\omega_c^2 s}{s^2 + 2\zeta\omega_c s + \omega_c^2}
        \approx s \left(1 - \frac{2\zeta}{\omega_c} s\right) \quad (s \to 0),

    a derivative delayed by ``2 zeta / omega_c`` at low frequency, realised in
    controllable canonical form ``A = [[0, 1], [-wc^2, -2 zeta wc]]``, ``B = [0, 1]``,
    ``C = [0, wc^2]``, ``D = 0`` and discretised with SciPy ``cont2discrete``.

    Parameters
    ----------
    cutoff
        ``omega_c`` (rad/s).
    damping
        ``zeta``.
    T
        The sample period (s).
    method
        ``"bilinear"`` (Tustin) or ``"zoh"``.

    Returns
    -------
    DiscreteFilter
        ``w_{k+1} = A w_k + B y_k``, ``v_k = C w_k + D y_k``.
    """
    A = np.array([[0.0, 1.0], [-cutoff**2, -2.0 * damping * cutoff]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.0, cutoff**2]])
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((A, B, C, np.zeros((1, 1))), T,
                                                   method=method)
    return DiscreteFilter(np.asarray(Ad), np.asarray(Bd)[:, 0], np.asarray(Cd)[0],
                          float(np.asarray(Dd)[0, 0]), float(T))


def filter_step(w: Any, y: Any, A: Any, B: Any, C: Any, D: Any) -> tuple[Any, Any]:
    """One sample of the recursion ``v_k = C w_k + D y_k``, ``w_{k+1} = A w_k + B y_k``
    for several channels at once.

    Parameters
    ----------
    w
        The filter states, ``(channels, 2)``.
    y
        The inputs, ``(channels,)``.
    A, B, C, D
        :meth:`DiscreteFilter.arrays`.

    Returns
    -------
    tuple
        ``(w_next, v)``: the next states and the outputs ``(channels,)``.
    """
    v = w @ C + D * y
    return w @ A.T + y[:, None] * B, v


def filter_rest_state(f: DiscreteFilter, y: float) -> np.ndarray:
    """State with a constant input ``y`` held forever: ``w = (I - A)^{-1} B y`` (v = 0)."""
    return np.linalg.solve(np.eye(2) - f.A, f.B) * y


def difference_step(y_prev: Any, y: Any, T: float) -> Any:
    """Backward difference ``(y_k - y_{k-1}) / T``."""
    return (y - y_prev) / T


def pendulum_rate(p: Params) -> Any:
    r"""The pendulum's own rate about a fixed pivot (rad/s),

    .. math:: \lambda = \sqrt{m_p g l_p / J_p} = \sqrt{3 g / (4 l_p)},

    its unstable eigenvalue upright and its swing frequency hanging."""
    return (3.0 * p.g / (4.0 * p.l_p)) ** 0.5


def tap_velocity(angle: float, p: Params) -> float:
    r"""The alpha_dot jump of a tap that deflects the pendulum by ``angle`` (signed).

    Calibration from energy, on the pendulum about a fixed pivot: the kick that would swing
    the *hanging* pendulum out to ``angle`` gives it the kinetic energy of the potential
    rise ``m_p g l_p (1 - cos angle)``,

    .. math:: \tfrac12 J_p \Delta\dot\alpha^2 = m_p g l_p (1 - \cos\theta)
        \;\Rightarrow\; \Delta\dot\alpha = 2 \lambda \sin(\theta / 2),
        \quad \lambda = \sqrt{3 g / (4 l_p)}.

    For small angles ``Delta alpha_dot = lambda theta``, which is also the upright
    pendulum's unstable-mode response: starting upright with that speed, the uncontrolled
    pendulum reaches ``theta`` after ``asinh(1) / lambda`` (0.19 s on the rig). How far the
    *balanced* pendulum actually goes depends on the controller; the lab reports it (peak
    deflection per tap). 14 deg on the IP02: 1.15 rad/s.

    Parameters
    ----------
    angle
        The deflection ``theta`` (rad, signed: positive is counter-clockwise).
    p
        The nominal parameters (one set).

    Returns
    -------
    float
        ``Delta alpha_dot`` (rad/s), with the sign of ``angle``.

    >>> from pendulab.params import Params
    >>> round(tap_velocity(math.radians(14), Params()), 2)
    1.15
    """
    return math.copysign(2.0 * float(pendulum_rate(p)) * math.sin(abs(angle) / 2.0), angle)


def friction_voltage(x_dot: Any, coulomb: Any, smoothing: Any, p: Params, xp=jnp) -> Any:
    r"""Voltage equivalent of the cart's Coulomb friction ``F = -F_c tanh(x_dot / v_eps)``.

    Every force on the cart enters the lab model as the motor force does (generalized force
    on x), and at a given speed the motor force is affine in V with slope
    ``dF/dV = K_g K_t / (R_m r_mp)`` (:func:`pendulab.models.motor_force`). So the friction
    is exactly ``Delta V = F / (dF/dV)`` added to the motor voltage, downstream of the DAC
    (friction does not saturate). tanh rather than sign: a smooth band of width ``v_eps``
    keeps the fixed-step integrator stable (stiffness ``F_c / (v_eps m)``).

    Parameters
    ----------
    x_dot
        Cart velocity (m/s).
    coulomb, smoothing
        ``F_c`` (N) and ``v_eps`` (m/s).
    p
        The parameters of the motor-force relation.
    xp
        The array namespace.

    Returns
    -------
    array
        The equivalent voltage ``Delta V`` (V).
    """
    per_volt = motor_force(0.0, 1.0, p) - motor_force(0.0, 0.0, p)
    return -coulomb * xp.tanh(x_dot / smoothing) / per_volt


@cache
def with_coulomb_friction(model: Model) -> Model:
    """``model`` driven by ``V = (volts, F_c, v_eps)``: its own accelerations at the voltage
    plus :func:`friction_voltage`. No new dynamics; cached, so the compiled loop sees one
    object per base model."""
    base = model.accelerations

    def accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
        volts, coulomb, smoothing = V
        dv = friction_voltage(x_dot, coulomb, smoothing, p, xp)
        return base(x, x_dot, alpha, alpha_dot, volts + dv, p, xp)

    return Model(f"{model.name}+coulomb", accelerations,
                 f"{model.name} with Coulomb friction on the cart (virtual lab)")
