r"""The single Gymnasium environment: the IP02 cart-pole on plain Python floats.

Why a native :class:`gymnasium.Env` and not the functional JAX env behind a wrapper:
one jit-compiled JAX call costs about 9 us of dispatch, as much as a whole step of
Gymnasium's ``CartPole-v1``. Here :meth:`PendulabCartPoleEnv.step` runs the *same* core
functions as the JAX env, ``model.accelerations`` through the integrators of
:mod:`pendulab.integrators`, with the array namespace ``xp = math`` on Python floats
(:class:`~pendulab.params.Params` holds Python floats), so a step costs a few
microseconds and never touches JAX. The test suite checks that it reproduces
:class:`~pendulab.envs.functional.CartPoleFunctional` step for step.

The task (paper, section 3; Algorithm 1):

* observation: the state ``(x, x_dot, alpha, alpha_dot)`` after the step, SI units,
  ``Box(-inf, inf, (4,), float64)``: float64 because the core integrates in float64
  and a training loop can cast; no noise, no wrapping of ``alpha``;
* action: the motor voltage, ``Box(-V_lim, V_lim, (1,), float32)`` volts
  (``V_lim = voltage_limit``, 10 V by default), clipped to the limit before use (the
  amplifier saturates), held for ``substeps`` plant steps of ``h`` (zero-order hold);
  float32 like Gymnasium's MuJoCo envs, since learning libraries emit float32 actions;
* reward: ``1`` if the *next* state satisfies ``|x| <= x_threshold`` and
  ``|alpha| <= alpha_threshold`` (both inclusive), else ``0``;
* terminated: the next state is outside those bounds (a NaN state is outside);
* truncated: by :class:`gymnasium.wrappers.TimeLimit`, which ``gymnasium.make`` adds
  with the registered ``max_episode_steps = 2000`` (20 s at ``h = 0.01``);
* initial state: uniform in ``[init_low, init_high]`` (default ``(-0.08, 0.08)^4``),
  drawn from ``self.np_random`` so that ``reset(seed=s)`` is reproducible.

``reset(options=...)`` accepts ``{"state": z0}`` (start exactly at ``z0``) or
``{"init_low": ..., "init_high": ...}`` (a different box for this episode only).
``info`` of a step holds ``"voltage"``, the clipped voltage that was applied.

``step()`` after ``terminated = True`` without ``reset()`` warns once per episode, as
Gymnasium's own environments do (:data:`STEP_AFTER_TERMINATED`), and keeps simulating:
the physics goes on, reward and termination judge the next state as before.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from pendulab._internal.validate import out_of_range
from pendulab.envs.config import (
    check_render_mode,
    check_reset_options,
    init_box,
    make_config,
    state_vector,
)
from pendulab.errors import PendulabError
from pendulab.simulation import integrate_held

__all__ = ["STEP_AFTER_TERMINATED", "PendulabCartPoleEnv", "action_space",
           "observation_space"]

_NAN4 = (math.nan, math.nan, math.nan, math.nan)
_RESET_KEYS = ("state", "init_low", "init_high")
#: The warning of a step after the end (the words of Gymnasium's classic-control envs).
STEP_AFTER_TERMINATED = (
    "You are calling 'step()' even though this environment has already returned "
    "terminated = True. You should always call 'reset()' once you receive "
    "'terminated = True'; the physics carries on, but the episode has ended.")


def observation_space() -> spaces.Box:
    """The 4 states, unbounded, float64 (see the module docstring for why)."""
    return spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)


def action_space(voltage_limit: float) -> spaces.Box:
    """The motor voltage in volts, ``[-voltage_limit, voltage_limit]``, float32."""
    return spaces.Box(-voltage_limit, voltage_limit, shape=(1,), dtype=np.float32)


class PendulabCartPoleEnv(gym.Env[np.ndarray, np.ndarray], EzPickle):
    """The Quanser IP02 inverted pendulum on a cart, one environment, pure Python floats.

    Options (keyword arguments, all validated; see :data:`pendulab.envs.config.OPTIONS`):
    ``model`` (``"lab"``, ``"simplified"``, ``"lti"``, ...), ``params`` (a
    :class:`~pendulab.params.Params`, a dict of overrides or a TOML path),
    ``x_threshold`` (m), ``alpha_threshold`` (rad), ``h`` (s), ``integrator``,
    ``substeps`` (control period ``dt = substeps * h``), ``init_low``/``init_high``
    (scalar or 4-vector), ``voltage_limit`` (V), ``render_width``/``render_height``.
    Episode length is ``gymnasium.make``'s ``max_episode_steps``.

    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import pendulab  # registers the pendulab/ IDs
    >>> env = gym.make("pendulab/LabCartPole-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype
    ((4,), dtype('float64'))
    >>> obs, reward, terminated, truncated, info = env.step(np.array([1.0], np.float32))
    >>> reward, terminated, truncated, info["voltage"]
    (1.0, False, False, 1.0)
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, render_mode: str | None = None, **options: Any) -> None:
        EzPickle.__init__(self, render_mode=render_mode, **options)
        self.config = c = make_config(**options)
        self.render_mode = check_render_mode(render_mode)
        self.observation_space = observation_space()
        self.action_space = action_space(c.voltage_limit)
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / c.dt}
        self.dt = c.dt
        # Hot-path bindings: step() reads these once per call.
        self._model = c.model
        self._params = c.params
        self._integrator = c.integrator
        self._h = c.h
        self._substeps = c.substeps
        self._x_thr = c.x_threshold
        self._a_thr = c.alpha_threshold
        self._v_lim = c.voltage_limit
        self._low, self._high = np.asarray(c.init_low), np.asarray(c.init_high)
        self._z: tuple[float, float, float, float] | None = None
        self._ended = False  # terminated = True was returned in this episode
        self._warned = False
        self._renderer = None

    # -- Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; the initial state comes from ``self.np_random``."""
        super().reset(seed=seed)
        opts = check_reset_options(options, _RESET_KEYS)
        if "state" in opts:
            if "init_low" in opts or "init_high" in opts:
                raise PendulabError("reset options: give either 'state' or "
                                    "'init_low'/'init_high', not both")
            z = state_vector("reset options", "state", opts["state"],
                             "4 finite numbers (x, x_dot, alpha, alpha_dot)")
        else:
            low, high = self._low, self._high
            if "init_low" in opts or "init_high" in opts:
                low, high = (np.asarray(b) for b in init_box(
                    opts.get("init_low", low), opts.get("init_high", high),
                    where="reset options"))
            z = tuple(float(v) for v in self.np_random.uniform(low, high))
        self._z = z  # type: ignore[assignment]
        self._ended = self._warned = False
        return np.array(z, dtype=np.float64), {}

    def step(self, action: Any):
        """Hold the clipped voltage for ``substeps`` plant steps
        (:func:`pendulab.simulation.integrate_held` on Python floats, ``xp = math``);
        reward the next state."""
        z = self._z
        if z is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self._ended and not self._warned:
            gym.logger.warn(STEP_AFTER_TERMINATED)
            self._warned = True
        if type(action) is np.ndarray and action.size == 1:
            V = float(action.item())
        else:
            V = _voltage(action)
        lim = self._v_lim
        if not -lim <= V <= lim:
            if V != V:
                raise out_of_range("step", "action", V, f"a voltage (clipped to [-{lim:g}, "
                                   f"{lim:g}] V)")
            V = lim if V > 0 else -lim
        try:
            z = integrate_held(self._model, self._params, z, V, h=self._h,
                               substeps=self._substeps, integrator=self._integrator,
                               xp=math)[0]
        except (ValueError, OverflowError):  # math.sin(inf) etc.: the state diverged
            z = _NAN4
        self._z = z
        x, alpha = z[0], z[2]
        ok = -self._x_thr <= x <= self._x_thr and -self._a_thr <= alpha <= self._a_thr
        self._ended |= not ok
        return np.array(z, dtype=np.float64), 1.0 if ok else 0.0, not ok, False, {"voltage": V}

    def render(self):
        """An ``(render_height, render_width, 3)`` uint8 image in ``rgb_array`` mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass "
                            "render_mode='rgb_array' to gymnasium.make")
            return None
        if self._renderer is None:
            from pendulab.envs.render import CartPoleRenderer

            c = self.config
            self._renderer = CartPoleRenderer(
                width=c.render_width, height=c.render_height, l_p=float(c.params.l_p),
                x_threshold=c.x_threshold, alpha_threshold=c.alpha_threshold)
        return self._renderer.render(_NAN4 if self._z is None else self._z)

    def close(self) -> None:
        self._renderer = None

    # -- conveniences ---------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray | None:
        """The current state ``(x, x_dot, alpha, alpha_dot)`` (a copy), None before reset."""
        return None if self._z is None else np.array(self._z, dtype=np.float64)


def _voltage(action: Any) -> float:
    """The slow path of action parsing: anything holding exactly one real number."""
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise PendulabError(f"action: expected one voltage (shape (1,)), got {action!r}"
                            ) from None
    if arr.size != 1:
        raise PendulabError(f"action: expected one voltage (shape (1,)), got shape "
                            f"{arr.shape}")
    return float(arr.reshape(()))
