"""The rig's physical parameters (the paper's Table ``TableOfParam``).

Twelve free parameters, named as in the paper, in SI units. The pendulum's inertia about
the pivot, ``J_p = (4/3) m_p l_p^2``, is *derived* (the table's 3.344e-2 kg m^2 is exactly
that; see ``shared/reference/ERRATA.md``), so it is a property, not a field.

Validation policy (one place, :data:`PARAMETERS`):

* every value must be finite;
* masses, lengths, resistance, gear ratio and the motor constants must be > 0
  (a zero there divides by zero or removes the actuator);
* ``g``, ``B_p``, ``B_c``, ``J_m`` and ``K_m`` may be 0: ``B_p = B_c = J_m = 0`` are the
  simplifications the paper makes for its reduced models, ``g = 0`` is a meaningful
  "no gravity" experiment, and ``K_m = 0`` removes the back-EMF (a current-driven or
  open-circuit motor), which makes the undamped models conservative at ``V = 0``;
* every value lies within a factor :data:`RANGE_FACTOR` (1000) of the paper's: in
  ``[paper / 1000, paper * 1000]`` (``[0, paper * 1000]`` where zero is allowed). That
  spans every cart-pole rig from a desk toy to a crane, and keeps the models' arithmetic
  (``r_mp^2`` against ``J_m K_g^2``, ``1 / l_p``) far from overflow, so that an absurd value
  (``l_p = 1e300``) is refused here, not met as an overflow or a SciPy error downstream.

:class:`Params` is an immutable JAX pytree. Its leaves may be Python floats (the fast
scalar path of the single Gymnasium env), arrays of any shape (a batch of parameter sets,
for ``vmap`` or broadcasting), or complex values (complex-step sensitivities). Validation
runs when a user constructs or loads a set; JAX transformations rebuild instances without
re-validating, because inside ``jit`` the values are abstract.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pendulab._internal.validate import check_keys, out_of_range
from pendulab.errors import PendulabError

#: Every parameter lies within this factor of the paper's value (module docstring).
RANGE_FACTOR = 1000.0


@dataclass(frozen=True)
class ParamSpec:
    """One row of the parameter table."""

    name: str
    default: float
    unit: str
    description: str
    allow_zero: bool = False

    @property
    def low(self) -> float:
        """The smallest allowed value: 0 where zero is allowed, else paper / RANGE_FACTOR."""
        return 0.0 if self.allow_zero else self.default / RANGE_FACTOR

    @property
    def high(self) -> float:
        """The largest allowed value, paper * RANGE_FACTOR."""
        return self.default * RANGE_FACTOR

    @property
    def allowed(self) -> str:
        """The range in interval notation, with the unit."""
        return f"[{self.low:g}, {self.high:g}] {self.unit}".rstrip()


#: The paper's Table ``TableOfParam``, in the paper's order and notation.
#: B_c multiplies the cart velocity in the cart's force balance, so its SI unit is N s/m
#: (the paper's table prints N-m-s/rad; Quanser calls the same 5.4 "B_eq", N s/m).
PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("m_c", 0.94, "kg", "mass of the cart (with the extra weight)"),
    ParamSpec("m_p", 0.23, "kg", "mass of the pendulum"),
    ParamSpec("l_p", 0.3302, "m", "pivot to pendulum centre of mass (half length)"),
    ParamSpec("g", 9.8, "m/s^2", "gravitational acceleration", allow_zero=True),
    ParamSpec("r_mp", 6.35e-3, "m", "radius of the motor pinion"),
    ParamSpec("R_m", 2.6, "ohm", "motor armature resistance"),
    ParamSpec("B_p", 0.0024, "N m s/rad", "viscous damping at the pendulum hinge",
              allow_zero=True),
    ParamSpec("B_c", 5.4, "N s/m", "equivalent viscous damping of the cart", allow_zero=True),
    ParamSpec("K_g", 3.71, "1", "gearbox ratio"),
    ParamSpec("K_m", 7.67e-3, "V s/rad", "back-EMF constant", allow_zero=True),
    ParamSpec("K_t", 7.67e-3, "N m/A", "motor torque constant"),
    ParamSpec("J_m", 3.90e-7, "kg m^2", "moment of inertia of the motor's output shaft",
              allow_zero=True),
)

__all__ = ["DEFAULTS", "NAMES", "PARAMETERS", "RANGE_FACTOR", "SPECS", "ParamSpec", "Params",
           "as_params", "changed_params", "read_toml_params", "stack", "table_rows"]

NAMES: tuple[str, ...] = tuple(s.name for s in PARAMETERS)
SPECS: dict[str, ParamSpec] = {s.name: s for s in PARAMETERS}
DEFAULTS: dict[str, float] = {s.name: s.default for s in PARAMETERS}


def _is_abstract(value: Any) -> bool:
    return isinstance(value, jax.core.Tracer)


def _check(name: str, value: Any, where: str = "Params") -> Any:
    """Validate one value; return it as a float (scalar) or unchanged (array)."""
    spec = SPECS[name]
    allowed = spec.allowed
    if isinstance(value, bool | str):
        raise out_of_range(where, name, value, allowed)
    if _is_abstract(value):
        return value
    try:
        arr = np.asarray(value)
    except Exception:  # e.g. ragged lists
        raise out_of_range(where, name, value, f"a number or array in {allowed}") from None
    if arr.dtype.kind not in "iufc":
        raise out_of_range(where, name, value, allowed)
    real = arr.real
    # the bounds as printed (%g) are accepted: a relative tolerance of 1e-12
    bad = ~np.isfinite(arr) | (real < spec.low * (1 - 1e-12)) | (real > spec.high * (1 + 1e-12))
    if np.any(bad):
        raise out_of_range(where, name, arr[bad].flat[0], allowed)
    if arr.ndim == 0 and arr.dtype.kind in "iuf":
        return float(arr)  # plain floats keep the scalar (math) path fast
    return value


@jax.tree_util.register_pytree_node_class
class Params:
    """An immutable, validated set of the 12 free parameters.

    ``Params()`` is the paper's table; ``Params(B_c=0.0)`` overrides fields. Unknown
    names, non-finite or out-of-range values raise :class:`PendulabError`.
    """

    __slots__ = NAMES

    def __init__(self, **values: Any) -> None:
        self._fill(values, "Params")

    def _fill(self, values: Mapping[str, Any], where: str) -> None:
        check_keys(where, values, NAMES)
        for name in NAMES:
            object.__setattr__(self, name,
                               _check(name, values.get(name, DEFAULTS[name]), where))

    # -- pytree protocol: flatten in table order; rebuild without validation --------
    def tree_flatten(self) -> tuple[tuple[Any, ...], None]:
        return tuple(getattr(self, n) for n in NAMES), None

    @classmethod
    def tree_unflatten(cls, aux: None, leaves: Iterable[Any]) -> Params:
        obj = object.__new__(cls)
        for name, leaf in zip(NAMES, leaves, strict=True):
            object.__setattr__(obj, name, leaf)
        return obj

    def __reduce__(self):  # pickle/copy: rebuild from the (already valid) leaves
        return (Params.tree_unflatten, (None, self.tree_flatten()[0]))

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("Params is immutable; use .replace(...)")

    def __repr__(self) -> str:
        inner = ", ".join(f"{n}={getattr(self, n)!r}" for n in NAMES)
        return f"Params({inner})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Params):
            return NotImplemented
        return all(np.array_equal(np.asarray(getattr(self, n)), np.asarray(getattr(other, n)))
                   for n in NAMES)

    __hash__ = None  # type: ignore[assignment]

    # -- derived quantities ----------------------------------------------------------
    @property
    def J_p(self) -> Any:
        """Pendulum inertia about the pivot, (4/3) m_p l_p^2 (kg m^2); derived."""
        return 4.0 / 3.0 * self.m_p * self.l_p**2

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Broadcast shape of the leaves: () for a single set."""
        return np.broadcast_shapes(*(np.shape(getattr(self, n)) for n in NAMES))

    # -- construction helpers --------------------------------------------------------
    def replace(self, **changes: Any) -> Params:
        """A validated copy with some fields changed."""
        return Params(**{**self.as_dict(), **changes})

    def unchecked_replace(self, **changes: Any) -> Params:
        """A copy with fields changed and *no* validation: for transformed values
        (complex-step perturbations, tracers) that validation cannot or should not see."""
        check_keys("Params.unchecked_replace", changes, NAMES)
        values = {**self.as_dict(), **changes}
        return Params.tree_unflatten(None, [values[n] for n in NAMES])

    def as_dict(self) -> dict[str, Any]:
        return {n: getattr(self, n) for n in NAMES}

    def as_array(self) -> np.ndarray:
        """The values in table order, shape ``batch_shape + (12,)``."""
        return np.stack(np.broadcast_arrays(*(np.asarray(getattr(self, n)) for n in NAMES)),
                        axis=-1)

    @classmethod
    def from_array(cls, values: Any) -> Params:
        """Inverse of :meth:`as_array`; validated. Last axis = the 12 parameters."""
        arr = np.asarray(values)
        if arr.shape[-1:] != (len(NAMES),):
            raise out_of_range("Params.from_array", "shape", arr.shape,
                               f"(..., {len(NAMES)}): the last axis is {', '.join(NAMES)}")
        return cls(**{n: arr[..., i] for i, n in enumerate(NAMES)})

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str = "parameters") -> Params:
        """Build from a mapping, accepting either flat ``{name: value}`` or a
        ``[params]`` table (the TOML layout written by :meth:`to_toml`)."""
        if "params" in data and isinstance(data["params"], Mapping):
            data = data["params"]
        obj = object.__new__(cls)
        obj._fill(dict(data), source)
        return obj

    @classmethod
    def from_toml(cls, path: str | Path) -> Params:
        """Load from a TOML file (``[params]`` table or top-level keys); parameters left
        out take the paper's values (:func:`read_toml_params` says which), a file that
        gives none is an error."""
        return read_toml_params(path)[0]

    def to_toml(self, path: str | Path) -> None:
        """Write atomically as a ``[params]`` table (scalar sets only)."""
        import tomli_w

        from pendulab._internal.io import atomic_write_text

        if self.batch_shape != ():
            raise PendulabError("to_toml: only a single parameter set can be saved, "
                                f"this one has batch shape {self.batch_shape}")
        body = {"params": {n: float(np.real(getattr(self, n))) for n in NAMES}}
        units = "\n".join(f"# {s.name:5s} [{s.unit}] {s.description}" for s in PARAMETERS)
        atomic_write_text(path, f"# pendulab parameter set (SI units)\n{units}\n\n"
                          + tomli_w.dumps(body))


