r"""The REINFORCE gradient of the compiled kernel (:mod:`pendulab.train.reinforce`): per seed,
a pass of matrix products over the rollout's stored states, in blocks, up to the longest
episode's end (no back-propagation through the rollout loop: the states do not depend on
theta through the gradient of the loss, the actions are samples).
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from pendulab.train.gaussian import gaussian_head, log_prob, net_stored
from pendulab.train.returns import return_weights

if TYPE_CHECKING:
    from pendulab.train.reinforce import Hyper, KernelSpec

__all__ = ["reinforce_gradient"]


def _seed_gradient(spec: KernelSpec, hp: Hyper, t: Any, args: tuple) -> Any:
    """One seed's gradient: ``args`` = (layers, s (T, E, 4), a (T, E), R (E,)[, shaped
    rewards (T, E)]); ``t`` the
    step indices (T, 1), made once outside the loop over seeds (made inside it, XLA gets
    a different program than the one ``benchmarks/bench_train.py`` measured).

    Blocks of ``grad_block`` steps up to its longest episode: entries past an episode's
    end are zeroed and weighted 0, so they add exactly 0.
    """
    B, E, T = spec.grad_block, spec.episodes_per_update, spec.horizon

    def block_loss(p, sb, ab, wb, vb):
        # masked entries become zeros *before* the network (a NaN there would otherwise
        # reach the gradient as 0 * NaN)
        sb = jnp.where(vb[..., None] > 0, sb, 0.0)
        ab = jnp.where(vb > 0, ab, 0.0)
        out0, out1 = net_stored(p, sb)
        if spec.transfer.symmetry == "odd":  # as policy_outputs, on stored states
            neg0, neg1 = net_stored(p, -sb)
            out0, out1 = (out0 - neg0) * 0.5, (out1 + neg1) * 0.5
        mean, std = gaussian_head(out0, out1, hp.std_floor)
        loss = -jnp.sum(wb * log_prob(ab, mean, std))
        # entropy of N(mu, sigma^2): log sigma + log(2 pi e) / 2 (zero weight by default)
        ent = jnp.log(std) + 0.5 * math.log(2 * math.pi * math.e)
        loss = loss - hp.entropy_coef * jnp.sum(vb * ent)
        return loss / E

    grad_fn = jax.grad(block_loss)
    p, s1, a1, ret1, *shaped = args
    length = jnp.minimum(ret1 + 1, T)
    valid = t < length
    r = (t < ret1).astype(s1.dtype)
    if shaped:
        r = r * shaped[0]
    w = return_weights(hp.gamma, spec.normalize_returns, r, valid)
    v = valid.astype(s1.dtype)

    def body(i, acc):
        sl = [jax.lax.dynamic_slice_in_dim(x, i * B, B, axis=0) for x in (s1, a1, w, v)]
        return jax.tree.map(jnp.add, acc, grad_fn(p, *sl))

    n_blocks = (jnp.max(length) + B - 1) // B
    return jax.lax.fori_loop(0, n_blocks, body, jax.tree.map(jnp.zeros_like, p))


def reinforce_gradient(spec: KernelSpec, hp: Hyper, params: tuple, s: Any, a: Any,
                       ret: Any, active: Any, r: Any = None) -> Any:
    r"""Per seed, the gradient of the REINFORCE loss of its ``E`` episodes.

    .. math::
        L = -\frac1E \sum_e \sum_{t < T_e} \big(w_{e,t} \log\pi_\theta(a_{e,t}|s_{e,t})
        + c\, H(\pi_\theta(\cdot|s_{e,t}))\big),\qquad
        \nabla_\theta L = -\frac1E \sum_e \sum_{t < T_e} w_{e,t}\,
        \nabla_\theta \log\pi_\theta(a_{e,t}|s_{e,t}) - c \nabla_\theta \sum H

    with :math:`w_{e,t} = G_t` (:func:`discounted_returns`), or standardised with
    ``normalize_returns``, and :math:`T_e` the steps episode ``e`` took; the rewards are
    1 per step inside the bounds, or the shaped ``r``.

    Parameters
    ----------
    spec, hp : KernelSpec, Hyper
        The kernel's structure and numbers.
    params : tuple of (W, b)
        Per-seed layers (leading axis S).
    s, a, ret : array
        :func:`rollout`'s states (T, S, E, 4), actions (T, S, E) and returns (S, E).
    active : array
        (S,) bool; inactive seeds get a zero gradient.
    r : array, optional
        :func:`rollout`'s shaped rewards (T, S, E); None: the paper's.

    Returns
    -------
    pytree like ``params``

    Notes
    -----
    Seeds are done one after another (a ``fori_loop``), each with the same unbatched
    matrix products, so a seed's gradient is bitwise the same whatever other seeds share
    the call (batched products may sum in another order).
    """
    # A loop whose trip count XLA cannot see: with one seed it would otherwise inline the
    # body and fuse it differently (another rounding than the same seed among several).
    n_seeds = jax.lax.optimization_barrier(jnp.int32(ret.shape[0]))
    s, a = jnp.moveaxis(s, 1, 0), jnp.moveaxis(a, 1, 0)
    extra = () if r is None else (jnp.moveaxis(r, 1, 0),)
    one_seed = partial(_seed_gradient, spec, hp, jnp.arange(spec.horizon)[:, None])

    def seed_body(i, grads):
        take = partial(jax.lax.dynamic_index_in_dim, index=i, axis=0, keepdims=False)
        p = jax.tree.map(take, params)
        g = jax.lax.cond(take(active), one_seed, lambda args: jax.tree.map(jnp.zeros_like,
                                                                           args[0]),
                         (p, take(s), take(a), take(ret), *map(take, extra)))
        return jax.tree.map(lambda acc, x: jax.lax.dynamic_update_index_in_dim(acc, x, i, 0),
                            grads, g)

    return jax.lax.fori_loop(0, n_seeds, seed_body, jax.tree.map(jnp.zeros_like, params))
