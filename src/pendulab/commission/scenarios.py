r"""Plants the fit cannot tell from the rig: the scenarios that design and certification
run the protocol on.

A scenario is one rig, as a lab configuration (:class:`~pendulab.virtual_lab.config.LabConfig`
of the ``quanser-ip02`` preset with its own ``[plant]`` and ``[effects]``), drawn from what
the commissioning knows:

* the **fitted** parameters (and extra, ``F_c``) jointly from the fit's sampling
  distribution: :math:`\log p \sim N(\log \hat p, \Sigma)`, ``Sigma`` the cluster-robust
  covariance of :math:`\log p` (the sandwich with the segments as clusters; its standard
  deviations are the half-widths of :attr:`pendulab.sysid.run.FitResult.interval_robust`
  over 1.96, its correlation ``fit.json``'s ``correlation_robust``). Jointly, because the
  data tie the fitted parameters together (a weaker motor with more friction does not
  explain a chirp that a stronger motor with more friction, or a weaker one with less,
  does: ``K_t`` and ``F_c`` correlate at about 0.5 in a hanging chirp's fit), and
  independent draws put the certification on plants the data rule out. Not
  independently uniform over each 95 % interval (stop 40's method, with which the
  benchmark's first results were judged: docs/commission.md), and not the adequacy
  check's widened interval: at its cap of 50 x on every hidden development rig, it made
  the certification refuse rigs the controller survives;
* every **other** parameter uniformly in the plausible-uncertainty table's box around the
  nominal value (``robustness/uncertainty.toml``), except those a fitted one stands for
  (:data:`ABSORBED`): the fitted ``K_t`` is the motor's force per volt
  ``K_g K_t / (R_m r_mp)`` (and scales the back-EMF with it), the fitted ``B_c`` the
  cart's whole viscous damping, back-EMF ``K_g^2 K_t K_m / (R_m r_mp^2)`` included; drawing
  ``R_m`` or ``K_m`` again would count their uncertainty twice;
* every **unmodelled effect** that the fit does not stand for uniformly in its documented
  plausible range (:data:`pendulab.virtual_lab.unknown.EFFECTS`): stiction above the
  fitted Coulomb level, the pivot's friction, the amplifier's offset, the cable's pull,
  encoder play, scale and zero errors, timing jitter. Those a fitted value stands for
  (:data:`ABSORBED_EFFECTS`) stay off: the fitted ``K_t`` is the force per volt the
  amplifier's gain is part of, the fitted ``B_c`` the viscous drag the cable's is part
  of, the fitted ``F_c`` the constant opposing force the motor's dead zone acts as while
  the cart moves.

The effect ranges are the ones the hidden rigs are drawn from, so on hidden rigs the
scenarios cover the effects by construction; a real rig's effects may lie outside them
(docs/commission.md says so). The parameters are the fit's and the table's, not the hidden
rigs' distribution. Scenario ``i`` of a stream draws from
``numpy.random.default_rng([STREAM, stream, seed, i])``: the same scenarios for every
candidate (paired), independent between the design's and the certification's streams.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pendulab.params import NAMES, Params
from pendulab.sysid.fit import Z95
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.sections import PENDULUM_COUNT
from pendulab.virtual_lab.unknown import EFFECTS

__all__ = [
    "CERTIFY",
    "DESIGN",
    "STREAM",
    "FitSummary",
    "Scenario",
    "draw_scenarios",
    "protocol_config",
    "training_randomization",
]

#: The first word of the scenarios' seeds ("com" in ASCII), apart from every other stream.
STREAM = 0x636F6D
#: The two streams: the design's choice and the certification's (fresh) plants.
DESIGN, CERTIFY = 1, 2

#: The parameters a fitted one stands for (module docstring): kept at their nominal values
#: when it is fitted.
ABSORBED: dict[str, tuple[str, ...]] = {"K_t": ("R_m", "K_g", "r_mp"), "B_c": ("K_m",)}

#: The effects a fitted value stands for (module docstring), and their "off" value.
ABSORBED_EFFECTS: dict[str, dict[str, float]] = {
    "K_t": {"amplifier_gain": 1.0}, "B_c": {"cable_drag": 0.0}, "F_c": {"dead_zone": 0.0}}

#: The largest true value a scenario takes, as a multiple of the nominal one (the virtual
#: lab takes relative offsets below 10): an interval can reach past it where the data
#: hardly tell a parameter (the hinge's damping).
MAX_FACTOR = 10.0

#: ``[plant] friction_smoothing`` of a scenario (m/s): the fit's friction law
#: (:data:`pendulab.sysid.problem.FRICTION_SMOOTHING`).
SMOOTHING = 0.005


@dataclass(frozen=True)
class FitSummary:
    """What the design and the certification use of a fit: the nominal parameters with the
    fitted ones in place, each fitted name's 95 % interval (cluster-robust, symmetric in
    ``log p`` about the estimate) and their correlation (of ``log p``, cluster-robust; a
    mapping of name pairs, absent pairs uncorrelated)."""

    params: Params
    intervals: Mapping[str, tuple[float, float]]
    coulomb: float = 0.0
    correlation: Mapping[tuple[str, str], float] = field(default_factory=dict)

    @classmethod
    def from_fit_json(cls, doc: Mapping[str, Any], nominal: Params) -> FitSummary:
        """From ``fit.json`` (:func:`pendulab.sysid.report.fit_document`)."""
        fitted = doc["fitted"]
        values = {n: float(r["value"]) for n, r in fitted.items() if n in NAMES}
        intervals = {n: tuple(float(v) for v in (r.get("ci95_robust") or r["ci95"]))
                     for n, r in fitted.items()}
        coulomb = float(doc.get("effects", {}).get("F_c", {}).get("value", 0.0))
        corr = doc.get("correlation_robust") or {"names": [], "matrix": []}
        names = list(corr["names"])
        correlation = {(a, b): float(corr["matrix"][i][j]) for i, a in enumerate(names)
                       for j, b in enumerate(names) if i != j}
        return cls(nominal.replace(**values), intervals, coulomb, correlation)

    def joint(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """The fitted names whose interval is above 0 and has a width (the others are
        drawn as :func:`draw_scenarios` says), the centre of ``log p`` and the Cholesky
        factor of its covariance (a half-width is
        :data:`pendulab.sysid.fit.Z95` standard deviations; a correlation matrix that
        rounding left indefinite is moved to the nearest positive definite one)."""
        names = tuple(n for n, (lo, hi) in self.intervals.items() if 0 < lo < hi)
        lo, hi = (np.log([self.intervals[n][k] for n in names]) for k in (0, 1))
        sd = (hi - lo) / (2.0 * Z95)
        C = np.eye(len(names))
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                if i != j:
                    C[i, j] = self.correlation.get((a, b), self.correlation.get((b, a), 0.0))
        w, U = np.linalg.eigh(0.5 * (C + C.T))
        C = (U * np.maximum(w, 1e-9)) @ U.T
        return names, 0.5 * (lo + hi), np.linalg.cholesky(C * np.outer(sd, sd))


@dataclass(frozen=True)
class Scenario:
    """One drawn rig: relative parameter offsets from the nominal, Coulomb friction (N)
    and ``[effects]`` values."""

    offsets: Mapping[str, float]
    coulomb: float
    effects: Mapping[str, float]


def _draw(rng: np.random.Generator, fit: FitSummary, nominal: Params,
          box: Mapping[str, tuple[float, float]]) -> Scenario:
    names, centre, L = fit.joint()
    drawn = dict(zip(names, np.exp(centre + L @ rng.standard_normal(len(names))),
                     strict=True))
    for name, (lo, hi) in fit.intervals.items():     # from 0 (no log scale), or a point
        if name not in drawn:
            drawn[name] = float(rng.uniform(lo, hi))
    offsets = {}
    fixed = {a for name in fit.intervals for a in ABSORBED.get(name, ())}
    for name in NAMES:
        base = float(getattr(nominal, name))
        if name in fit.intervals:
            value = min(float(drawn[name]), MAX_FACTOR * base)
        else:
            lo, hi = (0.0, 0.0) if name in fixed else box.get(name, (0.0, 0.0))
            value = float(getattr(fit.params, name)) * (1.0 + float(rng.uniform(lo, hi)))
        offsets[name] = value / base - 1.0
    coulomb = float(drawn["F_c"]) if "F_c" in fit.intervals else fit.coulomb
    effects: dict[str, float] = {}
    off = {k: v for name in fit.intervals for k, v in ABSORBED_EFFECTS.get(name, {}).items()}
    for r in EFFECTS:
        if r.key == "coulomb_friction":
            continue
        value = float(rng.uniform(r.low, r.high))   # drawn even when off: the same stream
        if r.key in off:
            effects[r.key] = off[r.key]
            continue
        if r.key == "stiction":
            value *= coulomb
        elif r.key == "alpha_offset":
            value *= PENDULUM_COUNT
        effects[r.key] = value
    return Scenario(offsets, coulomb, effects)


def training_randomization(fit: FitSummary, box: Mapping[str, tuple[float, float]]
                           ) -> dict[str, list[float]]:
    r"""What the fit knows as a training run's ``randomize`` table around ``fit.params``
    (:class:`pendulab.train.config.TrainConfig`: relative ``[low, high]``,
    :math:`p = \hat p (1 + \delta)`): a fitted parameter over its cluster-robust 95 %
    interval, :math:`\delta \in [p_{lo} / \hat p - 1, p_{hi} / \hat p - 1]` (within the
    training's bounds, -0.95 and :data:`MAX_FACTOR` - 1), every other parameter over the
    plausible box except those a fitted one stands for, as :func:`draw_scenarios` draws
    them. The unmodelled effects are not in the training model; the design and the
    certification judge them."""
    fixed = {a for name in fit.intervals for a in ABSORBED.get(name, ())}
    out: dict[str, list[float]] = {}
    for name in NAMES:
        value = float(getattr(fit.params, name))
        if name in fit.intervals:
            lo, hi = fit.intervals[name]
            out[name] = [min(max(lo / value - 1.0, -0.95), 0.0),
                         max(min(hi / value - 1.0, MAX_FACTOR - 1.0), 0.0)]
        elif name not in fixed and name in box and box[name] != (0.0, 0.0):
            out[name] = [float(box[name][0]), float(box[name][1])]
    return out


def draw_scenarios(fit: FitSummary, nominal: Params, box: Mapping[str, tuple[float, float]],
                   n: int, seed: int, stream: int) -> list[Scenario]:
    """``n`` scenarios of ``stream`` (:data:`DESIGN` or :data:`CERTIFY`) with ``seed``;
    ``box``: the plausible relative range of every parameter the fit did not identify."""
    return [_draw(np.random.default_rng([STREAM, stream, int(seed), i]), fit, nominal, box)
            for i in range(n)]


def protocol_config(scenario: Scenario | None, *, runs: int, duration: float,
                    taps: Sequence[str], seed: int, base: str | LabConfig = "quanser-ip02"
                    ) -> LabConfig:
    """The protocol (hand-raise start, energy-calibrated taps) on ``scenario``'s rig, or on
    ``base`` itself where ``scenario`` is None (the deployment on a virtual board)."""
    cfg = load_config(base)
    protocol = {"runs": runs, "duration": duration, "seed": seed, "taps": list(taps),
                "tap_calibration": "energy", "start": "hand-raise"}
    if scenario is None:
        return cfg.replace("commission", protocol=protocol)
    plant = {"param_offset": {k: v for k, v in scenario.offsets.items() if v != 0.0},
             "param_spread": {}, "coulomb_friction": scenario.coulomb,
             "friction_smoothing": SMOOTHING}
    return cfg.replace("commission scenario", protocol=protocol, plant=plant,
                       effects=dict(scenario.effects))
