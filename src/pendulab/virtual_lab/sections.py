"""The six sections of a virtual-lab configuration, one frozen dataclass per part of the rig.

Their defaults are the Quanser IP02 facts of ``docs/rig.md``, so the
shipped ``quanser-ip02`` preset and ``LabConfig()`` are the same thing (a test checks it):

* :class:`PlantConfig` - the continuous "true" plant: model, integration step and method,
  Coulomb friction, and the perturbation of the true parameters from the nominal ones;
* :class:`LoopConfig` - controller rate and loop delay;
* :class:`SensorConfig` - encoder resolutions, velocity estimation, additive noise;
* :class:`ActuatorConfig` - voltage saturation and DAC resolution;
* :class:`SafetyConfig` - watchdog limits and the track ends;
* :class:`ProtocolConfig` - the experiment: duration, runs, seed, start, taps, recovery;
* :class:`EffectsConfig` - what a real rig has and the training models leave out:
  stiction, pivot friction, amplifier error, dead zone, encoder backlash and scale error,
  a cable, loop timing jitter (:mod:`pendulab.virtual_lab.effects`; all off by default).

:func:`parse_tap` reads the ``TIME:ANGLE<deg|rad>`` text of a :class:`Tap`. The values are
checked by :mod:`pendulab.virtual_lab.checks` when a
:class:`~pendulab.virtual_lab.config.LabConfig` is built.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

from pendulab._internal.validate import out_of_range

__all__ = [
    "CART_COUNT", "FILTER_METHODS", "PENDULUM_COUNT", "PRESETS", "SECTIONS", "STARTS",
    "TAP_CALIBRATIONS", "VELOCITY_MODES", "ActuatorConfig", "EffectsConfig", "LoopConfig",
    "PlantConfig",
    "ProtocolConfig", "SafetyConfig", "SensorConfig", "Tap", "parse_tap", "parse_taps",
]

#: Encoder resolutions of the IP02 (QUANSER-IP02.md): cart m/count, pendulum rad/count.
CART_COUNT = 22.7485e-6
PENDULUM_COUNT = 2.0 * math.pi / 4096
VELOCITY_MODES = ("filter", "difference", "exact")
FILTER_METHODS = ("bilinear", "zoh")
STARTS = ("hand-raise", "near-upright", "hanging")
TAP_CALIBRATIONS = ("energy", "closed-loop")
PRESETS = ("ideal", "quanser-ip02")


@dataclass(frozen=True)
class Tap:
    """An impulse on the pendulum at ``time`` (s) that deflects it by ``angle`` (rad,
    signed: positive is counter-clockwise, like alpha). See
    :func:`pendulab.virtual_lab.sensors.tap_velocity` for the conversion."""

    time: float
    angle: float

    def label(self) -> str:
        return f"{self.time:g}:{math.degrees(self.angle):+.3g}deg"


@dataclass(frozen=True)
class PlantConfig:
    """The true plant. Parameters: ``p = p_nominal (1 + offset + spread u)``, ``u ~ U(-1, 1)``
    drawn per run and parameter; Coulomb friction ``F = -F_c tanh(x_dot / v_eps)``."""

    model: str = "lab"
    h: float = 1e-3
    integrator: str = "rk4"
    coulomb_friction: float = 0.0
    friction_smoothing: float = 0.01
    param_offset: Mapping[str, float] = field(default_factory=dict)
    param_spread: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class LoopConfig:
    """Controller rate (Hz; its period must be a whole number of plant steps) and the loop
    delay in controller samples (the voltage computed at sample k is applied at k + delay)."""

    rate: float = 500.0
    delay: int = 1


@dataclass(frozen=True)
class SensorConfig:
    """Encoders (resolution 0: exact), velocity estimation and additive noise (std)."""

    x_resolution: float = CART_COUNT
    alpha_resolution: float = PENDULUM_COUNT
    velocity: str = "filter"
    filter_cutoff_hz: float = 10.0
    filter_damping: float = 0.9
    filter_method: str = "bilinear"
    x_noise: float = 0.0
    alpha_noise: float = 0.0


@dataclass(frozen=True)
class ActuatorConfig:
    """DAC saturation (V) and resolution (V per count; 0: continuous)."""

    voltage_limit: float = 10.0
    dac_resolution: float = 0.0


@dataclass(frozen=True)
class SafetyConfig:
    """Quanser's watchdog (on the measured signals) and the physical track ends."""

    watchdog: bool = True
    x_limit: float = 0.3
    alpha_limit: float = math.radians(20.0)
    track_limit: float = 0.4


