r"""The compiled REINFORCE kernel: rollouts, gradients and NAdam steps of many seeds.

One call of :func:`chunk` runs ``updates_per_call`` REINFORCE updates for every seed it
is given, entirely inside XLA: sample the initial state, roll the stochastic policy out
on the core's dynamics, compute the discounted returns, take the gradient of the
REINFORCE loss, apply one NAdam step, and keep the convergence and divergence
bookkeeping. The host only sees metrics and the state at the end of the call.

**A deliberate second layout of the control period.** :func:`rollout` runs the closed
loop of :func:`pendulab.simulation.control_step` (sample the controller, saturate, hold
the voltage for one step of the same model and integrator) in a structure-of-arrays
layout, for speed (below); ``control_step`` takes any controller callable and cannot be
this loop. ``tests/test_train.py::test_rollout_is_the_simulate_closed_loop`` proves
that both compute the same closed loop: with zero noise, the kernel's states over an
episode equal those of :func:`pendulab.simulation.simulate` driving the exported policy,
to 1e-12 in float64 (``test_rollout_is_the_envs_dynamics_and_freezes``: the same against
the Gymnasium environment, with sampled actions).

The policy, its log-density and softplus are :mod:`pendulab.train.gaussian`; the
discounted returns :mod:`pendulab.train.returns`.

REINFORCE (Algorithm 1), per episode of length ``T`` (first step whose next state leaves
the bounds, or the horizon):

.. math::
    G_t = \sum_{k=t}^{T-1} \gamma^{k-t} r_k,\qquad
    L(\theta) = -\sum_{t=0}^{T-1} \log\pi_\theta(a_t \mid s_t)\, G_t,\qquad
    \nabla_\theta L = -\sum_{t=0}^{T-1} G_t\, \nabla_\theta \log\pi_\theta(a_t \mid s_t)

(``log pi`` of the *unclipped* sample, as in Gymnasium's REINFORCE tutorial the paper
adapted), then one NAdam step on ``L``.

Why it is fast (``benchmarks/bench_train.py`` measures it):

* **Two passes.** The states do not depend on ``theta`` through the gradient of ``L``
  (the actions are samples), so the rollout runs without autodiff, storing ``s_t`` and
  ``a_t``; the gradient is then a pass of matrix products over the stored states, in
  blocks, up to the episode's end, instead of back-propagation through a 2000-step loop.
* **A lean rollout loop.** XLA:CPU pays per kernel per step, so the step is a handful of
  fused kernels: the state is one (4, lanes) array (one lane per seed and episode), the
  network one small reduction per layer over weights laid out (out, in, lanes), the
  action for step t + 1 is sampled at the end of step t and carried (sampled at the top
  of the step, XLA would duplicate the network into every kernel that reads it),
  "alive" is ``R == t`` rather than a separate flag, and ``sin``/``cos`` are
  :data:`pendulab._internal.vecmath.vector_math`'s polynomials.
* **Noise is drawn up front**: ``T`` normal samples per lane in one vectorised call.
* **Fixed horizon, frozen state, early exit.** Buffers have the fixed horizon ``T``; a
  lane's state is *frozen* once its episode ends (not integrated onward, so a fallen
  pendulum cannot overflow into NaN), and its entries get weight 0 and are zeroed before
  the gradient's network. The loop stops, at a block boundary, once every lane has ended:
  the remaining steps would add exactly nothing.
* **Several updates per call** (``lax.scan``) amortise dispatch and host work.

Reproducibility: the seeds go through in groups of ``lanes`` (8) with *one* compiled
program, and each seed's gradient is computed alone in a loop, so a seed's result is
bitwise independent of the other seeds, of the number of devices and of
``updates_per_call`` (tested; XLA compiles loops of other widths with other roundings,
and its vectorised ``exp``/``log`` differ from the scalar ones in the last bit, hence
:func:`~pendulab.train.gaussian.softplus` in plain arithmetic). The initial network of a
seed comes from ``key(seed)``; episode ``n`` uses ``fold_in(run_key(seed), n)``: the
random stream is a pure function of (seed, episode index), so chunking and resuming do
not change it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pendulab._internal.vecmath import vector_math
from pendulab.integrators import get_integrator
from pendulab.models import Model
from pendulab.params import NAMES, Params
from pendulab.train.gaussian import gaussian_head, init_params, policy_outputs
from pendulab.train.gradient import reinforce_gradient
from pendulab.train.transfer import (
    Extras,
    Transfer,
    actuate,
    draw_extras,
    reward,
    sense,
    sense_start,
)

__all__ = ["DIVERGED", "Hyper", "KernelSpec", "TrainState", "chunk", "episode_extras",
           "episode_noise", "init_state", "physics_leaves", "reinforce_gradient", "rollout",
           "run_key"]

#: Divergence codes (first non-finite quantity found in an update).
DIVERGED = {0: "", 1: "state", 2: "gradient", 3: "parameters"}


@dataclass(frozen=True)
class KernelSpec:
    """The structure the compiled chunk specialises on (hashable; a static argument).

    Plain numbers (learning rate, discount, thresholds, ...) are *not* here but in
    :class:`Hyper`, a traced argument: changing them does not recompile.
    """

    model: Model
    integrator: str
    h: float
    horizon: int
    hidden: tuple[int, ...]
    episodes_per_update: int
    updates_per_call: int
    normalize_returns: bool
    window: int
    dtype: str
    unroll: int        # rollout steps per early-exit test (divides horizon)
    grad_block: int    # steps per block of the gradient pass (divides horizon)
    lanes: int = 8     # seeds per compiled group (see chunk)
    transfer: Transfer = field(default_factory=Transfer)  # pendulab.train.transfer; off

    @property
    def sizes(self) -> tuple[int, ...]:
        return (4, *self.hidden, 2)

    @property
    def np_dtype(self) -> Any:
        return np.dtype(self.dtype)


class Hyper(NamedTuple):
    """The numeric hyperparameters (0-d arrays; a traced argument of the chunk)."""

    gamma: Any
    std_floor: Any
    action_scale: Any
    x_threshold: Any
    alpha_threshold: Any
    init_low: Any
    init_high: Any
    lr: Any
    b1: Any
    b2: Any
    eps: Any
    entropy_coef: Any
    threshold: Any
    max_episodes: Any  # int32

    @classmethod
    def make(cls, dtype: Any, **values: float) -> Hyper:
        return cls(**{k: np.asarray(v, np.int32 if k == "max_episodes" else dtype)
                      for k, v in values.items()})

    def optimizer(self) -> optax.GradientTransformation:
        return optax.nadam(self.lr, b1=self.b1, b2=self.b2, eps=self.eps)


class TrainState(NamedTuple):
    """Per-seed training state (leading axis: seeds). Everything a checkpoint holds."""

    params: Any          # tuple of (W (S, out, in), b (S, out))
    opt_state: Any       # optax NAdam state, leaves with leading axis S
    episode: Any         # (S,) int32: episodes completed
    recent: Any          # (S, window) float: last returns (ring buffer)
    converged_at: Any    # (S,) int32: episodes when the threshold was reached, -1 if not
    diverged_at: Any     # (S,) int32: episode whose update went non-finite, -1 if none
    diverged_what: Any   # (S,) int32: DIVERGED code


def run_key(seed: Any) -> Any:
    """The key whose ``fold_in(., episode)`` drives episode ``episode`` of ``seed``."""
    return jax.random.split(jax.random.key(seed))[1]


def init_state(spec: KernelSpec, seeds: np.ndarray) -> TrainState:
    """The state before the first episode, for the given seeds (host arrays)."""
    dt = spec.np_dtype
    per_seed = [init_params(int(s), spec.sizes, dt) for s in seeds]
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *per_seed)
    opt_state = jax.vmap(optax.nadam(1e-3).init)(params)  # zeros; values do not matter
    n = len(seeds)
    state = TrainState(params, opt_state, np.zeros(n, np.int32),
                       np.zeros((n, spec.window), dt), np.full(n, -1, np.int32),
                       np.full(n, -1, np.int32), np.zeros(n, np.int32))
    return jax.tree.map(np.asarray, state)


# -- one update ---------------------------------------------------------------------------
def episode_noise(spec: KernelSpec, hp: Hyper, seeds: Any, episode: Any) -> tuple[Any, Any]:
    """Initial states (S, E, 4) and standard normals (T, S, E) for the next update.

    Episode ``n`` of a seed uses ``fold_in(run_key(seed), n)``: ``s_0 ~ U(init_low,
    init_high)^4`` and ``T`` standard normals per episode (``episode`` (S,): the first
    episode of the update per seed).
    """
    dt = spec.np_dtype
    E, T = spec.episodes_per_update, spec.horizon
    low, high = hp.init_low, hp.init_high

    def one(seed, ep):
        k0, k1 = jax.random.split(jax.random.fold_in(run_key(seed), ep))
        z0 = low + (high - low) * jax.random.uniform(k0, (E, 4), dt)
        return z0, jax.random.normal(k1, (T, E), dt)

    z0, eps = jax.vmap(one)(seeds, episode)
    return z0, jnp.moveaxis(eps, 1, 0)


def episode_extras(spec: KernelSpec, seeds: Any, episode: Any, physics: Params
                   ) -> Extras | None:
    """The update's draws beyond the paper's (:func:`pendulab.train.transfer.draw_extras`),
    from the same per-episode keys as :func:`episode_noise`; None in the paper's recipe."""
    if not spec.transfer.draws:
        return None
    keys = jax.vmap(lambda seed, ep: jax.random.fold_in(run_key(seed), ep))(seeds, episode)
    return draw_extras(spec.transfer, spec.np_dtype, keys, spec.episodes_per_update,
                       spec.horizon, physics)