def changed_params(values: Mapping[str, Any]) -> dict[str, float]:
    """The entries of ``values`` (name -> number) that differ from the paper's table, as
    floats in the table's order: a value equal to the paper's is no change, so a parameter
    file that repeats the table is the paper's plant (the study and the comparison key
    their runs on this).

    >>> changed_params({"K_m": 0.008, "B_c": 5.4, "g": 9.81})
    {'g': 9.81, 'K_m': 0.008}
    """
    return {n: float(values[n]) for n in NAMES
            if n in values and float(values[n]) != DEFAULTS[n]}


def read_toml_params(path: str | Path) -> tuple[Params, frozenset[str]]:
    """``(params, given)``: the set in a TOML parameter file and the names the file gives
    (the others are the paper's values). A file that gives no parameter at all (empty, or
    an empty ``[params]`` table) is an error: it is almost surely not the file meant."""
    from pendulab._internal.io import read_toml

    source = f"parameter file {path}"
    data = read_toml(path, source)
    table = data["params"] if isinstance(data.get("params"), Mapping) else data
    if not table:
        raise PendulabError(f"{source}: no parameters given (an empty file or [params] "
                            f"table); allowed a [params] table with any of {', '.join(NAMES)}")
    return Params.from_mapping(data, source=source), frozenset(table) & frozenset(NAMES)


