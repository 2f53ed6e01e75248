r"""Fixed-step integrators on the four state components, and an adaptive reference.

The fixed-step integrators take and return ``(x, x_dot, alpha, alpha_dot)`` as separate
components and accept an array namespace ``xp`` so the same code runs compiled (JAX),
batched (arrays of N) and on plain floats (the single Gymnasium environment). The voltage
is held constant over the step (zero-order hold).

* ``semi-implicit-euler`` (the paper's "semi-Euler"): velocities first, then positions
  with the *new* velocities; first order. It is symplectic (bounded energy error) only
  where the mass matrix is constant; the cart-pole's depends on alpha, so here it is
  simply a first-order method whose energy error shrinks like h (the tests check it).

  .. math:: v_{n+1} = v_n + h\,a(q_n, v_n, V),\qquad q_{n+1} = q_n + h\,v_{n+1}

* ``rk4``: classic fourth-order Runge–Kutta.
* :func:`solve_reference`: diffrax's 8th-order Dormand–Prince with adaptive steps, for
  validating the two above (``rtol = atol = 1e-12`` by default).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax.numpy as jnp

from pendulab._internal.validate import out_of_range
from pendulab.models import Model, get_model
from pendulab.params import Params

__all__ = [
    "INTEGRATORS",
    "ORDER",
    "Integrator",
    "State",
    "get_integrator",
    "rk4",
    "semi_implicit_euler",
    "solve_reference",
]

State = tuple[Any, Any, Any, Any]
Integrator = Callable[[Model, State, Any, Params, float, Any], State]


def semi_implicit_euler(model: Model, z: State, V: Any, p: Params, h: float, xp=jnp) -> State:
    """One symplectic-Euler step (velocities first, then positions)."""
    x, x_dot, alpha, alpha_dot = z
    x_ddot, alpha_ddot = model.accelerations(x, x_dot, alpha, alpha_dot, V, p, xp)
    x_dot = x_dot + h * x_ddot
    alpha_dot = alpha_dot + h * alpha_ddot
    return x + h * x_dot, x_dot, alpha + h * alpha_dot, alpha_dot


def rk4(model: Model, z: State, V: Any, p: Params, h: float, xp=jnp) -> State:
    """One classic Runge–Kutta step of order 4."""

    def f(s: State) -> State:
        return model.fields(*s, V, p, xp)

    def axpy(a: float, k: State, s: State) -> State:
        return tuple(si + a * ki for si, ki in zip(s, k, strict=True))  # type: ignore[return-value]

    k1 = f(z)
    k2 = f(axpy(h / 2, k1, z))
    k3 = f(axpy(h / 2, k2, z))
    k4 = f(axpy(h, k3, z))
    return tuple(zi + h / 6 * (a + 2 * b + 2 * c + d)  # type: ignore[return-value]
                 for zi, a, b, c, d in zip(z, k1, k2, k3, k4, strict=True))


INTEGRATORS: dict[str, Integrator] = {
    "semi-implicit-euler": semi_implicit_euler,
    "rk4": rk4,
}

#: Order of accuracy of each fixed-step integrator (checked by the tests).
ORDER: dict[str, int] = {"semi-implicit-euler": 1, "rk4": 4}


def get_integrator(name: str) -> Integrator:
    """The integrator registered as ``name`` (``semi-implicit-euler`` or ``rk4``)."""
    if isinstance(name, str) and name in INTEGRATORS:
        return INTEGRATORS[name]
    raise out_of_range("get_integrator", "integrator", name, "one of " + ", ".join(INTEGRATORS))


def solve_reference(model: str | Model, z0: Any, ts: Any, params: Params | None = None,
                    V: float | Callable[[Any, Any], Any] = 0.0, *, rtol: float = 1e-12,
                    atol: float = 1e-12, max_steps: int = 1_000_000) -> jnp.ndarray:
    """High-accuracy solution at times ``ts`` (``ts[0]`` is the initial time).

    ``V`` is a constant voltage or a smooth function ``V(t, z)``. Returns shape
    ``(len(ts), 4)``. Uses diffrax ``Dopri8`` with a PID step-size controller.
    """
    import diffrax

    f = get_model(model)
    p = Params() if params is None else params
    ts = jnp.asarray(ts, dtype=float)
    volt = V if callable(V) else (lambda t, z: V)

    def vector_field(t, z, args):
        return f(z, volt(t, z), p)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field), diffrax.Dopri8(), t0=ts[0], t1=ts[-1], dt0=1e-4,
        y0=jnp.asarray(z0, dtype=float), saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps)
    return sol.ys
