"""The one home of argument checks: every config class, the CLI and the public API call
these, so every bad value gets the same one-line :class:`~pendulab.errors.PendulabError`::

    <where>: <field> = <value> is out of range: allowed <range>

``where`` names the place the value was given (a function, a config class, a file,
``--option``), ``field`` the argument or key, ``range`` what would be accepted, in
interval notation with the unit (``(0, inf) s``, ``an integer >= 1``, ``one of a, b``).
An unknown key in a mapping is the same line with ``allowed`` listing the known keys.

>>> check_positive("simulate", "duration", 2)
2.0
>>> check_integer("train", "episodes", 0, low=1)
Traceback (most recent call last):
...
pendulab.errors.PendulabError: train: episodes = 0 is out of range: allowed an integer >= 1
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Collection, Iterable, Mapping
from typing import Any

import numpy as np

from pendulab.errors import PendulabError

__all__ = [
    "check_bool", "check_choice", "check_integer", "check_keys", "check_nonnegative",
    "check_number", "check_positive", "check_seed", "check_state", "interval", "out_of_range",
    "parse_floats", "parse_ints",
]


def _show(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return f"{float(value):g}"
    return repr(value) if isinstance(value, str) else str(value)


def out_of_range(where: str, field: str, value: Any, allowed: str) -> PendulabError:
    """The error (to raise) for ``field = value`` given at ``where``.

    Numbers show as ``%g`` (``-1``, ``0.015``, ``nan``), strings quoted.
    """
    return _error(where, field, _show(value), allowed)


def _error(where: str, field: str, shown: str, allowed: str) -> PendulabError:
    head = f"{where}: " if where else ""
    return PendulabError(f"{head}{field} = {shown} is out of range: allowed {allowed}")


def interval(low: float | None = None, high: float | None = None, *, low_open: bool = False,
             high_open: bool = False, unit: str | None = None) -> str:
    """``[low, high]`` in interval notation (``None`` = unbounded), with the unit."""
    lo = "(-inf" if low is None else ("(" if low_open else "[") + f"{low:g}"
    hi = "inf)" if high is None else f"{high:g}" + (")" if high_open else "]")
    return f"{lo}, {hi}" + (f" {unit}" if unit else "")


def check_number(where: str, field: str, value: Any, *, low: float | None = None,
                 high: float | None = None, low_open: bool = False, high_open: bool = False,
                 unit: str | None = None) -> float:
    """A finite real number (not a bool) in the interval; returned as a float."""
    allowed = interval(low, high, low_open=low_open, high_open=high_open, unit=unit)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise out_of_range(where, field, value, allowed)
    try:
        v = float(value)
    except OverflowError:            # an integer beyond the float range (a 400-digit one)
        raise _error(where, field, "inf", allowed) from None
    if not math.isfinite(v) or (low is not None and (v <= low if low_open else v < low)) or (
            high is not None and (v >= high if high_open else v > high)):
        raise out_of_range(where, field, value, allowed)
    return v


def check_positive(where: str, field: str, value: Any, unit: str | None = None) -> float:
    """A finite number ``> 0``."""
    return check_number(where, field, value, low=0.0, low_open=True, unit=unit)


def check_nonnegative(where: str, field: str, value: Any, unit: str | None = None) -> float:
    """A finite number ``>= 0``."""
    return check_number(where, field, value, low=0.0, unit=unit)


def check_integer(where: str, field: str, value: Any, *, low: int | None = None,
                  high: int | None = None) -> int:
    """An integer (not a bool, not a float) in ``[low, high]``."""
    if high is None:
        allowed = "an integer" + ("" if low is None else f" >= {low}")
    else:
        allowed = f"an integer in [{'-inf' if low is None else low}, {high}]"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        # repr: a float 2.0 must not read as the integer 2 in the message
        shown = repr(value) if isinstance(value, float) else _show(value)
        raise _error(where, field, shown, allowed)
    v = int(value)
    if (low is not None and v < low) or (high is not None and v > high):
        raise out_of_range(where, field, value, allowed)
    return v


def check_seed(where: str, value: Any, field: str = "seed") -> int:
    """A random seed: an integer ``>= 0``."""
    return check_integer(where, field, value, low=0)


def check_bool(where: str, field: str, value: Any) -> bool:
    """``True`` or ``False`` (not 0/1, not a string)."""
    if not isinstance(value, bool | np.bool_):
        raise out_of_range(where, field, value, "true or false")
    return bool(value)


def check_choice(where: str, field: str, value: Any, choices: Iterable[str]) -> str:
    """One of ``choices``."""
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        raise out_of_range(where, field, value, "one of " + ", ".join(choices))
    return value


def check_state(where: str, field: str, value: Any) -> np.ndarray:
    """One state ``(x, x_dot, alpha, alpha_dot)``: 4 finite numbers, as a float array."""
    try:
        z = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        z = np.full(0, np.nan)
    if z.shape != (4,) or not np.all(np.isfinite(z)):
        shown = value.tolist() if isinstance(value, np.ndarray) else value
        raise out_of_range(where, field, shown, "4 finite numbers (x, x_dot, alpha, alpha_dot)")
    return z


def check_keys(where: str, mapping: Mapping[str, Any], allowed: Collection[str]) -> None:
    """Every key of ``mapping`` is one of ``allowed`` (a typo is not silently ignored)."""
    unknown = [k for k in mapping if k not in allowed]
    if unknown:
        raise PendulabError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} "
                            f"{', '.join(map(str, unknown))}: allowed {', '.join(allowed)}")


def _split(text: str) -> list[str]:
    return [v for v in text.replace(" ", "").split(",") if v != ""]


def parse_floats(text: str, field: str, counts: Collection[int] | None = None, *,
                 where: str = "") -> list[float]:
    """Comma-separated finite numbers (``"0,0,0.1,0"``), as many as one of ``counts``."""
    want = ("" if counts is None else " or ".join(map(str, sorted(counts))) + " ")
    allowed = f"{want}comma-separated finite numbers"
    try:
        values = [float(v) for v in _split(text)]
    except ValueError:
        raise out_of_range(where, field, text, allowed) from None
    if (counts is not None and len(values) not in counts) or not all(
            math.isfinite(v) for v in values):
        raise out_of_range(where, field, text, allowed)
    return values


def parse_ints(text: str, field: str, *, low: int | None = None, where: str = "") -> list[int]:
    """Comma-separated integers and inclusive ranges (``"0-3,8"`` -> 0, 1, 2, 3, 8),
    each ``>= low``, none repeated."""
    allowed = ("comma-separated integers or ranges A-B" +
               ("" if low is None else f", each >= {low}") + ", none repeated")
    out: list[int] = []
    try:
        for part in _split(text):
            a, sep, b = part.partition("-") if not part.startswith("-") else (part, "", "")
            lo, hi = int(a), int(b) if sep else int(a)
            if hi < lo:
                raise ValueError
            out.extend(range(lo, hi + 1))
    except ValueError:
        raise out_of_range(where, field, text, allowed) from None
    if not out or len(set(out)) != len(out) or (low is not None and min(out) < low):
        raise out_of_range(where, field, text, allowed)
    return out
