r"""The rig's loop as commissioning designs for it: the velocity filter the controller is
deployed with, its margins on the fitted plant, the tap bound (what any controller's loop
can reach), and a closed-loop tuning of a linear controller's gains on scenarios drawn
from the fit.

The velocity estimate is part of the controller, not of the rig: a real board runs the
rig file's ``[filter]`` (``pendulab rig``), which deployment sets to the commissioning's
``cutoff_hz``; a virtual board's ``[sensors] filter_cutoff_hz`` is set the same way, and
so is every scenario's, so the design, the certification and the deployment judge the one
loop that runs.

:func:`tune_gains` searches the four gains of ``V = w z`` (a Policy of one linear layer)
for the least cart travel in the protocol, by Nelder-Mead on their logarithms (the signs
stay the LQR's), on scenarios whose watchdog is widened to :data:`TUNE_X_LIMIT` so that
the travel grades past the real watchdog:

.. math:: J(w) = \max_r \hat x_r + \tfrac15 \operatorname{mean}_r \hat x_r, \qquad
          \hat x_r = \begin{cases} \max_t |x_r(t)| & \text{run } r \text{ survived} \\
          0.4 + (T - t_{fail}) / T & \text{else} \end{cases}

The worst run leads (the protocol is 5/5 or nothing), the mean breaks its ties; a failed
run costs more than any surviving one and less the later it fails. Why a search and not
another LQR weight: on the development rigs the friction and the filter's lag cost the LQR
about 2 and 2.5 cm of its travel after a tap, and the gains that win them back are not an
LQR's of any weights within 7-10 % (docs/commission.md). Off by default
(``CommissionConfig.tune``): tuned on two design scenarios the gains did not carry over to
the development rigs (they fit those two), where the 60 Hz filter alone did.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from pendulab import lqr
from pendulab.commission.scenarios import Scenario, protocol_config
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.virtual_lab.config import LabConfig

__all__ = ["LQR_REACH", "LQR_REACH_CUTOFF_HZ", "MIN_DISK_MARGIN", "PROTOCOL_TAP_DEG",
           "TUNE_AFTER_TAP", "TUNE_STEP", "TUNE_X_LIMIT", "compensation_volts",
           "linear_gains", "loop_margins", "lqr_candidate",
           "scenario_lab", "tap_bound_on", "travel_cost", "tune_gains", "with_filter"]

#: The least disk margin (symmetric, Seiler et al. 2020) of a deployable controller in the
#: rig's sampled loop (one sample of delay, the velocity filter) on the fitted plant: the
#: loop stays stable for simultaneous gain changes within [0.82, 1.22] and phase changes
#: within +/-11 deg (the amplifier's and the fit's gain error, the timing jitter's lag).
#: A controller the linear loop calls unstable can still pass the protocol in the lab,
#: held in a limit cycle by the saturation and the friction: that is not a controller to
#: deploy.
MIN_DISK_MARGIN = 0.2

#: The protocol's tap (:data:`pendulab.commission.config.PROTOCOL_TAPS`: +/-14 deg).
PROTOCOL_TAP_DEG = 14.0
#: The tap bound's least travel (m) up to which one of the design's LQR candidates
#: (:data:`~pendulab.commission.config.DEFAULT_CANDIDATES`) designed on a hidden rig's true
#: parameters survived the protocol 5/5 on every rig measured, and from which none did,
#: with the velocity filter at :data:`LQR_REACH_CUTOFF_HZ` (64 rigs, docs/commission.md;
#: at the rig's 10 Hz the default LQR alone reached (0.212, 0.242)). A rig between is a
#: coin toss for the LQR family.
LQR_REACH = (0.242, 0.251)
#: The velocity filter (Hz) :data:`LQR_REACH` was measured with (commissioning's default).
LQR_REACH_CUTOFF_HZ = 60.0

#: The tuning's watchdog (m): inside the track's end (0.4 m), past the real one (0.3 m).
TUNE_X_LIMIT = 0.39
#: The tuning's first step in each log gain (a 35 % change: the LQR's gains on the
#: development rigs moved 10-30 %).
TUNE_STEP = 0.3
#: The tuning's runs end this long (s) after the protocol's last tap: a tap is caught or
#: lost within about a second, so the rest of the 40 s would only cost time.
TUNE_AFTER_TAP = 2.0


def with_filter(cfg: LabConfig, cutoff_hz: float) -> LabConfig:
    """``cfg`` with the velocity filter at ``cutoff_hz`` (Hz)."""
    return cfg.replace(cfg.name, sensors={"filter_cutoff_hz": float(cutoff_hz)})


def scenario_lab(scenario: Scenario | None, *, runs: int, duration: float,
                 taps: Sequence[str], seed: int, cutoff_hz: float,
                 base: str | LabConfig = "quanser-ip02", x_limit: float | None = None
                 ) -> LabConfig:
    """The protocol on ``scenario`` (:func:`.scenarios.protocol_config`) with the
    controller's velocity filter, and the watchdog at ``x_limit`` where given."""
    cfg = with_filter(protocol_config(scenario, runs=runs, duration=duration, taps=taps,
                                      seed=seed, base=base), cutoff_hz)
    return cfg if x_limit is None else cfg.replace(cfg.name, safety={"x_limit": x_limit})


