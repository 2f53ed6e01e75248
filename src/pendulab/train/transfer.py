r"""Training that transfers: what the REINFORCE kernel adds to the paper's episode.

Everything here is off in the paper's recipe (:class:`Transfer` with its defaults), and
then the kernel compiles exactly the paper's program. Each piece is switched on by a
field of :class:`~pendulab.train.config.TrainConfig`:

* **Randomized plants** (``randomize``): every episode draws its own true parameters,
  :math:`p_n = \bar p_n (1 + \delta_n)`, :math:`\delta_n \sim U(\delta_n^-, \delta_n^+)`.
* **The rig's sensing in the loop** (``delay``, ``x_resolution``, ``alpha_resolution``,
  ``velocity``, ``filter_cutoff_hz``, ``filter_damping``, ``x_noise``, ``alpha_noise``): the
  policy sees what the rig's controller sees,

  .. math:: y_k = Q_q\big((x_k, \alpha_k) + n_k\big),\quad
      \hat v_k = H_{\text{filter}}(y)_k,\quad o_k = (y_{k,0}, \hat v_{k,0}, y_{k,1},
      \hat v_{k,1}),\quad V_k = 10\,\mathrm{clip}(a_{k-d}, -1, 1),

  with the encoders' quantization :math:`Q_q`, Gaussian noise :math:`n_k`, the velocity
  estimator and the FIFO of ``d`` samples of :mod:`pendulab.sensing`: the functions the
  virtual lab runs (:mod:`pendulab.virtual_lab.kernel`), not a copy. The controller rate
  is the training step ``1 / h``; the filter is discretised at that period.
* **Taps** (``tap_rate``, ``tap_angle``): at each step, with probability
  ``tap_rate * h``, an impulse :math:`\Delta\dot\alpha = \pm u\,\Delta_{max}`,
  :math:`u \sim U(0, 1)`, with :math:`\Delta_{max}` the energy-calibrated push of a tap of
  ``tap_angle`` (:func:`pendulab.sensing.tap_velocity`, the virtual lab's ``energy``
  calibration).
* **A shaped reward** (``reward_x``, ``reward_alpha``, ``reward_voltage``): inside the
  bounds

  .. math:: r_t = 1 - w_x \Big(\frac{x_{t+1}}{x_{thr}}\Big)^2
      - w_\alpha \Big(\frac{\alpha_{t+1}}{\alpha_{thr}}\Big)^2
      - w_V \Big(\frac{V_t}{c}\Big)^2

  (the paper's ``r_t = 1`` when every weight is 0), which rewards staying centred and
  upright and penalises effort; the episode still ends when the next state leaves the
  bounds.
* **An odd-symmetric policy** (``symmetry = "odd"``): the network's mean is
  :math:`\mu(s) = (f_0(s) - f_0(-s)) / 2` and its raw deviation
  :math:`(f_1(s) + f_1(-s)) / 2`, so that :math:`\pi(-a \mid -s) = \pi(a \mid s)`: the
  plant is symmetric under :math:`(s, V) \to (-s, -V)`, and so is the policy, by
  construction. :func:`odd_layers` writes its mean as one plain ReLU network (twice as
  wide), so every export format carries it exactly.

The random draws of an episode come from keys folded off the episode's own key
(:func:`~pendulab.train.reinforce.run_key`), after the two the paper's episode uses, so
they too are a pure function of (seed, episode): a randomized or noisy run resumes from
its checkpoint to the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pendulab.params import NAMES, Params
from pendulab.sensing import (
    delay_push,
    filter_rest_state,
    filter_step,
    quantize,
    tap_velocity,
    velocity_filter,
    warm_filter,
)

__all__ = ["HISTORY_S", "VELOCITIES", "Extras", "Sensed", "Transfer", "actuate",
           "draw_extras", "odd_layers", "reward", "sense", "sense_start", "transfer_spec"]

#: How the policy gets velocities with the sensors in the loop (as the virtual lab).
VELOCITIES = ("exact", "filter", "difference")
#: Seconds of hand-held linear motion the velocity filter sees before an episode starts
#: (the virtual lab's ``history``), so that its first estimates are not a start-up
#: transient the rig never shows.
HISTORY_S = 0.5


@dataclass(frozen=True)
class Transfer:
    """The static (compiled-in) part of the transfer options; the defaults are the paper.

    ``randomize``: ``(name, low, high)`` relative changes; ``delay``: samples;
    ``velocity``: :data:`VELOCITIES`; ``q``, ``noise``: ``(x, alpha)`` resolutions and
    noise standard deviations; ``filt``: the discretised filter's ``(A, B, C, D, rest)``
    as nested tuples (hashable); ``n_hist``: samples of warm-up history; ``tap_prob``,
    ``tap_dv``: the chance of a tap per step and the largest push (rad/s);
    ``reward_x``, ``reward_alpha``, ``reward_voltage``: the shaped reward's weights;
    ``symmetry``: ``"none"`` or ``"odd"``.
    """

    randomize: tuple[tuple[str, float, float], ...] = ()
    delay: int = 0
    velocity: str = "exact"
    q: tuple[float, float] = (0.0, 0.0)
    noise: tuple[float, float] = (0.0, 0.0)
    filt: tuple | None = None
    n_hist: int = 0
    tap_prob: float = 0.0
    tap_dv: float = 0.0
    reward_x: float = 0.0
    reward_voltage: float = 0.0
    symmetry: str = "none"
    reward_alpha: float = 0.0

    @property
    def sensing(self) -> bool:
        """Whether the policy sees measurements instead of the true state."""
        return (self.velocity != "exact" or any(self.q) or any(self.noise)
                or self.delay > 0)

    @property
    def shaped(self) -> bool:
        return self.reward_x != 0.0 or self.reward_voltage != 0.0 or self.reward_alpha != 0.0

    @property
    def taps(self) -> bool:
        return self.tap_prob > 0.0 and self.tap_dv > 0.0

    @property
    def draws(self) -> bool:
        """Whether an episode needs random draws beyond the paper's."""
        return bool(self.randomize) or any(self.noise) or self.taps


