r"""The compiled core of :mod:`pendulab.train.run`: the Gaussian policy and REINFORCE updates.

One call of :func:`chunk` runs ``updates_per_call`` REINFORCE updates for every seed it
is given, entirely inside XLA: sample the initial state, roll the stochastic policy out
on the core's dynamics, compute the discounted returns, take the gradient of the
REINFORCE loss, apply one NAdam step, and keep the convergence and divergence
bookkeeping. The host only sees metrics and the state at the end of the call.

Policy (paper, section 2.3 and Fig. 2): a 4-36-10-2 ReLU network ``f_theta``;

.. math::
    \mu = f_\theta(s)_0,\qquad \sigma = \operatorname{softplus}(f_\theta(s)_1)
    + \sigma_{min},\qquad a \sim \mathcal N(\mu, \sigma^2),\qquad
    V = 10\,\operatorname{clip}(a, -1, 1)

so ``V/10 = mu`` is the deterministic network of eq. ``control_implemented``.

REINFORCE (Algorithm 1), per episode of length ``T`` (first step whose next state leaves
the bounds, or the horizon):

.. math::
    G_t = \sum_{k=t}^{T-1} \gamma^{k-t} r_k,\qquad
    L(\theta) = -\sum_{t=0}^{T-1} \log\pi_\theta(a_t \mid s_t)\, G_t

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
:func:`softplus` in plain arithmetic). The initial network of a seed comes from
``key(seed)``; episode ``n`` uses ``fold_in(run_key(seed), n)``: the random stream is a
pure function of (seed, episode index), so chunking and resuming do not change it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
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


def init_params(seed: int, sizes: tuple[int, ...], dtype: Any) -> tuple:
    """PyTorch ``nn.Linear`` default init: W, b ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    key = jax.random.split(jax.random.key(seed))[0]
    layers = []
    for n_in, n_out in itertools.pairwise(sizes):
        key, kw, kb = jax.random.split(key, 3)
        bound = 1.0 / math.sqrt(n_in)
        layers.append((jax.random.uniform(kw, (n_out, n_in), dtype, -bound, bound),
                       jax.random.uniform(kb, (n_out,), dtype, -bound, bound)))
    return tuple(layers)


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


# -- the policy ---------------------------------------------------------------------------
def _exp_nonpositive(y: Any) -> Any:
    """exp(y) for y <= 0 by plain arithmetic: y = n ln2 + r, Taylor series of e^r,
    times 2^n built from its bits. (Clamped at the underflow limit, e^-87 / e^-708.)"""
    single = y.dtype == jnp.float32
    y = jnp.maximum(y, -87.0 if single else -708.0)
    n = jnp.round(y * (1.0 / math.log(2.0)))
    r = (y - n * 0.693145751953125) - n * 1.42860682030941723212e-6  # Cody-Waite ln 2
    acc = jnp.ones_like(r)
    for k in range(9 if single else 15, 0, -1):  # e^r = 1 + r (1 + r/2 (1 + r/3 (...)))
        acc = 1.0 + r * acc * (1.0 / k)
    if single:
        two_n = jax.lax.bitcast_convert_type((n.astype(jnp.int32) + 127) << 23, jnp.float32)
    else:
        two_n = jax.lax.bitcast_convert_type((n.astype(jnp.int64) + 1023) << 52,
                                             jnp.float64)
    return acc * two_n


def _log1p_unit(u: Any) -> Any:
    """log(1 + u) for u in [0, 1]: 2 atanh(t), t = u / (2 + u) <= 1/3, by its series."""
    t = u / (2.0 + u)
    w = t * t
    terms = 8 if u.dtype == jnp.float32 else 17
    acc = jnp.full_like(u, 1.0 / (2 * terms - 1))
    for k in range(terms - 2, -1, -1):
        acc = acc * w + 1.0 / (2 * k + 1)
    return 2.0 * t * acc