def loop_margins(policy: Policy, params: Params, cutoff_hz: float) -> dict[str, Any]:
    """Gain, phase, delay and disk margins of the rig's loop on the fitted plant: sampled
    at 500 Hz with one sample of delay and the velocity filter at ``cutoff_hz``
    (:func:`pendulab.robustness.margins_study.loop_variants`). Of a Coulomb-compensated
    policy, its linear part's (:func:`pendulab.lqr.linear_part`): the linear plant
    has neither the friction nor its compensation, and the compensation's slope at rest
    (``V_c / v_0``) is outweighed by the friction's own there."""
    from pendulab._internal.stagefiles import finite_or_none
    from pendulab.robustness.loop import linearize_policy
    from pendulab.robustness.margins import is_stable, margins
    from pendulab.robustness.margins_study import loop_variants
    from pendulab.virtual_lab.config import load_config

    K = linearize_policy(lqr.linear_part(policy), name="controller").K
    lab = with_filter(load_config("quanser-ip02"), cutoff_hz)
    loop = loop_variants(K, "lab", params, lab, delay=1, velocity_filter=True)[-1]
    stable = is_stable(loop)
    g = margins(loop)
    return {"loop": loop.variant, "stable": bool(stable), "cutoff_hz": float(cutoff_hz),
            "k_low": finite_or_none(g.k_low), "k_high": finite_or_none(g.k_high),
            "pm_deg": finite_or_none(g.pm_deg), "delay_s": finite_or_none(g.delay_s),
            "disk_alpha": finite_or_none(g.disk_alpha)}


def compensation_volts(coulomb: float, params: Params, fraction: float) -> float:
    """The voltage whose motor force is ``fraction`` of the Coulomb friction ``coulomb``
    (N) on ``params`` (:func:`pendulab.models.force_voltage`): what the LQR candidates
    compensate (0 where the fit has no friction)."""
    from pendulab.models import force_voltage

    return max(0.0, float(fraction) * float(force_voltage(coulomb, params)))


def lqr_candidate(params: Params, q: Sequence[float], volts: float, velocity: float
                  ) -> Policy | None:
    """The LQR of weights ``q = (q_x, q_x_dot, q_alpha, q_alpha_dot, R)`` on ``params``
    with ``volts`` of Coulomb friction compensated from the cart speed ``velocity`` (m/s)
    on (:func:`pendulab.lqr.coulomb_compensated`; plain where ``volts`` is 0), or
    None where the LQR has no solution."""
    try:
        policy = lqr.design("lab", params, Q=list(q[:4]), R=q[4])
    except PendulabError:
        return None
    if volts <= 0.0:
        return policy
    return lqr.coulomb_compensated(policy.metadata["K"], volts, velocity,
                               voltage_limit=policy.voltage_limit, metadata=policy.metadata)


def linear_gains(policy: Policy) -> np.ndarray:
    """The four gains ``w`` of a policy ``V = w z`` (one linear layer, no bias)."""
    ws, bs = policy.weights, policy.biases
    if len(ws) != 1 or np.shape(ws[0]) != (1, 4) or np.any(np.asarray(bs[0]) != 0):
        raise PendulabError("commission: only a linear controller V = w z (one layer, no "
                            "bias) has gains to tune")
    return np.asarray(ws[0], dtype=float).reshape(4) * float(policy.output_scale)


