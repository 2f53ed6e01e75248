"""The rig file: what pendulab must know about the rig at hand (a TOML file, every key
optional; the defaults are the facts of ``docs/rig.md``).

::

    [channels]
    analog_out = 0          # DAC channel driving the amplifier
    cart_encoder = 0
    pendulum_encoder = 1
    [encoders]
    x_resolution = 2.27485e-05          # m per count
    alpha_resolution = 0.0015339807878856412   # rad per count (2 pi / 4096)
    x_sign = 1              # +1 or -1: which way a count is positive on this rig
    alpha_sign = 1
    [amplifier]
    gain = 1.0              # motor volts per DAC volt (VoltPAQ-X1: 1)
    [loop]
    rate = 500.0            # Hz, the board's hardware clock
    [filter]
    cutoff_hz = 10.0
    damping = 0.9
    [safety]
    voltage_limit = 10.0    # motor volts; the DAC's +/-10 V divided by nothing else
    x_limit = 0.3           # m, watchdog
    alpha_limit = 0.3490658503988659   # rad (20 deg), watchdog
    engage_angle = 0.05     # rad: the controller takes over within this of upright
    engage_timeout = 120.0  # s to wait for the pendulum to be raised
    max_hold = 5            # periods a board may hold a voltage the loop was late to
                            # replace; later: 0 V and the run ends (reason deadline)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pendulab._internal.validate import (
    check_integer,
    check_keys,
    check_number,
    check_positive,
    out_of_range,
)

__all__ = ["BOUNDS", "DAC_LIMIT", "MAX_HOLD", "SECTIONS", "TRACK_HALF", "Calibration", "RigConfig",
           "calibration", "load_rig"]

#: The board's analog output range (V), Q2-USB and Q8-USB alike.
DAC_LIMIT = 10.0

#: The most periods ``max_hold`` may allow (a second at 1 kHz: a held voltage that long
#: is no longer a late period but a loop that has stopped).
MAX_HOLD = 1000

#: Half the IP02's track (0.814 m of travel): a cart watchdog beyond it never trips.
TRACK_HALF = 0.4

#: The allowed range of every bounded number of a rig file: (low, high, unit), low open.
#: Each bound is physical: the track, a quarter turn of the pendulum, a board's clock.
BOUNDS: dict[str, tuple[float, float, str]] = {
    "x_resolution": (0.0, 1e-3, "m"), "alpha_resolution": (0.0, 0.1, "rad"),
    "gain": (0.0, 100.0, ""), "rate": (1.0, 1000.0, "Hz"), "cutoff_hz": (0.0, 500.0, "Hz"),
    "damping": (0.0, 10.0, ""), "x_limit": (0.0, TRACK_HALF, "m"),
    "alpha_limit": (0.0, math.pi / 2, "rad"), "engage_angle": (0.0, math.pi / 2, "rad"),
    "engage_timeout": (0.0, 3600.0, "s"), "voltage_limit": (0.0, 1000.0, "V"),
}

#: Rig-file section -> its keys (the :class:`RigConfig` field names).
SECTIONS = {
    "channels": ("analog_out", "cart_encoder", "pendulum_encoder"),
    "encoders": ("x_resolution", "alpha_resolution", "x_sign", "alpha_sign"),
    "amplifier": ("gain",),
    "loop": ("rate",),
    "filter": ("cutoff_hz", "damping"),
    "safety": ("voltage_limit", "x_limit", "alpha_limit", "engage_angle", "engage_timeout",
               "max_hold"),
}


@dataclass(frozen=True)
class RigConfig:
    """The rig file's values (SI units; defaults: ``docs/rig.md``)."""

    analog_out: int = 0
    cart_encoder: int = 0
    pendulum_encoder: int = 1
    x_resolution: float = 2.27485e-05
    alpha_resolution: float = 2 * math.pi / 4096
    x_sign: int = 1
    alpha_sign: int = 1
    gain: float = 1.0
    rate: float = 500.0
    cutoff_hz: float = 10.0
    damping: float = 0.9
    voltage_limit: float = 10.0
    x_limit: float = 0.3
    alpha_limit: float = math.radians(20.0)
    engage_angle: float = 0.05
    engage_timeout: float = 120.0
    max_hold: int = 5
    source: str = "default rig"

    @property
    def period(self) -> float:
        """The controller period T = 1 / rate (s)."""
        return 1.0 / self.rate

    def velocity_lag(self, p: Any = None) -> float:
        """How late the loop's filtered velocities are at the pendulum's frequency (s;
        :func:`pendulab.sensing.estimate_lag`, ``p`` the nominal parameters), as
        :meth:`pendulab.virtual_lab.config.LabConfig.velocity_lag` for the lab's loop."""
        from pendulab.params import Params
        from pendulab.sensing import estimate_lag

        return estimate_lag("filter", self.period, Params() if p is None else p,
                            2 * math.pi * self.cutoff_hz, self.damping)

    def validated(self) -> RigConfig:
        """This config with every value checked (one-line errors naming the file, the
        section and the key)."""
        out: dict[str, Any] = {}
        for section, keys in SECTIONS.items():
            where = f"{self.source} [{section}]"
            for key in keys:
                out[key] = _check(where, key, getattr(self, key))
        cfg = dataclasses.replace(self, **out)
        if cfg.cutoff_hz >= cfg.rate / 2:
            raise out_of_range(f"{self.source} [filter]", "cutoff_hz", cfg.cutoff_hz,
                               f"(0, {cfg.rate / 2:g}) Hz: below half the [loop] rate "
                               f"{cfg.rate:g} Hz (Nyquist)")
        if cfg.voltage_limit / cfg.gain > DAC_LIMIT * (1 + 1e-12):
            raise out_of_range(f"{self.source} [safety]", "voltage_limit", cfg.voltage_limit,
                               f"(0, {DAC_LIMIT * cfg.gain:g}] V: the DAC's +/-{DAC_LIMIT:g} V "
                               f"times [amplifier] gain = {cfg.gain:g}")
        return cfg


