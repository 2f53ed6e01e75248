r"""A compiled PPO in JAX for the swing-up (issue 29): rollouts, GAE and updates in XLA.

Proximal policy optimisation (Schulman et al., "Proximal Policy Optimization
Algorithms", 2017) as CleanRL's ``ppo_continuous_action.py`` writes it, top to bottom,
with the rollout and the update compiled as one program per iteration (the layout of
PureJaxRL, Lu et al. 2022): ``n_envs`` copies of the task of
:class:`pendulab.envs.swingup.SwingUpFunctional` step together under ``jax.vmap``, each
with its own plant drawn from a relative box around the table (the robust recipe's
:data:`pendulab.train.config.PLAUSIBLE_BOX` by default) at every reset.

Per iteration, with ``T = n_steps`` steps of ``N = n_envs`` lanes:

.. math::
    a_t \sim \mathcal N(\mu_\theta(o_t), \sigma^2),\quad V_t = V_{lim}\,\mathrm{clip}(a_t,
    -1, 1),\quad \delta_t = r_t + \gamma (1 - d_t) v(o_{t+1}) - v(o_t),\quad
    \hat A_t = \sum_k (\gamma\lambda)^k \delta_{t+k}

(an episode that reaches ``horizon`` without leaving the track is *truncated*, not
ended: its last reward gets :math:`\gamma v(o_{T})` of the state it reached, so that the
time limit is not read as a failure), then ``epochs`` passes over ``minibatches`` shuffled
minibatches of

.. math::
    L = -\mathbb E\big[\min(\rho \hat A, \mathrm{clip}(\rho, 1-\epsilon, 1+\epsilon)\hat A)
    \big] + c_v \mathbb E[(v - \hat R)^2] - c_H H[\pi],\qquad \rho =
    \pi_\theta(a|o) / \pi_{old}(a|o)

with advantages normalised per minibatch, Adam with the global gradient norm clipped
and the learning rate annealed linearly to 0 (optax).

The actor is a ReLU network of the observation scaled by :data:`OBS_SCALE`, with a
state-independent log standard deviation; its mean is exported exactly as a
``pendulab.policy/1`` network with ``features = "sincos"`` (the scale folded into the
first layer), ``V = clip(10 mu(o), -10, 10)``: what :func:`ppo_policy` returns, and what
every loop of pendulab runs. The critic is a separate ReLU network.

Reproducible: everything random comes from ``key(seed)``, split per iteration; one seed's
run is a pure function of its configuration.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pendulab._internal.validate import check_choice, check_integer, check_number, check_positive
from pendulab.controllers import Policy
from pendulab.envs.functional import EnvParams
from pendulab.envs.swingup import TRAINING_TASK, SwingUpFunctional, check_box
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.train.config import PLAUSIBLE_BOX, SENSORS

__all__ = [
    "OBS_SCALE",
    "RIG_DELAY",
    "PPOHyper",
    "PPOState",
    "env_sensors",
    "init_state",
    "iteration",
    "ppo_policy",
    "state_arrays",
    "state_from_arrays",
    "train_swingup",
]

#: The observation's scale before the networks: (x, x_dot, sin, cos, alpha_dot) of
#: the order of 1 over a swing-up (0.35 m of track, 2 m/s, 10 rad/s).
OBS_SCALE = (1 / 0.35, 0.5, 1.0, 1.0, 0.1)
_WHERE = "ppo"


@dataclass(frozen=True)
class PPOHyper:
    """PPO's numbers (defaults: CleanRL's continuous-action PPO, but for the batch and
    the episode, which the task's 10 ms period and 10 s episodes set)."""

    total_steps: int = 12_000_000
    n_envs: int = 64
    n_steps: int = 256
    epochs: int = 4
    minibatches: int = 8
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    log_std_init: float = -0.5
    horizon: int = 1000
    x_threshold: float = TRAINING_TASK["x_threshold"]
    p_anywhere: float = TRAINING_TASK["p_anywhere"]
    randomize: dict[str, float] = field(default_factory=lambda: dict(PLAUSIBLE_BOX))
    p_corner: float = 0.0       # share of plants at a box corner (docs/swingup.md)
    sensors: str = "none"       # the rig's sensing in the loop: "rig" (docs/swingup.md)
    iterations_per_call: int = 4

    def validated(self) -> PPOHyper:
        """Self, every field checked (one-line errors naming the field)."""
        for name in ("total_steps", "n_envs", "n_steps", "epochs", "minibatches",
                     "horizon", "iterations_per_call"):
            check_integer(_WHERE, name, getattr(self, name), low=1)
        for name in ("learning_rate", "clip", "max_grad_norm", "x_threshold"):
            check_positive(_WHERE, name, getattr(self, name))
        for name in ("gamma", "gae_lambda", "p_anywhere", "p_corner"):
            check_number(_WHERE, name, getattr(self, name), low=0.0, high=1.0)
        for name in ("vf_coef", "ent_coef"):
            check_number(_WHERE, name, getattr(self, name), low=0.0)
        check_number(_WHERE, "log_std_init", self.log_std_init, low=-10.0, high=2.0)
        if not self.hidden or any(not isinstance(n, int) or n < 1 for n in self.hidden):
            raise PendulabError(f"{_WHERE}: hidden = {self.hidden!r} is out of range: "
                                "allowed a non-empty tuple of integers >= 1")
        if (self.n_envs * self.n_steps) % self.minibatches:
            raise PendulabError(f"{_WHERE}: minibatches = {self.minibatches} is out of "
                                f"range: allowed a divisor of n_envs * n_steps = "
                                f"{self.n_envs * self.n_steps}")
        check_box(_WHERE, self.randomize)
        check_choice(_WHERE, "sensors", self.sensors, tuple(SENSORS))
        return self

    @property
    def iterations(self) -> int:
        """Iterations of ``n_envs * n_steps`` steps to reach ``total_steps``, a whole
        number of compiled calls of ``iterations_per_call``."""
        calls = math.ceil(self.total_steps / (self.n_envs * self.n_steps
                                              * self.iterations_per_call))
        return max(1, calls) * self.iterations_per_call


