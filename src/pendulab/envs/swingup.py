r"""The swing-up task as pure JAX functions: from hanging to balancing on the track.

:class:`SwingUpFunctional` is :class:`~pendulab.envs.functional.CartPoleFunctional` with
the functions that make it a swing-up (issue 29); the dynamics (``transition``) are the
same call of the core integrator. What changes:

* **initial**: hanging at rest with the protocol's small perturbations
  (:func:`pendulab.swingup.protocol.hanging_starts`'s distribution: ``x, x_dot ~ N(0, 5
  mm)``, ``alpha - pi ~ N(0, 0.02 rad)``, ``alpha_dot ~ N(0, 0.05 rad/s)``), or, with
  probability ``p_anywhere``, anywhere on the circle (``alpha ~ U(-pi, pi]``, ``alpha_dot
  ~ U(-2, 2) rad/s``, the cart ``U(-0.1, 0.1) m``): starts the protocol never gives but a
  fall does, so that one policy learns the catch and the re-swing too;
* **observation**: the features of a ``sincos`` policy (:data:`pendulab.controllers.
  FEATURES`), :math:`o = (x, \dot x, \sin\alpha, \cos\alpha, \dot\alpha)`: the angle
  counts turns on a rig, and a network of the raw angle would see hanging at
  :math:`\pm\pi` as two states;
* **sensing** (``sensors``, off by default): the rig's chain between the plant and the
  policy (:mod:`pendulab.sensing`, run at the plant's 2 ms step, the rig's 500 Hz): the
  encoders' quantization of ``x`` and ``alpha``, the velocity filter (its state carried
  in the environment's state, warmed to the start's motion), and ``delay`` samples of the
  loop's delay (the voltage decided at one control instant applies ``delay`` plant steps
  later); the state is then ``(x, x_dot, alpha, alpha_dot, w_x (2), w_alpha (2),
  V_prev)``, the observation the features of the *measured* state;
* **terminal**: the track only, :math:`|x| > x_{thr}` (0.35 m, the protocol's track), or a
  non-finite state; the angle is free;
* **reward**: the product of smooth factors of dm_control's cart-pole swing-up
  (Tassa et al., "DeepMind Control Suite", 2018, ``cartpole.py``), on this rig's scales,

  .. math::
      r = \tfrac12(1 + \cos\alpha)
          \cdot \tfrac12\big(1 + \max(0, 1 - (x / x_{thr})^2)\big)
          \cdot \tfrac15\big(4 + \max(0, 1 - (V / V_{lim})^2)\big)
          \cdot \tfrac12\big(1 + e^{-(\dot\alpha / 5)^2}\big)

  (upright, centred, a small voltage, slow)

  in ``[0, 1]``, largest upright at rest in the middle; every factor is at least a
  half away from that, so the upright term leads and the episode's end on the track
  (no more reward) is the only penalty.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from pendulab._internal.validate import check_number
from pendulab.controllers import feature_map
from pendulab.envs.cartpole import PendulabCartPoleEnv
from pendulab.envs.config import make_config
from pendulab.envs.functional import CartPoleFunctional, EnvParams
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.sensing import filter_rest_state, filter_step, quantize, velocity_filter
from pendulab.simulation import integrate_held

__all__ = ["HANGING_SD", "SENSOR_KEYS", "SWINGUP_DEFAULTS", "TRAINING_TASK",
           "PendulabSwingUpEnv", "SwingUpFunctional", "check_box", "check_sensors",
           "swingup_features", "swingup_reward"]

#: The swing-up's options that differ from the balance task's: the protocol's track,
#: an angle bound that never ends an episode (the angle is free), the control period
#: of 10 ms held over 5 RK4 steps of 2 ms (the protocol's plant step).
SWINGUP_DEFAULTS: dict[str, Any] = {
    "x_threshold": 0.35, "alpha_threshold": 1e9, "h": 0.002, "substeps": 5,
    "integrator": "rk4", "init_low": (0.0, 0.0, math.pi, 0.0),
    "init_high": (0.0, 0.0, math.pi, 0.0)}
#: The task the trained swing-up learns (the compiled PPO and SB3's peer): episodes end
#: at 0.25 m, inside the rig's 0.3 m watchdog, because the loop's filter and delay add to
#: the cart's travel (the robust recipe's reason, docs/training.md); a fifth of the starts
#: anywhere on the circle, for the catch and the re-swing.
TRAINING_TASK: dict[str, Any] = {"x_threshold": 0.25, "p_anywhere": 0.2}
#: Standard deviations of the hanging start (x, x_dot, alpha, alpha_dot), the protocol's.
HANGING_SD = (0.005, 0.005, 0.02, 0.05)


def check_box(where: str, box: Any) -> dict[str, float]:
    """A relative randomization box ``{name: w}``, each plant parameter drawn as ``p (1 +
    U(-w, w))``, ``w`` in [0, 0.9]."""
    if not isinstance(box, dict):
        raise PendulabError(f"{where}: randomize = {box!r} is out of range: allowed a dict "
                            "of parameter name -> relative width")
    for name, w in box.items():
        if name not in NAMES:
            raise PendulabError(f"{where}: randomize.{name} is out of range: allowed one of "
                                f"{', '.join(NAMES)}")
        check_number(where, f"randomize.{name}", w, low=0.0, high=0.9)
    return {n: float(w) for n, w in box.items()}


#: The keys of a ``sensors`` mapping (:class:`SwingUpFunctional`): the encoders'
#: resolutions (m, rad per count), the velocity filter (Hz, damping) and the loop's delay
#: (plant steps, fewer than a control period's).
SENSOR_KEYS = ("x_resolution", "alpha_resolution", "filter_cutoff_hz", "filter_damping",
               "delay")


def check_sensors(where: str, sensors: Any, substeps: int) -> dict[str, float] | None:
    """``sensors`` checked: None or {} (exact state), else every key of
    :data:`SENSOR_KEYS` in its range."""
    if not sensors:
        return None
    if not isinstance(sensors, dict) or set(sensors) != set(SENSOR_KEYS):
        raise PendulabError(f"{where}: sensors = {sensors!r} is out of range: allowed a "
                            f"dict of exactly {', '.join(SENSOR_KEYS)}")
    out = {k: check_number(where, f"sensors.{k}", sensors[k], low=0.0, high=1.0)
           for k in ("x_resolution", "alpha_resolution")}
    out["filter_cutoff_hz"] = check_number(where, "sensors.filter_cutoff_hz",
                                           sensors["filter_cutoff_hz"], low=0.0,
                                           high=1e4, low_open=True, unit="Hz")
    out["filter_damping"] = check_number(where, "sensors.filter_damping",
                                         sensors["filter_damping"], low=0.0, high=10.0,
                                         low_open=True)
    d = sensors["delay"]
    if not isinstance(d, int | np.integer) or isinstance(d, bool) or not 0 <= d < substeps:
        raise PendulabError(f"{where}: sensors.delay = {d!r} is out of range: allowed an "
                            f"integer in [0, {substeps - 1}] (plant steps)")
    out["delay"] = int(d)
    return out


def swingup_features(z: Any, xp=jnp) -> Any:
    """``(x, x_dot, sin alpha, cos alpha, alpha_dot)`` of states ``(..., 4)``: the
    ``sincos`` features the exported policy computes (one function for both)."""
    return feature_map("sincos", z, xp)


def swingup_reward(z_next: Any, V: Any, x_threshold: Any, voltage_limit: Any,
                   xp=jnp) -> Any:
    """The module docstring's product reward of the state after the step and its voltage."""
    upright = 0.5 * (1.0 + xp.cos(z_next[..., 2]))
    centred = 0.5 * (1.0 + xp.maximum(0.0, 1.0 - (z_next[..., 0] / x_threshold) ** 2))
    small_v = (4.0 + xp.maximum(0.0, 1.0 - (V / voltage_limit) ** 2)) / 5.0
    slow = 0.5 * (1.0 + xp.exp(-(z_next[..., 3] / 5.0) ** 2))
    return upright * centred * small_v * slow


