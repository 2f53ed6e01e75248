r"""A swing-up that respects the track: energy pumped by one cart reversal per bottom
passage, the cart staged for it in between, the LQR inside a catch angle.

With ``alpha`` wrapped to ``(-pi, pi]`` (0 upright), ``phi`` the angle from hanging and the
pendulum's energy relative to upright

.. math::

    E = \tfrac12 J_p \dot\alpha^2 + m_p g l_p (\cos\alpha - 1)
    \qquad (E = -2 m_p g l_p \text{ hanging at rest}, 0 \text{ upright at rest}),

the voltage is, by region:

* **catch** (``cos alpha > cos alpha_c`` and ``-E_short < E < E_catch``; or, given a certified
  catch region (:mod:`pendulab.swingup.catch`), ``z^T P z <= c*``): the balance
  controller's, ``-K z`` (the energy test keeps a pendulum thrown over the top with
  energy to spare out of it; the region also the cart racing toward the track's end);
* **pump** (``|phi| < phi_w``, near the bottom): ``V_max sat(k_E (E_t - E) sign(alpha_dot
  cos alpha))``, ``E_t`` upright's 0 or a little above (a loop's lag costs energy).
  There ``dE/dt`` is proportional to ``alpha_dot cos alpha x_ddot`` at its
  largest (``|cos alpha|`` near 1, ``|alpha_dot|`` at its peak), and the cart, staged to
  be moving the other way, reverses with the back-EMF on its side (Astrom and Furuta,
  "Swinging up a pendulum by energy control", Automatica 2000, for the energy law; the
  staging is what keeps it inside a short track);
* **stage** (elsewhere): a PD servo of the cart to ``s x_st``, ``s`` the sign of
  ``alpha_dot`` at the *next* bottom passage (the current sign while the pendulum falls
  toward the bottom, the opposite while it rises from it), so that the reversal starts
  from the side it will drive away from;
* **coast** (``E > E_t - E_off``, nearly enough energy): the PD servo to the centre, so that the
  pendulum rises to the catch with the cart slowing at the middle.

One function of the state, no memory, so the same law re-swings a pendulum that falls (a
tap that knocks it over is a new swing-up) and the virtual lab, the rig loop and
``simulate`` run it as any policy. The pump's and catch's numbers were chosen on the nominal
lab model in simulation (48 starts hanging, 500 Hz, exact state), the cart servo's ``k_p``,
``k_d`` on development runs with exact state and through the virtual lab's loop
(docs/swingup.md). A loop whose velocity estimate is late (the rig's filter: 29 ms) gives
``velocity_lag``: the energy is read at the angle that velocity belongs to.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab import lqr
from pendulab._internal.validate import check_number, check_positive
from pendulab.errors import PendulabError
from pendulab.models import wrap_angle
from pendulab.params import Params

__all__ = ["EnergySwingUp", "energy_swingup", "pendulum_energy"]


def pendulum_energy(z: Any, p: Params, xp=jnp) -> Any:
    """``E = J_p alpha_dot^2 / 2 + m_p g l_p (cos alpha - 1)`` (J), 0 upright at rest."""
    return 0.5 * p.J_p * z[..., 3] ** 2 + p.m_p * p.g * p.l_p * (xp.cos(z[..., 2]) - 1.0)


@jax.tree_util.register_pytree_node_class
class EnergySwingUp:
    """The swing-up law of the module docstring; build it with :func:`energy_swingup`.
    ``controller(z)`` on states ``(..., 4)``: volts. Leaves: the balance gain ``K`` (4,)
    and the law's numbers (a pytree, so compiled loops take it as an argument)."""

    def __init__(self, K: Any, gains: dict[str, Any], p: Params,
                 metadata: dict[str, Any] | None = None) -> None:
        self.K, self.gains, self.p = K, gains, p
        self.metadata = metadata or {}

    def tree_flatten(self) -> tuple[tuple, Any]:
        return (self.K, self.gains, self.p), self.metadata

    @classmethod
    def tree_unflatten(cls, aux: Any, children: tuple) -> EnergySwingUp:
        return cls(*children, metadata=aux)

    def mode(self, z: Any) -> jax.Array:
        """Per state: 0 catch, 1 pump, 2 stage, 3 coast (for plots and logs)."""
        alpha, phi, E = self._angles(jnp.asarray(z, float))
        g = self.gains
        m = jnp.where(jnp.abs(phi) < g["phi_w"], 1, 2)
        m = jnp.where(E > g["E_target"] - g["E_off"], 3, m)
        return jnp.where(self._catching(jnp.asarray(z, float), alpha, E), 0, m)

    def energy(self, z: Any) -> jax.Array:
        """The energy the law reads from ``z`` (J): :func:`pendulum_energy` at the angle
        ``alpha - tau alpha_dot`` the (``tau`` s late) velocity estimate belongs to."""
        return self._angles(jnp.asarray(z, float))[2]

    def _angles(self, z: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        alpha = wrap_angle(z[..., 2])
        phi = jnp.mod(alpha, 2 * jnp.pi) - jnp.pi               # 0 hanging
        # a velocity estimate late by tau is the velocity at the angle alpha - tau
        # alpha_dot: the energy of that one instant, not of two
        lagged = z.at[..., 2].add(-self.gains.get("tau", 0.0) * z[..., 3])
        return alpha, phi, pendulum_energy(lagged, self.p)

    def __call__(self, z: Any, xp=jnp) -> Any:
        z = jnp.asarray(z, dtype=float)
        g = self.gains
        Vmax = g["voltage_limit"]
        x, x_dot, alpha_dot = z[..., 0], z[..., 1], z[..., 3]
        alpha, phi, E = self._angles(z)
        toward = jnp.where(alpha_dot * jnp.cos(alpha) >= 0, 1.0, -1.0)
        pump = jnp.clip(g["k_E"] * (g["E_target"] - E) * toward, -Vmax, Vmax)
        falling = phi * alpha_dot < 0                      # moving toward the bottom
        side = jnp.where(falling, jnp.sign(alpha_dot), -jnp.sign(alpha_dot))
        stage = jnp.clip(g["k_p"] * (side * g["x_stage"] - x) - g["k_d"] * x_dot, -Vmax, Vmax)
        coast = jnp.clip(-g["k_p"] * x - g["k_d"] * x_dot, -Vmax, Vmax)
        V = jnp.where(jnp.abs(phi) < g["phi_w"], pump, stage)
        V = jnp.where(E > g["E_target"] - g["E_off"], coast, V)
        zb = jnp.stack([x, x_dot, alpha, alpha_dot], axis=-1)
        balance = -(zb @ self.K)
        return jnp.where(self._catching(zb, alpha, E), balance, V)

    def _catching(self, z: jax.Array, alpha: jax.Array, E: jax.Array) -> jax.Array:
        """Inside the certified catch region where there is one (``z`` with ``alpha``
        wrapped); else inside the catch angle with the energy near upright's (a pendulum
        thrown over the top with energy to spare is not caught: the LQR would chase it off
        the track)."""
        g = self.gains
        if "P" in g:
            return jnp.einsum("...i,ij,...j->...", z, g["P"], z) <= g["level"]
        return ((jnp.cos(alpha) > jnp.cos(g["alpha_c"])) & (E < g["E_catch"])
                & (E > -g["E_short"]))


def energy_swingup(params: Params | None = None, *, balance: Any = None,
                   catch_deg: float = 30.0, pump_deg: float = 20.0, x_stage: float = 0.18,
                   k_p: float = 40.0, k_d: float = 4.0, k_E: float = 60.0,
                   E_target: float = 0.0, E_off: float = 0.05, E_catch: float = 0.15,
                   E_short: float = 0.0825,
                   voltage_limit: float = 10.0, velocity_lag: float = 0.0,
                   catch: Any = None) -> EnergySwingUp:
    """The swing-up for ``params`` (the nominal plant; default the paper's table).

    Parameters
    ----------
    balance
        The catch's linear gain ``K`` (4,) or a controller with ``metadata["K"]``; default
        :func:`pendulab.lqr.design` on the lab model with ``params``.
    catch_deg, pump_deg
        The catch angle from upright and the pump's window around hanging (deg).
    x_stage
        Where the cart waits for the next reversal (m, either side of the centre).
    k_p, k_d
        The cart servo's gains (V/m, V s/m).
    k_E
        The energy gain (V/J; saturated at the voltage limit far from upright).
    E_target
        The energy pumped toward (J above upright's). 0 suits exact state; through the
        virtual lab's loop (the velocity filter and the delay cost energy on the way up)
        the pendulum then stalls 40 deg short of upright, and ``E_target = 0.15`` with
        ``E_catch = 0.25`` swung up 16 of 16 runs there, but only 53 of 200 over the
        plausible box's corners in exact state (docs/swingup.md): no one setting yet.
    E_off
        The energy short of ``E_target`` (J) at which pumping stops and the cart is
        centred.
    E_catch
        The catch needs ``E < E_catch`` (J) as well as the angle.
    E_short
        ... and ``E > -E_short`` (J): a pendulum that would stop more than about 27 deg
        from upright is not caught but falls back and is pumped again (the LQR, taking it
        at the catch's edge with the cart running outward, drove the cart off the track:
        the corners' failures with ``|E| < 0.15 J``). Chosen on development cases only
        (docs/swingup.md, "The catch's energy window").
    voltage_limit
        The pump's and the servo's saturation (V).
    catch
        A :class:`~pendulab.swingup.catch.CatchRegion` (:func:`~pendulab.swingup.catch.
        certified_catch` of the same balance gain): the catch is its sublevel set instead
        of ``catch_deg`` and ``E_catch``.
    """
    where = "swing-up"
    p = params if params is not None else Params()
    if balance is None:
        balance = lqr.design("lab", p)
    K = np.asarray(getattr(balance, "metadata", {}).get("K", balance), dtype=float).reshape(4)
    gains = {
        "alpha_c": math.radians(check_number(where, "catch_deg", catch_deg, low=1.0,
                                             high=90.0, unit="deg")),
        "phi_w": math.radians(check_number(where, "pump_deg", pump_deg, low=1.0, high=90.0,
                                           unit="deg")),
        "x_stage": check_number(where, "x_stage", x_stage, low=0.0, high=1.0, unit="m"),
        "k_p": check_positive(where, "k_p", k_p, "V/m"),
        "k_d": check_number(where, "k_d", k_d, low=0.0, high=1e4, unit="V s/m"),
        "k_E": check_positive(where, "k_E", k_E, "V/J"),
        "E_target": check_number(where, "E_target", E_target, low=0.0, high=10.0, unit="J"),
        "E_off": check_number(where, "E_off", E_off, low=0.0, high=10.0, unit="J"),
        "E_catch": check_positive(where, "E_catch", E_catch, "J"),
        "E_short": check_positive(where, "E_short", E_short, "J"),
        "voltage_limit": check_positive(where, "voltage_limit", voltage_limit, "V"),
        "tau": check_number(where, "velocity_lag", velocity_lag, low=0.0, high=1.0,
                            unit="s"),
    }
    meta = {"kind": "energy-swingup", "K": K.tolist(),
            **{k: float(v) for k, v in gains.items()}}
    if catch is not None:
        if catch.level <= 0:
            raise PendulabError("swing-up: catch: the certified level is 0 (no level of the "
                                "grid had every draw caught): no region to catch in")
        gains["P"], gains["level"] = np.asarray(catch.P, dtype=float), float(catch.level)
        meta["catch"] = {"level": float(catch.level), "P": np.asarray(catch.P).tolist()}
    return EnergySwingUp(jnp.asarray(K), {k: jnp.asarray(v) for k, v in gains.items()}, p,
                         meta)
