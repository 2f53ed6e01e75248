r"""The rig's sensing and actuation chain, written once for every closed loop that has it:
the virtual lab (:mod:`pendulab.virtual_lab.kernel`) and the REINFORCE kernel with the
rig's sensors in the loop (:mod:`pendulab.train.reinforce`).

* :func:`quantize` - an encoder or a DAC, ``q round(y / q)`` (error at most ``q / 2``).
* :func:`velocity_filter` - the rig's velocity estimator, the differentiating low-pass

  .. math:: H(s) = \frac{\omega_c^2 s}{s^2 + 2\zeta\omega_c s + \omega_c^2},

  discretised once on the host at the controller period ``T`` (SciPy ``cont2discrete``,
  bilinear/Tustin by default, or zero-order hold) into a state-space recursion
  ``w_{k+1} = A w_k + B y_k``, ``v_k = C w_k + D y_k`` that :func:`filter_step` runs inside
  the compiled loop. At low frequency ``H(s) ~ s (1 - 2 zeta s / w_c)``: a derivative
  delayed by ``2 zeta / w_c`` (29 ms for the rig's 10 Hz, 0.9).
* :func:`warm_filter` - the filter's state after a history of linear motion (the hand
  that brings the pendulum up before the controller engages).
* :func:`difference_step` - plain backward difference ``(y_k - y_{k-1}) / T``.
* :func:`delay_push` - a FIFO of ``d`` controller samples (the loop's delay).
* :func:`tap_velocity` - the alpha_dot impulse of a tap that deflects the pendulum by a
  given angle (the disturbance of the tap protocol).

Pure functions on arrays (``jax.numpy``; :func:`quantize` also NumPy); the velocity filter
is designed on the host with NumPy/SciPy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from pendulab.params import Params

__all__ = ["DiscreteFilter", "analytic_response", "delay_push", "difference_step",
           "estimate_lag", "filter_rest_state", "filter_step", "pendulum_rate", "quantize",
           "tap_velocity", "velocity_filter", "warm_filter"]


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

    def lag(self, omega: float) -> float:
        r"""How late a velocity estimate is at ``omega`` (rad/s), against the exact
        derivative ``j omega``: ``tau = (pi/2 - arg H(e^{j omega T})) / omega`` (s); about
        ``2 zeta / omega_c`` at low frequency (29 ms for the rig's 10 Hz, 0.9)."""
        w = float(omega)
        if not (w > 0 and math.isfinite(w)):
            raise ValueError(f"omega = {omega!r}: allowed > 0 (rad/s)")
        phase = float(np.angle(self.frequency_response(w)[0]))
        return (math.pi / 2 - phase) / w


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
    for several channels (and any trailing batch axes) at once.

    Written out element by element rather than as matrix products, so that the same
    function serves the virtual lab (per-run scalars under ``jax.vmap``: ``w`` of shape
    ``(channels, 2)``) and the REINFORCE kernel (lanes on the last axis: ``w`` of shape
    ``(channels, 2, lanes)``).

    Parameters
    ----------
    w
        The filter states, ``(channels, 2, *batch)``.
    y
        The inputs, ``(channels, *batch)``.
    A, B, C, D
        :meth:`DiscreteFilter.arrays`.

    Returns
    -------
    tuple
        ``(w_next, v)``: the next states and the outputs ``(channels, *batch)``.
    """
    w0, w1 = w[:, 0], w[:, 1]
    v = (w0 * C[0] + w1 * C[1]) + D * y
    n0 = (w0 * A[0, 0] + w1 * A[0, 1]) + y * B[0]
    n1 = (w0 * A[1, 0] + w1 * A[1, 1]) + y * B[1]
    return jnp.stack([n0, n1], axis=1), v


def filter_rest_state(f: DiscreteFilter, y: float) -> np.ndarray:
    """State with a constant input ``y`` held forever: ``w = (I - A)^{-1} B y`` (v = 0)."""
    return np.linalg.solve(np.eye(2) - f.A, f.B) * y


def difference_step(y_prev: Any, y: Any, T: float) -> Any:
    """Backward difference ``(y_k - y_{k-1}) / T``."""
    return (y - y_prev) / T


def warm_filter(pos0: Any, vel0: Any, q: Any, rest: Any, filt: tuple, n_hist: int,
                T: float) -> tuple[Any, Any]:
    r"""The filter's state after ``n_hist`` samples of linear motion ending at ``pos0``.

    The estimator sees the positions :math:`y_j = Q_q(p_0 + v_0 t_j)`,
    :math:`t_j = -(n - j) T` for :math:`j = 0 \dots n - 1`, starting from rest at
    :math:`y_0` (:func:`filter_rest_state`): after half a second of it the estimate is
    close to :math:`v_0`, as on a rig where a hand raised the pendulum.

    Parameters
    ----------
    pos0, vel0
        Positions and velocities of the channels at engagement, ``(channels, *batch)``.
    q
        The encoders' resolutions, broadcast against ``pos0``.
    rest
        :func:`filter_rest_state` for ``y = 1`` (shape ``(2,)``).
    filt
        :meth:`DiscreteFilter.arrays`.
    n_hist, T
        Samples of history (0: at rest at ``pos0``) and the sample period (s).

    Returns
    -------
    tuple
        ``(w, y_last)``: the filter state ``(channels, 2, *batch)`` and the last measured
        positions (the previous sample of a backward difference).
    """
    ts = -(n_hist - jnp.arange(n_hist)) * T
    ts = ts.reshape((n_hist,) + (1,) * jnp.ndim(pos0))
    y_hist = quantize(pos0[None] + vel0[None] * ts, q)
    y_first = y_hist[0] if n_hist else quantize(pos0, q)
    rest = jnp.asarray(rest).reshape((1, 2) + (1,) * (jnp.ndim(pos0) - 1))
    w0 = y_first[:, None] * rest
    w0 = jax.lax.scan(lambda w, y: (filter_step(w, y, *filt)[0], None), w0, y_hist)[0]
    return w0, (y_hist[-1] if n_hist else y_first)


def delay_push(buf: Any, u: Any) -> tuple[Any, Any]:
    """A FIFO of ``d = len(buf)`` samples: returns ``(u_{k-d}, buffer)``; ``u`` itself
    when ``d = 0``. The buffer starts at zeros (0 V before the first output arrives)."""
    if buf.shape[0] == 0:
        return u, buf
    return buf[0], jnp.concatenate([buf[1:], u[None]])


def pendulum_rate(p: Params) -> Any:
    r"""The pendulum's own rate about a fixed pivot (rad/s),

    .. math:: \lambda = \sqrt{m_p g l_p / J_p} = \sqrt{3 g / (4 l_p)},

    its unstable eigenvalue upright and its swing frequency hanging."""
    return (3.0 * p.g / (4.0 * p.l_p)) ** 0.5


def estimate_lag(velocity: str, T: float, p: Params, cutoff: float = 0.0,
                 damping: float = 0.0, method: str = "bilinear") -> float:
    r"""How late a loop's velocity estimate is at the pendulum's own frequency (s):
    ``"filter"``, :meth:`DiscreteFilter.lag` of :func:`velocity_filter` (``cutoff`` in
    rad/s) at :func:`pendulum_rate` (29 ms for the rig's 10 Hz, 0.9); ``"difference"``,
    the backward difference's ``T / 2``; ``"exact"``, 0.

    What a law that reads energy from the estimate needs (the swing-up,
    :mod:`pendulab.swingup.energy`): the velocity belongs to the angle ``lag`` earlier."""
    if velocity == "filter":
        return velocity_filter(cutoff, damping, T, method).lag(float(pendulum_rate(p)))
    if velocity == "difference":
        return 0.5 * T
    if velocity == "exact":
        return 0.0
    raise ValueError(f"velocity = {velocity!r}: allowed filter, difference or exact")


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
