r"""Models of the rig: ``lab``, ``lab-as-printed``, ``simplified`` and ``lti``.

State ``z = (x, x_dot, alpha, alpha_dot)`` in SI units; ``alpha = 0`` is upright and
counter-clockwise is positive (the pendulum's centre of mass sits at
``(x - l_p sin alpha, l_p cos alpha)``); ``V`` is the motor voltage in volts.

Every model is mechanical, ``x'' = a_x(z, V)``, ``alpha'' = a_alpha(z, V)``, so a model is
defined by its *accelerations*. They are written once, against an array namespace ``xp``
(``jax.numpy`` for compiled and differentiated code, :mod:`math` for the fast scalar path
of the single Gymnasium environment), on the four state components separately
(structure of arrays: batched code passes four arrays of N, which vectorizes better than
an N x 4 array). Only ``+ - * /`` and ``xp.sin``/``xp.cos`` are used, so every model is
holomorphic and works with complex inputs (complex-step sensitivities).

All models share the DC-motor force on the cart (paper, section 2.1)

.. math:: F_c = \frac{K_g K_t}{R_m r_{mp}}\Big(V_m - \frac{K_g K_m}{r_{mp}}\dot x\Big).

The lab model is the paper's eq. ``Sys2ndOrder`` with the two errata of
``shared/reference/ERRATA.md`` fixed (denominator ``D`` and the power of ``r_mp`` in the
voltage term of ``alpha''``); ``lab-as-printed`` keeps the printed errors, only to show
their effect. ``docs/models.md`` has the equations in full.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import out_of_range
from pendulab.errors import PendulabError
from pendulab.params import Params, as_params

__all__ = [
    "MODELS",
    "STATE_BOUNDS",
    "STATE_NAMES",
    "STATE_UNITS",
    "Accelerations",
    "Model",
    "check_state_bounds",
    "check_state_shape",
    "force_voltage",
    "friction_voltage",
    "get_model",
    "lab",
    "lab_accelerations",
    "lab_as_printed",
    "lab_as_printed_accelerations",
    "lagrangian_energy",
    "linearize",
    "lti",
    "lti_accelerations",
    "lti_coefficients",
    "lti_matrices",
    "motor_force",
    "register_model",
    "simplified",
    "simplified_accelerations",
    "with_coulomb_friction",
    "wrap_angle",
]

#: (x, x_dot, alpha, alpha_dot, V, params, xp) -> (x_ddot, alpha_ddot)
Accelerations = Callable[..., tuple[Any, Any]]

STATE_NAMES: tuple[str, ...] = ("x", "x_dot", "alpha", "alpha_dot")
STATE_UNITS: tuple[str, ...] = ("m", "m/s", "rad", "rad/s")
#: The largest magnitude of each component of a given state (an initial state, a box's
#: corner): ten times what the IP02 can reach (its track is +/-0.4 m, its motor moves the
#: cart at under 1 m/s), a turn each way, a pendulum spun at 16 turns per second. Beyond
#: them a state is a typing error, not a rig (``1e300`` ran to a NaN-free nonsense).
STATE_BOUNDS: tuple[float, ...] = (4.0, 10.0, 2 * math.pi, 100.0)


def check_state_bounds(where: str, field: str, z: Any) -> None:
    """Refuse, in one line, a state (or states, last axis of 4) beyond :data:`STATE_BOUNDS`."""
    arr = np.abs(np.asarray(z, dtype=float))
    for i, (name, unit, bound) in enumerate(zip(STATE_NAMES, STATE_UNITS, STATE_BOUNDS,
                                                strict=True)):
        worst = float(np.max(arr[..., i])) if arr.size else 0.0
        if worst > bound:
            raise out_of_range(where, f"{field} {name}", worst,
                               f"[-{bound:g}, {bound:g}] {unit}")


def motor_force(x_dot: Any, V: Any, p: Params) -> Any:
    """F_c = K_g K_t / (R_m r_mp) * (V - K_g K_m x_dot / r_mp), in newtons."""
    return p.K_g * p.K_t / (p.R_m * p.r_mp) * (V - p.K_g * p.K_m * x_dot / p.r_mp)


def _sys2ndorder(x, x_dot, alpha, alpha_dot, V, p: Params, xp, *, as_printed: bool):
    r"""The paper's eq. ``Sys2ndOrder``; ``as_printed`` keeps its two printed errors.

    .. math::
        D\,\ddot x = -\tfrac{3 r^2 B_p \cos\alpha\,\dot\alpha}{l_p}
                     - 4 m_p l_p r^2 \sin\alpha\,\dot\alpha^2
                     - \tfrac{4 (R_m r^2 B_c + K_g^2 K_t K_m)}{R_m}\dot x
                     + 3 m_p r^2 g \cos\alpha \sin\alpha
                     + \tfrac{4 r K_g K_t}{R_m} V

        D\,\ddot\alpha = -\tfrac{3 M_r B_p}{m_p l_p^2}\dot\alpha
                     - 3 m_p r^2 \cos\alpha\sin\alpha\,\dot\alpha^2
                     - \tfrac{3 (R_m r^2 B_c + K_g^2 K_t K_m)\cos\alpha}{R_m l_p}\dot x
                     + \tfrac{3 M_r g \sin\alpha}{l_p}
                     + \tfrac{3 r^{k} \cos\alpha\, K_g K_t}{R_m l_p} V

    with ``r = r_mp`` and ``M_r = (m_c + m_p) r^2 + J_m K_g^2``. Lagrangian-consistent:
    ``D = (4 m_c + m_p) r^2 + 4 J_m K_g^2 + 3 m_p r^2 sin^2(alpha)`` and ``k = 1``.
    As printed: ``D = 4 (m_c + m_p) r^2 + 4 J_m K_g^2 + 3 m_p r^2 sin^2(alpha)`` and ``k = 2``.
    """
    s, c = xp.sin(alpha), xp.cos(alpha)
    r, r2 = p.r_mp, p.r_mp * p.r_mp
    M_r = (p.m_c + p.m_p) * r2 + p.J_m * p.K_g * p.K_g
    damping = p.R_m * r2 * p.B_c + p.K_g * p.K_g * p.K_t * p.K_m
    gain = p.K_g * p.K_t / p.R_m
    if as_printed:
        D = 4.0 * (p.m_c + p.m_p) * r2 + 4.0 * p.J_m * p.K_g**2 + 3.0 * p.m_p * r2 * s * s
        volt_alpha = 3.0 * r2 * c * gain * V / p.l_p
    else:
        D = (4.0 * p.m_c + p.m_p) * r2 + 4.0 * p.J_m * p.K_g**2 + 3.0 * p.m_p * r2 * s * s
        volt_alpha = 3.0 * r * c * gain * V / p.l_p
    x_ddot = (
        -3.0 * r2 * p.B_p * c * alpha_dot / p.l_p
        - 4.0 * p.m_p * p.l_p * r2 * s * alpha_dot * alpha_dot
        - 4.0 * damping * x_dot / p.R_m
        + 3.0 * p.m_p * r2 * p.g * c * s
        + 4.0 * r * gain * V
    ) / D
    alpha_ddot = (
        -3.0 * M_r * p.B_p * alpha_dot / (p.m_p * p.l_p * p.l_p)
        - 3.0 * p.m_p * r2 * c * s * alpha_dot * alpha_dot
        - 3.0 * damping * c * x_dot / (p.R_m * p.l_p)
        + 3.0 * M_r * p.g * s / p.l_p
        + volt_alpha
    ) / D
    return x_ddot, alpha_ddot


def lab_accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
    """The Lagrangian-consistent lab model (eq. ``Sys2ndOrder`` with the errata fixed)."""
    return _sys2ndorder(x, x_dot, alpha, alpha_dot, V, p, xp, as_printed=False)


def lab_as_printed_accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
    """Eq. ``Sys2ndOrder`` exactly as printed, errors included. Do not train on it."""
    return _sys2ndorder(x, x_dot, alpha, alpha_dot, V, p, xp, as_printed=True)


def simplified_accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
    r"""The simplified nonlinear model, eq. ``eq:SimplePhysics``.

    No damping (B_p = B_c = 0), no motor inertia (J_m = 0), point-mass pendulum:

    .. math::
        \begin{bmatrix} m_c + m_p & -m_p l_p \cos\alpha \\ -\cos\alpha & l_p \end{bmatrix}
        \begin{bmatrix} \ddot x \\ \ddot\alpha \end{bmatrix} =
        \begin{bmatrix} F_c - m_p l_p \sin\alpha\,\dot\alpha^2 \\ g \sin\alpha \end{bmatrix}

    solved in closed form (determinant ``l_p (m_c + m_p sin^2 alpha)``).
    """
    s, c = xp.sin(alpha), xp.cos(alpha)
    f1 = motor_force(x_dot, V, p) - p.m_p * p.l_p * s * alpha_dot * alpha_dot
    den = p.m_c + p.m_p * s * s
    x_ddot = (f1 + p.m_p * p.g * c * s) / den
    alpha_ddot = (c * f1 + (p.m_c + p.m_p) * p.g * s) / (p.l_p * den)
    return x_ddot, alpha_ddot


def lti_coefficients(p: Params) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Non-trivial entries (a22, a23, a42, a43, b2, b4) of eq. ``eq:LTI_with_Control``."""
    emf = p.K_g**2 * p.K_t * p.K_m / (p.R_m * p.r_mp**2 * p.m_c)
    b = p.K_g * p.K_t / (p.R_m * p.r_mp * p.m_c)
    return (-emf, p.m_p * p.g / p.m_c, -emf / p.l_p, (p.m_c + p.m_p) * p.g / (p.m_c * p.l_p),
            b, b / p.l_p)


