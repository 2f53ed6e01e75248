r"""The environment as pure JAX functions (Gymnasium's functional API).

Modelled on Gymnasium's ``envs/phys2d/cartpole.py``: :class:`CartPoleFunctional` is a
:class:`gymnasium.experimental.functional.FuncEnv` whose ``initial``, ``transition``,
``observation``, ``terminal`` and ``reward`` are pure functions of an explicit state
(a float64 array ``(x, x_dot, alpha, alpha_dot)`` of shape ``(4,)``), so a single
transform, ``func_env.transform(jax.jit)`` or ``func_env.transform(jax.vmap)``, compiles
or batches all of them. The dynamics are the core's: ``transition`` calls the
integrator of :mod:`pendulab.integrators`, which calls ``model.accelerations`` with
``xp = jax.numpy``; nothing is re-derived here, and the single env
(:mod:`pendulab.envs.cartpole`) runs the very same functions with ``xp = math``.

Everything numeric that one might want to vary per environment (the physical
parameters, thresholds, voltage limit, initial-state box) lives in the pytree
:class:`EnvParams`, passed as the functions' ``params`` argument (default: the values
the env was built with), so ``jax.vmap`` over ``params`` simulates a batch of different
rigs (domain randomization) with one compiled function. Only the structure (model,
integrator, ``h``, ``substeps``) is static.

Semantics (identical to the single env):

.. math::
    V = \mathrm{clip}(a, -V_{lim}, V_{lim}),\qquad
    z_{k+1} = \Phi_h^{\,n}(z_k, V),\qquad
    r_k = [\,|x_{k+1}| \le x_{thr} \wedge |\alpha_{k+1}| \le \alpha_{thr}\,],\qquad
    \mathrm{terminal}(z_{k+1}) = 1 - r_k

with :math:`\Phi_h` one integrator step and :math:`n` = ``substeps``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.experimental.functional import FuncEnv

from pendulab.envs.cartpole import action_space, observation_space
from pendulab.envs.config import EnvConfig, make_config
from pendulab.envs.render import CartPoleRenderer
from pendulab.params import Params
from pendulab.simulation import integrate_held

__all__ = ["UNROLL_LIMIT", "CartPoleFunctional", "EnvParams", "within_bounds"]

#: Above this many substeps the plant loop is a ``fori_loop`` instead of unrolled.
UNROLL_LIMIT = 16


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EnvParams:
    """The numeric side of an environment, as a JAX pytree (every field is a leaf).

    ``physics`` is the rig's :class:`~pendulab.params.Params`; ``init_low`` and
    ``init_high`` have shape ``(4,)``; the rest are scalars. Leading batch axes on every
    leaf (see :meth:`broadcast`) make a batch of environments for ``jax.vmap``.
    """

    physics: Params
    x_threshold: Any
    alpha_threshold: Any
    voltage_limit: Any
    init_low: Any
    init_high: Any

    @classmethod
    def from_config(cls, config: EnvConfig) -> EnvParams:
        physics = jax.tree.map(lambda v: jnp.asarray(v, dtype=jnp.float64), config.params)
        return cls(physics=physics,
                   x_threshold=jnp.float64(config.x_threshold),
                   alpha_threshold=jnp.float64(config.alpha_threshold),
                   voltage_limit=jnp.float64(config.voltage_limit),
                   init_low=jnp.asarray(config.init_low, dtype=jnp.float64),
                   init_high=jnp.asarray(config.init_high, dtype=jnp.float64))

    def broadcast(self, n: int) -> EnvParams:
        """Every leaf with a leading axis of ``n`` (leaves already batched are kept)."""
        def lead(v: Any, event_ndim: int) -> Any:
            v = jnp.asarray(v)
            if v.ndim == event_ndim:
                return jnp.broadcast_to(v, (n, *v.shape))
            return jnp.broadcast_to(v, (n, *v.shape[-event_ndim:]) if event_ndim else (n,))

        physics = jax.tree.map(lambda v: lead(v, 0), self.physics)
        return EnvParams(physics=physics, x_threshold=lead(self.x_threshold, 0),
                         alpha_threshold=lead(self.alpha_threshold, 0),
                         voltage_limit=lead(self.voltage_limit, 0),
                         init_low=lead(self.init_low, 1), init_high=lead(self.init_high, 1))


def within_bounds(state: jax.Array, params: EnvParams) -> jax.Array:
    """``|x| <= x_threshold and |alpha| <= alpha_threshold`` (False for NaN)."""
    return (jnp.abs(state[0]) <= params.x_threshold) & (
        jnp.abs(state[2]) <= params.alpha_threshold)


class CartPoleFunctional(
    FuncEnv[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array, CartPoleRenderer,
            EnvParams]
):
    """The IP02 cart-pole task as pure JAX functions; options as the single env's.

    ``FuncEnv.__init__`` is given no options dict: the constants are the validated
    :class:`~pendulab.envs.config.EnvConfig` in ``self.config``.

    >>> import jax
    >>> import jax.numpy as jnp
    >>> fenv = CartPoleFunctional(model="lab")
    >>> z, a = jnp.array([0.0, 0.0, 0.05, 0.0]), jnp.array([1.0])
    >>> z1 = jax.jit(fenv.transition)(z, a)
    >>> z1.shape, bool(fenv.terminal(z1)), float(fenv.reward(z, a, z1))
    ((4,), False, 1.0)
    """

    def __init__(self, config: EnvConfig | None = None, **options: Any) -> None:
        self.config = make_config(**options) if config is None else config
        self.observation_space = observation_space()
        self.action_space = action_space(self.config.voltage_limit)
        super().__init__()

    def get_default_params(self, **overrides: Any) -> EnvParams:
        """The :class:`EnvParams` of this env's configuration (``overrides`` replace fields)."""
        base = EnvParams.from_config(self.config)
        if not overrides:
            return base
        return EnvParams(**{**{f: getattr(base, f) for f in base.__dataclass_fields__},
                            **overrides})

    def _p(self, params: EnvParams | None) -> EnvParams:
        return self.default_params if params is None else params

    def initial(self, rng: jax.Array, params: EnvParams | None = None) -> jax.Array:
        """Uniform in ``[init_low, init_high]``."""
        p = self._p(params)
        u = jax.random.uniform(rng, (4,), dtype=jnp.float64)
        return p.init_low + (p.init_high - p.init_low) * u

    def voltage(self, action: jax.Array, params: EnvParams | None = None) -> jax.Array:
        """The action, shape ``(1,)`` or ``()``, clipped to the voltage limit."""
        p = self._p(params)
        V = jnp.reshape(jnp.asarray(action, dtype=jnp.float64), ())
        return jnp.clip(V, -p.voltage_limit, p.voltage_limit)

    def transition(self, state: jax.Array, action: jax.Array, rng: Any = None,
                   params: EnvParams | None = None) -> jax.Array:
        """Hold the clipped voltage for ``substeps`` steps of the core integrator
        (:func:`pendulab.simulation.integrate_held`; above :data:`UNROLL_LIMIT` substeps
        one held step inside a ``fori_loop``, so that the compiled size stays bounded)."""
        p, c = self._p(params), self.config
        V = self.voltage(action, p)

        def held(z: tuple, n: int) -> tuple:
            return integrate_held(c.model, p.physics, z, V, h=c.h, substeps=n,
                                  integrator=c.integrator, xp=jnp)[0]

        z = (state[0], state[1], state[2], state[3])
        if c.substeps <= UNROLL_LIMIT:
            z = held(z, c.substeps)
        else:
            z = jax.lax.fori_loop(0, c.substeps, lambda _, s: held(s, 1), z)
        return jnp.stack(z)

    def observation(self, state: jax.Array, rng: Any = None,
                    params: EnvParams | None = None) -> jax.Array:
        """The full state (the rig's encoders measure x and alpha; velocities are
        estimated on the rig, exact here)."""
        return state

    def terminal(self, state: jax.Array, rng: Any = None,
                 params: EnvParams | None = None) -> jax.Array:
        """True outside the bounds."""
        return ~within_bounds(state, self._p(params))

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array,
               rng: Any = None, params: EnvParams | None = None) -> jax.Array:
        """1.0 when the *next* state is within the bounds, else 0.0."""
        return within_bounds(next_state, self._p(params)).astype(jnp.float64)

    def transition_info(self, state: jax.Array, action: jax.Array, next_state: jax.Array,
                        params: EnvParams | None = None) -> dict:
        """The voltage actually applied (after clipping)."""
        return {"voltage": self.voltage(action, params)}

    # -- rendering (host side, NumPy) ---------------------------------------------------
    def render_init(self, params: EnvParams | None = None, **kwargs: Any) -> CartPoleRenderer:
        c = self.config
        size = {"width": c.render_width, "height": c.render_height,
                **{k.removeprefix("screen_"): v for k, v in kwargs.items()}}
        p = self._p(params)
        return CartPoleRenderer(**size, l_p=float(np.ravel(p.physics.l_p)[0]),
                                x_threshold=float(np.ravel(p.x_threshold)[0]),
                                alpha_threshold=float(np.ravel(p.alpha_threshold)[0]))

    def render_image(self, state: jax.Array, render_state: CartPoleRenderer,
                     params: EnvParams | None = None) -> tuple[CartPoleRenderer, np.ndarray]:
        return render_state, render_state.render(np.asarray(state))

    def render_close(self, render_state: CartPoleRenderer,
                     params: EnvParams | None = None) -> None:
        return None
