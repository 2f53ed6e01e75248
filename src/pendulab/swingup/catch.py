r"""The catch region of a swing-up: where the balance controller is certified to take
over, computed with the region-of-attraction machinery (:func:`pendulab.roa.roa_labels`).

For the balance law ``V = -K z`` on the lab model linearized at upright,
``(A - B K)^T P + P (A - B K) = -(Q + K^T R K)`` gives a quadratic Lyapunov function
``v(z) = z^T P z`` of the linear closed loop. The catch region is a sublevel set

.. math::

    \mathcal{C}_c = \{ z : z^\top P z \le c \}, \qquad \alpha \text{ wrapped to } (-\pi, \pi],

and the certified level ``c*`` is the largest of a geometric grid of levels at which every
one of ``samples`` states drawn uniformly in the ellipsoid is caught: the balance law on
the *nonlinear* lab model, saturated at the voltage limit, keeps the cart within
``x_limit`` and brings ``|alpha|`` under 0.05 rad for the last second of ``duration``
(the ROA study's success test), each level's draws independent of the others'. With ``n``
draws all caught the success probability over the region is at least
``0.05^(1/n)`` with 95 % confidence (Clopper-Pearson; 0.9925 for 400), a Monte Carlo
certificate, not a proof.

Why a sublevel set of ``v`` rather than an angle and an energy test: the region accounts
for the cart's position and speed (a pendulum arriving upright with the cart racing toward
the end of the track is not caught), and ``v`` decreases along the linear closed loop, so
a state the balance law has taken stays inside the set where the linearization holds: the
switch does not chatter, the hysteresis a stateless law cannot keep.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np
import scipy.linalg

from pendulab._internal.validate import check_integer, check_positive
from pendulab.lqr import DEFAULT_Q, DEFAULT_R
from pendulab.models import linearize
from pendulab.params import Params
from pendulab.roa import roa_labels

__all__ = ["CatchRegion", "certified_catch", "ellipsoid_draws", "lyapunov_matrix"]


def lyapunov_matrix(K: Any, params: Params | None = None, Q: Any = DEFAULT_Q,
                    R: float = DEFAULT_R) -> np.ndarray:
    """``P`` of ``(A - B K)^T P + P (A - B K) = -(Q + K^T R K)`` for the lab model at upright
    (for the LQR designed with the same ``Q, R``, its Riccati solution)."""
    A, B = (np.asarray(m, dtype=float) for m in linearize("lab", 0.0, 0.0, params))
    K = np.asarray(K, dtype=float).reshape(1, 4)
    Qm = np.diag(np.asarray(Q, dtype=float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
    Acl = A - B @ K
    P = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Qm + K.T @ (R * K)))
    return (P + P.T) / 2.0


@dataclass(frozen=True)
class CatchRegion:
    """``{z : z^T P z <= level}`` (``alpha`` wrapped), with its certificate: per level
    tried, the draws caught; ``samples`` per level, ``x_limit`` (m) and ``duration`` (s)
    of the test."""

    P: np.ndarray
    level: float
    levels: tuple[float, ...]
    caught: tuple[int, ...]
    samples: int
    x_limit: float
    duration: float

    def value(self, z: Any, xp=jnp) -> Any:
        """``z^T P z`` with ``alpha`` wrapped to ``(-pi, pi]``."""
        z = xp.asarray(z)
        alpha = xp.mod(z[..., 2] + xp.pi, 2 * xp.pi) - xp.pi
        w = xp.stack([z[..., 0], z[..., 1], alpha, z[..., 3]], axis=-1)
        return xp.einsum("...i,ij,...j->...", w, xp.asarray(self.P), w)

    def contains(self, z: Any, xp=jnp) -> Any:
        """Whether each state is in the region."""
        return self.value(z, xp) <= self.level

    @property
    def confidence_bound(self) -> float:
        """The one-sided 95 % lower bound on the catch probability over the region
        (Clopper-Pearson with all ``samples`` draws caught): ``0.05^(1/samples)``."""
        return float(0.05 ** (1.0 / self.samples))

    def summary(self) -> dict[str, Any]:
        return {"level": self.level, "samples": self.samples, "x_limit": self.x_limit,
                "duration": self.duration, "confidence_bound": self.confidence_bound,
                "levels": list(self.levels), "caught": list(self.caught),
                "P": np.asarray(self.P).tolist()}


def ellipsoid_draws(P: np.ndarray, level: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states uniform in the ellipsoid ``z^T P z <= level``."""
    u = rng.standard_normal((n, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.uniform(0.0, 1.0, (n, 1)) ** 0.25
    L = np.linalg.cholesky(P)                     # P = L L^T, so z = L^-T y, |y| <= sqrt(c)
    y = np.sqrt(level) * r * u
    return np.linalg.solve(L.T, y.T).T


def certified_catch(K: Any, params: Params | None = None, *, x_limit: float = 0.35,
                    samples: int = 400, seed: int = 0, duration: float = 5.0,
                    h: float = 0.002, voltage_limit: float = 10.0,
                    levels: Any = None, plants: Params | None = None) -> CatchRegion:
    """The largest certified catch region of the balance gain ``K`` (module docstring).

    Parameters
    ----------
    K
        The balance law's gain (4,): ``V = -K z``.
    params
        The plant (default: the paper's table).
    x_limit
        The track the catch must keep the cart in (m).
    samples
        Draws per level (at least 20).
    seed
        Seed of the draws.
    duration, h
        Each draw's run (s) and the plant step and control period (s).
    voltage_limit
        The saturation of the balance law (V).
    levels
        The levels to try, ascending (default: 40 from 0.5 to 2000, geometric); the
        region's level is the largest with every draw caught at it and at every level
        below.
    plants
        One plant per draw (:class:`~pendulab.params.Params` whose leaves have length
        ``samples``, e.g. corners of the plausible box): the region is then certified for
        the plants the law will meet, not only for ``params`` (which still gives ``P``).
    """
    where = "certified_catch"
    x_limit = check_positive(where, "x_limit", x_limit, "m")
    samples = check_integer(where, "samples", samples, low=20, high=100_000)
    K = np.asarray(K, dtype=float).reshape(4)
    P = lyapunov_matrix(K, params)
    grid = np.geomspace(0.5, 2000.0, 40) if levels is None else np.sort(
        np.asarray(levels, dtype=float))
    rng = np.random.default_rng(seed)
    from pendulab.controllers import linear

    policy = linear(K.reshape(1, 4), voltage_limit=voltage_limit)
    tried, caught, level = [], [], 0.0
    for c in grid:
        z0 = ellipsoid_draws(P, float(c), samples, rng)
        ok = roa_labels("lab", policy, z0, params if plants is None else plants,
                        duration=duration, h=h,
                        x_limit=x_limit, dtype=jnp.float64, voltage_limit=voltage_limit)
        tried.append(float(c))
        caught.append(int(np.sum(ok)))
        if caught[-1] < samples:
            break
        level = float(c)
    return CatchRegion(P, level, tuple(tried), tuple(caught), samples, x_limit, duration)
