"""Taps: how hard each push is (calibration) and when it lands (controller samples).

A tap is an instantaneous jump of ``alpha_dot`` at the first controller sample at or
after its time. Its size comes from the nominal parameters, so it is the same push
whatever the run's true parameters: by energy (:func:`~pendulab.virtual_lab.sensors.
tap_velocity`, the same for every controller) or per controller in closed loop
(:func:`closed_loop_tap_velocity`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.models import Model
from pendulab.params import Params
from pendulab.simulation import simulate
from pendulab.virtual_lab.config import LabConfig
from pendulab.virtual_lab.sensors import tap_velocity

__all__ = ["CALIBRATION_WINDOW", "closed_loop_tap_velocity", "guard_tap", "loop_safety_filter",
           "tap_impulses", "tap_samples", "tap_velocities"]

#: Seconds after a tap within which the closed-loop calibration looks for the peak.
CALIBRATION_WINDOW = 2.0


def _peaks(controller: Policy, model: str | Model, p: Params, sign: float,
           w: np.ndarray) -> np.ndarray:
    """Peak ``sign * alpha`` within the window after each jump ``sign * w`` from rest."""
    z0 = np.zeros((len(w), 4))
    z0[:, 3] = sign * w
    tr = simulate(model, controller, z0, CALIBRATION_WINDOW, p, check_finite=False)
    return np.max(np.where(np.isfinite(tr.z[..., 2]), sign * tr.z[..., 2], np.inf), axis=1)


def closed_loop_tap_velocity(controller: Policy, angle: float, p: Params,
                             model: str | Model = "lab") -> float:
    """The alpha_dot jump after which ``controller`` lets the pendulum reach ``angle``.

    In the training simulation (:func:`pendulab.simulation.simulate`: nominal ``model``,
    semi-implicit Euler at 100 Hz, exact state) from upright at rest, the smallest jump
    ``w`` with ``max_{t <= 2 s} sign(theta) alpha(t) >= |theta|``
    (:data:`CALIBRATION_WINDOW`): the tap an experimenter gives to see that deflection.
    Solved on a grid: 33 geometric candidates from 1/16 to 4096 times the energy
    calibration (:func:`~pendulab.virtual_lab.sensors.tap_velocity`) bracket it, three
    rounds of 33 linear candidates narrow it (relative resolution ~3e-5); the peak grows
    with the jump.

    Parameters
    ----------
    controller
        The controller being tested.
    angle
        The deflection ``theta`` (rad, signed).
    p
        The nominal parameters (one set).
    model
        The training-simulation model.

    Returns
    -------
    float
        The signed jump (rad/s), the sign of ``angle``.
    """
    sign, target = math.copysign(1.0, angle), abs(angle)
    if _peaks(controller, model, p, sign, np.zeros(1))[0] >= target:
        raise PendulabError(f"tap calibration: the controller lets the pendulum reach "
                            f"{math.degrees(target):.3g} deg without any tap (it does not hold "
                            "the upright pendulum at rest in the training simulation); use "
                            "[protocol] tap_calibration = \"energy\"")
    grid = abs(tap_velocity(angle, p)) * np.geomspace(1 / 16, 4096, 33)
    pk = _peaks(controller, model, p, sign, grid)
    k = int(np.argmax(pk >= target))
    if pk[k] < target:
        raise PendulabError(f"tap calibration: no alpha_dot jump up to {grid[-1]:.3g} rad/s "
                            f"deflects the pendulum by {math.degrees(target):.3g} deg")
    lo, hi = (0.0 if k == 0 else grid[k - 1]), grid[k]
    for _ in range(3):
        grid = np.linspace(lo, hi, 33)
        k = int(np.argmax(_peaks(controller, model, p, sign, grid) >= target))
        lo, hi = grid[max(k - 1, 0)], grid[k]
    return sign * float(hi)


def tap_velocities(cfg: LabConfig, nominal: Params, controller: Policy | None = None
                   ) -> tuple[float, ...]:
    """The alpha_dot jump of every tap of ``cfg`` (rad/s), calibrated with the nominal
    parameters: by energy (:func:`~pendulab.virtual_lab.sensors.tap_velocity`) or, with
    ``tap_calibration = "closed-loop"``, for ``controller``
    (:func:`closed_loop_tap_velocity`)."""
    pr = cfg.protocol
    if pr.tap_calibration == "energy":
        return tuple(tap_velocity(tap.angle, nominal) for tap in pr.taps)
    if controller is None:
        raise PendulabError("tap calibration: closed-loop needs the controller")
    return tuple(closed_loop_tap_velocity(controller, tap.angle, nominal, cfg.plant.model)
                 for tap in pr.taps)


def tap_impulses(cfg: LabConfig, kicks: Sequence[float]) -> np.ndarray:
    """``(n_samples,)`` alpha_dot jumps: tap ``i`` adds ``kicks[i]`` at the first controller
    sample at or after its time, ``k = ceil(t_i / T)``, just before the encoders are read
    (so with exact state the controller reacts at once, as in the calibration
    simulation)."""
    out = np.zeros(cfg.n_samples)
    for k, kick in zip(tap_samples(cfg), kicks, strict=True):
        out[k] += kick
    return out


def tap_samples(cfg: LabConfig) -> list[int]:
    """The controller sample each tap of ``cfg`` lands on, ``k = ceil(t_i / T)`` (the last
    sample for a tap at or after the run's end): where :func:`tap_impulses` applies it
    and the run log marks it."""
    return [min(math.ceil(tap.time / cfg.period - 1e-9), cfg.n_samples - 1)
            for tap in cfg.protocol.taps]


def guard_tap(p: Params | None = None) -> float:
    """The alpha_dot jump (rad/s) of the tap a safety filter keeps survivable: the
    paper's protocol tap, :data:`pendulab.safety.GUARD_TAP_DEG`, energy-calibrated on the
    nominal parameters ``p`` (default: the paper's table)."""
    from pendulab.safety import GUARD_TAP_DEG

    return tap_velocity(math.radians(GUARD_TAP_DEG), Params() if p is None else p)


def loop_safety_filter(controller, p: Params | None, period: float, x_limit: float,
                       alpha_limit: float, model: str | Model = "lab"):
    """``controller`` behind the safety filter (:func:`pendulab.safety.safety_filter`)
    designed on ``model`` with ``p`` for a loop of ``period`` s inside a watchdog of
    ``x_limit`` m and ``alpha_limit`` rad (the soft limits inside it,
    :func:`pendulab.mpc.soft_limits`), guarding :func:`guard_tap`: the one filter of
    ``--safety-filter``, the commissioning and the comparison."""
    from pendulab.mpc import soft_limits
    from pendulab.safety import safety_filter

    x_max, alpha_max = soft_limits(x_limit, alpha_limit)
    return safety_filter(controller, model, p, period=period, x_max=x_max,
                         alpha_max=alpha_max, tap=guard_tap(p))
