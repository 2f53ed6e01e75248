r"""Rigs nobody has seen: ``unknown:SEED``, a virtual IP02 drawn from a fixed, documented
distribution over the parameters and every unmodelled effect (``docs/virtual-lab.md``,
"Rigs nobody has seen").

A user, a test and a benchmark rehearse on such a rig blind: ``pendulab lab --preset
unknown:7`` and ``pendulab rig --board virtual:unknown:7`` run it, and their files name
it without its values (``config.toml`` says ``base = "unknown:7"``; the run logs have no
true-state columns) unless ``--reveal`` is given. Every run of a protocol is on the same
rig (no ``param_spread``): a rig is one machine.

The distribution is :data:`PARAMETERS` and :data:`EFFECTS`, drawn in that order by
``numpy.random.default_rng([STREAM, VERSION, seed])`` after the cart's configuration (with
its extra weight, probability 3/4, or without). It was fixed, with the commissioning
benchmark's seeds, before any controller was judged on it; a change to it is a new
:data:`VERSION`, never an edit that makes a result pass.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from pendulab._internal.validate import out_of_range
from pendulab.params import Params
from pendulab.virtual_lab.sections import PENDULUM_COUNT

__all__ = ["EFFECTS", "PARAMETERS", "PREFIX", "STREAM", "VERSION", "WITHOUT_WEIGHT", "Range",
           "is_unknown", "parse_unknown", "true_parameters", "unknown_sections"]

PREFIX = "unknown:"
#: The distribution's version: part of every draw's seed and of the rig's description.
VERSION = 1
#: The first word of the draws' seed (``"unk"`` in ASCII), apart from every other stream.
STREAM = 0x756E6B
#: The cart without its extra weight (QUANSER-IP02.md): 0.57 kg and B_c 4.3 instead of
#: 0.94 kg and 5.4, as factors of the table's values; and its probability.
WITHOUT_WEIGHT = {"m_c": 0.57 / 0.94, "B_c": 4.3 / 5.4}
WITHOUT_WEIGHT_PROBABILITY = 0.25


@dataclass(frozen=True)
class Range:
    """``key`` of ``[section]`` drawn uniformly in ``[low, high]`` (``unit``), and why."""

    section: str
    key: str
    low: float
    high: float
    unit: str
    reason: str


#: The true parameters: relative offsets from the table (on the cart's configuration).
PARAMETERS: tuple[Range, ...] = (
    Range("param_offset", "m_c", -0.03, 0.03, "relative", "weighed; screws, bearings"),
    Range("param_offset", "m_p", -0.10, 0.10, "relative",
          "another pendulum, or one with an added bob or sensor"),
    Range("param_offset", "l_p", -0.10, 0.10, "relative",
          "another pendulum, or a centre of mass moved by an added part"),
    Range("param_offset", "g", -0.001, 0.001, "relative", "local gravity"),
    Range("param_offset", "r_mp", -0.01, 0.01, "relative", "machined pinion, wear"),
    Range("param_offset", "R_m", -0.15, 0.15, "relative",
          "data sheet +/-10 %, copper warms ~0.4 %/K"),
    Range("param_offset", "B_p", -0.5, 1.0, "relative",
          "numerically estimated (paper); a dry or dirty bearing damps more"),
    Range("param_offset", "B_c", -0.5, 0.5, "relative", "numerically estimated (paper)"),
    Range("param_offset", "K_g", -0.01, 0.01, "relative", "tooth counts; pitch"),
    Range("param_offset", "K_m", -0.10, 0.10, "relative", "data sheet"),
    Range("param_offset", "K_t", -0.10, 0.10, "relative", "data sheet"),
    Range("param_offset", "J_m", -0.20, 0.20, "relative",
          "data sheet rotor only; the gears' share not included"),
)

#: The unmodelled effects (``[plant] coulomb_friction`` and ``[effects]``).
EFFECTS: tuple[Range, ...] = (
    Range("plant", "coulomb_friction", 0.2, 1.5, "N",
          "a cart on a steel rail with plain bushings: 0.1-1 V of motor voltage "
          "(x 1.72 N/V) before it slides"),
    Range("effects", "stiction", 1.0, 1.6, "x coulomb_friction",
          "breakaway above sliding friction, typically 10-60 % for dry contacts"),
    Range("effects", "stribeck_velocity", 0.005, 0.05, "m/s",
          "the speed over which the breakaway force decays (Stribeck curve)"),
    Range("effects", "pivot_friction", 0.0, 1e-3, "N m",
          "ball-bearing hinge; 1e-3 N m is the gravity torque at 0.08 deg"),
    Range("effects", "amplifier_gain", 0.95, 1.05, "V/V",
          "VoltPAQ gain 1 within a few %"),
    Range("effects", "amplifier_offset", -0.05, 0.05, "V", "DAC and amplifier offset"),
    Range("effects", "dead_zone", 0.0, 0.3, "V", "brush and gearbox friction of the motor"),
    Range("effects", "cable_stiffness", 0.0, 1.0, "N/m",
          "the motor and encoder cables trailing the cart"),
    Range("effects", "cable_bias", -0.2, 0.2, "N", "the cable's rest point off centre"),
    Range("effects", "cable_drag", 0.0, 0.5, "N s/m", "the cable dragged along the bench"),
    Range("effects", "backlash", 0.0, 1.5e-4, "m",
          "play of the encoder pinion on the rack, up to ~6.6 counts"),
    Range("effects", "x_scale_error", -0.015, 0.015, "relative",
          "a public IP02 driver measures 2.302e-5 m/count against the nominal 2.275e-5 "
          "(+1.2 %)"),
    Range("effects", "alpha_offset", -2.0, 2.0, "counts",
          "the hanging pendulum not quite at rest when the encoders are zeroed"),
    Range("effects", "jitter", 0.0, 2e-4, "s",
          "mean lateness of the voltage update on a general-purpose computer (10 % of "
          "the 2 ms period at most)"),
)

#: ``[plant] friction_smoothing`` of a hidden rig (m/s): narrow enough that the friction
#: is 96 % of its level at 1 cm/s, wide enough for the 1 ms RK4 step.
SMOOTHING = 0.005

_NAME = re.compile(r"^unknown:(\d{1,10})$")


def is_unknown(name: Any) -> bool:
    """Whether ``name`` is of the form ``unknown:SEED`` (valid or not)."""
    return isinstance(name, str) and name.startswith(PREFIX)


def parse_unknown(name: str, field: str = "--preset", where: str = "") -> int:
    """The seed of ``unknown:SEED`` (an integer in ``[0, 2**31 - 1]``), or one line."""
    m = _NAME.match(str(name).strip())
    if not m or int(m.group(1)) > 2**31 - 1:
        raise out_of_range(where, field, name, "unknown:SEED with SEED an integer in "
                           "[0, 2147483647] (a hidden rig, e.g. unknown:7)")
    return int(m.group(1))


def unknown_sections(seed: int) -> dict[str, Any]:
    """The hidden rig ``unknown:SEED`` in the lab configuration's TOML layout (the
    sections it changes from ``quanser-ip02``): its name, description, ``[plant]`` with
    the true parameters' offsets and Coulomb friction, and ``[effects]``."""
    rng = np.random.default_rng([STREAM, VERSION, int(seed)])
    light = bool(rng.random() < WITHOUT_WEIGHT_PROBABILITY)
    offsets = {}
    for r in PARAMETERS:
        base = WITHOUT_WEIGHT.get(r.key, 1.0) if light else 1.0
        offsets[r.key] = base * (1.0 + float(rng.uniform(r.low, r.high))) - 1.0
    plant: dict[str, Any] = {"param_offset": offsets, "param_spread": {},
                             "friction_smoothing": SMOOTHING}
    effects: dict[str, Any] = {}
    for r in EFFECTS:
        value = float(rng.uniform(r.low, r.high))
        if r.key == "coulomb_friction":
            plant[r.key] = value
        elif r.key == "stiction":
            effects[r.key] = value * plant["coulomb_friction"]
        elif r.key == "alpha_offset":
            effects[r.key] = value * PENDULUM_COUNT
        else:
            effects[r.key] = value
    return {"name": f"{PREFIX}{seed}",
            "description": f"a hidden IP02 drawn from pendulab's unknown-rig distribution "
                           f"v{VERSION}; its values stay hidden without --reveal",
            "plant": plant, "effects": effects}


def true_parameters(seed: int, nominal: Params | None = None) -> Params:
    """The hidden rig ``unknown:SEED``'s true parameters, ``p = p_nominal (1 + offset)``
    (those the lab's runs take: no spread), around ``nominal`` (default: the paper's table).

    What ``--reveal`` shows, for a benchmark's diagnostics once its judgement is recorded;
    nothing that commissions or judges a rig may call it."""
    base = Params() if nominal is None else nominal
    offsets = unknown_sections(seed)["plant"]["param_offset"]
    return base.replace(**{k: float(getattr(base, k)) * (1.0 + float(v))
                           for k, v in offsets.items()})
