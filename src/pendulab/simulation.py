"""Closed-loop simulation: controller sampled every control period, zero-order hold.

The plant integrates with its own fixed step ``h``; the controller is evaluated every
``control_period`` (an integer multiple of ``h``) and its voltage, saturated to
``+/- voltage_limit``, is held until the next sample. With the paper's defaults
(``h = control_period = 0.01``, semi-implicit Euler) one control step is one training
step of Algorithm 1.

:func:`control_step` is the unit every other part of pendulab builds on (environments,
training, region of attraction, virtual lab): one control period, pure JAX, on state
components. :func:`simulate` records whole trajectories, batched over initial conditions,
parameter sets and controllers by broadcasting their leading axes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.validate import check_number, check_positive, out_of_range
from pendulab.controllers import saturate
from pendulab.errors import PendulabError
from pendulab.integrators import State, get_integrator
from pendulab.models import Model, check_state_bounds, get_model
from pendulab.params import Params, as_params

__all__ = ["DEFAULT_H", "DEFAULT_VOLTAGE_LIMIT", "DIVERGED_STATE", "MAX_DURATION",
           "MAX_PLANT_STEPS", "TRAJECTORY_BYTES", "Trajectory", "check_controller",
           "check_output", "check_timing", "control_step", "integrate_held",
           "parse_box", "positive_seconds", "simulate", "steps_in", "whole_steps"]

DEFAULT_H = 0.01
DEFAULT_VOLTAGE_LIMIT = 10.0
#: The longest run :func:`simulate` records (s): about 11.6 days of the rig.
MAX_DURATION = 1e6
#: The most plant steps one recorded trajectory may have (``duration / h``): 1e8 steps
#: are 4 GB of float64 states per trajectory before any copy.
MAX_PLANT_STEPS = 10**8
#: Bytes :func:`simulate` holds per recorded plant step and trajectory at its peak: the
#: scan's output, its reordered copy and the returned arrays (3 x (4 states + V) x 8 B).
TRAJECTORY_BYTES = 3 * 5 * 8


def integrate_held(model: Model, params: Params, z: State, V: Any, *, h: float = DEFAULT_H,
                   substeps: int = 1, integrator: str = "semi-implicit-euler", xp=jnp,
                   ) -> tuple[State, list[State]]:
    """Hold the voltage ``V`` for ``substeps`` plant steps of ``h``:
    ``z_{k+1} = step(f, z_k, V, p, h)``, ``k = 0 .. substeps - 1``.

    Returns ``(z_next, states)``, ``states`` the state after each plant step (its last
    entry is ``z_next``). The zero-order hold of every closed loop in pendulab.
    """
    step = get_integrator(integrator)
    states = []
    for _ in range(substeps):
        z = step(model, z, V, params, h, xp)
        states.append(z)
    return z, states


def control_step(model: Model, controller: Callable[[Any], Any], params: Params, z: State,
                 *, h: float = DEFAULT_H, substeps: int = 1,
                 integrator: str = "semi-implicit-euler",
                 voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, xp=jnp,
                 ) -> tuple[State, Any, list[State]]:
    """One control period: sample the controller at ``z``, saturate, hold, integrate.

    ``V = clip(pi(z), -V_max, V_max)``, then :func:`integrate_held` for ``substeps``
    plant steps. Returns ``(z_next, V, intermediate_states)``; ``intermediate_states``
    holds the state after each plant step (its last entry is ``z_next``).
    """
    if not callable(controller):
        raise PendulabError(f"control_step: controller: expected a callable z (..., 4) -> V "
                            f"(e.g. a Policy), got {type(controller).__name__}")
    params = as_params(params, "control_step")
    if not isinstance(z, tuple | list) or len(z) != 4:
        raise out_of_range("control_step", "z", f"{type(z).__name__} of {len(z)}"
                           if isinstance(z, tuple | list) else type(z).__name__,
                           "a state (x, x_dot, alpha, alpha_dot): 4 components")
    V = saturate(controller(xp.stack(z, axis=-1)), voltage_limit, xp)
    z, states = integrate_held(model, params, z, V, h=h, substeps=substeps,
                               integrator=integrator, xp=xp)
    return z, V, states


def positive_seconds(where: str, name: str, value: Any) -> float:
    """``value`` as a float, or a PendulabError unless it is a finite number > 0 (s)."""
    return check_positive(where, name, value, "s")


def steps_in(span: float, step: float) -> int:
    """The number of whole steps of length ``step`` in ``span`` (``round(span / step)``),
    for spans already checked by :func:`whole_steps`."""
    return round(span / step)


def whole_steps(where: str, name: str, span: float, step: float, step_name: str = "h") -> int:
    """``span / step`` as an integer >= 1, or a PendulabError naming ``name``."""
    if not np.isfinite(span / step):  # 1e300 / 1e-300: round() would raise OverflowError
        raise out_of_range(where, name, span, f"a positive integer multiple of {step_name} "
                           f"({step:g} s), a finite number of steps")
    n = steps_in(span, step)
    if n < 1 or abs(n * step - span) > 1e-9 * max(span, 1.0):
        raise out_of_range(where, name, span,
                           f"a positive integer multiple of {step_name} ({step:g} s)")
    return n


def check_timing(duration: float, h: float, control_period: float | None, *,
                 name: str = "duration", where: str = "simulate",
                 max_duration: float | None = None, max_steps: int | None = None,
                 ) -> tuple[int, int]:
    """Validate (duration, h, control_period); return (control steps, plant substeps).
    ``name`` is what the caller calls the duration in its error messages; ``max_duration``
    (s) and ``max_steps`` (plant steps, ``duration / h``) bound the run when given."""
    check_number(where, name, duration, low=0.0, low_open=True, high=max_duration, unit="s")
    positive_seconds(where, "h", h)
    if max_steps is not None and duration / h > max_steps * (1 + 1e-12):
        raise out_of_range(where, name, duration,
                           f"(0, {max_steps * h:g}] s: at most {max_steps:.0e} plant steps "
                           f"of h = {h:g} s")
    period = h if control_period is None else positive_seconds(where, "control_period",
                                                               control_period)
    substeps = whole_steps(where, "control_period", period, h)
    n = whole_steps(where, name, duration, period, "the control period")
    return n, substeps


@dataclass(frozen=True)
class Trajectory:
    """A simulated run. ``z[..., k, :]`` and ``V[..., k]`` belong to time ``t[k]``;
    ``V[..., k]`` is the voltage held from ``t[k]`` to the next plant step."""

    t: np.ndarray
    z: np.ndarray
    V: np.ndarray

    def to_csv(self, path: str) -> None:
        """Write ``t,x,x_dot,alpha,alpha_dot,V`` (SI units) atomically; single runs only."""
        from pendulab._internal.io import atomic_write_text

        if self.z.ndim != 2:
            raise PendulabError(f"to_csv: one trajectory at a time (batch shape "
                                f"{self.z.shape[:-2]})")
        table = np.column_stack([self.t, self.z, self.V])
        lines = ["t,x,x_dot,alpha,alpha_dot,V"]
        lines += [",".join(f"{v:.10g}" for v in row) for row in table]
        atomic_write_text(path, "\n".join(lines) + "\n")


def _batch_shape(z0: jax.Array, params: Params, controller: Any) -> tuple[int, ...]:
    ctrl_shapes = [np.shape(leaf)[:-2] for leaf in getattr(controller, "weights", ())]
    try:
        return np.broadcast_shapes(z0.shape[:-1], params.batch_shape, *ctrl_shapes)
    except ValueError:
        raise PendulabError(f"simulate: batch shapes do not broadcast: z0 {z0.shape[:-1]}, "
                            f"params {params.batch_shape}, controller weights "
                            f"{', '.join(map(str, ctrl_shapes)) or '()'}") from None


class _Static:
    """A controller that is not a pytree of arrays (a plain function), passed to the
    compiled loop as a static argument: hashed by identity, as the function it wraps."""

    def __init__(self, fn: Callable[[Any], Any]) -> None:
        self.fn = fn

    def __hash__(self) -> int:
        return id(self.fn)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Static) and other.fn is self.fn


def _is_array_pytree(controller: Any) -> bool:
    leaves = jax.tree.leaves(controller)
    return all(isinstance(x, jax.Array | np.ndarray | np.generic | int | float | complex)
               for x in leaves)


_CONTROLLER_IS = ("a Policy or a JAX-traceable function z (..., 4) -> V written with "
                  "jax.numpy (no NumPy conversion or Python branch on the state)")


def check_controller(where: str, controller: Any, batch: tuple[int, ...],
                     dtype: Any = jnp.float64) -> tuple[int, ...]:
    """Trace ``controller`` once on abstract states of shape ``batch + (4,)`` (no
    computation): the shape of its output, which must broadcast to ``batch``, or one line
    saying what a controller must be."""
    if not callable(controller):
        raise PendulabError(f"{where}: controller: expected {_CONTROLLER_IS}, got "
                            f"{type(controller).__name__}")
    try:
        out = jax.eval_shape(controller, jax.ShapeDtypeStruct((*batch, 4), dtype))
    except (TypeError, jax.errors.JAXIndexError) as err:  # tracer conversions included
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        name = getattr(controller, "__name__", type(controller).__name__)
        raise PendulabError(f"{where}: controller {name} cannot be traced by JAX ({first}); "
                            f"a controller must be {_CONTROLLER_IS}") from None
    shape = getattr(out, "shape", None)
    if shape is None or np.dtype(out.dtype).kind not in "iufc" or not _broadcasts(shape, batch):
        raise PendulabError(f"{where}: controller: its output for states of shape "
                            f"{(*batch, 4)} is {_describe(out)}; allowed one voltage per "
                            f"state, shape {batch} (or one that broadcasts to it)")
    return tuple(shape)


def _broadcasts(shape: tuple[int, ...], batch: tuple[int, ...]) -> bool:
    try:
        return np.broadcast_shapes(tuple(shape), batch) == batch
    except ValueError:
        return False


def _describe(out: Any) -> str:
    shape = getattr(out, "shape", None)
    return (f"an array of shape {tuple(shape)} and dtype {out.dtype}" if shape is not None
            else f"a {type(out).__name__}")


@partial(jax.jit, static_argnames=("model", "n", "substeps", "h", "integrator", "limit",
                                   "static"))
def _rollout(z0, params, controller, *, model, n, substeps, h, integrator, limit, static):
    ctrl = controller if static is None else static.fn

    def period(z, _):
        z_next, V, states = control_step(model, ctrl, params, z, h=h,
                                         substeps=substeps, integrator=integrator,
                                         voltage_limit=limit)
        V = jnp.broadcast_to(V, z_next[0].shape)
        return z_next, (jnp.stack([jnp.stack(s, axis=-1) for s in states]), V)

    z_final, (zs, Vs) = jax.lax.scan(period, z0, None, length=n)
    V_final = saturate(ctrl(jnp.stack(z_final, axis=-1)), limit)
    return zs, Vs, jnp.broadcast_to(V_final, z_final[0].shape)


#: A state beyond this has diverged whatever the controller says there: the models
#: square its components (alpha_dot^2), which overflow float64 from about 1e154 on.
DIVERGED_STATE = 1e150


def check_output(where: str, z: np.ndarray, V: np.ndarray, at: str = "") -> None:
    """Raise naming the first of the states ``z`` (N, 4) where the (saturated) voltage
    ``V`` (N,) is NaN although the state is finite and not diverged: the controller's
    fault (saturation maps +/-inf to the limit, so only NaN gets through). ``at`` says
    where in the run (``"t = 2 s, "``, ``"the initial "``)."""
    with np.errstate(invalid="ignore"):
        bad = np.all(np.abs(z) <= DIVERGED_STATE, axis=-1) & ~np.isfinite(V)
    if bad.any():
        i = int(np.argmax(bad))
        which = f" (trajectory {i})" if len(z) > 1 else ""
        raise PendulabError(f"{where}: the controller's output is not finite ({V[i]:g}) at "
                            f"{at}state ({', '.join(f'{v:.6g}' for v in z[i])}){which}: "
                            "check the policy's weights")


def _check_finite(t: np.ndarray, z: np.ndarray, V: np.ndarray) -> None:
    """After the run (the compiled loop checks nothing): a NaN voltage held from a finite,
    not yet diverged state is the controller's fault (:func:`check_output`); a
    non-finite state before that is a diverged simulation."""
    zf = z.reshape(-1, z.shape[-2], 4)
    Vf = V.reshape(-1, V.shape[-1])
    with np.errstate(invalid="ignore"):
        bad_V = np.all(np.abs(zf) <= DIVERGED_STATE, axis=-1) & ~np.isfinite(Vf)
    bad_z = ~np.all(np.isfinite(zf), axis=-1)            # (runs, times)
    k_V = int(np.argmax(bad_V.any(axis=0))) if bad_V.any() else len(t)
    k_z = int(np.argmax(bad_z.any(axis=0))) if bad_z.any() else len(t)
    if k_V < k_z:
        run = int(np.argmax(bad_V[:, k_V]))
        index = tuple(int(i) for i in np.unravel_index(run, z.shape[:-2]))
        check_output("simulate", zf[run, k_V:k_V + 1], Vf[run, k_V:k_V + 1],
                     f"t = {t[k_V]:g} s{f' (run {index})' if index else ''}, ")
    if k_z < len(t):
        raise PendulabError(f"simulation diverged: non-finite state at t = {t[k_z]:g} s")
    if not np.all(np.isfinite(Vf)):  # a NaN voltage only where the state had blown up
        k = int(np.argmax((~np.isfinite(Vf)).any(axis=0)))
        raise PendulabError(f"simulation diverged: the state exceeds {DIVERGED_STATE:g} at "
                            f"t = {t[k]:g} s, where the controller's output is not finite")


def simulate(model: str | Model, controller: Callable[[Any], Any], z0: Any,
             duration: float, params: Params | None = None, *, h: float = DEFAULT_H,
             control_period: float | None = None, integrator: str = "semi-implicit-euler",
             voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, check_finite: bool = True,
             ) -> Trajectory:
    r"""Simulate the closed loop from ``z0`` for ``duration`` seconds.

    Every control period ``T = control_period`` (a multiple of ``h``) the controller is
    sampled and its voltage held (zero-order hold) while the plant integrates:

    .. math::

        V_k = \mathrm{clip}(\pi(z(kT)), -V_{max}, V_{max}), \qquad
        \dot z = f(z, V_k, p) \ \text{on}\ [kT, (k+1)T)

    (:func:`control_step`). Leading axes of ``z0``, of the parameter leaves and of the
    controller's weights broadcast against each other.

    Parameters
    ----------
    model : str or Model
        ``"lab"``, ``"lab-as-printed"``, ``"simplified"``, ``"lti"`` or a registered model.
    controller : callable
        ``z (..., 4) -> V``: a :class:`~pendulab.controllers.Policy` or any function that
        JAX can trace (written with ``jax.numpy``); checked by :func:`check_controller`.
    z0 : array_like, shape (..., 4)
        Initial state ``(x, x_dot, alpha, alpha_dot)`` in SI units.
    duration : float
        Seconds, a whole number of control periods; at most :data:`MAX_DURATION` and
        :data:`MAX_PLANT_STEPS` plant steps, and refused before it starts when its
        trajectories (:data:`TRAJECTORY_BYTES` per plant step and run) would not fit in
        half the free memory.
    params : Params or mapping, optional
        The physical parameters (default: the paper's table); may be batched. A mapping
        ``{name: value}`` is validated into a :class:`~pendulab.params.Params`.
    h, control_period, integrator, voltage_limit
        Plant step (s), controller period (s, default ``h``), ``"semi-implicit-euler"``
        or ``"rk4"``, and the saturation (V).
    check_finite : bool
        Raise :class:`PendulabError` naming the first time a state became NaN or inf, or,
        when the controller's output was NaN at a finite state, that time and state.

    Returns
    -------
    Trajectory
        ``t`` (n + 1,), ``z`` (..., n + 1, 4) and the held ``V`` (..., n + 1).

    Examples
    --------
    >>> import pendulab as pl
    >>> tr = pl.simulate("lti", pl.zero(), [0.0, 0.0, 0.01, 0.0], 0.5)
    >>> tr.z.shape, bool(tr.z[-1, 2] > 0.01)    # uncontrolled: it falls
    ((51, 4), True)
    """
    f = get_model(model)
    get_integrator(integrator)
    p = as_params(params, "simulate")
    n, substeps = check_timing(duration, h, control_period, max_duration=MAX_DURATION,
                               max_steps=MAX_PLANT_STEPS)
    check_positive("simulate", "voltage_limit", voltage_limit, "V")
    try:
        z0 = jnp.asarray(z0, dtype=float)
    except (TypeError, ValueError):  # ragged, text, complex
        raise out_of_range("simulate", "z0", z0, "finite states of shape (..., 4): x, "
                           "x_dot, alpha, alpha_dot") from None
    if z0.shape[-1:] != (4,) or not bool(jnp.all(jnp.isfinite(z0))):
        raise out_of_range("simulate", "z0", np.asarray(z0).tolist(),
                           "finite states of shape (..., 4): x, x_dot, alpha, alpha_dot")
    batch = _batch_shape(z0, p, controller)
    check_memory("simulate", "duration", float(duration),
                 TRAJECTORY_BYTES * math.prod(batch) * (n * substeps + 1),
                 "lower duration, raise h, or simulate fewer states at a time")
    check_controller("simulate", controller, batch)
    dynamic = _is_array_pytree(controller)
    z0b = tuple(jnp.broadcast_to(z0[..., i], batch) for i in range(4))
    zs, Vs, V_final = _rollout(z0b, p, controller if dynamic else None, model=f, n=n,
                               substeps=substeps, h=float(h), integrator=integrator,
                               limit=float(voltage_limit),
                               static=None if dynamic else _Static(controller))
    # zs: (n, substeps, *batch, 4) -> (*batch, n*substeps, 4), with z0 in front
    zs = jnp.moveaxis(zs.reshape((n * substeps, *batch, 4)), 0, -2)
    z = np.concatenate([np.asarray(jnp.stack(z0b, -1))[..., None, :], np.asarray(zs)], -2)
    V = np.concatenate([np.repeat(np.moveaxis(np.asarray(Vs), 0, -1), substeps, axis=-1),
                        np.asarray(V_final)[..., None]], axis=-1)
    t = np.arange(n * substeps + 1) * float(h)
    if check_finite:
        _check_finite(t, z, V)
    return Trajectory(t=t, z=z, V=V)


def parse_box(box: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` 4-vectors of the initial-state box.

    ``box`` is ``(low, high)`` with two numbers (the same interval for x, x_dot, alpha and
    alpha_dot) or two 4-vectors (per component, in state order). ``low < high``
    componentwise: an empty or inverted box is an error.
    """
    try:
        arr = np.asarray(box, dtype=float)
    except (TypeError, ValueError):
        raise PendulabError(f"parse_box: box expected (low, high) as two numbers or two 4-vectors, "
                            f"got {box!r}") from None
    if arr.shape == (2,):
        arr = np.repeat(arr[:, None], 4, axis=1)
    if arr.shape != (2, 4):
        raise PendulabError(f"parse_box: box expected (low, high) as two numbers or two 4-vectors "
                            f"(x, x_dot, alpha, alpha_dot), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PendulabError(f"parse_box: box bounds must be finite, got {box!r}")
    check_state_bounds("parse_box", "box", arr)
    low, high = arr
    for i, name in enumerate(("x", "x_dot", "alpha", "alpha_dot")):
        if not low[i] < high[i]:
            raise PendulabError(f"parse_box: box {name} interval ({low[i]:g}, {high[i]:g}) is "
                                f"{'empty' if low[i] == high[i] else 'inverted'}; "
                                "allowed low < high")
    return low, high