def lti_matrices(p: Params) -> tuple[jax.Array, jax.Array]:
    """The printed matrices (A, B) of eq. ``eq:LTI_with_Control``; B has shape (4, 1)."""
    a22, a23, a42, a43, b2, b4 = lti_coefficients(p)
    zero, one = jnp.zeros_like(jnp.asarray(a22)), jnp.ones_like(jnp.asarray(a22))
    A = jnp.stack([jnp.stack([zero, one, zero, zero]),
                   jnp.stack([zero, a22, a23, zero]),
                   jnp.stack([zero, zero, zero, one]),
                   jnp.stack([zero, a42, a43, zero])])
    B = jnp.stack([zero, b2 * one, zero, b4 * one])[:, None]
    return A, B


def lti_accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
    """The paper's linear model, eq. ``eq:LTI_with_Control``."""
    a22, a23, a42, a43, b2, b4 = lti_coefficients(p)
    return (a22 * x_dot + a23 * alpha + b2 * V, a42 * x_dot + a43 * alpha + b4 * V)


@dataclass(frozen=True)
class Model:
    """A named plant. Calling it is the right-hand side ``f(z, V, params) -> dz/dt``."""

    name: str
    accelerations: Accelerations
    summary: str

    def fields(self, x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
        """dz/dt on separate components: (x_dot, x_ddot, alpha_dot, alpha_ddot)."""
        x_ddot, alpha_ddot = self.accelerations(x, x_dot, alpha, alpha_dot, V, p, xp)
        return x_dot, x_ddot, alpha_dot, alpha_ddot

    def __call__(self, z: Any, V: Any, params: Params | None = None) -> jax.Array:
        """f(z, V, params) -> dz/dt with z of shape (..., 4), V broadcastable to (...).

        Shapes are checked here (``z[..., 3]`` of a 3-vector would silently read a clamped
        index under JAX): they are static under ``jit``/``vmap``, so the check costs
        nothing at run time."""
        p = as_params(params, self.name)
        z = check_state_shape(self.name, "z", z)
        V = jnp.asarray(V)
        try:
            np.broadcast_shapes(z.shape[:-1], V.shape, p.batch_shape)
        except ValueError:
            raise PendulabError(f"{self.name}: shapes do not broadcast: z {z.shape} "
                                f"(batch {z.shape[:-1]}), V {V.shape}, params "
                                f"{p.batch_shape}") from None
        dz = self.fields(z[..., 0], z[..., 1], z[..., 2], z[..., 3], V, p, jnp)
        return jnp.stack(jnp.broadcast_arrays(*dz), axis=-1)

    def scalar_fields(self, z: tuple[float, float, float, float], V: float, p: Params):
        """dz/dt on Python floats via :mod:`math` (no JAX dispatch; ~1 us)."""
        return self.fields(*z, V, p, math)


def wrap_angle(alpha: Any) -> Any:
    """``alpha`` in ``[-pi, pi)``, 0 upright: ``(alpha + pi) mod 2 pi - pi``, the floor
    modulo of Python's and NumPy's and JAX's ``%`` alike (floats, arrays, traced values).
    The models count turns (``alpha`` is continuous); a swing-up, which may bring the
    pendulum up a turn away, is judged and drawn on this."""
    return (alpha + math.pi) % (2 * math.pi) - math.pi


def check_state_shape(where: str, field: str, z: Any) -> jax.Array:
    """``z`` as an array whose last axis is the 4 state components, or a one-line
    PendulabError. Works on tracers (only the static shape is read)."""
    try:
        z = jnp.asarray(z)
    except (TypeError, ValueError):
        raise out_of_range(where, field, z, "an array of shape (..., 4): x, x_dot, alpha, "
                           "alpha_dot") from None
    if z.ndim == 0 or z.shape[-1] != 4:
        raise out_of_range(where, f"{field}.shape", z.shape,
                           "(..., 4): the last axis is x, x_dot, alpha, alpha_dot")
    if z.dtype.kind not in "iufc":
        raise out_of_range(where, f"{field}.dtype", z.dtype, "real or complex numbers")
    return z


MODELS: dict[str, Model] = {}


def register_model(model: Model, *, overwrite: bool = False) -> Model:
    """Add a model to the registry so every tool (CLI, envs, analyses) can use it by name."""
    if model.name in MODELS and not overwrite:
        raise PendulabError(f"model {model.name!r} is already registered")
    MODELS[model.name] = model
    return model


def get_model(model: str | Model) -> Model:
    """Look a model up by name (or pass a :class:`Model` through).

    >>> get_model("lab").name
    'lab'
    """
    if isinstance(model, Model):
        return model
    if isinstance(model, str) and model in MODELS:
        return MODELS[model]
    raise out_of_range("get_model", "model", model, "one of " + ", ".join(sorted(MODELS)))


# The four built-in models, registered alike so that every tool finds them by name.
lab = register_model(Model(
    "lab", lab_accelerations,
    "detailed nonlinear lab model, Lagrangian-consistent (paper eq. Sys2ndOrder, errata fixed)"))
lab_as_printed = register_model(Model(
    "lab-as-printed", lab_as_printed_accelerations,
    "paper eq. Sys2ndOrder verbatim, with its two printed errors (for comparison only)"))
simplified = register_model(Model(
    "simplified", simplified_accelerations,
    "simplified nonlinear model (eq. SimplePhysics): no damping, no J_m, point mass"))
lti = register_model(Model(
    "lti", lti_accelerations,
    "linear model (eq. LTI_with_Control): the simplified model linearized at upright"))


def linearize(model: str | Model, z_eq: Any = 0.0, V_eq: Any = 0.0,
              params: Params | None = None) -> tuple[jax.Array, jax.Array]:
    r"""Jacobians of ``f`` at ``(z_eq, V_eq)`` by forward-mode AD:

    .. math::

        A = \frac{\partial f}{\partial z}\Big|_{(z_{eq}, V_{eq})}, \qquad
        B = \frac{\partial f}{\partial V}\Big|_{(z_{eq}, V_{eq})}

    so that ``d(dz)/dt ~ A dz + B dV`` near the equilibrium.

    Parameters
    ----------
    model : str or Model
        The plant.
    z_eq : array_like, shape (4,) or scalar
        Equilibrium state (default: upright at rest).
    V_eq : float
        Equilibrium voltage.
    params : Params, optional
        Default: the paper's table.

    Returns
    -------
    A : jax.Array, shape (4, 4)
    B : jax.Array, shape (4, 1)
        As python-control expects.

    Examples
    --------
    >>> A, B = linearize("lti")
    >>> bool(jnp.allclose(A, lti_matrices(Params())[0]))   # LTI: its own linearization
    True
    """
    f = get_model(model)
    p = as_params(params, "linearize")
    try:
        z_eq = jnp.asarray(z_eq, dtype=float)
        V_eq = jnp.asarray(V_eq, dtype=float)
    except (TypeError, ValueError):
        raise out_of_range("linearize", "z_eq, V_eq", f"{type(z_eq).__name__}, "
                           f"{type(V_eq).__name__}", "numbers: a state (4,) or a "
                           "scalar, and a voltage") from None
    if V_eq.shape != ():
        raise out_of_range("linearize", "V_eq.shape", V_eq.shape, "(): one voltage")
    if z_eq.shape not in ((), (4,)):
        raise out_of_range("linearize", "z_eq.shape", z_eq.shape,
                           "() or (4,): x, x_dot, alpha, alpha_dot")
    z_eq = jnp.broadcast_to(z_eq, (4,))
    A = jax.jacfwd(lambda z: f(z, V_eq, p))(z_eq)
    B = jax.jacfwd(lambda v: f(z_eq, v, p))(V_eq)
    return A, B[:, None]


def lagrangian_energy(model: str | Model, z: Any, params: Params | None = None) -> jax.Array:
    """Mechanical energy T + U of the Lagrangian behind ``lab`` or ``simplified`` (J).

    Lab: ``T = 1/2 (M x_dot^2 - 2 m_p l_p cos(alpha) x_dot alpha_dot + 4/3 m_p l_p^2
    alpha_dot^2)`` with ``M = m_c + m_p + J_m K_g^2 / r_mp^2``; simplified: point mass
    (``m_p l_p^2`` instead of ``4/3 m_p l_p^2``, no J_m). ``U = m_p g l_p cos(alpha)``.
    """
    name = get_model(model).name
    p = as_params(params, "lagrangian_energy")
    z = check_state_shape("lagrangian_energy", "z", z)
    x_dot, alpha, alpha_dot = z[..., 1], z[..., 2], z[..., 3]
    if name == "lab":
        M, J = p.m_c + p.m_p + p.J_m * p.K_g**2 / p.r_mp**2, 4.0 / 3.0 * p.m_p * p.l_p**2
    elif name == "simplified":
        M, J = p.m_c + p.m_p, p.m_p * p.l_p**2
    else:
        raise PendulabError(f"lagrangian_energy: defined for 'lab' and 'simplified', "
                            f"not {name!r}")
    T = 0.5 * (M * x_dot**2 - 2.0 * p.m_p * p.l_p * jnp.cos(alpha) * x_dot * alpha_dot
               + J * alpha_dot**2)
    return T + p.m_p * p.g * p.l_p * jnp.cos(alpha)


def friction_voltage(x_dot: Any, coulomb: Any, smoothing: Any, p: Params, xp=jnp) -> Any:
    r"""Voltage equivalent of the cart's Coulomb friction ``F = -F_c tanh(x_dot / v_eps)``.

    Every force on the cart enters the lab model as the motor force does (generalized force
    on x), and at a given speed the motor force is affine in V with slope
    ``dF/dV = K_g K_t / (R_m r_mp)`` (:func:`pendulab.models.motor_force`). So the friction
    is exactly ``Delta V = F / (dF/dV)`` added to the motor voltage, downstream of the DAC
    (friction does not saturate). tanh rather than sign: a smooth band of width ``v_eps``
    keeps the fixed-step integrator stable (stiffness ``F_c / (v_eps m)``).

    Parameters
    ----------
    x_dot
        Cart velocity (m/s).
    coulomb, smoothing
        ``F_c`` (N) and ``v_eps`` (m/s).
    p
        The parameters of the motor-force relation.
    xp
        The array namespace.

    Returns
    -------
    array
        The equivalent voltage ``Delta V`` (V).
    """
    return force_voltage(-coulomb * xp.tanh(x_dot / smoothing), p)


def force_voltage(force: Any, p: Params) -> Any:
    """The voltage whose motor force is ``force`` at any speed: ``F / (dF/dV)``, the motor
    force being affine in V with slope ``dF/dV = K_g K_t / (R_m r_mp)``
    (:func:`motor_force`). Every force on the cart that the models lack enters this way."""
    return force / (motor_force(0.0, 1.0, p) - motor_force(0.0, 0.0, p))


@cache
def with_coulomb_friction(model: Model) -> Model:
    """``model`` driven by ``V = (volts, F_c, v_eps)``: its own accelerations at the voltage
    plus :func:`friction_voltage`. No new dynamics; cached, so the compiled loop sees one
    object per base model."""
    base = model.accelerations

    def accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
        volts, coulomb, smoothing = V
        dv = friction_voltage(x_dot, coulomb, smoothing, p, xp)
        return base(x, x_dot, alpha, alpha_dot, volts + dv, p, xp)

    return Model(f"{model.name}+coulomb", accelerations,
                 f"{model.name} with Coulomb friction on the cart (virtual lab)")