def transfer_spec(cfg: Any) -> Transfer:
    """The :class:`Transfer` of a validated :class:`~pendulab.train.config.TrainConfig`."""
    randomize = []
    for name in NAMES:  # a fixed order: the draws do not depend on the table's order
        if name in cfg.randomize:
            v = cfg.randomize[name]
            lo, hi = (-float(v), float(v)) if not isinstance(v, list | tuple) else map(float, v)
            if (lo, hi) != (0.0, 0.0):
                randomize.append((name, lo, hi))
    filt, n_hist = None, 0
    velocity = cfg.velocity
    if velocity == "filter":
        f = velocity_filter(2 * math.pi * cfg.filter_cutoff_hz, cfg.filter_damping, cfg.h)
        A, B, C, D = f.arrays()
        rest = filter_rest_state(f, 1.0)
        filt = tuple(tuple(np.asarray(a, float).ravel().tolist()) for a in (A, B, C, D, rest))
    if velocity != "exact":
        n_hist = round(HISTORY_S / cfg.h)
    p = Params(**cfg.params)
    tap_dv = abs(tap_velocity(cfg.tap_angle, p)) if cfg.tap_angle > 0 else 0.0
    return Transfer(tuple(randomize), int(cfg.delay), velocity,
                    (float(cfg.x_resolution), float(cfg.alpha_resolution)),
                    (float(cfg.x_noise), float(cfg.alpha_noise)), filt, n_hist,
                    float(min(cfg.tap_rate * cfg.h, 1.0)), float(tap_dv),
                    float(cfg.reward_x), float(cfg.reward_voltage), cfg.symmetry,
                    float(cfg.reward_alpha))


