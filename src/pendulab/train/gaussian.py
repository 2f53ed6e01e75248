r"""The Gaussian ReLU policy of the REINFORCE kernel (paper, section 2.3 and Fig. 2).

A 4-36-10-2 ReLU network ``f_theta``, initialised as PyTorch's ``nn.Linear``;

.. math::
    \mu = f_\theta(s)_0,\qquad \sigma = \operatorname{softplus}(f_\theta(s)_1)
    + \sigma_{min},\qquad a \sim \mathcal N(\mu, \sigma^2),\qquad
    V = 10\,\operatorname{clip}(a, -1, 1)

so ``V/10 = mu`` is the deterministic network of eq. ``control_implemented``. The
network in the rollout's lane layout (:func:`net_lanes`) and on stored states
(:func:`net_stored`, the gradient pass), and every function here, are traced inside
the compiled chunk of :mod:`pendulab.train.reinforce`.

>>> import numpy as np
>>> float(log_prob(np.float64(0.0), 0.0, 1.0))  # -log(2 pi) / 2
-0.9189385332046727
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["gaussian_head", "init_params", "log_prob", "net_lanes", "net_stored",
           "policy_outputs", "softplus"]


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
    r"""The Gaussian log-density :math:`\log\mathcal N(a; \mu, \sigma^2)`.

    .. math:: \log\pi(a) = -\frac12 \Big(\frac{a - \mu}{\sigma}\Big)^2 - \log\sigma
              - \frac12 \log 2\pi

    Parameters
    ----------
    a, mean, std : array
        The action, :math:`\mu` and :math:`\sigma > 0` (broadcasting).

    Returns
    -------
    array
    """
    return -0.5 * jnp.square((a - mean) / std) - jnp.log(std) - 0.5 * math.log(2 * math.pi)


def net_lanes(layers: list[tuple[Any, Any]], z: Any) -> Any:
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


def policy_outputs(lanes: list[tuple[Any, Any]], z: Any, symmetry: str) -> tuple[Any, Any]:
    """The raw (mean, deviation) outputs at states (4, lanes); with ``symmetry = "odd"``
    the odd part of the mean and the even part of the deviation
    (:mod:`pendulab.train.transfer`)."""
    out = net_lanes(lanes, z)
    if symmetry != "odd":
        return out[0], out[1]
    neg = net_lanes(lanes, -z)
    return (out[0] - neg[0]) * 0.5, (out[1] + neg[1]) * 0.5


def net_stored(params: tuple, s: Any) -> tuple[Any, Any]:
    """Raw outputs of one seed's network for stored states ``s`` of shape (B, E, 4)."""
    h = s
    last = len(params) - 1
    for li, (W, b) in enumerate(params):
        h = h @ W.T + b
        if li != last:
            h = jax.nn.relu(h)
    return h[..., 0], h[..., 1]
