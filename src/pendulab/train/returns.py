"""The weights of ``log pi`` in the REINFORCE loss: discounted returns, optionally
standardised per update. Traced inside the compiled chunk of
:mod:`pendulab.train.reinforce`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["discounted_returns", "return_weights"]


def discounted_returns(r: Any, gamma: float) -> Any:
    r"""The discounted returns along axis 0.

    .. math:: G_t = \sum_{k=0}^{T-1-t} \gamma^k r_{t+k} = r_t + \gamma G_{t+1},
              \qquad G_T = 0

    By an associative scan: the affine maps ``G -> r + gamma G`` compose as
    ``(a1, b1) o (a2, b2) = (a1 a2, b1 + a1 b2)``, so depth is log T and every step is
    vectorised.

    Parameters
    ----------
    r : array
        Rewards, time on axis 0.
    gamma : float
        The discount, in [0, 1].

    Returns
    -------
    array
        ``G``, the shape of ``r``.

    >>> import numpy as np
    >>> np.asarray(discounted_returns(np.array([1.0, 1.0, 1.0]), 0.5)).tolist()
    [1.75, 1.5, 1.0]
    """
    a = jnp.full_like(r, gamma)

    def compose(later, earlier):  # reverse scan: `later` holds the larger t
        a2, b2 = later
        a1, b1 = earlier
        return a1 * a2, b1 + a1 * b2

    _, G = jax.lax.associative_scan(compose, (a, r), reverse=True, axis=0)
    return G


def return_weights(gamma: Any, normalize: bool, r: Any, valid: Any) -> Any:
    """One seed's per-step weights of log pi in the loss, shape (T, E): ``G_t``, or with
    ``normalize`` ``(G_t - mean) / std`` over the update's valid steps (a constant
    baseline and a scale); 0 where the step was not taken."""
    G = discounted_returns(r, gamma)
    v = valid.astype(r.dtype)
    if normalize:
        n = jnp.maximum(v.sum(), 1.0)
        mean = (G * v).sum() / n
        std = jnp.sqrt((jnp.square(G - mean) * v).sum() / n)
        G = (G - mean) / (std + 1e-8)
    return G * v