def as_params(value: Any, where: str) -> Params:
    """``value`` as a :class:`Params`: a Params (unchanged), None (the paper's table) or a
    mapping ``{name: value}`` (validated, missing names the paper's); anything else is a
    one-line error naming ``where``."""
    if isinstance(value, Params):
        return value
    if value is None:
        return Params()
    if isinstance(value, Mapping):
        return Params.from_mapping(value, source=where)
    raise PendulabError(f"{where}: params: expected a pendulab Params, a mapping of "
                        f"parameter names to values or None, got {type(value).__name__}")


def stack(sets: Sequence[Params]) -> Params:
    """Stack parameter sets into one batched set with leading axis ``len(sets)``."""
    if not sets:
        raise PendulabError("stack: need at least one parameter set")
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *sets)


def table_rows(p: Params) -> list[tuple[str, str, str, str, str]]:
    """(symbol, value, unit, allowed range, description) rows, plus the derived J_p, for
    display."""
    rows = [(s.name, f"{float(np.real(getattr(p, s.name))):.6g}", s.unit,
             s.allowed.removesuffix(s.unit).strip(), s.description) for s in PARAMETERS]
    rows.append(("J_p", f"{float(np.real(p.J_p)):.6g}", "kg m^2", "derived",
                 "pendulum inertia about the pivot, (4/3) m_p l_p^2 (derived)"))
    return rows

