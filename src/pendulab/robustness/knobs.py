r"""The knobs of the mismatch atlas: what can differ between the controller's world and
the rig, each with a direction, a physical range and a way to apply a value.

Two kinds (``docs/robustness.md``, the atlas section):

* **parameters**: each of the twelve parameters of :data:`pendulab.params.PARAMETERS`
  in both directions, as a relative change ``delta`` of the true plant's value, the
  virtual lab's ``param_offset``:

  .. math:: p_{\mathrm{true}} = p_{\mathrm{nominal}} (1 + \delta).

  ``B_c+`` raises the cart damping, ``B_c-`` lowers it. Down, ``delta`` lies in
  ``[-1, 0]`` where a zero value is allowed (a damping, ``g``, ``J_m``, ``K_m``) and in
  ``[-0.999, 0]`` otherwise (a mass, a length: never zero or negative, at most the
  parameter table's factor 1000 below the paper); up, in ``[0, 999]``. The search runs
  up to ``+900 %`` (ten times the paper's value) and down to the physical end.
* **imperfections** of the rig (one direction each, the harmful one), starting from the
  preset's value: ``delay`` (loop delay, samples), ``cutoff`` (velocity-filter cut-off,
  Hz, down), ``encoder`` (resolution of both encoders, in counts of the IP02's encoders),
  ``noise`` (additive sensor noise, std in counts of those encoders), ``friction``
  (Coulomb friction on the cart, N), ``dac`` (DAC resolution, V), ``rate`` (controller
  rate, Hz, down: the period a whole number of plant steps) and ``tap`` (one
  energy-calibrated tap, deg, counter-clockwise).

A knob maps a search coordinate ``t`` in ``[0, 1]`` to a value (:meth:`Knob.value_at`):
geometric in ``1 + v`` for parameters up and most imperfections (``log1p``), geometric
for the cut-off (``log``), linear for parameters down; ``delay`` and ``rate`` are
integers (samples; plant steps per controller period) searched over whole numbers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from pendulab._internal.validate import check_number, out_of_range
from pendulab.params import PARAMETERS, SPECS
from pendulab.virtual_lab.config import PENDULUM_COUNT, LabConfig

__all__ = ["IMPERFECTIONS", "PARAM_UP_LIMIT", "Knob", "all_knobs", "imperfection_knobs",
           "knob_names", "parameter_knobs", "select_knobs"]

#: Search limit of a parameter's rise: +900 % (ten times the paper's value).
PARAM_UP_LIMIT = 9.0
#: Imperfections: name -> (description, unit).
IMPERFECTIONS: dict[str, tuple[str, str]] = {
    "delay": ("loop delay", "samples"),
    "cutoff": ("velocity-filter cut-off", "Hz"),
    "encoder": ("encoder resolution (both encoders)", "counts"),
    "noise": ("sensor noise std (both encoders)", "counts"),
    "friction": ("Coulomb friction on the cart", "N"),
    "dac": ("DAC resolution", "V"),
    "rate": ("controller rate", "Hz"),
    "tap": ("tap (energy calibration, ccw)", "deg"),
}
#: Search ends of the imperfections (the physical bounds are wider).
_DELAY_SPAN_S = 0.15       # the loop delay searched up to 150 ms
_MIN_RATE_HZ = 20.0        # the controller rate searched down to 20 Hz
_CUTOFF_END_HZ = 0.5
_COUNTS_END = 64.0
#: The lab accepts at most 0.1 rad of pendulum resolution / noise: 65 counts.
_COUNTS_HIGH = 0.1 / PENDULUM_COUNT
_DAC_END_V = 2.5
_TAP_END_DEG = 60.0
_FRICTION_END_N = 10.0


@dataclass(frozen=True)
class Knob:
    """One knob in one direction.

    ``start`` is the value that changes nothing (0 for a parameter, the preset's value
    for an imperfection), ``end`` the far end of the search, ``low``/``high`` the
    physical range a value must lie in; ``scale`` is ``linear``, ``log1p``, ``log`` or
    ``integer``; ``step`` (the rate only) is the plant step h: the value is a number of
    plant steps per period, reported as the rate ``1 / (value h)``.
    """

    name: str
    direction: str
    kind: str
    unit: str
    description: str
    start: float
    end: float
    low: float
    high: float
    scale: str = "linear"
    step: float = 0.0

    @property
    def label(self) -> str:
        """``B_c+``, ``B_c-`` for parameters, the name for imperfections."""
        return self.name + (self.direction if self.kind == "parameter" else "")

    @property
    def integer(self) -> bool:
        return self.scale == "integer"

    def value_at(self, t: float) -> float:
        """The value at search coordinate ``t`` in ``[0, 1]`` (integers: see
        :mod:`pendulab.robustness.bisect`, which searches them directly)."""
        a, b = self.start, self.end
        if self.scale == "log1p":
            return (1.0 + a) * ((1.0 + b) / (1.0 + a)) ** t - 1.0
        if self.scale == "log":
            return a * (b / a) ** t
        v = a + (b - a) * t
        return float(round(v)) if self.integer else v

    def check(self, value: Any, where: str = "atlas", field: str | None = None) -> float:
        """``value`` in the physical range (one line naming the knob and the range)."""
        field = field or self.label
        v = check_number(where, field, value, low=self.low, high=self.high, unit=self.unit)
        if self.integer and not float(v).is_integer():
            raise out_of_range(where, field, value, f"a whole number in [{self.low:g}, "
                               f"{self.high:g}] {self.unit}")
        return v

    def with_end(self, end: Any, where: str = "atlas") -> Knob:
        """This knob searched up to ``end``: within the physical range, on the knob's side
        of ``start`` (``m_c-=-1.5``, a negative mass, is one line naming the range)."""
        field = f"{self.label} limit"
        if self.end > self.start:
            v = check_number(where, field, end, low=self.start, low_open=True,
                             high=self.high, unit=self.unit)
        else:
            v = check_number(where, field, end, low=self.low, high=self.start,
                             high_open=True, unit=self.unit)
        if self.integer and not float(v).is_integer():
            raise out_of_range(where, field, end, f"a whole number of {self.unit}")
        return dataclasses.replace(self, end=v)

    def shown(self, value: float) -> float:
        """The value as reported: the controller rate in Hz, the rest unchanged."""
        return 1.0 / (value * self.step) if self.step else value

    @property
    def shown_unit(self) -> str:
        return "Hz" if self.step else self.unit


def parameter_knobs() -> list[Knob]:
    """Every parameter up and down (relative change of the true value)."""
    out = []
    for spec in PARAMETERS:
        low = -1.0 if spec.allow_zero else spec.low / spec.default - 1.0
        high = spec.high / spec.default - 1.0
        for direction in ("+", "-"):
            end = PARAM_UP_LIMIT if direction == "+" else low
            out.append(Knob(spec.name, direction, "parameter", "1",
                            f"relative change of the true {spec.name} ({spec.description})",
                            0.0, end, low, high, "log1p" if direction == "+" else "linear"))
    return out


def _friction_end(cfg: LabConfig) -> float:
    """The largest Coulomb force the tanh band allows at this step (check_friction_step)."""
    from pendulab.params import Params

    p = Params()
    m_eff = ((4 * p.m_c + p.m_p) * p.r_mp**2 + 4 * p.J_m * p.K_g**2) / (4 * p.r_mp**2)
    limit = cfg.plant.friction_smoothing * m_eff / cfg.plant.h
    return min(_FRICTION_END_N, 0.95 * limit)


def imperfection_knobs(cfg: LabConfig) -> list[Knob]:
    """The rig imperfections, starting at ``cfg``'s values, each in its harmful direction."""
    se, loop = cfg.sensors, cfg.loop
    k0 = cfg.substeps
    # the filter's cut-off (checked even when unused) must stay below the Nyquist rate
    rate_min = max(_MIN_RATE_HZ, 2.05 * se.filter_cutoff_hz)
    k_end = max(k0 + 1, int(1.0 / (rate_min * cfg.plant.h)))
    cut0 = se.filter_cutoff_hz if se.velocity == "filter" else 50.0
    nyq = 0.5 * loop.rate
    enc0 = se.alpha_resolution / PENDULUM_COUNT
    noise0 = se.alpha_noise / PENDULUM_COUNT
    d_end = max(loop.delay + 2, math.ceil(_DELAY_SPAN_S * loop.rate))
    spec = {
        "delay": (loop.delay, d_end, 0.0, 10_000.0, "integer"),
        "cutoff": (min(cut0, 0.99 * nyq), _CUTOFF_END_HZ, 1e-3, nyq, "log"),
        "encoder": (enc0, min(max(_COUNTS_END, 2 * enc0), _COUNTS_HIGH), 0.0, _COUNTS_HIGH,
                    "log1p"),
        "noise": (noise0, min(max(_COUNTS_END, 2 * noise0), _COUNTS_HIGH), 0.0, _COUNTS_HIGH,
                  "log1p"),
        "friction": (cfg.plant.coulomb_friction, _friction_end(cfg), 0.0, 1000.0, "log1p"),
        "dac": (cfg.actuator.dac_resolution, _DAC_END_V, 0.0, 20.0, "log1p"),
        "rate": (k0, k_end, 1.0, 1e6, "integer"),
        "tap": (0.0, _TAP_END_DEG, 0.0, 179.0, "log1p"),
    }
    out = []
    for name, (start, end, low, high, scale) in spec.items():
        desc, unit = IMPERFECTIONS[name]
        if name == "rate":  # searched in plant steps per period; reported in Hz
            unit = "steps/period"
        out.append(Knob(name, "+" if end > start else "-", "imperfection", unit, desc,
                        float(start), float(end), low, high, scale,
                        cfg.plant.h if name == "rate" else 0.0))
    return out