def _lane_weights(params: tuple, E: int) -> list[tuple[Any, Any]]:
    """Each seed's layers repeated for its ``E`` lanes, laid out (out, in, L) so that
    ``W[k, i]`` is a contiguous lane vector."""
    return [(jnp.moveaxis(jnp.repeat(W, E, axis=0), 0, -1),
             jnp.moveaxis(jnp.repeat(b, E, axis=0), 0, -1)) for W, b in params]


def _lane_step(spec: KernelSpec, hp: Hyper, lanes: list[tuple[Any, Any]], physics: Params,
               step: Any) -> tuple[Any, Any]:
    """``(sample, inner)``: the sampled action at a state, and one control period of
    every lane as a ``lax.scan`` body over the next step's noise (see :func:`rollout`)."""
    lim_x, lim_a, scale = hp.x_threshold, hp.alpha_threshold, hp.action_scale
    tr = spec.transfer

    def sample(z, eps_t):
        """The sampled (unclipped) action at z: one output, so one fusion computes it."""
        mean, std = gaussian_head(*policy_outputs(lanes, z, tr.symmetry), hp.std_floor)
        return mean + std * eps_t

    def inner(c, eps_next):
        # "alive" is not carried: a lane is alive at step t iff every step so far was
        # rewarded (R == t). A NaN state needs no check: it fails the bounds test, ends
        # the episode and stays frozen in the final state.
        t, z, a, ret = c
        alive = ret == t
        V = jnp.clip(a, -1.0, 1.0) * scale
        z_next = jnp.stack(step(spec.model, (z[0], z[1], z[2], z[3]), V, physics, spec.h,
                                vector_math))
        z_new = jnp.where(alive, z_next, z)  # frozen after the end
        ok = (jnp.abs(z_new[0]) <= lim_x) & (jnp.abs(z_new[2]) <= lim_a)
        ret = ret + (alive & ok).astype(jnp.int32)
        # The next step's action, sampled here and carried (as pendulab.batch carries the
        # voltage): sampled at the top of the step, XLA would duplicate the network into
        # every fusion that consumes it.
        return (t + 1, z_new, sample(z_new, eps_next), ret), (z, a)

    def inner_transfer(c, xs):
        # The same period with the transfer pieces: the policy acts on the observation
        # o (what the sensors report), the plant on the FIFO's voltage, taps kick the
        # true state, the reward may be shaped. Buffers store (o, a[, r]).
        eps_next, noise_next, kick_next = xs
        (t, z, a, ret), o, st = c
        alive = ret == t
        V = jnp.clip(a, -1.0, 1.0) * scale
        V_plant, st = actuate(st, V)
        z_next = jnp.stack(step(spec.model, (z[0], z[1], z[2], z[3]), V_plant, physics,
                                spec.h, vector_math))
        if kick_next is not None:
            z_next = z_next.at[3].add(kick_next)
        z_new = jnp.where(alive, z_next, z)
        ok = (jnp.abs(z_new[0]) <= lim_x) & (jnp.abs(z_new[2]) <= lim_a)
        ret = ret + (alive & ok).astype(jnp.int32)
        o_new, st = sense(tr, z_new, noise_next, st, spec.h)
        out = (o, a)
        if tr.shaped:
            out = (o, a, jnp.where(alive & ok, reward(tr, hp, z_new, V), 0.0))
        return ((t + 1, z_new, sample(o_new, eps_next), ret), o_new, st), out

    return sample, (inner if tr == Transfer() else inner_transfer)