def softplus(x: Any) -> Any:
    """log(1 + e^x) = max(x, 0) + log1p(e^-|x|), in plain arithmetic.

    Why not ``jax.nn.softplus``: XLA:CPU evaluates ``exp``/``log1p`` with vectorised
    approximations in wide loops and scalar ones in narrow loops, which differ in the last
    bit; then a seed's rollout would depend on how many seeds share its device. With
    ``+ - * /`` only, every lane computes the same bits. Within a few ulp of
    ``jax.nn.softplus`` (tested), value and derivative; below the underflow limit of exp
    (x < -87 in float32) it returns e^-87 instead of e^x, an absolute error < 2e-38.
    """
    # -|x| and max(x, 0) written with `where` so that the derivative at 0 is 1/2
    return jnp.where(x > 0, x, 0.0) + _log1p_unit(_exp_nonpositive(jnp.where(x > 0, -x, x)))


def gaussian_head(out0: Any, out1: Any, std_floor: float) -> tuple[Any, Any]:
    """(mean, std) from the two raw outputs: std = softplus(raw) + floor."""
    return out0, softplus(out1) + std_floor


def log_prob(a: Any, mean: Any, std: Any) -> Any:
    """log N(a; mean, std^2)."""
    return -0.5 * jnp.square((a - mean) / std) - jnp.log(std) - 0.5 * math.log(2 * math.pi)


def _net_lanes(layers: list[tuple[Any, Any]], z: Any) -> Any:
    """The network on states laid out (4, lanes); weights (out, in, lanes), biases
    (out, lanes). Each layer is one broadcast product and a sum over its inputs: XLA
    makes that one small reduction kernel per layer, which compiles fast and vectorises
    over the lanes (the per-unit scalar form of :mod:`pendulab.batch` compiled 2x
    slower and ran no faster at 8 lanes). Returns the raw outputs (2, lanes)."""
    h = z
    last = len(layers) - 1
    for li, (W, b) in enumerate(layers):
        h = b + jnp.sum(W * h[None], axis=1)
        if li != last:
            h = jnp.maximum(h, 0.0)
    return h


def _net_stored(params: tuple, s: Any) -> tuple[Any, Any]:
    """Raw outputs of one seed's network for stored states ``s`` of shape (B, E, 4)."""
    h = s
    last = len(params) - 1
    for li, (W, b) in enumerate(params):
        h = h @ W.T + b
        if li != last:
            h = jax.nn.relu(h)
    return h[..., 0], h[..., 1]


# -- one update ---------------------------------------------------------------------------
def _episode_noise(spec: KernelSpec, hp: Hyper, seeds: Any, episode: Any,
                   ) -> tuple[Any, Any]:
    """Initial states (S, E, 4) and standard normals (T, S, E) for the next update."""
    dt = spec.np_dtype
    E, T = spec.episodes_per_update, spec.horizon
    low, high = hp.init_low, hp.init_high

    def one(seed, ep):
        k0, k1 = jax.random.split(jax.random.fold_in(run_key(seed), ep))
        z0 = low + (high - low) * jax.random.uniform(k0, (E, 4), dt)
        return z0, jax.random.normal(k1, (T, E), dt)

    z0, eps = jax.vmap(one)(seeds, episode)
    return z0, jnp.moveaxis(eps, 1, 0)