@dataclass(frozen=True)
class Calibration:
    r"""Counts to calibrated positions, as the rig loop computes them: with a whole
    number ``half_turn`` of pendulum counts per half turn (4096 a turn: 2048)

    .. math:: x = |s_x q_x| (\mathrm{sgn}(s_x q_x) c_x), \qquad
              \alpha = |s_\alpha q_\alpha| (\mathrm{sgn}(s_\alpha q_\alpha)
              c_\alpha + h),

    one rounding each, so the angle lies exactly on the encoder's grid (``pi + q s c``
    would round twice and sit an ulp off it); else (``half_turn`` None)
    :math:`x = s_x q_x c_x`, :math:`\alpha = s_\alpha q_\alpha c_\alpha + \pi`.
    ``engage``: the engage threshold on :math:`|\alpha|`, the rig file's
    ``engage_angle`` plus half a count (the measurement's own error)."""

    scale: tuple[float, float]
    half_turn: float | None
    engage: float


def calibration(rig: RigConfig, resolutions: tuple[float, float]) -> Calibration:
    """The :class:`Calibration` of ``rig`` on encoders of ``resolutions`` (m, rad per
    count); the rig loop's and the exported C loop's (:mod:`pendulab.export.c_loop`)."""
    q = resolutions
    half = math.pi / q[1]
    half_turn = float(round(half)) if abs(half - round(half)) < 1e-9 else None
    return Calibration((rig.x_sign * q[0], rig.alpha_sign * q[1]), half_turn,
                       rig.engage_angle + 0.5 * q[1])


def _check(where: str, key: str, value: Any) -> Any:
    """One rig-file value checked and normalised."""
    if key in ("analog_out", "cart_encoder", "pendulum_encoder"):
        return check_integer(where, key, value, low=0)
    if key == "max_hold":
        return check_integer(where, key, value, low=0, high=MAX_HOLD)
    if key in ("x_sign", "alpha_sign"):
        sign = check_integer(where, key, value)
        if sign not in (1, -1):
            raise out_of_range(where, key, value, "1 or -1")
        return sign
    if key in BOUNDS:
        low, high, unit = BOUNDS[key]
        return check_number(where, key, value, low=low, high=high, low_open=low == 0.0,
                            unit=unit or None)
    return check_positive(where, key, value)


def load_rig(path: str | Path | None = None) -> RigConfig:
    """The rig file at ``path``, validated (None: the defaults of ``docs/rig.md``).

    >>> load_rig().rate
    500.0
    """
    if path is None:
        return RigConfig().validated()
    from pendulab._internal.io import read_toml

    text = str(path)
    data = read_toml(path, text, missing_hint=" (a rig file, docs/rig.md)")
    check_keys(text, data, tuple(SECTIONS))
    values: dict[str, Any] = {}
    for section, table in data.items():
        if not isinstance(table, dict):
            raise out_of_range(text, section, table, "a table of " + ", ".join(SECTIONS[section]))
        check_keys(f"{text} [{section}]", table, SECTIONS[section])
        values.update(table)
    return RigConfig(**values, source=text).validated()
