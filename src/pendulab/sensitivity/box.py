"""The parameter box of the global analysis: the 12 parameters independent and uniform,
``p_k ~ U[a_k, b_k]``, by default ``p*_k (1 +/- 10 %)`` around their nominal values."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pendulab._internal.validate import (
    check_integer,
    check_keys,
    check_number,
    check_seed,
    out_of_range,
)
from pendulab.errors import PendulabError
from pendulab.params import NAMES, SPECS, Params
from pendulab.sensitivity.checks import nominal_params

__all__ = ["DEFAULT_RELATIVE", "ParameterBox", "check_range", "parse_box_overrides"]

DEFAULT_RELATIVE = 0.10


def check_range(where: str, name: str, low: float, high: float) -> None:
    """``[low, high]`` is a finite, non-empty range inside parameter ``name``'s allowed
    values (:data:`pendulab.params.SPECS`: within a factor 1000 of the paper's value, or
    down to 0 where zero is allowed) on the whole box."""
    spec = SPECS[name]
    # the parameter's own range (params.SPECS), so no box reaches an absurd plant
    check_number(where, f"low of {name}", low, low=spec.low, high=spec.high, unit=spec.unit)
    check_number(where, f"high of {name}", high, low=low, high=spec.high, unit=spec.unit)


def _relative(where: str, field: str, value: object) -> float:
    return check_number(where, field, value, low=0.0, high=1.0, high_open=True)


@dataclass(frozen=True)
class ParameterBox:
    """Independent uniform ranges ``[low_k, high_k]`` for the 12 parameters (NAMES order).

    Build it with :meth:`around`. Every range is checked by :func:`check_range`.

    >>> box = ParameterBox.around(relative=0.1, overrides={"B_c": (4.0, 6.0)})
    >>> box.as_dict()["B_c"], [round(v, 3) for v in box.as_dict()["g"]]
    ([4.0, 6.0], [8.82, 10.78])
    >>> box.sample(4, seed=0).shape
    (4, 12)
    """

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.low) != len(NAMES) or len(self.high) != len(NAMES):
            raise PendulabError(f"ParameterBox: need {len(NAMES)} lower and upper bounds "
                                f"({', '.join(NAMES)})")
        for name, lo, hi in zip(NAMES, self.low, self.high, strict=True):
            check_range("ParameterBox", name, lo, hi)

    @classmethod
    def around(cls, params: Params | None = None, relative: float = DEFAULT_RELATIVE,
               overrides: Mapping[str, float | tuple[float, float]] | None = None, *,
               where: str = "ParameterBox.around") -> ParameterBox:
        """``[p*_k (1 - r), p*_k (1 + r)]`` for every parameter, ``r = relative`` in
        ``[0, 1)``; ``overrides`` maps a name to its own relative half-width (a number)
        or to an absolute ``(low, high)`` range. ``where`` names the origin of the
        values in error messages (``--box`` for the command line)."""
        p = nominal_params(where, params)
        r = _relative(where, "relative", relative)
        nominal = dict(zip(NAMES, np.asarray(p.as_array(), dtype=float), strict=True))
        lo = {k: v * (1 - r) for k, v in nominal.items()}
        hi = {k: v * (1 + r) for k, v in nominal.items()}
        overrides = dict(overrides or {})
        check_keys(where, overrides, NAMES)
        for name, spec in overrides.items():
            if isinstance(spec, tuple | list):
                if len(spec) != 2:
                    raise out_of_range(where, name, list(spec), "(low, high)")
                lo[name], hi[name] = spec
            else:
                rk = _relative(where, f"relative half-width of {name}", spec)
                lo[name], hi[name] = nominal[name] * (1 - rk), nominal[name] * (1 + rk)
            check_range(where, name, lo[name], hi[name])
        if all(hi[k] <= lo[k] for k in NAMES):
            raise out_of_range(where, "relative", r, "(0, 1), or a parameter of --box with a "
                               "width: a box of zero width in every parameter has nothing "
                               "to rank")
        return cls(tuple(float(lo[k]) for k in NAMES), tuple(float(hi[k]) for k in NAMES))

    @property
    def width(self) -> np.ndarray:
        """``b - a``, per parameter (12,)."""
        return np.asarray(self.high) - np.asarray(self.low)

    def scale(self, unit: np.ndarray) -> np.ndarray:
        """Map points of the unit cube (N, 12) onto the box."""
        return np.asarray(self.low) + unit * self.width

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` points of a scrambled Sobol sequence in the box, (n, 12). Powers of two
        keep the sequence balanced; other sizes work (scipy warns about the balance)."""
        from scipy.stats import qmc

        n = check_integer("ParameterBox.sample", "n", n, low=1)
        sampler = qmc.Sobol(d=len(NAMES), scramble=True,
                            seed=check_seed("ParameterBox.sample", seed))
        m = math.ceil(math.log2(n))
        return self.scale(sampler.random_base2(m)[:n])

    def as_dict(self) -> dict[str, list[float]]:
        """name -> ``[low, high]``."""
        return {k: [lo, hi] for k, lo, hi in zip(NAMES, self.low, self.high, strict=True)}


def parse_box_overrides(items: Sequence[str]) -> dict[str, float | tuple[float, float]]:
    """CLI ``--box`` items: ``NAME=R`` (relative half-width, 0.2 = +/-20 %) or
    ``NAME=LOW:HIGH`` (an absolute range in SI units).

    >>> parse_box_overrides(["B_c=0.2", "m_c=0.5:1.5"])
    {'B_c': 0.2, 'm_c': (0.5, 1.5)}
    """
    allowed = "NAME=R or NAME=LOW:HIGH (e.g. B_c=0.2 or B_c=4:6)"
    out: dict[str, float | tuple[float, float]] = {}
    for item in items:
        name, sep, value = (part.strip() for part in item.partition("="))
        if not sep:
            raise out_of_range("", "--box", item, allowed)
        check_keys("--box", {name: value}, NAMES)
        try:
            numbers = [float(v) for v in value.split(":")]
        except ValueError:
            raise out_of_range("", "--box", item, allowed) from None
        if len(numbers) > 2:
            raise out_of_range("", "--box", item, allowed)
        out[name] = numbers[0] if len(numbers) == 1 else (numbers[0], numbers[1])
    return out
