"""Validation of a virtual-lab configuration, one function per TOML section.

Every check goes through :mod:`pendulab._internal.validate`, so a bad value is the one-line
:class:`~pendulab.errors.PendulabError` of the whole package, with ``where`` naming the
file or preset and the section::

    rig.toml [loop]: delay = -1 is out of range: allowed an integer in [0, 1000]

Sections depend on each other in file order (the loop rate on the plant step, the filter
cut-off on the rate, the engage angle on the watchdog limit, ...), so
:func:`check_sections` checks them in that order and hands each what it needs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from pendulab._internal.validate import (
    check_bool,
    check_choice,
    check_integer,
    check_keys,
    check_number,
    out_of_range,
)
from pendulab.integrators import INTEGRATORS
from pendulab.models import MODELS
from pendulab.params import NAMES as PARAM_NAMES
from pendulab.params import SPECS as PARAM_SPECS
from pendulab.simulation import steps_in, whole_steps
from pendulab.virtual_lab.sections import (
    FILTER_METHODS,
    SECTIONS,
    STARTS,
    TAP_CALIBRATIONS,
    VELOCITY_MODES,
    ActuatorConfig,
    EffectsConfig,
    LoopConfig,
    PlantConfig,
    ProtocolConfig,
    SafetyConfig,
    SensorConfig,
    Tap,
    parse_tap,
)

__all__ = [
    "PIVOT_MODELS", "check_actuator", "check_effects", "check_loop", "check_plant",
    "check_protocol", "check_safety", "check_section", "check_sections", "check_sensors",
    "check_taps",
]


def check_section(source: str, name: str, values: Any) -> Mapping[str, Any]:
    """``values`` is a table of keys of section ``name`` (a typo is not silently ignored)."""
    check_keys(source, {name: None}, SECTIONS)
    if not isinstance(values, Mapping):
        raise out_of_range(source, f"[{name}]", values, "a table")
    check_keys(f"{source} [{name}]", values, [f.name for f in dataclasses.fields(SECTIONS[name])])
    return values


def _param_table(where: str, key: str, table: Any, low: float, high: float
                 ) -> dict[str, float]:
    """A table ``{ name = relative value }`` of parameter names, values in ``[low, high)``."""
    if not isinstance(table, Mapping):
        raise out_of_range(where, key, table, "a table of parameter names, e.g. { B_c = 0.2 }")
    check_keys(f"{where} {key}", table, PARAM_NAMES)
    return {k: check_number(where, f"{key}.{k}", v, low=low, high=high, high_open=True,
                            unit="(relative)") for k, v in table.items()}


def _check_true_params(where: str, offset: Mapping[str, float],
                       spread: Mapping[str, float]) -> None:
    """``1 + offset - spread``, the smallest factor a draw can give, keeps every parameter
    in its domain (``> 0``, or ``>= 0`` where zero is allowed)."""
    for name in sorted(set(offset) | set(spread)):
        low = 1.0 + offset.get(name, 0.0) - spread.get(name, 0.0)
        zero_ok = PARAM_SPECS[name].allow_zero
        if low < 0 or (low == 0 and not zero_ok):
            raise out_of_range(
                where, f"param_offset.{name}", offset.get(name, 0.0),
                f"1 + param_offset - param_spread {'>= 0' if zero_ok else '> 0'} "
                f"(param_spread.{name} = {spread.get(name, 0.0):g}; else the true {name} "
                f"can be {'negative' if low < 0 else 'zero'})")


def check_plant(pl: PlantConfig, where: str) -> PlantConfig:
    """``[plant]``: a registered model and integrator, ``0 < h <= 0.1`` s, friction, and
    parameter offsets/spreads that keep every true parameter in its domain."""
    check_choice(where, "model", pl.model, MODELS)
    check_choice(where, "integrator", pl.integrator, INTEGRATORS)
    h = check_number(where, "h", pl.h, low=0.0, high=0.1, low_open=True, unit="s")
    offset = _param_table(where, "param_offset", pl.param_offset, -1.0, 10.0)
    spread = _param_table(where, "param_spread", pl.param_spread, 0.0, 1.0)
    _check_true_params(where, offset, spread)
    return PlantConfig(
        pl.model, h, pl.integrator,
        check_number(where, "coulomb_friction", pl.coulomb_friction, low=0.0, high=100.0,
                     unit="N"),
        check_number(where, "friction_smoothing", pl.friction_smoothing, low=0.0, high=1.0,
                     low_open=True, unit="m/s"), offset, spread)


def check_loop(loop: LoopConfig, h: float, where: str) -> LoopConfig:
    """``[loop]``: a rate whose period is a whole number of plant steps ``h``, a delay of
    0 to 1000 samples."""
    rate = check_number(where, "rate", loop.rate, low=0.0, high=1.0 / h * (1 + 1e-12),
                        low_open=True, unit=f"Hz (at most 1/h = {1.0 / h:g} Hz, the plant rate)")
    sub = steps_in(1.0 / rate, h)
    if sub < 1 or abs(sub * h * rate - 1.0) > 1e-9:
        raise out_of_range(where, "rate", rate, f"a rate whose period 1/rate is a whole "
                           f"number of plant steps h = {h:g} s")
    return LoopConfig(rate, check_integer(where, "delay", loop.delay, low=0, high=1000))


def check_sensors(se: SensorConfig, rate: float, where: str) -> SensorConfig:
    """``[sensors]``: encoder resolutions, the velocity estimate (a filter cut-off below
    the Nyquist rate ``rate / 2``) and the noise."""
    nyquist = rate / 2.0
    return SensorConfig(
        check_number(where, "x_resolution", se.x_resolution, low=0.0, high=0.01, unit="m"),
        check_number(where, "alpha_resolution", se.alpha_resolution, low=0.0, high=0.1,
                     unit="rad"),
        check_choice(where, "velocity", se.velocity, VELOCITY_MODES),
        check_number(where, "filter_cutoff_hz", se.filter_cutoff_hz, low=0.0, high=nyquist,
                     low_open=True, high_open=True,
                     unit=f"Hz (below the Nyquist rate {nyquist:g} Hz)"),
        check_number(where, "filter_damping", se.filter_damping, low=0.0, high=10.0,
                     low_open=True),
        check_choice(where, "filter_method", se.filter_method, FILTER_METHODS),
        check_number(where, "x_noise", se.x_noise, low=0.0, high=0.01, unit="m"),
        check_number(where, "alpha_noise", se.alpha_noise, low=0.0, high=0.1, unit="rad"))


def check_actuator(ac: ActuatorConfig, where: str) -> ActuatorConfig:
    """``[actuator]``: the saturation and a DAC resolution no coarser than it."""
    limit = check_number(where, "voltage_limit", ac.voltage_limit, low=0.0, high=100.0,
                         low_open=True, unit="V")
    return ActuatorConfig(limit, check_number(where, "dac_resolution", ac.dac_resolution,
                                              low=0.0, high=limit, unit="V"))


def check_safety(sa: SafetyConfig, where: str) -> SafetyConfig:
    """``[safety]``: the watchdog switch and limits (``x_limit`` inside the track)."""
    watchdog = check_bool(where, "watchdog", sa.watchdog)
    track = check_number(where, "track_limit", sa.track_limit, low=0.0, high=10.0,
                         low_open=True, unit="m")
    return SafetyConfig(
        watchdog, check_number(where, "x_limit", sa.x_limit, low=0.0, high=track,
                               low_open=True, unit="m (at most track_limit)"),
        check_number(where, "alpha_limit", sa.alpha_limit, low=0.0, high=math.pi,
                     low_open=True, unit="rad"), track)


def check_taps(taps: Any, duration: float, where: str) -> tuple[Tap, ...]:
    """Taps (a :class:`Tap` or its ``TIME:ANGLE<deg|rad>`` text) at ``0 <= time < duration``
    with ``0 < |angle| <= pi/2``, sorted by time."""
    if isinstance(taps, str) or not isinstance(taps, list | tuple):
        raise out_of_range(where, "taps", taps, 'a list of taps like "10:+14deg"')
    out = []
    for i, tap in enumerate(taps):
        t = tap if isinstance(tap, Tap) else parse_tap(tap, f"taps[{i}]", where)
        time = check_number(where, f"taps[{i}].time", t.time, low=0.0, high=duration,
                            high_open=True, unit="s (within the run)")
        angle = check_number(where, f"taps[{i}].angle", t.angle, low=-math.pi / 2,
                             high=math.pi / 2, unit="rad")
        if angle == 0.0:
            raise out_of_range(where, f"taps[{i}].angle", angle,
                               "a nonzero angle in [-pi/2, pi/2] rad")
        out.append(Tap(time, angle))
    return tuple(sorted(out, key=lambda t: t.time))


def _check_start(pr: ProtocolConfig, alpha_limit: float, where: str
                 ) -> tuple[str, tuple[float, ...], float]:
    """(start, initial_box, engage_angle): a near-upright box inside the engage angle."""
    start = check_choice(where, "start", pr.start, STARTS)
    box = pr.initial_box
    if isinstance(box, str) or not isinstance(box, list | tuple) or len(box) != 4:
        raise out_of_range(where, "initial_box", box, "4 half-widths (x, x_dot, alpha, "
                           "alpha_dot)")
    box = tuple(check_number(where, f"initial_box[{i}]", b, low=0.0, high=1.0)
                for i, b in enumerate(box))
    engage = check_number(where, "engage_angle", pr.engage_angle, low=0.0, high=alpha_limit,
                          low_open=True, unit="rad (at most alpha_limit)")
    if start == "near-upright" and box[2] > engage:
        raise out_of_range(where, "initial_box[2]", box[2], f"[0, engage_angle = "
                           f"{engage:g}] rad: the near-upright start engages the "
                           "controller at |alpha| <= engage_angle")
    return start, box, engage


def check_protocol(pr: ProtocolConfig, rate: float, alpha_limit: float, where: str
                   ) -> ProtocolConfig:
    """``[protocol]``: a duration of whole controller periods, runs, seed, start, taps and
    the recovery test."""
    duration = check_number(where, "duration", pr.duration, low=0.0, high=3600.0,
                            low_open=True, unit="s")
    whole_steps(where, "duration", duration, 1.0 / rate, "the controller period 1/rate")
    start, box, engage = _check_start(pr, alpha_limit, where)
    return ProtocolConfig(
        duration, check_integer(where, "runs", pr.runs, low=1, high=10_000),
        check_integer(where, "seed", pr.seed, low=0, high=2**31 - 1), start, box, engage,
        check_number(where, "raise_speed", pr.raise_speed, low=0.0, high=10.0, unit="rad/s"),
        check_number(where, "history", pr.history, low=0.0, high=10.0, unit="s"),
        check_taps(pr.taps, duration, where),
        check_choice(where, "tap_calibration", pr.tap_calibration, TAP_CALIBRATIONS),
        check_number(where, "recovery_band", pr.recovery_band, low=0.0, high=math.pi,
                     low_open=True, unit="rad"),
        check_number(where, "recovery_hold", pr.recovery_hold, low=0.0, high=duration,
                     unit="s"))


#: Models whose pivot has the hinge damping ``B_p`` that pivot friction rides on.
PIVOT_MODELS = ("lab", "lab-as-printed")


def check_effects(e: EffectsConfig, plant: PlantConfig, rate: float, where: str
                  ) -> EffectsConfig:
    """``[effects]``: each effect within a physical range (a ``stiction`` at or below the
    cart's Coulomb friction is no Stribeck peak); pivot friction only on a model with
    hinge damping; a mean timing jitter of at most one controller period."""
    def num(key: str, low: float, high: float, unit: str, **kw: Any) -> float:
        return check_number(where, key, getattr(e, key), low=low, high=high, unit=unit, **kw)

    stiction = num("stiction", 0.0, 100.0, "N")
    pivot = num("pivot_friction", 0.0, 1.0, "N m")
    if pivot > 0 and plant.model not in PIVOT_MODELS:
        raise out_of_range(where, "pivot_friction", pivot, f"0 with [plant] model = "
                           f"{plant.model!r} (it has no hinge damping B_p to carry it; "
                           f"models with one: {', '.join(PIVOT_MODELS)})")
    period = 1.0 / rate
    return EffectsConfig(
        stiction, num("stribeck_velocity", 0.0, 1.0, "m/s", low_open=True), pivot,
        num("pivot_smoothing", 0.0, 10.0, "rad/s", low_open=True),
        num("amplifier_gain", 0.0, 10.0, "(motor V per DAC V)", low_open=True),
        num("amplifier_offset", -5.0, 5.0, "V"), num("dead_zone", 0.0, 10.0, "V"),
        num("cable_stiffness", 0.0, 1000.0, "N/m"), num("cable_bias", -100.0, 100.0, "N"),
        num("cable_drag", 0.0, 100.0, "N s/m"), num("backlash", 0.0, 0.01, "m"),
        num("x_scale_error", -0.5, 0.5, "(relative)"),
        num("alpha_offset", -0.1, 0.1, "rad"),
        num("jitter", 0.0, period * (1 + 1e-12),
            f"s (the mean lateness, at most the controller period {period:g} s)"))


def check_sections(cfg: Any, source: str) -> dict[str, Any]:
    """Every section of a :class:`~pendulab.virtual_lab.config.LabConfig` checked and
    normalised (floats, tuples, sorted taps): section name -> its checked dataclass.
    ``source`` names the file or preset (``"rig.toml"``, ``"preset ideal"``)."""
    for key in ("name", "description"):
        if not isinstance(getattr(cfg, key), str):
            raise out_of_range(source, key, getattr(cfg, key), "a string")

    def where(section: str) -> str:
        return f"{source} [{section}]"

    plant = check_plant(cfg.plant, where("plant"))
    loop = check_loop(cfg.loop, plant.h, where("loop"))
    safety = check_safety(cfg.safety, where("safety"))
    return {"plant": plant, "loop": loop,
            "sensors": check_sensors(cfg.sensors, loop.rate, where("sensors")),
            "actuator": check_actuator(cfg.actuator, where("actuator")), "safety": safety,
            "protocol": check_protocol(cfg.protocol, loop.rate, safety.alpha_limit,
                                       where("protocol")),
            "effects": check_effects(cfg.effects, plant, loop.rate, where("effects"))}
