r"""The virtual lab's disturbance and friction pieces; the sensing chain itself (encoders,
velocity filter, delay) is :mod:`pendulab.sensing`, re-exported here, the one copy that
the virtual lab and the REINFORCE kernel both run.

* :func:`tap_velocity` - the alpha_dot impulse of a tap that deflects the pendulum by a
  given angle.
* :func:`friction_voltage` - unmodelled Coulomb friction on the cart, expressed as the
  equivalent voltage so that it enters through the model's own motor-force relation
  (:mod:`pendulab.models`, where system identification fits it too).
"""

from __future__ import annotations

from pendulab.models import friction_voltage, with_coulomb_friction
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