class Extras(NamedTuple):
    """An update's draws beyond the paper's, lanes flattened to ``L = S E``:
    ``physics`` (a :class:`~pendulab.params.Params` of (L,) leaves, or None),
    ``obs_noise`` (T + 1, 2, L) or None, ``kicks`` (T + 1, L) or None."""

    physics: Any
    obs_noise: Any
    kicks: Any


def draw_extras(tr: Transfer, dtype: Any, keys: Any, E: int, T: int,
                physics: Params) -> Extras:
    """The draws of ``E`` episodes per seed from the episodes' keys ``keys`` (S,).

    Keys are folded off each episode's key (``fold_in(key, 1..3)``), so the paper's two
    draws (initial state, action noise) are untouched and every draw is a pure function of
    (seed, episode).
    """

    def one(key):
        kp, kn, kt = (jax.random.fold_in(key, i) for i in (1, 2, 3))
        out = {}
        if tr.randomize:
            lo = jnp.asarray([r[1] for r in tr.randomize], dtype)
            hi = jnp.asarray([r[2] for r in tr.randomize], dtype)
            out["delta"] = lo + (hi - lo) * jax.random.uniform(kp, (E, len(lo)), dtype)
        if any(tr.noise):
            out["noise"] = jax.random.normal(kn, (T + 1, 2, E), dtype)
        if tr.taps:
            k1, k2, k3 = jax.random.split(kt, 3)
            hit = jax.random.uniform(k1, (T + 1, E), dtype) < tr.tap_prob
            size = jax.random.uniform(k2, (T + 1, E), dtype) * tr.tap_dv
            sign = jnp.where(jax.random.bernoulli(k3, 0.5, (T + 1, E)), 1.0, -1.0)
            out["kicks"] = jnp.where(hit, sign * size, 0.0).astype(dtype)
        return out

    d = jax.vmap(one)(keys)
    phys = noise = kicks = None
    if tr.randomize:
        delta = d["delta"].reshape(-1, len(tr.randomize))  # (L, n)
        leaves = {n: getattr(physics, n) * jnp.ones(delta.shape[0], dtype) for n in NAMES}
        for i, (name, _, _) in enumerate(tr.randomize):
            leaves[name] = getattr(physics, name) * (1.0 + delta[:, i])
        phys = Params(**leaves)
    if any(tr.noise):
        sd = jnp.asarray(tr.noise, dtype)[:, None]
        noise = jnp.moveaxis(d["noise"], 0, 2).reshape(T + 1, 2, -1) * sd
    if tr.taps:
        kicks = jnp.moveaxis(d["kicks"], 0, 1).reshape(T + 1, -1)
    return Extras(phys, noise, kicks)


class Sensed(NamedTuple):
    """The sensing chain's carried state: filter states (2, 2, L) or None, the last
    measured positions (2, L) or None, the delay FIFO (d, L)."""

    w: Any
    y_prev: Any
    fifo: Any


def _filter_arrays(tr: Transfer, dtype: Any) -> tuple:
    A, B, C, D, rest = tr.filt
    return (jnp.asarray(np.reshape(A, (2, 2)), dtype), jnp.asarray(B, dtype),
            jnp.asarray(C, dtype), jnp.asarray(D[0], dtype)), jnp.asarray(rest, dtype)


def _measure(tr: Transfer, z: Any, noise_t: Any, dtype: Any) -> Any:
    """Encoder readings (2, L) of the true state ``z`` (4, L)."""
    pos = jnp.stack([z[0], z[2]])
    if noise_t is not None:
        pos = pos + noise_t
    q = jnp.asarray(tr.q, dtype)[:, None]
    return quantize(pos, q) if any(tr.q) else pos


def _observation(y: Any, v: Any) -> Any:
    return jnp.stack([y[0], v[0], y[1], v[1]])


