"""Strict JSON files: a bounded, one-line-error read, keys checked, values checked.

For file formats with a schema (the policy file): whatever is wrong with the file or a
value in it is one :class:`~pendulab.errors.PendulabError` line naming the file and the
field by its path (``layers[0].weight[2][1]``, ``metadata.K[2]``), in the style of
:mod:`pendulab._internal.validate`.

>>> real_array("f", "w", [[1, 2.5]]).tolist()
[[1.0, 2.5]]
>>> real_array("f", "w", [[1, "2.5"]])
Traceback (most recent call last):
...
pendulab.errors.PendulabError: f: w[0][1] = '2.5' is out of range: allowed a finite real number
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.io import read_bounded
from pendulab._internal.validate import check_keys, out_of_range
from pendulab.errors import PendulabError

__all__ = ["JSON_VALUES", "MAX_DEPTH", "brief", "check_fields", "json_value", "read_json",
           "real_array"]

#: Deepest nesting of lists and objects accepted in a value (and in a weight array):
#: deeper is no file pendulab writes, and unbounded recursion is a traceback.
MAX_DEPTH = 32
JSON_VALUES = ("JSON data: objects with string keys, lists, strings, finite numbers, "
               "true, false, null")


def brief(value: Any) -> Any:
    """``value`` for an error message, or its type where it would make the line long."""
    return value if len(repr(value)) <= 40 else type(value)


def _not_real(where: str, field: str, value: Any) -> PendulabError:
    return out_of_range(where, field, brief(value), "a finite real number")


def _too_deep(where: str, field: str, depth: int) -> PendulabError:
    return out_of_range(where, f"{field} nesting", depth, f"at most {MAX_DEPTH}")


def _reals(where: str, field: str, value: Any, ndim: int | None, depth: int = 0) -> Any:
    """Nested lists of finite real numbers as nested lists of floats; the first element
    that is anything else (a string, a bool, null, inf, a list where a number belongs)
    is named by its index."""
    if isinstance(value, list | tuple | np.ndarray) and depth != ndim:
        if depth >= MAX_DEPTH:
            raise _too_deep(where, field, depth + 1)
        return [_reals(where, f"{field}[{k}]", v, ndim, depth + 1)
                for k, v in enumerate(value)]
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise _not_real(where, field, value)
    try:
        v = float(value)
    except OverflowError:  # an integer beyond the doubles
        v = math.inf
    if not math.isfinite(v):
        raise _not_real(where, field, v)
    return v


def real_array(where: str, field: str, value: Any, ndim: int | None = None) -> Any:
    """A finite real array: float arrays (NumPy or JAX) as given, anything else (nested
    lists, integer arrays) as float64; ``ndim`` (if given) is how deep lists may nest.

    A JAX tracer (under ``jit`` or ``grad``) has no values to check, only its type.
    """
    if isinstance(value, jax.core.Tracer):
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise out_of_range(where, f"{field} dtype", str(value.dtype), "a real float type")
        return value
    if isinstance(value, np.ndarray | jax.Array) and value.dtype.kind in "fiu":
        arr = value if value.dtype.kind == "f" else np.asarray(value, dtype=np.float64)
        finite = np.isfinite(np.asarray(arr))
        if not finite.all():
            index = tuple(int(k) for k in np.argwhere(~finite)[0])
            raise _not_real(where, field + "".join(f"[{k}]" for k in index),
                            float(np.asarray(arr)[index]))
        return arr
    nested = _reals(where, field, value, ndim)
    try:
        return np.asarray(nested, dtype=np.float64)
    except ValueError:  # rows of different lengths
        raise out_of_range(where, f"{field} shape", "ragged", "rows of equal length") from None


def json_value(where: str, field: str, value: Any, depth: int = 0) -> Any:
    """``value`` as plain JSON, so that what is saved loads back equal: NumPy scalars and
    arrays become numbers and lists, tuples lists; a NaN, a non-string key or an object
    JSON cannot hold is refused, named by its path (``metadata.K[2]``)."""
    if isinstance(value, np.generic | np.ndarray):
        value = value.tolist()
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return _reals(where, field, value, 0)
    if depth >= MAX_DEPTH and isinstance(value, Mapping | list | tuple):
        raise _too_deep(where, field, depth + 1)
    if isinstance(value, Mapping):
        bad = next((k for k in value if not isinstance(k, str)), None)
        if bad is not None:
            raise out_of_range(where, f"{field} key", brief(bad), "a string")
        return {k: json_value(where, f"{field}.{k}", v, depth + 1) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_value(where, f"{field}[{k}]", v, depth + 1) for k, v in enumerate(value)]
    raise out_of_range(where, field, type(value), JSON_VALUES)


def check_fields(where: str, mapping: Mapping[str, Any], allowed: Sequence[str],
                 required: Sequence[str]) -> None:
    """No key outside ``allowed`` (a typo), and every key of ``required`` present."""
    check_keys(where, mapping, allowed)
    missing = [k for k in required if k not in mapping]
    if missing:
        raise PendulabError(f"{where}: missing key{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)}: required {', '.join(required)}")


def _read_bounded(path: Path, source: str, max_bytes: int) -> bytes:
    return read_bounded(path, source, max_bytes, "the file is JSON text")


def _unique(source: str, pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object whose keys all differ: JSON readers keep the last of a repeated key
    silently, so a second ``output_scale`` would override the first unseen."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise PendulabError(f"{source}: key {key!r} is given twice")
        out[key] = value
    return out


def read_json(path: str | Path, source: str, max_bytes: int) -> Any:
    """The JSON value in ``path`` (at most ``max_bytes``); a missing, unreadable,
    oversized, binary, truncated or malformed file, a repeated key or nesting without
    end is one line starting with ``source``."""
    raw = _read_bounded(Path(path), source, max_bytes)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise PendulabError(f"{source}: not a text file (byte {err.start} is not UTF-8)"
                            ) from None
    try:
        return json.loads(text, object_pairs_hook=lambda pairs: _unique(source, pairs))
    except PendulabError:
        raise
    except json.JSONDecodeError as err:
        raise PendulabError(f"{source}: invalid JSON ({err.msg}, line {err.lineno})"
                            ) from None
    except RecursionError:
        raise PendulabError(f"{source}: invalid JSON (nested too deeply)") from None
    except ValueError as err:  # e.g. an integer of more digits than int() converts
        raise PendulabError(f"{source}: invalid JSON ({' '.join(str(err).split())[:80]})"
                            ) from None