@dataclass(frozen=True)
class ProtocolConfig:
    """The experiment (section 3.3 of the paper): see ``docs/virtual-lab.md``."""

    duration: float = 40.0
    runs: int = 5
    seed: int = 0
    start: str = "hand-raise"
    initial_box: tuple[float, float, float, float] = (0.02, 0.01, 0.03, 0.05)
    engage_angle: float = 0.05
    raise_speed: float = 0.2
    history: float = 0.5
    taps: tuple[Tap, ...] = ()
    tap_calibration: str = "energy"
    recovery_band: float = 0.02
    recovery_hold: float = 0.5


@dataclass(frozen=True)
class EffectsConfig:
    """What a real rig has and the training models leave out (``docs/virtual-lab.md``,
    "Unmodelled effects"; the equations in :mod:`pendulab.virtual_lab.effects`). Every
    default is "off"; Coulomb friction on the cart itself is ``[plant] coulomb_friction``.

    * ``stiction`` (N): the cart's breakaway force ``F_s`` of the Stribeck curve
      ``F = -(F_c + (F_s - F_c)^+ exp(-(v / v_s)^2)) tanh(v / v_eps)``; at or below
      ``[plant] coulomb_friction`` (0 by default): no peak, the curve is plain Coulomb;
      ``stribeck_velocity`` ``v_s`` (m/s).
    * ``pivot_friction`` (N m): Coulomb torque at the pendulum's pivot,
      ``-T_c tanh(alpha_dot / pivot_smoothing)`` (``pivot_smoothing`` in rad/s).
    * ``amplifier_gain`` (motor V per DAC V), ``amplifier_offset`` (V): the power
      amplifier's error, ``V_motor = gain V + offset``; ``dead_zone`` (V): no motor force
      for ``|V_motor| <= dead_zone`` (brush and gearbox friction), linear beyond.
    * ``cable_stiffness`` (N/m), ``cable_bias`` (N), ``cable_drag`` (N s/m): the cable
      that trails the cart, ``F = -k x + F_b - d x_dot``.
    * ``backlash`` (m): play of the cart encoder's pinion on the rack (the encoder follows
      the cart only once the gap is closed); ``x_scale_error`` (relative): the cart
      encoder's metres per count off by this; ``alpha_offset`` (rad): the pendulum
      encoder's zero error (the pendulum not quite at rest, hanging, when zeroed).
    * ``jitter`` (s): mean lateness of each voltage update (exponential, at most one
      controller period), the loop's timing on a computer that does not keep time exactly.
    """

    stiction: float = 0.0
    stribeck_velocity: float = 0.01
    pivot_friction: float = 0.0
    pivot_smoothing: float = 0.01
    amplifier_gain: float = 1.0
    amplifier_offset: float = 0.0
    dead_zone: float = 0.0
    cable_stiffness: float = 0.0
    cable_bias: float = 0.0
    cable_drag: float = 0.0
    backlash: float = 0.0
    x_scale_error: float = 0.0
    alpha_offset: float = 0.0
    jitter: float = 0.0


#: TOML table name -> its dataclass, in file order.
SECTIONS: dict[str, type] = {
    "plant": PlantConfig, "loop": LoopConfig, "sensors": SensorConfig,
    "actuator": ActuatorConfig, "safety": SafetyConfig, "protocol": ProtocolConfig,
    "effects": EffectsConfig,
}


_TAP = re.compile(r"^\s*([^:]+):\s*([+-]?[0-9.eE+-]+)\s*(deg|rad)\s*$")
_TAP_FORMAT = "TIME:ANGLEdeg or TIME:ANGLErad (e.g. 10:+14deg)"


def parse_tap(text: str, field: str = "--taps", where: str = "") -> Tap:
    """``TIME:ANGLE<deg|rad>``, e.g. ``10:+14deg`` or ``20:-0.24rad`` (time in s).

    ``field`` and ``where`` name the option or key in the error of a bad one.

    >>> parse_tap("10:+90deg")
    Tap(time=10.0, angle=1.5707963267948966)
    """
    m = _TAP.match(str(text))
    try:
        if not m:
            raise ValueError
        time, angle = float(m.group(1)), float(m.group(2))
    except ValueError:
        raise out_of_range(where, field, text, _TAP_FORMAT) from None
    return Tap(time, math.radians(angle) if m.group(3) == "deg" else angle)


def parse_taps(text: str, field: str = "--taps", where: str = "") -> tuple[Tap, ...]:
    """Comma-separated taps: ``10:+14deg,20:-14deg``."""
    return tuple(parse_tap(t, field, where) for t in str(text).split(",") if t.strip())