def _block_loop(T: int, U: int, inner: Any, xs: Any, init: tuple, bufs: tuple) -> tuple:
    """Blocks of ``U`` steps of ``inner`` until every lane has ended or ``T`` steps ran.

    ``init``: the carry, whose first entry (or the entry itself) starts with
    ``(t, z, a, R)``; ``xs``: the per-step inputs (time on axis 0, one row ahead);
    ``bufs``: the episode buffers the scan's outputs are written into. Returns
    ``(carry, bufs)``."""

    def head(carry):
        return carry[0] if isinstance(carry[0], tuple) else carry

    def cond(c):
        t, _, _, ret = head(c[0])[:4]
        return (t < T) & jnp.any(ret == t)

    def body(c):
        # a block of U steps as a scan (its outputs are written in place), then one
        # copy into the episode buffers: early exit at block granularity
        carry, bufs = c
        t = head(carry)[0]
        xs_blk = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, t + 1, U, axis=0), xs)
        carry, blk = jax.lax.scan(inner, carry, xs_blk)
        t = head(carry)[0]
        bufs = jax.tree.map(lambda b, x: jax.lax.dynamic_update_slice_in_dim(b, x, t - U, axis=0),
                            bufs, blk)
        return carry, bufs

    return jax.lax.while_loop(cond, body, (init, bufs))