def sense_start(tr: Transfer, z0: Any, noise0: Any, h: float) -> tuple[Any, Sensed]:
    """The first observation (4, L) of every lane and the chain's state: the filter warmed
    by :data:`HISTORY_S` of the linear motion that ends at ``z0`` (as the virtual lab's
    hand-raise), the FIFO at 0 V."""
    dt = z0.dtype
    L = z0.shape[1]
    fifo = jnp.zeros((tr.delay, L), dt)
    y = _measure(tr, z0, noise0, dt)
    q = jnp.asarray(tr.q, dt)[:, None]
    pos0, vel0 = jnp.stack([z0[0], z0[2]]), jnp.stack([z0[1], z0[3]])
    if tr.velocity == "filter":
        filt, rest = _filter_arrays(tr, dt)
        w, _ = warm_filter(pos0, vel0, q, rest, filt, tr.n_hist, h)
        w, v = filter_step(w, y, *filt)
        return _observation(y, v), Sensed(w, None, fifo)
    if tr.velocity == "difference":
        y_prev = quantize(pos0 - vel0 * h, q)
        return _observation(y, (y - y_prev) / h), Sensed(None, y, fifo)
    return _observation(y, vel0), Sensed(None, None, fifo)


def sense(tr: Transfer, z: Any, noise_t: Any, st: Sensed, h: float) -> tuple[Any, Sensed]:
    """The observation (4, L) of the true states ``z`` (4, L) and the chain's next state."""
    dt = z.dtype
    y = _measure(tr, z, noise_t, dt)
    if tr.velocity == "filter":
        filt, _ = _filter_arrays(tr, dt)
        w, v = filter_step(st.w, y, *filt)
        return _observation(y, v), st._replace(w=w)
    if tr.velocity == "difference":
        return _observation(y, (y - st.y_prev) / h), st._replace(y_prev=y)
    return _observation(y, jnp.stack([z[1], z[3]])), st


def actuate(st: Sensed, V: Any) -> tuple[Any, Sensed]:
    """The voltage the plant gets this step: ``V`` through the loop's FIFO."""
    V, fifo = delay_push(st.fifo, V)
    return V, st._replace(fifo=fifo)


def reward(tr: Transfer, hp: Any, z_next: Any, V: Any) -> Any:
    """The shaped reward of a step inside the bounds (module docstring)."""
    r = 1.0 - tr.reward_x * jnp.square(z_next[0] / hp.x_threshold)
    if tr.reward_alpha:
        r = r - tr.reward_alpha * jnp.square(z_next[2] / hp.alpha_threshold)
    return r - tr.reward_voltage * jnp.square(V / hp.action_scale)


def odd_layers(layers: list[tuple[np.ndarray, np.ndarray]]
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    r"""The odd part :math:`g(s) = (f(s) - f(-s)) / 2` of a ReLU network as one ReLU
    network of twice the width: the first layer stacks :math:`W_1` and :math:`-W_1`, the
    hidden layers act block-diagonally on the two copies, the last layer is
    :math:`[W_L / 2, -W_L / 2]` with bias 0 (``b_L`` cancels). Exact: only the halving
    (exact in binary) and sums reordered.

    Parameters
    ----------
    layers
        ``(W, b)`` of the network ``f``, ``W`` of shape (out, in), the last with one row.

    Returns
    -------
    list
        ``(W, b)`` of ``g``.
    """
    (W1, b1), *mid, (WL, bL) = [(np.asarray(W, float), np.asarray(b, float))
                                for W, b in layers]
    out = [(np.concatenate([W1, -W1]), np.concatenate([b1, b1]))]
    for W, b in mid:
        Z = np.zeros_like(W)
        out.append((np.block([[W, Z], [Z, W]]), np.concatenate([b, b])))
    out.append((np.concatenate([WL, -WL], axis=1) * 0.5, np.zeros_like(bL)))
    return out