def _rollout(spec: KernelSpec, hp: Hyper, params: tuple, physics: Params, z0: Any,
             noise: Any, active: Any):
    """Roll out every lane (seed x episode) with the stochastic policy.

    Returns ``(s, a)`` buffers of shape (T, S, E, 4) and (T, S, E) (entries after an
    episode's end are the frozen terminal state and a stale action: the gradient pass
    masks them), the undiscounted return ``R`` (S, E) (steps whose next state is
    within the bounds: the episode survived ``R`` steps), the final (frozen) states
    (S, E, 4), and the number of steps the loop ran. ``active`` (S,): seeds that train in
    this update; the others' lanes end at once.

    Lean on purpose, because XLA:CPU pays per fused kernel per step: the state is one
    (4, L) array; "alive" is not carried but is ``R == t`` (a lane is alive at step t iff
    every step so far was rewarded); non-finite states need no per-step check, because a
    NaN state fails the bounds test, ends the episode and stays frozen in the final state.
    """
    dt = spec.np_dtype
    S, E, T, U = z0.shape[0], z0.shape[1], spec.horizon, spec.unroll
    L = S * E
    step = get_integrator(spec.integrator)
    # weights per lane, laid out (out, in, L) so that W[k, i] is a contiguous lane vector
    lanes = [(jnp.moveaxis(jnp.repeat(W, E, axis=0), 0, -1),
            jnp.moveaxis(jnp.repeat(b, E, axis=0), 0, -1)) for W, b in params]
    # one extra row: the loop samples the action of step t + 1 at the end of step t
    noise = jnp.concatenate([noise.reshape(T, L), jnp.zeros((1, L), dt)])
    lim_x, lim_a, scale = hp.x_threshold, hp.alpha_threshold, hp.action_scale

    def sample(z, eps_t):
        """The sampled (unclipped) action at z: one output, so one fusion computes it."""
        out = _net_lanes(lanes, z)
        mean, std = gaussian_head(out[0], out[1], hp.std_floor)
        return mean + std * eps_t

    def inner(c, eps_next):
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

    def cond(carry):
        t, _, _, ret = carry[:4]
        return (t < T) & jnp.any(ret == t)

    def body(carry):
        # a block of U steps as a scan (its outputs are written in place), then one
        # copy into the episode buffers: early exit at block granularity
        t, z, a, ret, s_buf, a_buf = carry
        eps_blk = jax.lax.dynamic_slice_in_dim(noise, t + 1, U, axis=0)
        (t, z, a, ret), (s_blk, a_blk) = jax.lax.scan(inner, (t, z, a, ret), eps_blk)
        s_buf = jax.lax.dynamic_update_slice_in_dim(s_buf, s_blk, t - U, axis=0)
        a_buf = jax.lax.dynamic_update_slice_in_dim(a_buf, a_blk, t - U, axis=0)
        return t, z, a, ret, s_buf, a_buf

    z_init = jnp.moveaxis(z0.reshape(L, 4), 0, 1)
    # inactive lanes start "dead": R = -1 never equals t
    ret0 = jnp.where(jnp.repeat(active, E), 0, -1).astype(jnp.int32)
    init = (jnp.zeros((), jnp.int32), z_init, sample(z_init, noise[0]), ret0,
            jnp.zeros((T, 4, L), dt), jnp.zeros((T, L), dt))
    t_end, z_fin, _, ret, s_buf, a_buf = jax.lax.while_loop(cond, body, init)
    s = jnp.moveaxis(s_buf, 1, -1).reshape(T, S, E, 4)
    return (s, a_buf.reshape(T, S, E), jnp.maximum(ret, 0).reshape(S, E),
            jnp.moveaxis(z_fin, 0, 1).reshape(S, E, 4), t_end)


def discounted_returns(r: Any, gamma: float) -> Any:
    r"""G_t = r_t + gamma G_{t+1} along axis 0 (``G_T = 0``), by an associative scan:
    the affine maps ``G -> r + gamma G`` compose as ``(a1, b1) o (a2, b2) = (a1 a2,
    b1 + a1 b2)``, so depth is log T and every step is vectorised."""
    a = jnp.full_like(r, gamma)

    def compose(later, earlier):  # reverse scan: `later` holds the larger t
        a2, b2 = later
        a1, b1 = earlier
        return a1 * a2, b1 + a1 * b2

    _, G = jax.lax.associative_scan(compose, (a, r), reverse=True, axis=0)
    return G


def _weights(hp: Hyper, normalize: bool, r: Any, valid: Any) -> Any:
    """One seed's per-step weights of log pi in the loss, shape (T, E): ``G_t``, or with
    ``normalize`` ``(G_t - mean) / std`` over the update's valid steps (a constant
    baseline and a scale); 0 where the step was not taken."""
    G = discounted_returns(r, hp.gamma)
    v = valid.astype(r.dtype)
    if normalize:
        n = jnp.maximum(v.sum(), 1.0)
        mean = (G * v).sum() / n
        std = jnp.sqrt((jnp.square(G - mean) * v).sum() / n)
        G = (G - mean) / (std + 1e-8)
    return G * v