class Rollout(NamedTuple):
    """:func:`rollout`'s buffers and results (see there); ``r`` (T, S, E) the shaped
    rewards per step, None with the paper's reward (1 per step inside the bounds)."""

    s: Any
    a: Any
    R: Any
    z_final: Any
    steps: Any
    r: Any = None


def rollout(spec: KernelSpec, hp: Hyper, params: tuple, physics: Params, z0: Any,
            noise: Any, active: Any, extras: Extras | None = None) -> Rollout:
    r"""Roll out every lane (seed x episode) with the stochastic policy.

    Per lane, step :math:`t` is one control period of
    :func:`pendulab.simulation.control_step`: :math:`a_t = \mu(s_t) + \sigma(s_t)
    \epsilon_t`, :math:`V_t = c\,\mathrm{clip}(a_t, -1, 1)` held for one step ``h``;
    :math:`r_t = 1` while :math:`s_{t+1}` is within the bounds, else the episode ends.
    With the transfer options (:mod:`pendulab.train.transfer`) the policy acts on the
    sensors' observation :math:`o_t` instead of :math:`s_t`, the plant gets the delayed
    voltage, the plant's parameters are the lane's own, taps kick :math:`\dot\alpha`
    and the reward may be shaped.

    Parameters
    ----------
    spec, hp : KernelSpec, Hyper
        The kernel's structure and numbers.
    params : tuple of (W, b)
        Per-seed layers, ``W`` of shape (S, out, in).
    physics : Params
        The plant's parameters (:func:`physics_leaves`).
    z0, noise : array
        Initial states (S, E, 4) and standard normals (T, S, E) (:func:`episode_noise`).
    active : array
        (S,) bool: seeds that train in this update; the others' lanes end at once.
    extras : Extras, optional
        The transfer draws (:func:`episode_extras`): per-lane parameters, sensor noise,
        taps.

    Returns
    -------
    Rollout
        Buffers of what the policy saw ``s`` (T, S, E, 4) (the states, or the
        observations) and unclipped actions ``a`` (T, S, E) (entries after an episode's
        end are stale: the gradient pass masks them), the steps survived ``R`` (S, E)
        (the paper's undiscounted return), the final (frozen) true states (S, E, 4), the
        steps the loop ran, and the shaped rewards ``r`` (or None).
    """
    dt = spec.np_dtype
    S, E, T, U = z0.shape[0], z0.shape[1], spec.horizon, spec.unroll
    L = S * E
    tr = spec.transfer
    step = get_integrator(spec.integrator)
    lanes = _lane_weights(params, E)
    if extras is not None and extras.physics is not None:
        physics = extras.physics
    # one extra row: the loop samples the action of step t + 1 at the end of step t
    noise = jnp.concatenate([noise.reshape(T, L), jnp.zeros((1, L), dt)])
    sample, inner = _lane_step(spec, hp, lanes, physics, step)
    z_init = jnp.moveaxis(z0.reshape(L, 4), 0, 1)
    # inactive lanes start "dead": R = -1 never equals t
    ret0 = jnp.where(jnp.repeat(active, E), 0, -1).astype(jnp.int32)
    bufs = (jnp.zeros((T, 4, L), dt), jnp.zeros((T, L), dt))
    if tr == Transfer():
        init = (jnp.zeros((), jnp.int32), z_init, sample(z_init, noise[0]), ret0)
        xs = noise
    else:
        obs_noise = None if extras is None else extras.obs_noise
        kicks = None if extras is None else extras.kicks
        o0, st0 = sense_start(tr, z_init, None if obs_noise is None else obs_noise[0], spec.h)
        init = ((jnp.zeros((), jnp.int32), z_init, sample(o0, noise[0]), ret0), o0, st0)
        xs = (noise, obs_noise, kicks)
        if tr.shaped:
            bufs = (*bufs, jnp.zeros((T, L), dt))
    carry, bufs = _block_loop(T, U, inner, xs, init, bufs)
    t_end, z_fin, _, ret = carry if tr == Transfer() else carry[0]
    s = jnp.moveaxis(bufs[0], 1, -1).reshape(T, S, E, 4)
    r = bufs[2].reshape(T, S, E) if len(bufs) > 2 else None
    return Rollout(s, bufs[1].reshape(T, S, E), jnp.maximum(ret, 0).reshape(S, E),
                   jnp.moveaxis(z_fin, 0, 1).reshape(S, E, 4), t_end, r)


