"""Sweeps: survival against one imperfection, everything else of the configuration fixed.

Every value runs the same runs (initial states, true parameters, noise) for every
controller, so the survival counts are paired across values and controllers.

On an executor other than ``local`` (:mod:`pendulab._internal.executor`), each value is
one unit: the protocol of every controller on ``sweep_config(cfg, knob, value)``, whose
runs are drawn from the configuration's seed alone, so a unit's counts do not depend on
where it runs; the counts are combined in value order.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pendulab._internal.executor import UnitExecutor, UnitsFailed, map_units
from pendulab._internal.validate import out_of_range
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import PARAMETERS, Params
from pendulab.stats import clopper_pearson
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.lab import run_protocol

__all__ = ["MAX_SWEEP_VALUES", "SWEEP_KNOBS", "SweepResult", "knob_label", "sweep", "sweep_config"]

#: knob -> (what it sets, unit). Any parameter name is a knob too: the relative error of the
#: true value, p_true = p_nominal (1 + value).
SWEEP_KNOBS: dict[str, tuple[str, str]] = {
    "delay": ("loop delay", "samples"),
    "cutoff": ("velocity-filter cut-off", "Hz"),
    "friction": ("Coulomb friction on the cart", "N"),
    "rate": ("controller rate", "Hz"),
    "x_noise": ("cart-position noise (std)", "m"),
    "alpha_noise": ("pendulum-angle noise (std)", "rad"),
}


def knob_label(knob: str) -> tuple[str, str]:
    """(description, unit) of a sweep knob, or a PendulabError listing the knobs."""
    if knob in SWEEP_KNOBS:
        return SWEEP_KNOBS[knob]
    if knob in {p.name for p in PARAMETERS}:
        return (f"relative error of the true {knob}", "1")
    raise out_of_range("--sweep", "knob", knob, f"one of {', '.join(SWEEP_KNOBS)} or a "
                       f"parameter name ({', '.join(p.name for p in PARAMETERS)})")


#: The most values of one sweep (each runs the whole protocol, a second or more).
MAX_SWEEP_VALUES = 100


def sweep_config(cfg: LabConfig, knob: str, value: float) -> LabConfig:
    """``cfg`` with one imperfection set to ``value`` (validated like a TOML field)."""
    knob_label(knob)
    src = f"--sweep {knob}={value:g}"
    if knob == "delay":
        if not float(value).is_integer():
            raise out_of_range(src, "delay", value, "a whole number of samples")
        return cfg.replace(src, loop={"delay": int(value)})
    if knob == "cutoff":
        return cfg.replace(src, sensors={"velocity": "filter", "filter_cutoff_hz": value})
    if knob == "friction":
        return cfg.replace(src, plant={"coulomb_friction": value})
    if knob == "rate":
        return cfg.replace(src, loop={"rate": value})
    if knob in ("x_noise", "alpha_noise"):
        return cfg.replace(src, sensors={knob: value})
    offset = {**cfg.plant.param_offset, knob: value}
    return cfg.replace(src, plant={"param_offset": offset})


@dataclass(frozen=True)
class SweepResult:
    """Survival against one knob: ``survived[name][j]`` of ``runs`` at ``values[j]``."""

    knob: str
    values: tuple[float, ...]
    runs: int
    survived: dict[str, tuple[int, ...]]
    config: LabConfig

    def rate(self, name: str) -> np.ndarray:
        """Survival rate per value, ``survived / runs``."""
        return np.asarray(self.survived[name], float) / self.runs

    def interval(self, name: str) -> np.ndarray:
        """95 % Clopper-Pearson interval per value, shape (len(values), 2)."""
        return np.asarray([clopper_pearson(k, self.runs) for k in self.survived[name]])


def sweep(controllers: Mapping[str, Policy], config: LabConfig | str, knob: str,
          values: Sequence[float], params: Params | None = None, *,
          executor: UnitExecutor | None = None) -> SweepResult:
    """Survival of every controller at each value of one imperfection.

    Parameters
    ----------
    controllers
        Name -> controller.
    config
        The configuration (preset name, TOML path or :class:`LabConfig`); the rest of it
        is unchanged at every value.
    knob
        A key of :data:`SWEEP_KNOBS` or a parameter name (its relative error).
    values
        The knob's values; all are checked before anything runs.
    params
        The nominal parameters (default: the paper's table).
    executor
        Where the values run, one unit each (:func:`pendulab._internal.executor.
        open_executor`); default: here, in order. The result is the same on every one.

    Returns
    -------
    SweepResult
    """
    if not values:
        raise PendulabError(f"--sweep {knob}: give at least one value")
    if len(values) > MAX_SWEEP_VALUES:
        raise PendulabError(f"--sweep {knob}: {len(values)} values is out of range: allowed "
                            f"at most {MAX_SWEEP_VALUES} (each value runs the whole "
                            "protocol for every controller: split the sweep)")
    cfg = load_config(config)
    configs = [sweep_config(cfg, knob, float(v)) for v in values]  # all checked up front
    survived: dict[str, list[int]] = {name: [] for name in controllers}
    if executor is None or executor.spec.kind == "local":
        for c in configs:
            for name, res in run_protocol(controllers, c, params).items():
                survived[name].append(res.survived)
    else:
        for counts in _remote_counts(dict(controllers), configs, params, executor, knob,
                                     values):
            for name, k in zip(controllers, counts, strict=True):
                survived[name].append(k)
    return SweepResult(knob, tuple(float(v) for v in values), cfg.protocol.runs,
                       {k: tuple(v) for k, v in survived.items()}, cfg)


def _value_counts(controllers: dict[str, Policy], cfg: LabConfig, params: Params | None
                  ) -> tuple[int, ...] | PendulabError:
    """One unit: survivors per controller at one value. A bad configuration (a friction
    too stiff for the step, a run too large for memory) comes back as its error, so it
    is reported once, as here, instead of being retried."""
    try:
        return tuple(res.survived for res in run_protocol(controllers, cfg, params).values())
    except PendulabError as err:
        return err


def _remote_counts(controllers: dict[str, Policy], configs: list[LabConfig],
                   params: Params | None, executor: UnitExecutor, knob: str,
                   values: Sequence[float]) -> list[tuple[int, ...]]:
    units = [(controllers, c, params) for c in configs]
    try:
        out = map_units(executor, _value_counts, units,
                        name=lambda i: f"value {float(values[i]):g}")
    except UnitsFailed as err:
        raise UnitsFailed(f"--sweep {knob}: {err}", err.results, err.failures) from None
    for r in out:  # the first bad value, as the in-order run would stop at it
        if isinstance(r, PendulabError):
            raise r
    return out