def all_knobs(cfg: LabConfig) -> list[Knob]:
    """The 24 parameter directions and the 8 imperfections."""
    return parameter_knobs() + imperfection_knobs(cfg)


def knob_names(cfg: LabConfig | None = None) -> list[str]:
    """Every knob label: ``m_c+``, ``m_c-``, ..., ``delay``, ..., ``tap``."""
    return [k.label for k in all_knobs(cfg or LabConfig())]


def select_knobs(cfg: LabConfig, specs: list[str] | None = None) -> list[Knob]:
    """The knobs named by ``specs`` (all when None or empty).

    Each spec is ``NAME`` (a parameter: both directions), ``NAME+``/``NAME-``, or either
    with ``=LIMIT``, the far end of the search (``m_c-=-0.5``, ``delay=80``), checked
    against the knob's physical range: ``m_c-=-1.5`` (a negative mass) is refused in one
    line naming the field and the allowed range.
    """
    knobs = all_knobs(cfg)
    if not specs:
        return knobs
    by_label = {k.label: k for k in knobs}
    out: list[Knob] = []
    for spec in specs:
        label, sep, limit = str(spec).partition("=")
        label = label.strip()
        if label in SPECS:
            chosen = [by_label[label + "+"], by_label[label + "-"]]
        elif label in by_label:
            chosen = [by_label[label]]
        else:
            raise out_of_range("atlas", "--knob", label, "a parameter name (both "
                               "directions), NAME+ or NAME-, or one of "
                               + ", ".join(IMPERFECTIONS) + ", optionally =LIMIT")
        if sep:
            try:
                value = float(limit)
            except ValueError:
                raise out_of_range("atlas", f"{label} limit", limit, "a number") from None
            chosen = [k.with_end(value) for k in chosen]
        out += [k for k in chosen if k.label not in {o.label for o in out}]
    return out