def _linear(w: np.ndarray, voltage_limit: float, metadata: dict[str, Any]) -> Policy:
    return Policy([np.asarray(w, dtype=float).reshape(1, 4)], [np.zeros(1)], ["none"],
                  output_scale=1.0, voltage_limit=voltage_limit, metadata=metadata)


def travel_cost(runs: Sequence[Any], duration: float) -> float:
    """:math:`J` of the module docstring over the runs' metrics
    (:class:`pendulab.virtual_lab.metrics.RunMetrics`)."""
    x = np.array([m.max_abs_x if m.survived else 0.4 + (duration - m.fail_time) / duration
                  for m in runs], dtype=float)
    if not np.all(np.isfinite(x)):
        raise PendulabError("commission: a tuning run's travel is not finite")
    return float(x.max() + 0.2 * x.mean())


def tune_gains(policy: Policy, labs: Sequence[LabConfig], nominal: Params,
               evaluations: int, callback: Callable[[int, float], None] | None = None
               ) -> tuple[Policy, dict[str, Any]]:
    """``policy``'s gains tuned for the least :math:`J` over the protocol on ``labs``
    (scenarios with the controller's filter and the tuning's watchdog,
    :func:`scenario_lab`), by at most ``evaluations`` Nelder-Mead evaluations (scipy) from
    the policy itself; ``callback(k, J)`` after each. Returns the tuned policy and the
    search's record (the gains before and after, :math:`J` of each)."""
    from scipy.optimize import minimize

    from pendulab.virtual_lab.lab import run_lab

    w0 = linear_gains(policy)
    count = [0]

    def cost(s: np.ndarray) -> float:
        candidate = _linear(w0 * np.exp(s), policy.voltage_limit, {})
        runs = [m for lab in labs for m in run_lab(candidate, lab, nominal).metrics]
        value = travel_cost(runs, labs[0].protocol.duration)
        count[0] += 1
        if callback is not None:
            callback(count[0], value)
        return value

    j0 = cost(np.zeros(4))
    res = minimize(cost, np.zeros(4), method="Nelder-Mead",
                   options={"maxfev": max(int(evaluations) - 1, 1), "xatol": 1e-3,
                            "fatol": 1e-4,
                            "initial_simplex": np.vstack([np.zeros(4),
                                                          TUNE_STEP * np.eye(4)])})
    better = bool(res.fun < j0)
    w = w0 * np.exp(res.x) if better else w0
    record = {"gains_from": w0.tolist(), "gains": w.tolist(), "cost_from": j0,
              "cost": float(min(res.fun, j0)), "evaluations": count[0],
              "improved": better}
    return _linear(w, policy.voltage_limit, {"tuned": record}), record


def tap_bound_on(params: Params, nominal: Params | None = None, voltage_limit: float = 10.0
                 ) -> dict[str, Any]:
    """The tap bound on ``params`` (:func:`pendulab.robustness.tap_bound.min_peak_travel`):
    the least peak cart travel with which any voltage sequence within ``voltage_limit``
    recovers the protocol's energy tap (exact state, no delay: a bound for every
    controller), beside the watchdog and :data:`LQR_REACH`. The tap's alpha_dot jump is
    calibrated on ``nominal`` (default: the table), as the protocol's
    (:func:`pendulab.virtual_lab.taps.tap_velocities`): the same on every rig, so a longer
    pendulum meets a larger tap in its own energy (14.7 deg at 10 % longer)."""
    from pendulab._internal.stagefiles import finite_or_none
    from pendulab.robustness.tap_bound import BoundSettings, min_peak_travel
    from pendulab.sensing import tap_velocity

    kick = float(tap_velocity(math.radians(PROTOCOL_TAP_DEG),
                              Params() if nominal is None else nominal))
    s = BoundSettings(params=params, voltage_limit=voltage_limit)
    tr = min_peak_travel(kick, s)
    return {"travel_m": finite_or_none(tr.value) if tr.recovered else None,
            "x_limit": s.x_limit, "tap_deg": PROTOCOL_TAP_DEG, "kick_rad_s": kick,
            "lqr_reach_m": list(LQR_REACH), "lqr_reach_cutoff_hz": LQR_REACH_CUTOFF_HZ}
