r"""The virtual lab's disturbance and friction pieces; the sensing chain itself (encoders,
velocity filter, delay) is :mod:`pendulab.sensing`, re-exported here, the one copy that
the virtual lab and the REINFORCE kernel both run.

* :func:`tap_velocity` - the alpha_dot impulse of a tap that deflects the pendulum by a
  given angle.
* :func:`friction_voltage` - unmodelled Coulomb friction on the cart, expressed as the
  equivalent voltage so that it enters through the model's own motor-force relation.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import jax.numpy as jnp

from pendulab.models import Model, motor_force
from pendulab.params import Params
from pendulab.sensing import (
    DiscreteFilter,
    analytic_response,
    difference_step,
    filter_rest_state,
    filter_step,
    pendulum_rate,
    quantize,
    tap_velocity,
    velocity_filter,
)

__all__ = [
    "DiscreteFilter", "analytic_response", "difference_step", "filter_rest_state",
    "filter_step", "friction_voltage", "pendulum_rate", "quantize", "tap_velocity",
    "velocity_filter", "with_coulomb_friction",
]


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
