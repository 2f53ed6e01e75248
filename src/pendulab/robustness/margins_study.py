"""Margins of several controllers on several loop variants: the API behind
``pendulab margins``.

A variant is the continuous loop, the sampled loop at the control period ``T`` (ZOH,
exact velocities, no delay), or the sampled loop with the rig's extra delay samples and/or
its velocity filter, the settings of a virtual-lab :class:`~pendulab.virtual_lab.config.LabConfig`
(rate, ``[sensors]`` filter cut-off, damping and method). The discrete plant is the exact
ZOH of the linearization (``plant = "zoh"``) or the Jacobian of one period of the lab's own
integrator (``plant = "lab"``: its ``[plant] integrator`` and step ``h``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from pendulab._internal.validate import (
    check_choice,
    check_integer,
    check_number,
    out_of_range,
)
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.models import get_model
from pendulab.params import Params
from pendulab.robustness.loop import (
    Loop,
    PolicyLinearization,
    continuous_loop,
    discrete_loop,
    integrator_map,
    linearize_policy,
)
from pendulab.robustness.margins import Margins, margins

__all__ = ["MAX_CONTROLLERS", "MAX_MARGIN_DELAY", "MAX_RATE", "PLANTS", "ControllerMargins",
           "controller_margins", "loop_variants"]

#: Most delay samples of a margins variant (each is a state; the search solves one
#: system of that size per grid frequency).
MAX_MARGIN_DELAY = 100
#: Highest control rate (Hz) of a discrete variant.
MAX_RATE = 100_000.0
#: Lowest: the upright pendulum's unstable pole is near 6 rad/s, so a loop slower than 1 Hz
#: holds its voltage longer than the pendulum takes to fall; periods of hours overflow the
#: zero-order hold's matrix exponential.
MIN_RATE = 1.0
#: Most controllers in one call.
MAX_CONTROLLERS = 64
#: Discrete plants: the exact ZOH of the linearization, or the lab integrator's period map.
PLANTS = ("zoh", "lab")


@dataclass(frozen=True)
class ControllerMargins:
    """One controller on one loop variant: its linearization, the loop and the margins."""

    name: str
    linearization: PolicyLinearization
    loop: Loop
    margins: Margins


def loop_variants(K, model, params: Params | None, config, *, discrete: bool = False,
                  rate: float | None = None, delay: int | None = None,
                  velocity_filter: bool = False, plant: str = "zoh") -> list[Loop]:
    """The loops asked for: continuous always; ``discrete`` adds the sampled loop; a
    ``delay`` or ``velocity_filter`` adds the sampled loop with them.

    Parameters
    ----------
    K
        The policy's Jacobian ``K_pol`` (4,).
    model, params
        The plant (any registered model) and its parameters.
    config
        A LabConfig (or preset name / TOML path) for the rate and the filter settings.
    discrete, rate, delay, velocity_filter, plant
        As described above; ``rate`` (Hz) overrides the config's ``[loop] rate``.
    """
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.sensors import velocity_filter as make_filter

    plant = check_choice("margins", "plant", plant, PLANTS)
    cont = continuous_loop(model, params, K)
    loops = [cont]
    if not (discrete or delay is not None or velocity_filter):
        return loops
    cfg = load_config(config)
    hz = cfg.loop.rate if rate is None else check_number(
        "margins", "rate", rate, low=MIN_RATE, high=MAX_RATE, unit="Hz")
    T = 1.0 / hz
    phi = None
    if plant == "lab":
        phi = integrator_map(model, params, T, cfg.plant.h, cfg.plant.integrator)
    if discrete:
        loops.append(discrete_loop(cont.A, cont.B, K, T, plant=phi))
    if delay is not None or velocity_filter:
        n = 0 if delay is None else check_integer("margins", "delay", delay, low=0,
                                                  high=MAX_MARGIN_DELAY)
        se = cfg.sensors
        if velocity_filter and se.filter_cutoff_hz >= hz / 2:
            raise out_of_range("margins", "rate", hz, f"({2 * se.filter_cutoff_hz:g}, "
                               f"{MAX_RATE:g}] Hz with the filter: above twice its cut-off "
                               f"{se.filter_cutoff_hz:g} Hz")
        filt = make_filter(2 * math.pi * se.filter_cutoff_hz, se.filter_damping, T,
                           se.filter_method) if velocity_filter else None
        loops.append(discrete_loop(cont.A, cont.B, K, T, delay=n, plant=phi,
                                   velocity="filter" if velocity_filter else "exact",
                                   filt=filt))
    return loops


def controller_margins(controllers: Mapping[str, Policy], model="lab",
                       params: Params | None = None, config="quanser-ip02",
                       **variants) -> list[ControllerMargins]:
    """Margins of every controller on every variant of :func:`loop_variants`.

    Parameters
    ----------
    controllers
        Name -> :class:`~pendulab.controllers.Policy` (at most :data:`MAX_CONTROLLERS`).
    model, params, config
        The plant, its parameters and the virtual-lab settings of the discrete variants.
    **variants
        ``discrete``, ``rate``, ``delay``, ``velocity_filter``, ``plant``.

    Returns
    -------
    list
        One :class:`ControllerMargins` per controller and variant, controllers in order.
    """
    if not controllers:
        raise PendulabError("margins: give at least one controller")
    if len(controllers) > MAX_CONTROLLERS:
        raise PendulabError(f"margins: {len(controllers)} controllers is out of range: "
                            f"allowed at most {MAX_CONTROLLERS}")
    get_model(model)
    out = []
    for name, policy in controllers.items():
        lin = linearize_policy(policy, name=name)
        for loop in loop_variants(lin.K, model, params, config, **variants):
            out.append(ControllerMargins(name, lin, loop, margins(loop)))
    return out
