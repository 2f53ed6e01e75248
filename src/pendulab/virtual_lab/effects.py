r"""What a real rig has and the training models leave out: the virtual lab's unmodelled
effects (``[effects]`` of a lab configuration, :class:`~pendulab.virtual_lab.sections.
EffectsConfig`; the plausible ranges and their reasons in ``docs/virtual-lab.md``).

Each effect enters the one plant of the virtual lab (:func:`pendulab.virtual_lab.kernel.
plant_period`, which the rig's virtual board runs too) without writing any dynamics
again:

* **Forces on the cart** (Stribeck friction, the cable) enter as the motor force does:
  the lab model's force on ``x`` is affine in the voltage with slope
  ``dF/dV = K_g K_t / (R_m r_mp)`` (:func:`pendulab.models.motor_force`), so a force ``F``
  is exactly the voltage ``F / (dF/dV)`` added at the motor
  (:func:`pendulab.models.force_voltage`), as :func:`pendulab.models.friction_voltage`
  does for Coulomb friction:

  .. math:: F = -\big(F_c + (F_s - F_c)^+ e^{-(\dot x / v_s)^2}\big)
              \tanh(\dot x / v_\varepsilon) - k_c x + F_b - d_c \dot x .

* **Pivot friction** ``tau = -T_c tanh(alpha_dot / w_eps)`` enters as extra hinge damping:
  in the lab model the pivot's generalized force is ``-B_p alpha_dot`` and ``B_p`` appears
  nowhere else, so ``B_p + T_c tanh(alpha_dot / w_eps) / alpha_dot`` (limit ``T_c / w_eps``
  at rest) is exactly that torque (:func:`pivot_damping`; a test checks it against the
  Lagrangian's mass matrix). Only the lab models have ``B_p``; the checks refuse pivot
  friction on the others.
* **The amplifier and the motor's dead zone** act between the DAC and the motor:
  ``V_m = u - clip(u, -V_dz, V_dz)``, ``u = g V + V_0`` (:func:`motor_voltage`). The logs
  keep the DAC's voltage, as a rig's log does: the error is the rig's secret.
* **The cart encoder** reads through a play of width ``b`` (the encoder pinion's backlash
  on the rack, a play operator on the sampled position) and a scale error ``e``; the
  pendulum encoder has a zero error ``alpha_0`` (:func:`measure`):
  ``p_k = clip(p_{k-1}, x_k - b/2, x_k + b/2)``, ``y = Q(p_k (1 + e), alpha_k + alpha_0)``.
* **Timing jitter**: each period's new voltage reaches the motor ``d_k`` late,
  ``d_k = min(j E_k, T)``, ``E_k ~ Exp(1)`` from the run's noise key
  (:func:`late_draws`), the previous voltage held until then. A plant step that the update
  falls inside holds the time-weighted mean of the two (:func:`held_volts`): exact where
  ``d_k`` is a whole number of plant steps, the same impulse otherwise.

Every function is pure, on per-run scalars, for ``jax.numpy`` or NumPy (``xp``), so the
lab's compiled loop and the rig's virtual board compute the same numbers. With every
effect off (:func:`has_effects` False) none of this is compiled in: the lab's program is
the one without effects, bit for bit.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import jax
import jax.numpy as jnp

from pendulab.models import Model, force_voltage
from pendulab.params import Params
from pendulab.virtual_lab.sections import EffectsConfig

__all__ = ["JITTER_STREAM", "MAGNITUDES", "PLANT_INPUTS", "SENSOR_INPUTS", "approach_seen",
           "cart_force", "has_effects", "held_volts", "late_draws", "measure",
           "motor_voltage", "pivot_damping", "plant_inputs", "sensor_inputs",
           "with_rig_effects"]

#: The fields of :class:`EffectsConfig` whose value switches an effect on (the others,
#: ``stribeck_velocity`` and ``pivot_smoothing``, only shape one), each with its "off".
MAGNITUDES: dict[str, float] = {
    "stiction": 0.0, "pivot_friction": 0.0, "amplifier_gain": 1.0, "amplifier_offset": 0.0,
    "dead_zone": 0.0, "cable_stiffness": 0.0, "cable_bias": 0.0, "cable_drag": 0.0,
    "backlash": 0.0, "x_scale_error": 0.0, "alpha_offset": 0.0, "jitter": 0.0,
}
#: The plant's inputs (:func:`plant_inputs`), per run scalars in the compiled loop.
PLANT_INPUTS = ("coulomb", "smoothing", "stiction", "stribeck_velocity", "pivot_friction",
                "pivot_smoothing", "amplifier_gain", "amplifier_offset", "dead_zone",
                "cable_stiffness", "cable_bias", "cable_drag")
#: The sensors' inputs (:func:`sensor_inputs`).
SENSOR_INPUTS = ("backlash", "x_scale_error", "alpha_offset")
#: ``fold_in`` of a run's noise key that draws its timing jitter (the noise draws stay as
#: they were).
JITTER_STREAM = 0x6A17


def has_effects(effects: EffectsConfig) -> bool:
    """Whether any effect is on (a magnitude of :data:`MAGNITUDES` is not its "off")."""
    return any(getattr(effects, k) != off for k, off in MAGNITUDES.items())


def plant_inputs(cfg: Any) -> dict[str, jax.Array]:
    """The plant's effect inputs of a lab configuration (its ``[plant]`` Coulomb friction
    included), name -> 0-d array."""
    e, pl = cfg.effects, cfg.plant
    values = {"coulomb": pl.coulomb_friction, "smoothing": pl.friction_smoothing,
              **{k: getattr(e, k) for k in PLANT_INPUTS[2:]}}
    return {k: jnp.asarray(float(values[k])) for k in PLANT_INPUTS}


def sensor_inputs(effects: EffectsConfig) -> dict[str, jax.Array]:
    """The encoders' effect inputs, name -> 0-d array."""
    return {k: jnp.asarray(float(getattr(effects, k))) for k in SENSOR_INPUTS}