def _all_finite(tree: Any) -> Any:
    """(S,) bool: every leaf of the seed is finite."""
    leaves = jax.tree.leaves(tree)
    ok = [jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), axis=1) for x in leaves]
    return jnp.stack(ok).all(axis=0)


def _where_seed(mask: Any, new: Any, old: Any) -> Any:
    """Per-seed select on pytrees with leading axis S (scalars per seed too)."""
    def sel(n, o):
        m = mask.reshape(mask.shape + (1,) * (jnp.ndim(n) - 1))
        return jnp.where(m, n, o)

    return jax.tree.map(sel, new, old)


def _update(spec: KernelSpec, hp: Hyper, physics: Params, seeds: Any, state: TrainState):
    """One REINFORCE update (``E`` episodes) for every active seed."""
    E = spec.episodes_per_update
    active = (state.converged_at < 0) & (state.diverged_at < 0) & (
        state.episode < hp.max_episodes)
    z0, noise = episode_noise(spec, hp, seeds, state.episode)
    extras = episode_extras(spec, seeds, state.episode, physics)
    s, a, ret, z_fin, _, r = rollout(spec, hp, state.params, physics, z0, noise, active,
                                     extras)
    grads = reinforce_gradient(spec, hp, state.params, s, a, ret, active, r)
    updates, opt_state = jax.vmap(hp.optimizer().update)(grads, state.opt_state,
                                                         state.params)
    params = optax.apply_updates(state.params, updates)

    ok_z = jnp.isfinite(z_fin).all(axis=(1, 2))
    ok_g = _all_finite(grads)
    ok_p = _all_finite(params)
    bad = active & ~(ok_z & ok_g & ok_p)
    what = jnp.where(~ok_z, 1, jnp.where(~ok_g, 2, 3)).astype(jnp.int32)
    keep = active & ~bad
    params = _where_seed(keep, params, state.params)
    opt_state = _where_seed(keep, opt_state, state.opt_state)

    # (S, E) undiscounted: the paper's return is the steps survived
    returns = ret.astype(s.dtype) if r is None else r.sum(axis=0)
    lengths = jnp.minimum(ret + 1, spec.horizon)          # (S, E) steps taken
    recent = state.recent
    for e in range(E):  # ring buffer of the last `window` returns
        slot = (state.episode + e) % spec.window
        upd = recent.at[jnp.arange(recent.shape[0]), slot].set(returns[:, e])
        recent = jnp.where(keep[:, None], upd, recent)
    episode = jnp.where(keep, state.episode + E, state.episode)
    full = episode >= spec.window
    running = recent.mean(axis=1)
    converged_at = jnp.where(keep & full & (running >= hp.threshold) &
                             (state.converged_at < 0), episode, state.converged_at)
    diverged_at = jnp.where(bad, state.episode, state.diverged_at)
    diverged_what = jnp.where(bad, what, state.diverged_what)
    new = TrainState(params, opt_state, episode, recent, converged_at, diverged_at,
                     diverged_what)
    metrics = {"return": returns, "length": lengths, "trained": keep,
               "running": jnp.where(full, running, jnp.nan)}
    return new, metrics


