"""Sweeps: survival against one imperfection, everything else of the configuration fixed.

Every value runs the same runs (initial states, true parameters, noise) for every
controller, so the survival counts are paired across values and controllers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pendulab._internal.validate import out_of_range
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import PARAMETERS, Params
from pendulab.stats import clopper_pearson
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.lab import run_protocol

__all__ = ["SWEEP_KNOBS", "SweepResult", "knob_label", "sweep", "sweep_config"]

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
          values: Sequence[float], params: Params | None = None) -> SweepResult:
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

    Returns
    -------
    SweepResult
    """
    if not values:
        raise PendulabError(f"--sweep {knob}: give at least one value")
    cfg = load_config(config)
    configs = [sweep_config(cfg, knob, float(v)) for v in values]  # all checked up front
    survived: dict[str, list[int]] = {name: [] for name in controllers}
    for c in configs:
        for name, res in run_protocol(controllers, c, params).items():
            survived[name].append(res.survived)
    return SweepResult(knob, tuple(float(v) for v in values), cfg.protocol.runs,
                       {k: tuple(v) for k, v in survived.items()}, cfg)