class Lanes(NamedTuple):
    """The environments' state: per lane the plant state, step in the episode, the
    plant's parameters (leaves of shape (n_envs,)), the running return and length."""

    z: jax.Array
    t: jax.Array
    physics: Params
    ret: jax.Array
    length: jax.Array


class PPOState(NamedTuple):
    """Everything a run carries from one iteration to the next."""

    actor: tuple
    critic: tuple
    log_std: jax.Array
    opt: Any
    lanes: Lanes
    key: jax.Array
    iteration: jax.Array


def _init_layers(key: jax.Array, sizes: tuple[int, ...], last_scale: float) -> tuple:
    """Orthogonal init (CleanRL's): gain sqrt(2) for hidden layers, ``last_scale`` for
    the output; zero biases. Weights (out, in)."""
    layers = []
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        key, k = jax.random.split(key)
        gain = last_scale if i == len(sizes) - 2 else math.sqrt(2.0)
        W = jax.nn.initializers.orthogonal(gain)(k, (n_in, n_out), jnp.float64).T
        layers.append((W, jnp.zeros(n_out, jnp.float64)))
    return tuple(layers)


def _net(layers: tuple, o: jax.Array) -> jax.Array:
    """ReLU between layers, none after the last; the scalar output."""
    h = o
    for i, (W, b) in enumerate(layers):
        h = h @ W.T + b
        if i < len(layers) - 1:
            h = jax.nn.relu(h)
    return h[..., 0]


def _draw_physics(key: jax.Array, hp: PPOHyper, n: int) -> Params:
    """``n`` plants, each parameter ``p (1 + w u)`` for its box width ``w``: ``u ~ U(-1,
    1)``, or, for a share ``p_corner`` of the plants, ``u = +/-1`` (a random corner of
    the box: uniform draws in a dozen dimensions almost never meet one)."""
    p0 = Params()
    corner = None
    if hp.p_corner > 0:       # else the draws of the runs before p_corner existed
        k_pick, key = jax.random.split(key)
        corner = jax.random.uniform(k_pick, (n,), jnp.float64) < hp.p_corner
    keys = jax.random.split(key, len(NAMES))
    leaves = []
    for k, name in zip(keys, NAMES, strict=True):
        w = hp.randomize.get(name, 0.0)
        u = jax.random.uniform(k, (n,), jnp.float64, -1.0, 1.0)
        if corner is not None:
            u = jnp.where(corner, jnp.sign(u), u)
        leaves.append(float(getattr(p0, name)) * (1.0 + w * u))
    return Params.tree_unflatten(None, leaves)


