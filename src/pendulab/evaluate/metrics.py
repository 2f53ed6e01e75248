"""Per-run metrics of the cross-evaluation: a :func:`pendulab.batch.rollout` reducer and
the metrics it gives.

All over the whole horizon ``[0, T]``, ``n = T / h`` plant steps, state ``z_k`` at
``t_k = k h``, ``V_k`` the voltage held from ``t_k`` to ``t_{k+1}``:

* **inside** ``z_k``: ``|x_k| <= x_bound`` and ``|alpha_k| <= alpha_bound`` (0.2 m,
  0.2 rad: the bounds of the paper's reward and of its training loop, Algorithm 1; NaN
  is outside).
* **success**: inside at every ``k = 0..n`` (the paper's training criterion: balanced
  for the whole 20 s without the pendulum falling or the cart leaving the track).
* **steps survived**: the number of steps ``k >= 1`` before the first state outside
  (``n`` if none; 0 if ``z_0`` is outside). It equals the return of an episode of the
  training environment (reward 1 per step whose next state is inside).
* **max |x|**: ``max_k |x_k|`` over the whole horizon, also after leaving the bounds,
  as the paper's figures show the cart past 0.2 m. ``inf`` for a diverged run.
* **RMS voltage**: ``sqrt(mean_k V_k^2)``, ``k = 0..n-1`` (control effort).
* **voltage TV per second**: ``sum_k |V_k - V_{k-1}| / T`` (V/s), a chattering measure:
  the lab experiments with the LTI-trained controller showed a motor "constantly going
  back and forth". A smooth LQR transient gives a few V/s, a +/-10 V bang-bang limit
  cycle switching every step 2,000 V/s.
* **settling time of alpha**: ``t_s = k_s h`` with ``k_s`` the first index from which
  ``|alpha_k| <= settle_alpha`` for every ``k >= k_s`` up to ``n`` (0 if always). A run
  is *settled* if it did not diverge and the band held for at least ``settle_hold``
  seconds at the end (``t_s <= T - settle_hold``); otherwise its settling time is NaN.
  Defaults: 0.01 rad (0.57 deg, a twentieth of the 0.2 rad bound; a relative band such
  as 2 % of the initial angle is undefined for the near-zero initial angles the box
  produces) held for 1 s (the final window of the paper's region-of-attraction test).
* **diverged**: some state or voltage became NaN or inf. Such a run fails, its max |x|
  is ``inf`` and its RMS and TV are NaN.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab.integrators import State

__all__ = ["ALPHA_BOUND", "SETTLE_ALPHA", "SETTLE_HOLD", "X_BOUND", "EpisodeMetrics",
           "episode_metrics"]

#: The training bounds, |x| <= 0.2 m and |alpha| <= 0.2 rad.
X_BOUND = 0.2
ALPHA_BOUND = 0.2
#: Settling band of alpha (rad) and how long it must hold at the end (s).
SETTLE_ALPHA = 0.01
SETTLE_HOLD = 1.0


@dataclass(frozen=True)
class EpisodeMetrics:
    """Per-trajectory accumulator of the metrics in the module docstring (a
    :func:`pendulab.batch.rollout` reducer: hashable, every leaf of length n).

    ``finalize`` returns raw per-run arrays (``alive``, ``steps``, ``max_abs_x``,
    ``finite``, ``sum_v2``, ``tv``, ``settle_step``); :func:`episode_metrics` turns them
    into the documented metrics, which need ``h`` and the settling hold as well.
    """

    n_plant_steps: int
    x_bound: float = X_BOUND
    alpha_bound: float = ALPHA_BOUND
    settle_alpha: float = SETTLE_ALPHA

    def _inside(self, z: State) -> Any:
        return (jnp.abs(z[0]) <= self.x_bound) & (jnp.abs(z[2]) <= self.alpha_bound)

    def _out_of_band(self, z: State) -> Any:
        return ~(jnp.abs(z[2]) <= self.settle_alpha)  # NaN is out of the band

    @staticmethod
    def _finite(z: State) -> Any:
        ok = jnp.isfinite(z[0])
        for c in z[1:]:
            ok = ok & jnp.isfinite(c)
        return ok

    def init(self, z0: State) -> dict[str, Any]:
        zero = jnp.zeros_like(z0[0])
        return {
            "alive": self._inside(z0),
            "steps": jnp.zeros(z0[0].shape, jnp.int32),
            "max_abs_x": jnp.abs(z0[0]),
            "finite": self._finite(z0),
            "sum_v2": zero,
            "tv": zero,
            "prev_v": zero,
            "last_out": jnp.where(self._out_of_band(z0), 0, -1).astype(jnp.int32),
        }

    def update(self, c: dict[str, Any], step: Any, z: State, V: Any) -> dict[str, Any]:
        alive = c["alive"] & self._inside(z)
        return {
            "alive": alive,
            "steps": c["steps"] + alive.astype(jnp.int32),
            "max_abs_x": jnp.maximum(c["max_abs_x"], jnp.abs(z[0])),
            "finite": c["finite"] & self._finite(z) & jnp.isfinite(V),
            "sum_v2": c["sum_v2"] + V * V,
            # V is the voltage held during plant step `step`; the first has no predecessor
            "tv": c["tv"] + jnp.where(step > 1, jnp.abs(V - c["prev_v"]), 0.0),
            "prev_v": V,
            "last_out": jnp.where(self._out_of_band(z), step, c["last_out"]
                                  ).astype(jnp.int32),
        }

    def finalize(self, c: dict[str, Any]) -> dict[str, Any]:
        return {"alive": c["alive"], "steps": c["steps"], "max_abs_x": c["max_abs_x"],
                "finite": c["finite"], "sum_v2": c["sum_v2"], "tv": c["tv"],
                "settle_step": c["last_out"] + 1}


def episode_metrics(raw: Mapping[str, np.ndarray], n_steps: int, h: float,
                    settle_hold_steps: int) -> dict[str, np.ndarray]:
    """Per-run metrics (module docstring) from :class:`EpisodeMetrics`' raw result.

    Parameters
    ----------
    raw : mapping
        ``EpisodeMetrics.finalize`` of a rollout of ``n_steps`` plant steps.
    n_steps : int
        Plant steps per run, ``n = T / h``.
    h : float
        Plant step (s).
    settle_hold_steps : int
        Steps the settling band must hold at the end for a run to count as settled.

    Returns
    -------
    dict of ndarray, each of length n (runs)
        ``success`` (bool), ``steps`` (int), ``max_abs_x``, ``rms_voltage``
        ``= sqrt(sum_k V_k^2 / n)``, ``voltage_tv_per_s`` ``= sum_k |V_k - V_{k-1}| / T``,
        ``settling_time`` (NaN unless settled), ``settled`` (bool), ``diverged`` (bool).
    """
    finite = np.asarray(raw["finite"], bool)
    duration = n_steps * h
    settle_step = np.asarray(raw["settle_step"], np.int64)
    settled = finite & (n_steps - settle_step >= settle_hold_steps)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.asarray(raw["sum_v2"], float) / n_steps)
    return {
        "success": np.asarray(raw["alive"], bool) & finite,
        "steps": np.asarray(raw["steps"], np.int64),
        "max_abs_x": np.where(finite, np.asarray(raw["max_abs_x"], float), np.inf),
        "rms_voltage": np.where(finite, rms, np.nan),
        "voltage_tv_per_s": np.where(finite, np.asarray(raw["tv"], float) / duration, np.nan),
        "settling_time": np.where(settled, settle_step * h, np.nan),
        "settled": settled,
        "diverged": ~finite,
    }