def chunk(spec: KernelSpec, hp: Hyper, physics: Params, seeds: Any, state: TrainState):
    """``updates_per_call`` updates of every seed; metrics get a leading axis of that size.

    The seeds (leading axis, a multiple of ``spec.lanes``) go through in groups of
    ``spec.lanes``: every group runs the *same* compiled program, so a seed's result does
    not depend on how many seeds share the run or the device (XLA compiles narrower or
    wider lane loops differently, to other roundings); unused lanes are padding.
    """
    W, K = spec.lanes, spec.updates_per_call
    n_groups = seeds.shape[0] // W

    def group(seeds_g, state_g):
        def body(st, _):
            return _update(spec, hp, physics, seeds_g, st)

        return jax.lax.scan(body, state_g, None, length=K)

    if n_groups == 1:
        return group(seeds, state)
    # a loop XLA cannot unroll or inline (see reinforce_gradient): the same program for every group
    trips = jax.lax.optimization_barrier(jnp.int32(n_groups))
    metrics0 = jax.eval_shape(group, seeds[:W], jax.tree.map(lambda x: x[:W], state))[1]
    metrics0 = jax.tree.map(lambda m: jnp.zeros((K, seeds.shape[0], *m.shape[2:]), m.dtype),
                            metrics0)

    def body(g, carry):
        st, met = carry
        take = partial(jax.lax.dynamic_slice_in_dim, start_index=g * W, slice_size=W, axis=0)
        new_g, met_g = group(take(seeds), jax.tree.map(take, st))
        st = jax.tree.map(lambda x, y: jax.lax.dynamic_update_slice_in_dim(x, y, g * W, 0),
                          st, new_g)
        met = jax.tree.map(lambda x, y: jax.lax.dynamic_update_slice_in_dim(x, y, g * W, 1),
                           met, met_g)
        return st, met

    return jax.lax.fori_loop(0, trips, body, (state, metrics0))


def physics_leaves(params: Params, dtype: Any) -> Params:
    """The parameter set as 0-d arrays of ``dtype`` (a pytree argument of the kernel)."""
    return Params.tree_unflatten(None, [np.asarray(getattr(params, n), dtype) for n in NAMES])