class SwingUpFunctional(CartPoleFunctional):
    """The swing-up task (module docstring); options as the balance task's, with
    :data:`SWINGUP_DEFAULTS` as defaults, and ``p_anywhere`` in [0, 1].

    >>> import jax, jax.numpy as jnp
    >>> fenv = SwingUpFunctional()
    >>> z = fenv.initial(jax.random.key(0))
    >>> bool(abs(z[2] - jnp.pi) < 0.2), fenv.observation(z).shape
    (True, (5,))
    """

    def __init__(self, *, p_anywhere: float = 0.0, sensors: dict[str, float] | None = None,
                 **options: Any) -> None:
        super().__init__(make_config(**{**SWINGUP_DEFAULTS, **options}))
        self.p_anywhere = check_number("swing-up environment", "p_anywhere", p_anywhere,
                                       low=0.0, high=1.0)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(5,), dtype=np.float64)
        self.sensors = check_sensors("swing-up environment", sensors, self.config.substeps)
        if self.sensors:
            T = self.config.h                      # the rig samples at the plant's step
            f = velocity_filter(2 * math.pi * self.sensors["filter_cutoff_hz"],
                                self.sensors["filter_damping"], T)
            self._filter = tuple(jnp.asarray(a) for a in f.arrays())
            # the filter's state after a ramp y = p + v t held forever, w = r p + s v:
            # w_{k+1} = A w_k + B y_k with w_k affine in k gives r = (I - A)^-1 B (the
            # rest state) and s = -(I - A)^-1 r T (its output is then v exactly)
            r = filter_rest_state(f, 1.0)
            self._ramp = (jnp.asarray(r), jnp.asarray(-np.linalg.solve(np.eye(2) - f.A, r) * T))
            self._q = jnp.asarray([self.sensors["x_resolution"],
                                   self.sensors["alpha_resolution"]])

    def initial(self, rng: jax.Array, params: EnvParams | None = None) -> jax.Array:
        """Hanging with the protocol's perturbations, or anywhere (``p_anywhere``)."""
        k_hang, k_any, k_pick = jax.random.split(rng, 3)
        hang = jnp.asarray(HANGING_SD) * jax.random.normal(k_hang, (4,), jnp.float64)
        hang = hang.at[2].add(jnp.pi)
        u = jax.random.uniform(k_any, (4,), jnp.float64, -1.0, 1.0)
        anywhere = jnp.array([0.1, 0.1, jnp.pi, 2.0]) * u
        pick = jax.random.uniform(k_pick, (), jnp.float64) < self.p_anywhere
        z = jnp.where(pick, anywhere, hang)
        if not self.sensors:
            return z
        # the filter as if the start's motion had lasted (the hand before engagement)
        pos, vel = quantize(z[jnp.array([0, 2])], self._q), z[jnp.array([1, 3])]
        r, s = self._ramp
        w = pos[:, None] * r[None, :] + vel[:, None] * s[None, :]
        return jnp.concatenate([z, w.reshape(4), jnp.zeros(1)])

    def measured(self, state: jax.Array) -> jax.Array:
        """What the policy sees, ``(y_x, v_x, y_alpha, v_alpha)``: the state itself
        without ``sensors``; else the encoders' positions and the filter's velocities."""
        if not self.sensors:
            return state
        y = quantize(state[jnp.array([0, 2])], self._q)
        _, v = filter_step(state[4:8].reshape(2, 2), y, *self._filter)
        return jnp.stack([y[0], v[0], y[1], v[1]])

    def transition(self, state: jax.Array, action: jax.Array, rng: Any = None,
                   params: EnvParams | None = None) -> jax.Array:
        """The core integrator's held steps; with ``sensors``, one plant step at a time
        with the filter advanced on each sample and the previous voltage held for the
        first ``delay`` steps."""
        if not self.sensors:
            return super().transition(state, action, rng, params)
        p, c = self._p(params), self.config
        V = self.voltage(action, p)
        z = (state[0], state[1], state[2], state[3])
        w = state[4:8].reshape(2, 2)
        for i in range(c.substeps):
            w, _ = filter_step(w, quantize(jnp.stack([z[0], z[2]]), self._q), *self._filter)
            u = state[8] if i < self.sensors["delay"] else V
            z = integrate_held(c.model, p.physics, z, u, h=c.h, substeps=1,
                               integrator=c.integrator, xp=jnp)[0]
        return jnp.concatenate([jnp.stack(z), w.reshape(4), V[None]])

    def observation(self, state: jax.Array, rng: Any = None,
                    params: EnvParams | None = None) -> jax.Array:
        """:func:`swingup_features` of the measured state (:meth:`measured`)."""
        return swingup_features(self.measured(state))

    def terminal(self, state: jax.Array, rng: Any = None,
                 params: EnvParams | None = None) -> jax.Array:
        """The cart beyond the track, or a non-finite state."""
        p = self._p(params)
        return ~(jnp.abs(state[0]) <= p.x_threshold) | ~jnp.all(jnp.isfinite(state))

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array,
               rng: Any = None, params: EnvParams | None = None) -> jax.Array:
        """:func:`swingup_reward`, 0 once the next state is terminal."""
        p = self._p(params)
        r = swingup_reward(next_state, self.voltage(action, p), p.x_threshold,
                           p.voltage_limit)
        return jnp.where(self.terminal(next_state, params=p), 0.0, r)