#: The rig's loop delay in plant steps of the swing-up task (2 ms): one sample at 500 Hz,
#: as the virtual lab's ``quanser-ip02``.
RIG_DELAY = 1


def env_sensors(name: str) -> dict[str, float] | None:
    """The swing-up task's ``sensors`` for a :data:`pendulab.train.config.SENSORS` name:
    None for ``none`` (exact state), else its encoders and filter and :data:`RIG_DELAY`."""
    s = SENSORS[name]
    if s["velocity"] == "exact":
        return None
    return {**{k: s[k] for k in ("x_resolution", "alpha_resolution", "filter_cutoff_hz",
                                 "filter_damping")}, "delay": RIG_DELAY}


def _env(hp: PPOHyper) -> SwingUpFunctional:
    return SwingUpFunctional(p_anywhere=hp.p_anywhere, x_threshold=hp.x_threshold,
                             sensors=env_sensors(hp.sensors))


def init_state(hp: PPOHyper, seed: int) -> PPOState:
    """The networks, the optimiser and ``n_envs`` fresh episodes of seed ``seed``."""
    hp = hp.validated()
    env = _env(hp)
    k_a, k_c, k_z, k_p, key = jax.random.split(jax.random.key(seed), 5)
    actor = _init_layers(k_a, (5, *hp.hidden, 1), 0.01)
    critic = _init_layers(k_c, (5, *hp.hidden, 1), 1.0)
    log_std = jnp.float64(hp.log_std_init)
    z = jax.vmap(env.initial)(jax.random.split(k_z, hp.n_envs))
    lanes = Lanes(z, jnp.zeros(hp.n_envs, jnp.int32), _draw_physics(k_p, hp, hp.n_envs),
                  jnp.zeros(hp.n_envs), jnp.zeros(hp.n_envs, jnp.int32))
    opt = _optimizer(hp).init((actor, critic, log_std))
    return PPOState(actor, critic, log_std, opt, lanes, key, jnp.int32(0))


def _optimizer(hp: PPOHyper) -> optax.GradientTransformation:
    updates = hp.iterations * hp.epochs * hp.minibatches
    schedule = optax.linear_schedule(hp.learning_rate, 0.0, updates)
    return optax.chain(optax.clip_by_global_norm(hp.max_grad_norm),
                       optax.adam(schedule, eps=1e-5))


def _obs(env: SwingUpFunctional, z: jax.Array) -> jax.Array:
    return env.observation(z) * jnp.asarray(OBS_SCALE)


def _log_prob(a: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    return -0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)


class Batch(NamedTuple):
    obs: jax.Array
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array


def _rollout(hp: PPOHyper, env: SwingUpFunctional, s: PPOState, key: jax.Array):
    """``n_steps`` steps of every lane; returns the lanes, the batch, the last value and
    the finished episodes' (return, length, done) per step and lane."""
    base = env.default_params

    def one(lane_z, lane_t, phys, k, actor, critic, log_std):
        k_a, k_reset = jax.random.split(k)
        o = _obs(env, lane_z)
        mean, value = _net(actor, o), _net(critic, o)
        a = mean + jnp.exp(log_std) * jax.random.normal(k_a, (), jnp.float64)
        V = base.voltage_limit * jnp.clip(a, -1.0, 1.0)
        p = EnvParams(physics=phys, x_threshold=base.x_threshold,
                      alpha_threshold=base.alpha_threshold,
                      voltage_limit=base.voltage_limit, init_low=base.init_low,
                      init_high=base.init_high)
        z1 = env.transition(lane_z, V, params=p)
        term = env.terminal(z1, params=p)
        r = jnp.where(term, 0.0, env.reward(lane_z, V, z1, params=p))
        trunc = (lane_t + 1 >= hp.horizon) & ~term
        # a truncated episode keeps the value of where it got to (module docstring)
        r = r + jnp.where(trunc, hp.gamma * _net(critic, _obs(env, jnp.nan_to_num(z1))),
                          0.0)
        done = term | trunc
        z_new = jnp.where(done, env.initial(k_reset), jnp.nan_to_num(z1))
        return (o, a, _log_prob(a, mean, log_std), value, r, done, z_new,
                jnp.where(done, 0, lane_t + 1))

    step_lanes = jax.vmap(one, in_axes=(0, 0, 0, 0, None, None, None))

    def body(carry, k):
        lanes = carry
        k_step, k_phys = jax.random.split(k)
        o, a, logp, v, r, done, z, t = step_lanes(
            lanes.z, lanes.t, lanes.physics, jax.random.split(k_step, hp.n_envs),
            s.actor, s.critic, s.log_std)
        fresh = _draw_physics(k_phys, hp, hp.n_envs)
        phys = jax.tree.map(lambda new, old: jnp.where(done, new, old), fresh,
                            lanes.physics)
        ret, length = lanes.ret + r, lanes.length + 1
        out = (Batch(o, a, logp, v, r, done.astype(jnp.float64)), ret, length, done)
        lanes = Lanes(z, t, phys, jnp.where(done, 0.0, ret), jnp.where(done, 0, length))
        return lanes, out

    lanes, (batch, ret, length, done) = jax.lax.scan(
        body, s.lanes, jax.random.split(key, hp.n_steps))
    last_value = jax.vmap(lambda z: _net(s.critic, _obs(env, z)))(lanes.z)
    return lanes, batch, last_value, (ret, length, done)