def cart_force(x: Any, x_dot: Any, e: dict, xp=jnp) -> Any:
    r"""The unmodelled forces on the cart (N): Stribeck friction and the cable,

    .. math:: F = -\big(F_c + (F_s - F_c)^+ e^{-(\dot x / v_s)^2}\big)
              \tanh(\dot x / v_\varepsilon) - k_c x + F_b - d_c \dot x .

    ``(F_s - F_c)^+``: no Stribeck peak where ``stiction`` is 0.
    """
    peak = xp.maximum(e["stiction"] - e["coulomb"], 0.0)
    level = e["coulomb"] + peak * xp.exp(-(x_dot / e["stribeck_velocity"]) ** 2)
    friction = -level * xp.tanh(x_dot / e["smoothing"])
    return friction - e["cable_stiffness"] * x + e["cable_bias"] - e["cable_drag"] * x_dot


def motor_voltage(V: Any, e: dict, xp=jnp) -> Any:
    """The motor's effective voltage from the DAC's ``V``: the amplifier's gain and offset,
    then the dead zone, ``u - clip(u, -V_dz, V_dz)`` with ``u = g V + V_0`` (``V``
    itself, exactly, with every one off)."""
    u = e["amplifier_gain"] * V + e["amplifier_offset"]
    return u - xp.clip(u, -e["dead_zone"], e["dead_zone"])


def pivot_damping(alpha_dot: Any, e: dict, xp=jnp) -> Any:
    """The hinge damping (N m s/rad) whose torque ``-B alpha_dot`` is the pivot's Coulomb
    friction ``-T_c tanh(alpha_dot / w_eps)``: ``T_c tanh(alpha_dot / w_eps) / alpha_dot``,
    ``T_c / w_eps`` at rest."""
    w_eps = e["pivot_smoothing"]
    small = xp.abs(alpha_dot) < 1e-6 * w_eps
    ratio = xp.where(small, 1.0 / w_eps,
                     xp.tanh(alpha_dot / w_eps) / xp.where(small, 1.0, alpha_dot))
    return e["pivot_friction"] * ratio


@cache
def with_rig_effects(model: Model) -> Model:
    """``model`` driven by ``V = (volts, inputs)`` (:func:`plant_inputs`): its own
    accelerations at the motor's voltage (:func:`motor_voltage`) plus the cart's forces
    (:func:`cart_force`, :func:`~pendulab.models.force_voltage`), with the pivot's
    friction as extra hinge damping (:func:`pivot_damping`). No new dynamics; cached, one
    object per base model."""
    base = model.accelerations

    def accelerations(x, x_dot, alpha, alpha_dot, V, p: Params, xp=jnp):
        volts, e = V
        drive = motor_voltage(volts, e, xp) + force_voltage(cart_force(x, x_dot, e, xp), p)
        p = p.unchecked_replace(B_p=p.B_p + pivot_damping(alpha_dot, e, xp))
        return base(x, x_dot, alpha, alpha_dot, drive, p, xp)

    return Model(f"{model.name}+effects", accelerations,
                 f"{model.name} with the rig's unmodelled effects (virtual lab)")


def measure(x: Any, alpha: Any, play: Any, s: dict, xp=jnp) -> tuple[Any, Any, Any]:
    """What the encoders see before they count: ``(x_seen, alpha_seen, play)``, the play
    operator ``p = clip(play, x - b/2, x + b/2)`` (the encoder pinion's position on the
    rack), ``x_seen = p (1 + e)`` and ``alpha_seen = alpha + alpha_0``."""
    half = 0.5 * s["backlash"]
    play = xp.clip(play, x - half, x + half)
    return play * (1.0 + s["x_scale_error"]), alpha + s["alpha_offset"], play


def approach_seen(z0: Any, sensing: dict, xp=jnp) -> tuple[Any, Any]:
    """The encoders' view of the hand's approach to ``z0``: positions and velocities
    ``(x (1 + e), alpha + alpha_0)``, ``(x_dot (1 + e), alpha_dot)`` (no play: the cart is
    at rest, the encoder pinion centred in its gap)."""
    scale = 1.0 + sensing["x_scale_error"]
    return (xp.stack([z0[0] * scale, z0[2] + sensing["alpha_offset"]]),
            xp.stack([z0[1] * scale, z0[3]]))


def late_draws(key: jax.Array, n: int, jitter: float, T: float) -> jax.Array:
    """``(n,)`` latenesses of a run's voltage updates (s): ``min(jitter E_k, T)``,
    ``E_k ~ Exp(1)`` from ``fold_in(key, JITTER_STREAM)`` (zeros without jitter)."""
    draws = jax.random.exponential(jax.random.fold_in(key, JITTER_STREAM), (n,))
    return jnp.minimum(jitter * draws, T)


def held_volts(V_now: Any, V_prev: Any, late: Any, h: float, substeps: int, xp=jnp) -> Any:
    """``(substeps,)`` voltages the plant steps of one period hold when the new voltage
    ``V_now`` arrives ``late`` s into it: step ``i`` holds ``V_now + f_i (V_prev - V_now)``,
    ``f_i = clip((late - i h) / h, 0, 1)`` the part of it still under ``V_prev``."""
    f = xp.clip((late - h * xp.arange(substeps)) / h, 0.0, 1.0)
    return V_now + f * (V_prev - V_now)
