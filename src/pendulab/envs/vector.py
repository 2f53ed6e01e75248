r"""A batch of cart-poles in one compiled JAX call per step (``vector_entry_point``).

``gymnasium.make_vec("pendulab/LabCartPole-v0", num_envs=N,
vectorization_mode="vector_entry_point")`` builds :class:`PendulabCartPoleVectorEnv`.
Each step is a single ``jax.jit(jax.vmap(...))`` call over the pure functions of
:class:`~pendulab.envs.functional.CartPoleFunctional` (transition, reward, terminal,
observation, initial), with the time limit and the autoreset done inside the compiled
function, so the host only converts the results to NumPy.

Why not Gymnasium's ``FunctionalJaxVectorEnv``: in Gymnasium 1.3 its autoreset builds
the next state from the *previous* state (``self.state.at[to_reset].set(...)``), so on
every step where some environment resets, all the others fail to advance (checked
with Gymnasium's own phys2d ``CartPoleJaxVectorEnv``); it also picks the finished
environments with host-side, data-dependent indexing, and returns JAX arrays.

Semantics, per environment, are the single env's plus Gymnasium's ``NEXT_STEP``
autoreset: the step after an episode ends (terminated or truncated) ignores its action,
returns the new episode's first observation with reward 0 and
``terminated = truncated = False``. Truncation: ``truncated`` when the episode has had
``max_episode_steps`` steps (2000 by default; ``None`` for no limit), like
:class:`gymnasium.wrappers.TimeLimit`. Observations are float64 ``(N, 4)``, rewards
float64 ``(N,)``, actions ``(N, 1)`` (or ``(N,)``) volts. ``info["voltage"]`` holds the
applied voltages (with the ``"_voltage"`` mask of Gymnasium's vector-info convention).

``params`` may be a single :class:`~pendulab.params.Params` or one batched over the
environments (leaves of shape ``(N,)``, e.g. ``pendulab.params.stack``): each environment
then simulates its own rig.

Seeding: ``reset(seed=s)`` seeds ``self.np_random``; every reset draws the JAX key of
the batch from it, so the same seed gives the same episodes (initial states are drawn
with JAX, so they differ from the single env's for the same seed).
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.utils import EzPickle
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from jax.flatten_util import ravel_pytree

from pendulab._internal.validate import check_integer, out_of_range
from pendulab.envs.config import (
    DEFAULT_MAX_EPISODE_STEPS,
    WHERE,
    EnvConfig,
    check_max_episode_steps,
    check_render_mode,
    check_reset_options,
    make_config,
)
from pendulab.envs.functional import CartPoleFunctional, EnvParams
from pendulab.errors import PendulabError
from pendulab.models import Model

__all__ = ["PendulabCartPoleVectorEnv", "flat_params"]

@functools.lru_cache(maxsize=32)
def _compiled(model: Model, integrator: str, h: float, substeps: int,
              max_steps: int | None):
    """jit(vmap(...)) reset and step functions, shared by every env of this structure.

    Host round trips dominate a small batch (a jitted call costs about 1 us per argument
    and result buffer), so the per-env :class:`EnvParams` travel as one flat float64
    row (``ravel_pytree``) and everything the host reads back comes as one
    ``(N, 8)`` float64 array: obs (4), reward, terminated, truncated, voltage.
    """
    config = make_config(model=model, integrator=integrator, h=h, substeps=substeps)
    fenv = CartPoleFunctional(config)
    _, unravel = ravel_pytree(fenv.default_params)

    def reset_one(key, flat_params):
        key, k0 = jax.random.split(key)
        return fenv.initial(k0, unravel(flat_params)), key

    def step_one(carry, action, flat_params):
        z, steps, done, key = carry
        params = unravel(flat_params)
        z_next = fenv.transition(z, action, None, params)
        reward = fenv.reward(z, action, z_next, None, params)
        term = fenv.terminal(z_next, None, params)
        voltage = fenv.voltage(action, params)
        steps = steps + 1
        trunc = steps >= max_steps if max_steps is not None else jnp.zeros_like(term)
        # NEXT_STEP autoreset: an env that finished last step starts its next episode.
        key, k0 = jax.random.split(key)
        z_next = jnp.where(done, fenv.initial(k0, params), z_next)
        reward = jnp.where(done, 0.0, reward)
        term, trunc = term & ~done, trunc & ~done
        steps = jnp.where(done, 0, steps)
        obs = fenv.observation(z_next, None, params)
        host = jnp.concatenate([obs, jnp.stack([reward, term, trunc, voltage]).astype(
            jnp.float64)])
        return (z_next, steps, term | trunc, key), host

    return jax.jit(jax.vmap(reset_one)), jax.jit(jax.vmap(step_one))


def flat_params(params: EnvParams) -> jax.Array:
    """Batched :class:`EnvParams` (leading axis N) as an ``(N, P)`` float64 array."""
    return jax.vmap(lambda p: ravel_pytree(p)[0])(params)


class PendulabCartPoleVectorEnv(gym.vector.VectorEnv, EzPickle):
    """``num_envs`` IP02 cart-poles stepped together; options as the single env's, plus
    ``max_episode_steps`` (int >= 1 or None). For example (not a doctest: the first
    reset and step compile for a few seconds; ``tests/test_envs.py`` runs the same)::

        import gymnasium as gym
        import numpy as np
        import pendulab  # registers the pendulab/ IDs

        envs = gym.make_vec("pendulab/LabCartPole-v0", num_envs=2,
                            vectorization_mode="vector_entry_point")
        obs, info = envs.reset(seed=0)                  # obs: (2, 4) float64
        obs, rewards, terminated, truncated, info = envs.step(np.ones((2, 1)))
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"], "render_fps": 100,
        "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None,
                 max_episode_steps: int | None = DEFAULT_MAX_EPISODE_STEPS,
                 **options: Any) -> None:
        EzPickle.__init__(self, num_envs=num_envs, render_mode=render_mode,
                          max_episode_steps=max_episode_steps, **options)
        self.num_envs = n = check_integer(WHERE, "num_envs", num_envs, low=1)
        self.max_episode_steps = check_max_episode_steps(max_episode_steps)
        self.config: EnvConfig = make_config(batch=n, **options)
        self.render_mode = check_render_mode(render_mode)
        c = self.config
        self.func_env = CartPoleFunctional(c)
        self.single_observation_space = self.func_env.observation_space
        self.single_action_space = self.func_env.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / c.dt}
        self.dt = c.dt
        self.env_params = EnvParams.from_config(c).broadcast(n)
        self._flat_params = flat_params(self.env_params)
        self._reset_fn, self._step_fn = _compiled(c.model, c.integrator, c.h, c.substeps,
                                                  self.max_episode_steps)
        self._carry: tuple | None = None
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every environment. ``options={"state": z0}``, ``z0`` of shape (4,) or
        (num_envs, 4), starts them exactly there."""
        super().reset(seed=seed)
        opts = check_reset_options(options, ("state",))
        seed_int = int(self.np_random.integers(0, 2**63 - 1))
        keys = jax.random.split(jax.random.key(seed_int), self.num_envs)
        z, keys = self._reset_fn(keys, self._flat_params)
        if "state" in opts:
            z = jnp.asarray(self._state_option(opts["state"]))
        self._carry = (z, jnp.zeros(self.num_envs, dtype=jnp.int32),
                       jnp.zeros(self.num_envs, dtype=bool), keys)
        return np.array(z), {}

    def _state_option(self, value: Any) -> np.ndarray:
        n = self.num_envs
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape not in ((4,), (n, 4)) or not np.all(np.isfinite(arr)):
            raise PendulabError(f"reset option state: expected finite numbers of shape (4,) "
                                f"or (num_envs, 4) = ({n}, 4), got {value!r}")
        return np.broadcast_to(arr, (n, 4))

    def step(self, actions: Any):
        """Step all environments with voltages of shape ``(num_envs, 1)`` or ``(num_envs,)``."""
        if self._carry is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        n = self.num_envs
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape not in ((n,), (n, 1)):
            shape = "?" if a is None else a.shape
            raise PendulabError(f"actions: expected shape ({n}, 1) or ({n},) volts, got "
                                f"{shape}")
        if np.isnan(a).any():
            raise out_of_range("step", "actions", "NaN", "voltages (clipped to the limit)")
        self._carry, host = self._step_fn(self._carry, a.reshape(n, 1), self._flat_params)
        host = np.asarray(host)
        info = {"voltage": host[:, 7].copy(), "_voltage": np.ones(n, dtype=bool)}
        return (host[:, :4].copy(), host[:, 4].copy(), host[:, 5] != 0, host[:, 6] != 0,
                info)

    def render(self):
        """A tuple of ``num_envs`` uint8 images, as :class:`gymnasium.vector.SyncVectorEnv`
        (drawn with the first environment's rod length and thresholds)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass "
                            "render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = self.func_env.render_init()
        states = self.state if self._carry is not None else np.full((self.num_envs, 4), np.nan)
        return tuple(self._renderer.render(s) for s in states)

    def close_extras(self, **kwargs: Any) -> None:
        self._renderer = None

    @property
    def state(self) -> np.ndarray | None:
        """The current states, shape ``(num_envs, 4)`` (a copy), None before reset."""
        return None if self._carry is None else np.array(self._carry[0])