def _gae(hp: PPOHyper, b: Batch, last_value: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Advantages and returns (the module docstring's sums, computed backwards)."""
    def back(carry, x):
        gae, next_v = carry
        r, v, d = x
        delta = r + hp.gamma * next_v * (1 - d) - v
        gae = delta + hp.gamma * hp.gae_lambda * (1 - d) * gae
        return (gae, v), gae

    _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value),
                          (b.reward, b.value, b.done), reverse=True)
    return adv, adv + b.value


def _loss(hp: PPOHyper, theta: tuple, b: Batch, adv: jax.Array, ret: jax.Array):
    actor, critic, log_std = theta
    mean, value = _net(actor, b.obs), _net(critic, b.obs)
    ratio = jnp.exp(_log_prob(b.action, mean, log_std) - b.logp)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - hp.clip, 1 + hp.clip) * adv)
    entropy = log_std + 0.5 * math.log(2 * math.pi * math.e)
    return -surrogate.mean() + hp.vf_coef * jnp.mean((value - ret) ** 2) - \
        hp.ent_coef * entropy


def _update(hp: PPOHyper, s: PPOState, b: Batch, adv: jax.Array, ret: jax.Array,
            key: jax.Array) -> PPOState:
    n = hp.n_envs * hp.n_steps
    flat = jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), (b, adv, ret))
    opt = _optimizer(hp)
    grad = jax.grad(lambda th, mb: _loss(hp, th, *mb))

    def minibatch(carry, idx):
        theta, state = carry
        mb = jax.tree.map(lambda x: x[idx], flat)
        updates, state = opt.update(grad(theta, mb), state, theta)
        return (optax.apply_updates(theta, updates), state), None

    def epoch(carry, k):
        perm = jax.random.permutation(k, n).reshape(hp.minibatches, -1)
        return jax.lax.scan(minibatch, carry, perm)[0], None

    (theta, state), _ = jax.lax.scan(epoch, ((s.actor, s.critic, s.log_std), s.opt),
                                     jax.random.split(key, hp.epochs))
    return s._replace(actor=theta[0], critic=theta[1], log_std=theta[2], opt=state)


def _one_iteration(hp: PPOHyper, s: PPOState) -> tuple[PPOState, dict[str, jax.Array]]:
    env = _env(hp)
    key, k_roll, k_upd = jax.random.split(s.key, 3)
    lanes, b, last_value, (ret, length, done) = _rollout(hp, env, s, k_roll)
    adv, returns = _gae(hp, b, last_value)
    s = _update(hp, s._replace(lanes=lanes), b, adv, returns, k_upd)
    finished = jnp.sum(done)
    metrics = {"episodes": finished,
               "return": jnp.sum(jnp.where(done, ret, 0.0)) / jnp.maximum(finished, 1),
               "length": jnp.sum(jnp.where(done, length, 0)) / jnp.maximum(finished, 1),
               "upright": jnp.mean(b.obs[..., 3] > math.cos(math.radians(10)))}
    return s._replace(key=key, iteration=s.iteration + 1), metrics


