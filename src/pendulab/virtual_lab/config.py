"""Configuration of the virtual lab: dataclasses, TOML presets and their validation.

A :class:`LabConfig` has six sections, one per part of the rig, each a frozen dataclass
whose defaults are the Quanser IP02 facts of ``shared/reference/QUANSER-IP02.md`` (so the
shipped ``quanser-ip02`` preset and ``LabConfig()`` are the same thing; a test checks it):

* :class:`PlantConfig` - the continuous "true" plant: model, integration step and method,
  Coulomb friction, and the perturbation of the true parameters from the nominal ones;
* :class:`LoopConfig` - controller rate and loop delay;
* :class:`SensorConfig` - encoder resolutions, velocity estimation, additive noise;
* :class:`ActuatorConfig` - voltage saturation and DAC resolution;
* :class:`SafetyConfig` - watchdog limits and the track ends;
* :class:`ProtocolConfig` - the experiment: duration, runs, seed, start, taps, recovery.

Presets are TOML files in ``pendulab/virtual_lab/presets`` (``ideal``, ``quanser-ip02``); a user
file has the same schema. Any key left out of a user file takes the value of its ``base``
preset (``base = "ideal"``; default ``quanser-ip02``). Every value is validated when a
config is built (:meth:`LabConfig.validated`); a bad one is a single-line
:class:`~pendulab.errors.PendulabError` naming ``[section] key`` and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from pendulab.errors import PendulabError
from pendulab.params import NAMES as PARAM_NAMES
from pendulab.params import SPECS as PARAM_SPECS

#: Encoder resolutions of the IP02 (QUANSER-IP02.md): cart m/count, pendulum rad/count.
CART_COUNT = 22.7485e-6
PENDULUM_COUNT = 2.0 * math.pi / 4096
VELOCITY_MODES = ("filter", "difference", "exact")
FILTER_METHODS = ("bilinear", "zoh")
STARTS = ("hand-raise", "near-upright")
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


SECTIONS: dict[str, type] = {
    "plant": PlantConfig, "loop": LoopConfig, "sensors": SensorConfig,
    "actuator": ActuatorConfig, "safety": SafetyConfig, "protocol": ProtocolConfig,
}


@dataclass(frozen=True)
class LabConfig:
    """The whole virtual lab. ``LabConfig()`` is the ``quanser-ip02`` preset."""

    name: str = "quanser-ip02"
    description: str = "Quanser IP02 with the long pendulum, as in QUANSER-IP02.md"
    plant: PlantConfig = field(default_factory=PlantConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)

    @property
    def period(self) -> float:
        """Controller period T = 1 / rate (s)."""
        return 1.0 / self.loop.rate

    @property
    def substeps(self) -> int:
        """Plant steps per controller period."""
        return round(self.period / self.plant.h)

    @property
    def n_samples(self) -> int:
        """Controller samples in one run."""
        return round(self.protocol.duration * self.loop.rate)

    def replace(self, source: str = "config", **sections: Mapping[str, Any]) -> LabConfig:
        """A validated copy with fields changed, e.g. ``replace(loop={"delay": 2})``."""
        changes = {}
        for name, values in sections.items():
            if name not in SECTIONS:
                raise PendulabError(f"{source}: unknown section [{name}]: allowed "
                                    f"{', '.join(SECTIONS)}")
            _no_unknown(source, name, values, SECTIONS[name])
            changes[name] = dataclasses.replace(getattr(self, name), **values)
        return dataclasses.replace(self, **changes).validated(source)

    def validated(self, source: str = "config") -> LabConfig:
        """This config with every field checked and normalised (floats, tuples)."""
        return _validate(self, source)

    def to_dict(self) -> dict[str, Any]:
        """The TOML layout: name, description and one table per section."""
        out: dict[str, Any] = {"name": self.name, "description": self.description}
        for name in SECTIONS:
            sec = dataclasses.asdict(getattr(self, name))
            if name == "protocol":
                sec["initial_box"] = list(sec["initial_box"])
                sec["taps"] = [f"{t.time!r}:{t.angle!r}rad" for t in getattr(self, name).taps]
            if name == "plant":
                sec["param_offset"] = dict(sec["param_offset"])
                sec["param_spread"] = dict(sec["param_spread"])
            out[name] = sec
        return out

    def to_toml(self, path: str | Path) -> None:
        """Write atomically, as a preset file that :func:`load_config` reads back equal."""
        import tomli_w

        from pendulab._internal.io import atomic_write_text

        header = ("# pendulab virtual-lab configuration (SI units: m, rad, s, V, N; rates "
                  "in Hz)\n# schema: docs/virtual-lab.md\n\n")
        atomic_write_text(path, header + tomli_w.dumps(self.to_dict()))


# -- parsing -------------------------------------------------------------------------------
_TAP = re.compile(r"^\s*([^:]+):\s*([+-]?[0-9.eE+-]+)\s*(deg|rad)\s*$")


def parse_tap(text: str, where: str = "--taps") -> Tap:
    """``TIME:ANGLE<deg|rad>``, e.g. ``10:+14deg`` or ``20:-0.24rad`` (time in s)."""
    m = _TAP.match(str(text))
    if not m:
        raise PendulabError(f"{where}: tap {text!r} must be TIME:ANGLEdeg or TIME:ANGLErad "
                            "(e.g. 10:+14deg)")
    try:
        time, angle = float(m.group(1)), float(m.group(2))
    except ValueError:
        raise PendulabError(f"{where}: tap {text!r}: time and angle must be numbers") from None
    return Tap(time, math.radians(angle) if m.group(3) == "deg" else angle)


def parse_taps(text: str, where: str = "--taps") -> tuple[Tap, ...]:
    """Comma-separated taps: ``10:+14deg,20:-14deg``."""
    return tuple(parse_tap(t, where) for t in str(text).split(",") if t.strip())


def _no_unknown(source: str, section: str, values: Mapping[str, Any], cls: type) -> None:
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise PendulabError(f"{source}: unknown key [{section}] {unknown[0]}: allowed "
                            f"{', '.join(names)}")


def from_mapping(data: Mapping[str, Any], source: str = "config") -> LabConfig:
    """Build a validated config from the TOML layout (missing keys: the base preset)."""
    if not isinstance(data, Mapping):
        raise PendulabError(f"{source}: expected a table")
    top = {"name", "description", "base", *SECTIONS}
    unknown = sorted(set(data) - top)
    if unknown:
        raise PendulabError(f"{source}: unknown key {unknown[0]!r}: allowed "
                            f"{', '.join(sorted(top))}")
    base_name = data.get("base", "quanser-ip02")
    if base_name not in PRESETS:
        raise PendulabError(f"{source}: base = {base_name!r} is not a preset: choose one "
                            f"of {', '.join(PRESETS)}")
    # LabConfig() *is* quanser-ip02 (a test checks the shipped file against it); the
    # shipped presets spell out every key and name no base.
    base = preset(base_name) if "base" in data else LabConfig()
    sections: dict[str, dict[str, Any]] = {}
    for name in SECTIONS:
        values = data.get(name, {})
        if not isinstance(values, Mapping):
            raise PendulabError(f"{source}: [{name}] must be a table")
        values = dict(values)
        if name == "protocol":
            if "taps" in values:
                taps = values["taps"]
                if isinstance(taps, str) or not isinstance(taps, list | tuple):
                    raise PendulabError(f"{source}: [protocol] taps must be a list of "
                                        "strings like \"10:+14deg\"")
                values["taps"] = tuple(t if isinstance(t, Tap) else
                                       parse_tap(t, f"{source}: [protocol] taps")
                                       for t in taps)
        sections[name] = values
    cfg = dataclasses.replace(base, name=data.get("name", base.name),
                              description=data.get("description", base.description))
    return cfg.replace(source, **sections)


def preset(name: str) -> LabConfig:
    """A shipped preset by name: ``ideal`` or ``quanser-ip02``."""
    if name not in PRESETS:
        raise PendulabError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)} "
                            "or give a TOML file")
    import tomllib

    source = f"preset {name}"
    text = resources.files("pendulab.virtual_lab").joinpath("presets", f"{name}.toml").read_text()
    return from_mapping(tomllib.loads(text), source)


def load_config(spec: str | Path | LabConfig) -> LabConfig:
    """A preset name, the path of a TOML file, or a :class:`LabConfig` (validated)."""
    if isinstance(spec, LabConfig):
        return spec.validated()
    text = str(spec)
    if text in PRESETS:
        return preset(text)
    path = Path(text)
    if path.suffix != ".toml" and not path.exists():
        raise PendulabError(f"unknown preset {text!r}: choose one of {', '.join(PRESETS)} "
                            "or give a TOML file")
    from pendulab._internal.io import read_toml

    label = f"lab config {path}"
    return from_mapping(read_toml(path, label), label)


# -- validation ------------------------------------------------------------------------------
def _number(where: str, value: Any, lo: float, hi: float = math.inf, *,
            lo_open: bool = False, hi_open: bool = False, unit: str = "") -> float:
    """``value`` as a float in the interval, or a PendulabError naming ``where``."""
    rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open or hi == math.inf else ']'}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PendulabError(f"{where} must be a number in {rng} {unit}, got {value!r}".strip())
    v = float(value)
    bad = (not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo)
           or (hi_open and v == hi))
    if bad:
        raise PendulabError(f"{where} = {v:g} is out of range: allowed {rng} {unit}".strip())
    return v


def _integer(where: str, value: Any, lo: int, hi: int | None = None) -> int:
    rng = f"[{lo}, {'inf' if hi is None else hi}]"
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            isinstance(value, float) and not value.is_integer()):
        raise PendulabError(f"{where} must be an integer in {rng}, got {value!r}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        raise PendulabError(f"{where} = {v} is out of range: allowed {rng}")
    return v


def _choice(where: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise PendulabError(f"{where} = {value!r} is not allowed: choose one of "
                            f"{', '.join(allowed)}")
    return str(value)


def _param_table(where: str, table: Any, lo: float, hi: float, lo_open: bool
                 ) -> dict[str, float]:
    if not isinstance(table, Mapping):
        raise PendulabError(f"{where} must be a table of parameter names")
    out = {}
    for k, v in table.items():
        if k not in PARAM_NAMES:
            raise PendulabError(f"{where}: unknown parameter {k!r}: allowed "
                                f"{', '.join(PARAM_NAMES)}")
        out[k] = _number(f"{where} {k}", v, lo, hi, lo_open=lo_open, hi_open=True,
                         unit="(relative)")
    return out


def _validate(cfg: LabConfig, source: str) -> LabConfig:
    from pendulab.integrators import INTEGRATORS
    from pendulab.models import MODELS

    def w(section: str, key: str) -> str:
        return f"{source}: [{section}] {key}"

    for key in ("name", "description"):
        if not isinstance(getattr(cfg, key), str):
            raise PendulabError(f"{source}: {key} must be a string")
    pl = cfg.plant
    _choice(w("plant", "model"), pl.model, tuple(MODELS))
    _choice(w("plant", "integrator"), pl.integrator, tuple(INTEGRATORS))
    h = _number(w("plant", "h"), pl.h, 0.0, 0.1, lo_open=True, unit="s")
    offset = _param_table(w("plant", "param_offset"), pl.param_offset, -1.0, 10.0, False)
    spread = _param_table(w("plant", "param_spread"), pl.param_spread, 0.0, 1.0, False)
    for name in set(offset) | set(spread):
        low = 1.0 + offset.get(name, 0.0) - spread.get(name, 0.0)
        if low < 0 or (low == 0 and not PARAM_SPECS[name].allow_zero):
            raise PendulabError(f"{w('plant', 'param_offset')} {name}: 1 + offset - spread "
                                f"= {low:g} would make {name} "
                                f"{'negative' if low < 0 else 'zero'}; allowed "
                                f"{'>= 0' if PARAM_SPECS[name].allow_zero else '> 0'}")
    plant = PlantConfig(
        pl.model, h, pl.integrator,
        _number(w("plant", "coulomb_friction"), pl.coulomb_friction, 0.0, 100.0, unit="N"),
        _number(w("plant", "friction_smoothing"), pl.friction_smoothing, 0.0, 1.0,
                lo_open=True, unit="m/s"), offset, spread)
    rate = _number(w("loop", "rate"), cfg.loop.rate, 0.0, 1.0 / h * (1 + 1e-12),
                   lo_open=True, unit=f"Hz (at most 1/h = {1.0 / h:g} Hz, the plant rate)")
    sub = round(1.0 / (rate * h))
    if sub < 1 or abs(sub * h * rate - 1.0) > 1e-9:
        raise PendulabError(f"{w('loop', 'rate')} = {rate:g} Hz: its period 1/rate must be "
                            f"a whole number of plant steps h = {h:g} s")
    loop = LoopConfig(rate, _integer(w("loop", "delay"), cfg.loop.delay, 0, 1000))
    se = cfg.sensors
    nyquist = rate / 2.0
    sensors = SensorConfig(
        _number(w("sensors", "x_resolution"), se.x_resolution, 0.0, 0.01, unit="m"),
        _number(w("sensors", "alpha_resolution"), se.alpha_resolution, 0.0, 0.1, unit="rad"),
        _choice(w("sensors", "velocity"), se.velocity, VELOCITY_MODES),
        _number(w("sensors", "filter_cutoff_hz"), se.filter_cutoff_hz, 0.0, nyquist,
                lo_open=True, hi_open=True, unit=f"Hz (below the Nyquist rate {nyquist:g} Hz)"),
        _number(w("sensors", "filter_damping"), se.filter_damping, 0.0, 10.0, lo_open=True),
        _choice(w("sensors", "filter_method"), se.filter_method, FILTER_METHODS),
        _number(w("sensors", "x_noise"), se.x_noise, 0.0, 0.01, unit="m"),
        _number(w("sensors", "alpha_noise"), se.alpha_noise, 0.0, 0.1, unit="rad"))
    ac = cfg.actuator
    limit = _number(w("actuator", "voltage_limit"), ac.voltage_limit, 0.0, 100.0,
                    lo_open=True, unit="V")
    actuator = ActuatorConfig(limit, _number(w("actuator", "dac_resolution"),
                                             ac.dac_resolution, 0.0, limit, unit="V"))
    sa = cfg.safety
    if not isinstance(sa.watchdog, bool):
        raise PendulabError(f"{w('safety', 'watchdog')} must be true or false, "
                            f"got {sa.watchdog!r}")
    track = _number(w("safety", "track_limit"), sa.track_limit, 0.0, 10.0, lo_open=True,
                    unit="m")
    safety = SafetyConfig(
        sa.watchdog, _number(w("safety", "x_limit"), sa.x_limit, 0.0, track, lo_open=True,
                             unit="m (at most track_limit)"),
        _number(w("safety", "alpha_limit"), sa.alpha_limit, 0.0, math.pi, lo_open=True,
                unit="rad"), track)
    pr = cfg.protocol
    duration = _number(w("protocol", "duration"), pr.duration, 0.0, 3600.0, lo_open=True,
                       unit="s")
    if abs(round(duration * rate) - duration * rate) > 1e-6 * max(1.0, duration * rate):
        raise PendulabError(f"{w('protocol', 'duration')} = {duration:g} s must be a whole "
                            f"number of controller periods (1/rate = {1 / rate:g} s)")
    box = pr.initial_box
    if isinstance(box, str) or not isinstance(box, list | tuple) or len(box) != 4:
        raise PendulabError(f"{w('protocol', 'initial_box')} must be 4 half-widths "
                            "(x, x_dot, alpha, alpha_dot)")
    box = tuple(_number(f"{w('protocol', 'initial_box')}[{i}]", b, 0.0, 1.0)
                for i, b in enumerate(box))
    engage = _number(w("protocol", "engage_angle"), pr.engage_angle, 0.0,
                     safety.alpha_limit, lo_open=True, unit="rad (at most alpha_limit)")
    if pr.start == "near-upright" and box[2] > engage:
        raise PendulabError(f"{w('protocol', 'initial_box')}[2] = {box[2]:g} rad: the "
                            f"near-upright start engages the controller at |alpha| <= "
                            f"engage_angle = {engage:g} rad, so it must be <= that")
    taps = tuple(pr.taps)
    for i, t in enumerate(taps):
        if not isinstance(t, Tap):
            raise PendulabError(f"{w('protocol', 'taps')}[{i}] must be a Tap")
        _number(f"{w('protocol', 'taps')}[{i}] time", t.time, 0.0, duration, hi_open=True,
                unit="s (within the run)")
        if not (isinstance(t.angle, int | float) and math.isfinite(t.angle)
                and 0 < abs(t.angle) <= math.pi / 2):
            raise PendulabError(f"{w('protocol', 'taps')}[{i}] angle = {t.angle!r} rad is out "
                                "of range: allowed 0 < |angle| <= pi/2 (90 deg)")
    taps = tuple(sorted((Tap(float(t.time), float(t.angle)) for t in taps),
                        key=lambda t: t.time))
    protocol = ProtocolConfig(
        duration, _integer(w("protocol", "runs"), pr.runs, 1, 10_000),
        _integer(w("protocol", "seed"), pr.seed, 0, 2**31 - 1),
        _choice(w("protocol", "start"), pr.start, STARTS), box, engage,
        _number(w("protocol", "raise_speed"), pr.raise_speed, 0.0, 10.0, unit="rad/s"),
        _number(w("protocol", "history"), pr.history, 0.0, 10.0, unit="s"),
        taps, _choice(w("protocol", "tap_calibration"), pr.tap_calibration, TAP_CALIBRATIONS),
        _number(w("protocol", "recovery_band"), pr.recovery_band, 0.0, math.pi,
                lo_open=True, unit="rad"),
        _number(w("protocol", "recovery_hold"), pr.recovery_hold, 0.0, duration,
                unit="s"))
    return LabConfig(cfg.name, cfg.description, plant, loop, sensors, actuator, safety,
                     protocol)
