r"""The plausible-uncertainty table: how far each mismatch may plausibly be on the rig.

Shipped defaults: ``pendulab/robustness/uncertainty.toml`` (each value with its reason;
the numerically estimated dampings ``B_c``, ``B_p`` +/-50 %, data-sheet motor constants
+/-10 %, weighed masses +/-2 %). A user file has the same two tables, ``[parameters]``
(a relative half-width ``w``, the box ``delta in [-w, w]``, or ``[low, high]``) and
``[imperfections]`` (the plausible worst value of each, in the knob's unit); keys left
out keep the defaults, unknown keys and values outside a knob's physical range are one
line naming the file, the table, the key and the allowed range.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pendulab._internal.io import read_toml
from pendulab._internal.validate import check_keys, check_number, out_of_range
from pendulab.errors import PendulabError
from pendulab.params import NAMES, SPECS
from pendulab.robustness.knobs import IMPERFECTIONS

__all__ = ["Uncertainty", "default_uncertainty", "load_uncertainty"]


@dataclass(frozen=True)
class Uncertainty:
    """``parameters[name] = (low, high)`` relative changes; ``imperfections[name]`` the
    plausible worst value (``rate`` in Hz)."""

    parameters: dict[str, tuple[float, float]]
    imperfections: dict[str, float]
    source: str

    def box(self) -> dict[str, tuple[float, float]]:
        """The parameters whose plausible box is not a point."""
        return {n: b for n, b in self.parameters.items() if b != (0.0, 0.0)}


def _param_range(where: str, name: str, value: Any) -> tuple[float, float]:
    spec = SPECS[name]
    floor = -1.0 if spec.allow_zero else spec.low / spec.default - 1.0
    if isinstance(value, list):
        if len(value) != 2:
            raise out_of_range(where, name, value, "a half-width or [low, high]")
        lo = check_number(where, f"{name}[0]", value[0], low=floor, high=0.0)
        hi = check_number(where, f"{name}[1]", value[1], low=0.0, high=spec.high / spec.default - 1)
        return lo, hi
    w = check_number(where, name, value, low=0.0, high=-floor)
    return -w, w


def _parse(data: dict[str, Any], source: str,
           base: Uncertainty | None) -> Uncertainty:
    check_keys(source, data, ("parameters", "imperfections"))
    params = dict(base.parameters) if base else {}
    imps = dict(base.imperfections) if base else {}
    table = data.get("parameters", {})
    if not isinstance(table, dict):
        raise PendulabError(f"{source} [parameters]: expected a table")
    check_keys(f"{source} [parameters]", table, NAMES)
    for name, value in table.items():
        params[name] = _param_range(f"{source} [parameters]", name, value)
    table = data.get("imperfections", {})
    if not isinstance(table, dict):
        raise PendulabError(f"{source} [imperfections]: expected a table")
    check_keys(f"{source} [imperfections]", table, tuple(IMPERFECTIONS))
    for name, value in table.items():
        low = 0.0 if name != "rate" else 1e-3
        imps[name] = check_number(f"{source} [imperfections]", name, value, low=low,
                                  low_open=name == "rate", unit=IMPERFECTIONS[name][1])
    missing = [n for n in (*NAMES, *IMPERFECTIONS) if n not in params and n not in imps]
    if missing:
        raise PendulabError(f"{source}: missing {', '.join(missing)}")
    return Uncertainty(params, imps, source)


def default_uncertainty() -> Uncertainty:
    """The shipped table."""
    text = resources.files("pendulab.robustness").joinpath("uncertainty.toml").read_text()
    return _parse(tomllib.loads(text), "uncertainty.toml (default)", None)


def load_uncertainty(path: str | Path | None = None) -> Uncertainty:
    """The shipped table, or a user file on top of it (strict keys, checked values)."""
    base = default_uncertainty()
    if path is None:
        return base
    data = read_toml(path, f"uncertainty file {path}")
    return _parse(data, str(path), base)