def _gradient(spec: KernelSpec, hp: Hyper, params: tuple, s: Any, a: Any, ret: Any,
              active: Any) -> Any:
    r"""Per seed, d/dtheta of the REINFORCE loss of its ``E`` episodes:

    .. math:: L = -\frac1E \sum_e \sum_{t < T_e} \big(w_{e,t} \log\pi(a_{e,t}|s_{e,t})
              + c\, H(\pi(\cdot|s_{e,t}))\big)

    Seeds are done one after another (``lax.map``), each with the same unbatched matrix
    products, so a seed's gradient is bitwise the same whatever other seeds share the
    call (batched products may sum in another order). Within a seed, blocks of
    ``grad_block`` steps up to its longest episode: entries past an episode's end are
    zeroed and weighted 0, so they add exactly 0.
    """
    B, E, T = spec.grad_block, spec.episodes_per_update, spec.horizon
    t = jnp.arange(T)[:, None]

    def block_loss(p, sb, ab, wb, vb):
        # masked entries become zeros *before* the network (a NaN there would otherwise
        # reach the gradient as 0 * NaN)
        sb = jnp.where(vb[..., None] > 0, sb, 0.0)
        ab = jnp.where(vb > 0, ab, 0.0)
        out0, out1 = _net_stored(p, sb)
        mean, std = gaussian_head(out0, out1, hp.std_floor)
        loss = -jnp.sum(wb * log_prob(ab, mean, std))
        # entropy of N(mu, sigma^2): log sigma + log(2 pi e) / 2 (zero weight by default)
        ent = jnp.log(std) + 0.5 * math.log(2 * math.pi * math.e)
        loss = loss - hp.entropy_coef * jnp.sum(vb * ent)
        return loss / E

    grad_fn = jax.grad(block_loss)

    def one_seed(args):
        p, s1, a1, ret1 = args                      # (T, E, 4), (T, E), (E,)
        length = jnp.minimum(ret1 + 1, T)
        valid = t < length
        r = (t < ret1).astype(s1.dtype)
        w = _weights(hp, spec.normalize_returns, r, valid)
        v = valid.astype(s1.dtype)

        def body(i, acc):
            sl = [jax.lax.dynamic_slice_in_dim(x, i * B, B, axis=0) for x in (s1, a1, w, v)]
            return jax.tree.map(jnp.add, acc, grad_fn(p, *sl))

        n_blocks = (jnp.max(length) + B - 1) // B
        return jax.lax.fori_loop(0, n_blocks, body, jax.tree.map(jnp.zeros_like, p))

    # A loop whose trip count XLA cannot see: with one seed it would otherwise inline the
    # body and fuse it differently (another rounding than the same seed among several).
    n_seeds = jax.lax.optimization_barrier(jnp.int32(ret.shape[0]))
    s, a = jnp.moveaxis(s, 1, 0), jnp.moveaxis(a, 1, 0)

    def seed_body(i, grads):
        take = partial(jax.lax.dynamic_index_in_dim, index=i, axis=0, keepdims=False)
        p = jax.tree.map(take, params)
        g = jax.lax.cond(take(active), one_seed, lambda args: jax.tree.map(jnp.zeros_like,
                                                                           args[0]),
                         (p, take(s), take(a), take(ret)))
        return jax.tree.map(lambda acc, x: jax.lax.dynamic_update_index_in_dim(acc, x, i, 0),
                            grads, g)

    return jax.lax.fori_loop(0, n_seeds, seed_body, jax.tree.map(jnp.zeros_like, params))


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
    z0, noise = _episode_noise(spec, hp, seeds, state.episode)
    s, a, ret, z_fin, _ = _rollout(spec, hp, state.params, physics, z0, noise, active)
    grads = _gradient(spec, hp, state.params, s, a, ret, active)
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

    returns = ret.astype(s.dtype)                         # (S, E) undiscounted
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
    # a loop XLA cannot unroll or inline (see _gradient): the same program for every group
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