#: The compiled iteration per configuration (seeds of one run share it: no recompile).
_COMPILED: dict[str, Any] = {}


def iteration(hp: PPOHyper):
    """The compiled function ``state -> (state, metrics)`` of ``iterations_per_call``
    iterations (metrics stacked per iteration)."""
    key = repr(asdict(hp))
    if key not in _COMPILED:
        def run(s: PPOState):
            return jax.lax.scan(lambda c, _: _one_iteration(hp, c), s, None,
                                length=hp.iterations_per_call)
        _COMPILED.clear()  # one configuration at a time: bounded memory
        _COMPILED[key] = jax.jit(run)
    return _COMPILED[key]


def ppo_policy(hp: PPOHyper, s: PPOState, metadata: dict[str, Any] | None = None) -> Policy:
    """The deterministic actor as a ``pendulab.policy/1`` network with ``sincos``
    features: the observation's scale folded into the first layer, ``V = clip(10 mu,
    -10, 10)`` (the training's ``V = 10 clip(a, -1, 1)`` at ``a = mu``)."""
    layers = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in s.actor]
    layers[0] = (layers[0][0] * np.asarray(OBS_SCALE)[None, :], layers[0][1])
    acts = ["relu"] * (len(layers) - 1) + ["none"]
    meta = {"kind": "ppo-swingup", "hyper": {k: v for k, v in asdict(hp).items()},
            **(metadata or {})}
    return Policy([W for W, _ in layers], [b for _, b in layers], acts, output_scale=10.0,
                  voltage_limit=10.0, features="sincos", metadata=meta)


def state_arrays(s: PPOState) -> dict[str, np.ndarray]:
    """The state as named NumPy arrays (``leaf_<i>``, the key as its raw data): a
    checkpoint's contents."""
    s = s._replace(key=jax.random.key_data(s.key))
    return {f"leaf_{i}": np.asarray(v) for i, v in enumerate(jax.tree.leaves(s))}


def state_from_arrays(hp: PPOHyper, arrays: dict[str, np.ndarray], where: str) -> PPOState:
    """The inverse of :func:`state_arrays`; a checkpoint of another configuration (other
    shapes, another count of arrays) is one line naming ``where``."""
    template = init_state(hp, 0)
    template = template._replace(key=jax.random.key_data(template.key))
    leaves, treedef = jax.tree.flatten(template)
    if len(arrays) != len(leaves):
        raise PendulabError(f"{where}: holds {len(arrays)} arrays, the configuration's state "
                            f"has {len(leaves)}: a checkpoint of another configuration")
    new = []
    for i, ref in enumerate(leaves):
        a = arrays.get(f"leaf_{i}")
        if a is None or a.shape != np.shape(ref) or a.dtype != np.asarray(ref).dtype:
            raise PendulabError(f"{where}: leaf_{i} is not the configuration's "
                                f"{np.asarray(ref).dtype}{list(np.shape(ref))}")
        new.append(jnp.asarray(a))
    s = jax.tree.unflatten(treedef, new)
    return s._replace(key=jax.random.wrap_key_data(s.key))


def train_swingup(hp: PPOHyper, seed: int, progress: Any = None, *,
                  state: PPOState | None = None, checkpoint: Any = None
                  ) -> tuple[PPOState, list[dict[str, float]]]:
    """Train one seed to ``hp.iterations``; returns the final state and the metrics of
    the iterations run here (host floats).

    ``state`` continues a checkpointed run (its ``iteration`` says where);
    ``progress(iterations_done, iterations, metrics)`` and ``checkpoint(state, metrics)``
    are called after each compiled call. A run resumed from any checkpoint ends in the
    state the uninterrupted run ends in, bit for bit (the same compiled program, the same
    keys).
    """
    hp = hp.validated()
    run = iteration(hp)
    s = init_state(hp, seed) if state is None else state
    history: list[dict[str, float]] = []
    while int(s.iteration) < hp.iterations:
        s, m = run(s)
        m = {k: np.asarray(v).tolist() for k, v in m.items()}
        rows = [dict(zip(m, vals, strict=True)) for vals in zip(*m.values(), strict=True)]
        history += rows
        if checkpoint is not None:
            checkpoint(s, rows)
        if progress is not None:
            progress(min(int(s.iteration), hp.iterations), hp.iterations, history[-1])
    return s, history
