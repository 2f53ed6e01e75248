r"""Issue 29's protocol from hanging, in one place: the starts, the plants (the nominal one
and corners of a plausible box), the runs (exact state in :func:`pendulab.simulation.
simulate`, or a virtual lab's record) and the judgement, for ``benchmarks/bench_swingup.py``
and the ``swingup`` stage of ``pendulab reproduce``.

A run **succeeds** when the pendulum is within :data:`UP_DEG` of upright within
:data:`BY_S` seconds, stays within :data:`HOLD_DEG` from then to the end, at least
:data:`HOLD_S` seconds, and the cart stays within :data:`X_TRACK` throughout (and, in the
virtual lab, the lab did not stop the run: watchdog, track end).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from pendulab.models import wrap_angle
from pendulab.params import NAMES, Params
from pendulab.simulation import simulate
from pendulab.stats import clopper_pearson

__all__ = ["BY_S", "CORNERS_SEED", "HOLD_DEG", "HOLD_S", "NOMINAL_SEED", "PER_CORNER",
           "UP_DEG", "X_TRACK", "box_corners", "exact_cases", "hanging_starts", "judge",
           "run_exact", "summary"]

#: The protocol's numbers (module docstring): m, deg, deg, s, s.
X_TRACK, UP_DEG, HOLD_DEG, BY_S, HOLD_S = 0.35, 10.0, 20.0, 15.0, 30.0
#: The generators of the exact-state cases (:func:`exact_cases`): the nominal starts; the
#: corners and their starts. Fixed before any result was seen.
NOMINAL_SEED, CORNERS_SEED = 2, 3
#: Starts per corner of the plausible box.
PER_CORNER = 5


def hanging_starts(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` starts at rest hanging with small perturbations: x, x_dot ~ N(0, 5 mm),
    alpha - pi ~ N(0, 0.02 rad), alpha_dot ~ N(0, 0.05 rad/s); ``(n, 4)``."""
    return np.stack([rng.normal(0, 0.005, n), rng.normal(0, 0.005, n),
                     math.pi + rng.normal(0, 0.02, n), rng.normal(0, 0.05, n)], -1)


def box_corners(box: Mapping[str, tuple[float, float]], n_corners: int, per: int,
                rng: np.random.Generator, nominal: Params | None = None) -> Params:
    """``n_corners`` random corners of ``box`` (relative ``(low, high)`` per parameter,
    e.g. :meth:`pendulab.robustness.uncertainty.Uncertainty.box`), each repeated ``per``
    times: a batch of ``n_corners * per`` parameter sets."""
    p0 = Params() if nominal is None else nominal
    names = [n for n in box if len(set(box[n])) == 2]
    bits = rng.integers(0, 2, (n_corners, len(names)))
    leaves = {n: np.full(n_corners * per, float(getattr(p0, n))) for n in NAMES}
    for j, n in enumerate(names):
        lo, hi = box[n]
        leaves[n] = np.repeat(float(getattr(p0, n)) * (1 + np.where(bits[:, j], hi, lo)), per)
    return Params.tree_unflatten(None, [leaves[n] for n in NAMES])


def run_exact(controller: Any, z0: np.ndarray, params: Params | None = None,
              seconds: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """``(t, z)`` of every start on the lab model with exact state: RK4, 500 Hz."""
    tr = simulate("lab", controller, z0, seconds, params, control_period=0.002, h=0.002,
                  integrator="rk4", check_finite=False)
    return np.asarray(tr.t), np.asarray(tr.z)


def exact_cases(controller: Any, box: Mapping[str, tuple[float, float]], runs: int = 200,
                n_corners: int = 40, params: Params | None = None) -> dict[str, Any]:
    """The protocol's exact-state cases, as every benchmark and the reproduce stage run
    them: ``runs`` starts hanging on ``params`` (generator :data:`NOMINAL_SEED`), and
    ``n_corners`` corners of ``box`` around ``params`` x :data:`PER_CORNER` starts
    (generator :data:`CORNERS_SEED`). Returns the :func:`judge` of each (``nominal``,
    ``corners``) and the corners' parameters (``corner_params``)."""
    nominal = judge(*run_exact(controller, hanging_starts(
        runs, np.random.default_rng(NOMINAL_SEED)), params))
    rng = np.random.default_rng(CORNERS_SEED)
    P = box_corners(box, n_corners, PER_CORNER, rng, params)
    corners = judge(*run_exact(controller, hanging_starts(n_corners * PER_CORNER, rng), P))
    return {"nominal": nominal, "corners": corners, "corner_params": P}


def judge(t: np.ndarray, z: np.ndarray, status: np.ndarray | None = None
          ) -> dict[str, np.ndarray]:
    """Per run ``ok`` (module docstring), ``t_up`` (s, inf: never up) and ``x_max`` (m),
    from the sample times ``(n,)`` and the true states ``(runs, n, 4)``; ``status`` the
    virtual lab's (0: not stopped)."""
    alpha = wrap_angle(z[..., 2])
    up = np.abs(alpha) < math.radians(UP_DEG)
    got = up.any(axis=-1)
    first = np.argmax(up, axis=-1)
    t_up = np.where(got, t[first], np.inf)
    held = np.array([g and bool((np.abs(a[k:]) < math.radians(HOLD_DEG)).all())
                     and t[-1] - t[k] >= HOLD_S for g, a, k in zip(got, alpha, first,
                                                                  strict=True)])
    x_max = np.max(np.abs(z[..., 0]), axis=-1)
    ok = got & (t_up <= BY_S) & held & (x_max <= X_TRACK)
    if status is not None:
        ok &= np.asarray(status) == 0
    return {"ok": ok, "t_up": t_up, "x_max": x_max}


def summary(j: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Counts, the success rate with its 95 % Clopper-Pearson interval, the time to
    upright (median, max over runs that got up) and the largest cart excursion."""
    n, k = len(j["ok"]), int(np.sum(j["ok"]))
    low, high = clopper_pearson(k, n)
    up = j["t_up"][np.isfinite(j["t_up"])]
    return {"runs": n, "succeeded": k, "rate": k / n if n else math.nan, "low": low,
            "high": high, "t_up_median": float(np.median(up)) if up.size else None,
            "t_up_max": float(np.max(up)) if up.size else None,
            "x_max": float(np.max(j["x_max"]))}