def _draw_start(rng: np.random.Generator, p_anywhere: float) -> tuple[float, ...]:
    """One start of :meth:`SwingUpFunctional.initial`'s distribution, by NumPy."""
    if rng.uniform() < p_anywhere:
        u = rng.uniform(-1.0, 1.0, 4)
        return tuple(float(v) for v in np.array([0.1, 0.1, math.pi, 2.0]) * u)
    z = np.asarray(HANGING_SD) * rng.normal(size=4)
    z[2] += math.pi
    return tuple(float(v) for v in z)


class PendulabSwingUpEnv(PendulabCartPoleEnv):
    """The swing-up as one Gymnasium environment (module docstring): observation
    :func:`swingup_features` (5 numbers), reward :func:`swingup_reward`, terminated when
    the cart leaves the track (or the state is not finite); options as
    :class:`SwingUpFunctional`'s.

    >>> import gymnasium as gym, numpy as np
    >>> import pendulab
    >>> env = gym.make("pendulab/LabCartPoleSwingUp-v0")
    >>> obs, _ = env.reset(seed=0)
    >>> obs.shape, bool(obs[3] < -0.99)          # cos(alpha): hanging
    ((5,), True)
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, render_mode: str | None = None, p_anywhere: float = 0.0,
                 randomize: dict[str, float] | None = None, **options: Any) -> None:
        super().__init__(render_mode=render_mode, **{**SWINGUP_DEFAULTS, **options})
        self.p_anywhere = check_number("swing-up environment", "p_anywhere", p_anywhere,
                                       low=0.0, high=1.0)
        self.randomize = check_box("swing-up environment", randomize or {})
        self._nominal = self._params
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(5,), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start hanging (or anywhere, ``p_anywhere``); ``options={"state": z}`` as the
        balance task's."""
        _, info = super().reset(seed=seed, options=options)
        if not options:
            self._z = _draw_start(self.np_random, self.p_anywhere)
        if self.randomize:  # a plant of its own per episode, as the compiled PPO's lanes
            p0 = self._nominal
            self._params = Params(**{n: getattr(p0, n) * (1.0 + w * float(
                self.np_random.uniform(-1.0, 1.0))) if w else getattr(p0, n)
                for n, w in ((n, self.randomize.get(n, 0.0)) for n in NAMES)})
        return swingup_features(np.array(self._z), np), info

    def step(self, action: Any):
        z, _r, _term, _trunc, info = super().step(action)
        out = not (abs(z[0]) <= self._x_thr and bool(np.all(np.isfinite(z))))
        self._ended = out
        r = 0.0 if out else float(swingup_reward(z, info["voltage"], self._x_thr,
                                                 self._v_lim, np))
        return swingup_features(z, np), r, out, False, info
