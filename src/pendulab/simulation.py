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

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import check_positive, out_of_range
from pendulab.controllers import saturate
from pendulab.errors import PendulabError
from pendulab.integrators import State, get_integrator
from pendulab.models import Model, get_model
from pendulab.params import Params

__all__ = ["DEFAULT_H", "DEFAULT_VOLTAGE_LIMIT", "Trajectory", "check_timing", "control_step",
           "integrate_held", "parse_box", "positive_seconds", "simulate", "steps_in",
           "whole_steps"]

DEFAULT_H = 0.01
DEFAULT_VOLTAGE_LIMIT = 10.0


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
    n = steps_in(span, step)
    if n < 1 or abs(n * step - span) > 1e-9 * max(span, 1.0):
        raise out_of_range(where, name, span,
                           f"a positive integer multiple of {step_name} ({step:g} s)")
    return n


def check_timing(duration: float, h: float, control_period: float | None, *,
                 name: str = "duration", where: str = "simulate") -> tuple[int, int]:
    """Validate (duration, h, control_period); return (control steps, plant substeps).
    ``name`` is what the caller calls the duration in its error messages."""
    positive_seconds(where, name, duration)
    positive_seconds(where, "h", h)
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
    return np.broadcast_shapes(z0.shape[:-1], params.batch_shape, *ctrl_shapes)


@partial(jax.jit, static_argnames=("model", "n", "substeps", "h", "integrator", "limit"))
def _rollout(z0, params, controller, *, model, n, substeps, h, integrator, limit):
    def period(z, _):
        z_next, V, states = control_step(model, controller, params, z, h=h,
                                         substeps=substeps, integrator=integrator,
                                         voltage_limit=limit)
        return z_next, (jnp.stack([jnp.stack(s, axis=-1) for s in states]), V)

    z_final, (zs, Vs) = jax.lax.scan(period, z0, None, length=n)
    V_final = saturate(controller(jnp.stack(z_final, axis=-1)), limit)
    return zs, Vs, V_final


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
        ``z (..., 4) -> V``, e.g. a :class:`~pendulab.controllers.Policy`.
    z0 : array_like, shape (..., 4)
        Initial state ``(x, x_dot, alpha, alpha_dot)`` in SI units.
    duration : float
        Seconds, a whole number of control periods.
    params : Params, optional
        The physical parameters (default: the paper's table); may be batched.
    h, control_period, integrator, voltage_limit
        Plant step (s), controller period (s, default ``h``), ``"semi-implicit-euler"``
        or ``"rk4"``, and the saturation (V).
    check_finite : bool
        Raise :class:`PendulabError` naming the first time a state became NaN or inf.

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
    p = Params() if params is None else params
    n, substeps = check_timing(duration, h, control_period)
    check_positive("simulate", "voltage_limit", voltage_limit, "V")
    z0 = jnp.asarray(z0, dtype=float)
    if z0.shape[-1:] != (4,) or not bool(jnp.all(jnp.isfinite(z0))):
        raise out_of_range("simulate", "z0", np.asarray(z0).tolist(),
                           "finite states of shape (..., 4): x, x_dot, alpha, alpha_dot")
    batch = _batch_shape(z0, p, controller)
    z0b = tuple(jnp.broadcast_to(z0[..., i], batch) for i in range(4))
    zs, Vs, V_final = _rollout(z0b, p, controller, model=f, n=n, substeps=substeps,
                               h=float(h), integrator=integrator, limit=float(voltage_limit))
    # zs: (n, substeps, *batch, 4) -> (*batch, n*substeps, 4), with z0 in front
    zs = jnp.moveaxis(zs.reshape((n * substeps, *batch, 4)), 0, -2)
    z = np.concatenate([np.asarray(jnp.stack(z0b, -1))[..., None, :], np.asarray(zs)], -2)
    V = np.concatenate([np.repeat(np.moveaxis(np.asarray(Vs), 0, -1), substeps, axis=-1),
                        np.asarray(V_final)[..., None]], axis=-1)
    t = np.arange(n * substeps + 1) * float(h)
    if check_finite and not np.all(np.isfinite(z)):
        k = int(np.argmax(~np.all(np.isfinite(z.reshape(-1, z.shape[-2], 4)), axis=(0, 2))))
        raise PendulabError(f"simulation diverged: non-finite state at t = {t[k]:g} s")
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
    low, high = arr
    for i, name in enumerate(("x", "x_dot", "alpha", "alpha_dot")):
        if not low[i] < high[i]:
            raise PendulabError(f"parse_box: box {name} interval ({low[i]:g}, {high[i]:g}) is "
                                f"{'empty' if low[i] == high[i] else 'inverted'}; "
                                "allowed low < high")
    return low, high
