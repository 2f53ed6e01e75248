"""Cross-evaluation: every controller on every model, from the same initial states.

The paper's section 3.2 ("Training Results and Simulations") compares a controller
trained on the LTI model with one trained on the lab model by simulating each on both
models from one initial condition. One trajectory cannot say how often a controller
fails, so :func:`evaluate` runs each controller x model pair from ``episodes`` initial
states drawn uniformly from the training box (``(-0.08, 0.08)^4``, the paper's training
distribution), the *same* states for every pair (a paired comparison: differences between
pairs are differences of controller or model, not of luck), with the paper's simulation
(semi-implicit Euler, ``h = 0.01`` s, control period ``h``, ``+/-10`` V), and
:func:`write_report` writes the table (``metrics.csv``, ``metrics.md``) and the
trajectory figures of the paper's kind.

The closed loops run through :func:`pendulab.batch.rollout` with the per-trajectory
reducer :class:`EpisodeMetrics` (O(N) memory, no trajectories kept); the figures use
:func:`pendulab.simulation.simulate`. Everything is seeded: the same inputs give the same
numbers, bit for bit.

Per-run metrics (all over the whole horizon ``[0, T]``, ``n = T / h`` plant steps,
state ``z_k`` at ``t_k = k h``, ``V_k`` the voltage held from ``t_k`` to ``t_{k+1}``)
------------------------------------------------------------------------------------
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

Per-pair aggregates (:class:`PairMetrics`)
------------------------------------------
successes / n with a 95 % Clopper-Pearson (exact) interval; mean steps survived over all
runs; max |x| over all runs (``inf`` if any diverged); RMS voltage and TV per second
averaged over the runs that did not diverge (``n_diverged`` says how many did not count;
NaN if all diverged); settling time as the median over *settled* runs only, reported
together with the fraction settled (NaN and 0 when none settled). Unsettled runs are never
averaged in as a number.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab._internal.validate import count as _count
from pendulab._internal.validate import positive as _positive
from pendulab._internal.validate import seed as _seed
from pendulab.batch import rollout
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import State
from pendulab.models import Model, get_model
from pendulab.params import Params
from pendulab.simulation import (
    DEFAULT_H,
    DEFAULT_VOLTAGE_LIMIT,
    Trajectory,
    parse_box,
    positive_seconds,
    simulate,
    whole_steps,
)
from pendulab.stats import clopper_pearson

__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_BOX",
    "DEFAULT_X0",
    "EpisodeMetrics",
    "EvalSettings",
    "PairMetrics",
    "episode_metrics",
    "eval_settings",
    "evaluate",
    "initial_states",
    "pair_metrics",
    "write_report",
]

#: The paper's training distribution of initial states: uniform on (-0.08, 0.08)^4.
DEFAULT_BOX: tuple[float, float] = (-0.08, 0.08)
#: Initial state of the trajectory figures: cart centred and at rest, pendulum at rest and
#: tilted 0.05 rad (2.9 deg). That is the lab's start ("a stationary upright pendulum on a
#: cart near the centre of the rail"), inside the training box so every controller was
#: trained for it, and far enough from upright that the transient is visible. (The paper
#: does not state the initial condition of its figures.)
DEFAULT_X0: tuple[float, float, float, float] = (0.0, 0.0, 0.05, 0.0)
#: The training bounds, |x| <= 0.2 m and |alpha| <= 0.2 rad.
X_BOUND = 0.2
ALPHA_BOUND = 0.2
#: Settling band of alpha (rad) and how long it must hold at the end (s).
SETTLE_ALPHA = 0.01
SETTLE_HOLD = 1.0
#: Confidence level of the success-rate interval.
CONFIDENCE = 0.95

#: Columns of ``metrics.csv``, in order.
CSV_COLUMNS: tuple[str, ...] = (
    "controller", "path", "model", "n", "successes", "success_rate", "ci_low", "ci_high",
    "n_steps", "mean_steps", "max_abs_x", "rms_voltage", "voltage_tv_per_s",
    "settling_time", "settled_fraction", "n_diverged",
)


# -- the reducer ---------------------------------------------------------------------------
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

    Returns arrays of n: ``success`` (bool), ``steps`` (int), ``max_abs_x``,
    ``rms_voltage``, ``voltage_tv_per_s``, ``settling_time`` (NaN unless settled),
    ``settled`` (bool), ``diverged`` (bool).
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


# -- inputs ---------------------------------------------------------------------------------
def initial_states(episodes: int, box: Any = DEFAULT_BOX, seed: int = 0) -> np.ndarray:
    """``episodes`` initial states (episodes, 4), uniform on the box, from ``seed``.

    NumPy's PCG64 (``default_rng(seed)``): the same seed gives the same states on every
    machine, so a table can be reproduced from its settings.
    """
    n = _count("episodes", episodes)
    s = _seed(seed)
    low, high = parse_box(box)
    return np.random.default_rng(s).uniform(low, high, (n, 4))








def _state(name: str, value: Any) -> tuple[float, float, float, float]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise PendulabError(f"{name}: expected 4 finite numbers (x, x_dot, alpha, "
                            f"alpha_dot), got {value!r}")
    return tuple(float(v) for v in arr)  # type: ignore[return-value]


@dataclass(frozen=True)
class EvalSettings:
    """The validated settings of one evaluation (shared by all its :class:`PairMetrics`)."""

    episodes: int
    duration: float
    seed: int
    box_low: tuple[float, ...]
    box_high: tuple[float, ...]
    h: float = DEFAULT_H
    voltage_limit: float = DEFAULT_VOLTAGE_LIMIT
    x_bound: float = X_BOUND
    alpha_bound: float = ALPHA_BOUND
    settle_alpha: float = SETTLE_ALPHA
    settle_hold: float = SETTLE_HOLD
    params: Params | None = field(default=None, compare=False, repr=False)

    @property
    def n_steps(self) -> int:
        return round(self.duration / self.h)

    @property
    def settle_hold_steps(self) -> int:
        return round(self.settle_hold / self.h)


@dataclass(frozen=True)
class PairMetrics:
    """The metrics of one controller on one model (see the module docstring).

    ``per_run`` holds the per-run arrays of :func:`episode_metrics`; ``initial_states``
    the (n, 4) states every pair of the evaluation started from; ``policy`` the controller
    (for the figures). Use :meth:`as_row` to compare two evaluations (NaN-safe there).
    """

    controller: str
    path: str
    model: str
    n: int
    successes: int
    success_rate: float
    ci_low: float
    ci_high: float
    n_steps: int
    mean_steps: float
    max_abs_x: float
    rms_voltage: float
    voltage_tv_per_s: float
    settling_time: float
    settled_fraction: float
    n_diverged: int
    settings: EvalSettings = field(repr=False)
    per_run: dict[str, np.ndarray] = field(repr=False, compare=False)
    initial_states: np.ndarray = field(repr=False, compare=False)
    policy: Any = field(repr=False, compare=False)

    def as_row(self) -> dict[str, Any]:
        """The ``metrics.csv`` row as a dict (column -> value)."""
        return {c: getattr(self, c) for c in CSV_COLUMNS}


def _aggregate(name: str, path: str, model: str, per: dict[str, np.ndarray],
               s: EvalSettings, z0: np.ndarray, policy: Any) -> PairMetrics:
    n = len(per["success"])
    k = int(per["success"].sum())
    lo, hi = clopper_pearson(k, n)
    ok = ~per["diverged"]
    settled = per["settled"]
    return PairMetrics(
        controller=name, path=path, model=model, n=n, successes=k, success_rate=k / n,
        ci_low=lo, ci_high=hi, n_steps=s.n_steps, mean_steps=float(per["steps"].mean()),
        max_abs_x=float(per["max_abs_x"].max()),
        rms_voltage=float(per["rms_voltage"][ok].mean()) if ok.any() else math.nan,
        voltage_tv_per_s=(float(per["voltage_tv_per_s"][ok].mean()) if ok.any()
                          else math.nan),
        settling_time=(float(np.median(per["settling_time"][settled])) if settled.any()
                       else math.nan),
        settled_fraction=float(settled.mean()), n_diverged=int((~ok).sum()),
        settings=s, per_run=per, initial_states=z0, policy=policy)


def _models(models: Any) -> list[Model]:
    if isinstance(models, str | Model):
        models = [models]
    try:
        items = list(models)
    except TypeError:
        raise PendulabError(f"models: expected a list of model names, got {models!r}"
                            ) from None
    if not items:
        raise PendulabError("models: give at least one model (e.g. lab, lti)")
    out = [get_model(m) for m in items]
    names = [m.name for m in out]
    dup = next((m for m in names if names.count(m) > 1), None)
    if dup is not None:
        raise PendulabError(f"models: {dup!r} is given twice; each model once")
    return out


def _controllers(controllers: Any) -> dict[str, Any]:
    if not isinstance(controllers, Mapping) or not controllers:
        raise PendulabError("controllers: give at least one controller, as a mapping "
                            "name -> Policy")
    for name, ctrl in controllers.items():
        if not isinstance(name, str) or not name.strip():
            raise PendulabError(f"controllers: names must be non-empty strings, got {name!r}")
        if not (isinstance(ctrl, Policy) or callable(ctrl)):
            raise PendulabError(f"controller {name!r}: expected a pendulab Policy, got "
                                f"{type(ctrl).__name__}")
    return dict(controllers)


def eval_settings(*, episodes: int = 200, duration: float = 20.0, seed: int = 0,
             box: Any = DEFAULT_BOX, params: Params | None = None, h: float = DEFAULT_H,
             voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, x_bound: float = X_BOUND,
             alpha_bound: float = ALPHA_BOUND, settle_alpha: float = SETTLE_ALPHA,
             settle_hold: float = SETTLE_HOLD) -> EvalSettings:
    """Validate the settings of :func:`evaluate` (every error a one-line PendulabError)."""
    h = positive_seconds("h", h)
    duration = positive_seconds("duration", duration)
    n = whole_steps("duration", duration, h)
    if isinstance(settle_hold, bool) or not isinstance(settle_hold, int | float) or not (
            math.isfinite(settle_hold) and 0 <= settle_hold <= duration):
        raise PendulabError(f"settle_hold must be a number of seconds in [0, duration = "
                            f"{duration:g}], got {settle_hold!r}")
    if settle_hold > 0:
        whole_steps("settle_hold", float(settle_hold), h)
    if params is not None and not isinstance(params, Params):
        raise PendulabError(f"params must be a pendulab Params or None, got "
                            f"{type(params).__name__}")
    low, high = parse_box(box)
    return EvalSettings(
        episodes=_count("episodes", episodes), duration=n * h, seed=_seed(seed),
        box_low=tuple(map(float, low)), box_high=tuple(map(float, high)), h=h,
        voltage_limit=_positive("voltage_limit", voltage_limit, "volts"),
        x_bound=_positive("x_bound", x_bound, "m"),
        alpha_bound=_positive("alpha_bound", alpha_bound, "rad"),
        settle_alpha=_positive("settle_alpha", settle_alpha, "rad"),
        settle_hold=float(settle_hold), params=params)


# -- the evaluation -------------------------------------------------------------------------
def evaluate(controllers: Mapping[str, Policy], models: Sequence[str | Model] = ("lab", "lti"),
             *, episodes: int = 200, duration: float = 20.0, seed: int = 0,
             box: Any = DEFAULT_BOX, params: Params | None = None,
             sources: Mapping[str, str] | None = None, **options: Any) -> list[PairMetrics]:
    """Every controller on every model, from the same ``episodes`` seeded initial states.

    ``controllers``: name -> :class:`~pendulab.controllers.Policy`; ``models``: names
    (see ``pendulab models``); ``box``: see :func:`parse_box`; ``params``: the physical
    parameters of every model (default: the paper's table); ``sources``: name -> file the
    controller came from (the ``path`` column). ``options``: ``h``, ``voltage_limit``,
    ``x_bound``, ``alpha_bound``, ``settle_alpha``, ``settle_hold`` (see
    :func:`eval_settings`). Returns one :class:`PairMetrics` per pair, controllers outer,
    models inner, in the order given.
    """
    ctrls = _controllers(controllers)
    fs = _models(models)
    s = eval_settings(episodes=episodes, duration=duration, seed=seed, box=box, params=params,
                 **options)
    sources = dict(sources or {})
    z0 = initial_states(s.episodes, (s.box_low, s.box_high), s.seed)
    return [pair_metrics(f, ctrl, z0, s, name=name, path=str(sources.get(name, "")))
            for name, ctrl in ctrls.items() for f in fs]


def pair_metrics(model: str | Model, controller: Any, z0: Any, s: EvalSettings, *,
                 name: str = "", path: str = "") -> PairMetrics:
    """The metrics of one controller on one model from the given initial states (n, 4).

    The unit :func:`evaluate` repeats for every pair; use it directly to evaluate from
    states of your own (a grid, recorded lab starts). ``s`` comes from
    :func:`eval_settings` (its box, seed and episodes are not used here). float64,
    because the metrics are compared with :func:`pendulab.simulation.simulate` to 1e-9.
    """
    f = get_model(model)
    if not isinstance(s, EvalSettings):
        raise PendulabError(f"settings: expected an EvalSettings (from eval_settings()), "
                            f"got {type(s).__name__}")
    reducer = EpisodeMetrics(n_plant_steps=s.n_steps, x_bound=s.x_bound,
                             alpha_bound=s.alpha_bound, settle_alpha=s.settle_alpha)
    res = rollout(f, controller, z0, s.n_steps, s.params, h=s.h,
                  voltage_limit=s.voltage_limit, dtype=jnp.float64, reducer=reducer)
    per = episode_metrics(res.reduced, s.n_steps, s.h, s.settle_hold_steps)
    z0 = np.broadcast_to(np.asarray(z0, dtype=float), (len(per["success"]), 4))
    return _aggregate(name, path, f.name, per, s, z0, controller)


# -- the report -----------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if isinstance(v, bool | int | np.integer | str):
        return str(v)
    return f"{float(v):.10g}"


def metrics_csv(results: Sequence[PairMetrics]) -> str:
    """The ``metrics.csv`` text: a header and one row per pair (floats to 10 digits)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in results:
        w.writerow([_fmt(v) for v in r.as_row().values()])
    return buf.getvalue()


def _md(text: str) -> str:
    return str(text).replace("|", "\\|")


def _pct(v: float) -> str:
    return f"{100 * v:.1f}"


def metrics_markdown(results: Sequence[PairMetrics], figures: Sequence[str] = ()) -> str:
    """A markdown report: the settings, the table, the definitions and the figures."""
    s = results[0].settings
    lo, hi = np.asarray(s.box_low), np.asarray(s.box_high)
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        box = f"({lo[0]:g}, {hi[0]:g})^4"
    else:
        box = " x ".join(f"({a:g}, {b:g})" for a, b in zip(lo, hi, strict=True))
    lines = [
        "# Cross-evaluation: controllers x models",
        "",
        f"{s.episodes} initial states drawn uniformly from {box} (x, x_dot, alpha, "
        f"alpha_dot; seed {s.seed}), the same states for every pair. Each run: "
        f"{s.duration:g} s = {s.n_steps} steps, semi-implicit Euler, h = {s.h:g} s, control "
        f"period {s.h:g} s, voltage saturated at +/-{s.voltage_limit:g} V.",
        "",
        "| controller | model | successes | success rate % [95 % CI] | mean steps survived "
        "| max abs x (m) | RMS V (V) | V total variation (V/s) | alpha settling time, "
        "median (s) | settled | diverged |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        settle = "not settled" if math.isnan(r.settling_time) else f"{r.settling_time:.2f}"
        lines.append(
            f"| {_md(r.controller)} | {_md(r.model)} | {r.successes}/{r.n} | "
            f"{_pct(r.success_rate)} [{_pct(r.ci_low)}, {_pct(r.ci_high)}] | "
            f"{r.mean_steps:.1f} / {r.n_steps} | {r.max_abs_x:.4g} | {r.rms_voltage:.3g} | "
            f"{r.voltage_tv_per_s:.4g} | {settle} | {_pct(r.settled_fraction)} % | "
            f"{r.n_diverged} |")
    lines += [
        "",
        "Definitions (per run, over the whole horizon):",
        "",
        f"- success: |x| <= {s.x_bound:g} m and |alpha| <= {s.alpha_bound:g} rad at every "
        "step (the training bounds); CI: Clopper-Pearson (exact).",
        "- steps survived: steps before the first state outside the bounds (capped at the "
        "horizon); the training environment's episode return.",
        "- max abs x: largest |x| over the whole run (also after leaving the bounds), worst "
        "run; inf if a run diverged.",
        "- RMS V and total variation sum |V_k - V_(k-1)| / duration (chattering): mean over "
        "runs that did not diverge.",
        f"- alpha settling time: first time after which |alpha| <= {s.settle_alpha:g} rad "
        f"until the end; a run is settled if that band held for at least "
        f"{s.settle_hold:g} s at the end. Median over settled runs only; 'not settled' if "
        "none.",
        "- diverged: runs whose state became NaN or inf.",
    ]
    if figures:
        lines += ["", "## Trajectories", ""]
        lines += [f"![{_md(f)}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "controller"


def _exit_time(tr: Trajectory, x_bound: float, alpha_bound: float) -> float | None:
    inside = (np.abs(tr.z[:, 0]) <= x_bound) & (np.abs(tr.z[:, 2]) <= alpha_bound)
    return None if inside.all() else float(tr.t[int(np.argmin(inside))])


def _plot_controller(name: str, trajs: Sequence[tuple[str, Trajectory]], s: EvalSettings,
                     x0: Sequence[float], path: Path) -> None:
    from pendulab.plotting import plot_trajectories

    labels = []
    for model, tr in trajs:
        t_out = _exit_time(tr, s.x_bound, s.alpha_bound)
        note = "stays within bounds" if t_out is None else f"leaves bounds at {t_out:.2f} s"
        labels.append(f"{model} model ({note})")
    x0s = ", ".join(f"{v:g}" for v in x0)
    plot_trajectories([tr for _, tr in trajs], labels, path,
                      title=f"controller {name} simulated on each model, z0 = ({x0s}); "
                            f"dashed: training bounds ±{s.x_bound:g} m, "
                            f"±{s.alpha_bound:g} rad",
                      x_bound=s.x_bound, alpha_bound=s.alpha_bound, angle_unit="rad",
                      voltage_limit=s.voltage_limit)


def _plot_grid(results: Sequence[PairMetrics], trajs: dict[tuple[str, str], Trajectory],
               s: EvalSettings, x0: Sequence[float], path: Path) -> None:
    from pendulab._internal.figures import bounded_ylim, draw_bounds, pyplot, save_figure

    plt = pyplot()
    ctrls = list(dict.fromkeys(r.controller for r in results))
    models = list(dict.fromkeys(r.model for r in results))
    by_pair = {(r.controller, r.model): r for r in results}
    # Each cell has its own y-range (a diverging pair would squash the others flat); the
    # dashed bounds in every cell make the scales comparable.
    fig, axes = plt.subplots(len(ctrls), len(models), squeeze=False, sharex=True,
                             figsize=(4.8 * len(models), 2.7 * len(ctrls) + 0.5),
                             layout="constrained")
    bound = max(s.x_bound, s.alpha_bound)
    for i, c in enumerate(ctrls):
        for j, m in enumerate(models):
            ax, tr, r = axes[i, j], trajs[(c, m)], by_pair[(c, m)]
            ax.plot(tr.t, tr.z[:, 0], color="tab:blue", lw=1.3, label="x [m]")
            ax.plot(tr.t, tr.z[:, 2], color="tab:orange", lw=1.3, label="α [rad]")
            bounded_ylim(ax, [tr.z[:, 0], tr.z[:, 2]], bound)
            draw_bounds(ax, s.x_bound)
            if s.alpha_bound != s.x_bound:
                draw_bounds(ax, s.alpha_bound)
            t_out = _exit_time(tr, s.x_bound, s.alpha_bound)
            if t_out is not None:
                ax.axvline(t_out, color="0.3", lw=0.8, ls=":")
            ax.set_title(f"{c} on {m}: success {_pct(r.success_rate)} % "
                         f"[{_pct(r.ci_low)}, {_pct(r.ci_high)}]", fontsize=9)
            ax.grid(True, lw=0.4, alpha=0.6)
            ax.margins(x=0)
            if i == len(ctrls) - 1:
                ax.set_xlabel("time t [s]")
            if j == 0:
                ax.set_ylabel(f"{c}\nx [m], α [rad]", fontsize=9)
    axes[0, 0].legend(loc="upper right", fontsize=8, framealpha=0.85)
    x0s = ", ".join(f"{v:g}" for v in x0)
    fig.suptitle(f"Trajectories from z0 = ({x0s}); rows: controllers, columns: models\n"
                 f"dashed: training bounds, dotted: first exit; success rates [95 % CI] over "
                 f"{s.episodes} random initial states", fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


def write_report(results: Sequence[PairMetrics], out_dir: str | Path, *,
                 x0: Sequence[float] = DEFAULT_X0, plot_duration: float | None = None,
                 plots: bool = True) -> list[Path]:
    """Write ``metrics.csv``, ``metrics.md`` and the figures into ``out_dir``; return paths.

    Figures (``plots``): ``trajectories_<controller>.png``, one per controller, x, alpha
    and V on every model overlaid (the paper's "Control Learned with LTI Systems Simulated
    with Different Systems"), and ``trajectories_grid.png``, rows controllers, columns
    models. All start from ``x0`` (default :data:`DEFAULT_X0`) and run for
    ``plot_duration`` seconds (default: the evaluation's duration; a shorter one shows the
    transient larger). Every file is written atomically.
    """
    results = list(results)
    if not results or not all(isinstance(r, PairMetrics) for r in results):
        raise PendulabError("write_report: expected the non-empty list of PairMetrics that "
                            "evaluate() returns")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise PendulabError(f"out: {out} exists and is not a folder")
    z0 = _state("x0", x0)
    s = results[0].settings
    if any(r.settings != s for r in results):
        raise PendulabError("write_report: the results come from evaluations with different "
                            "settings; report one evaluate() call at a time")
    t_plot = s.duration if plot_duration is None else positive_seconds("plot_duration",
                                                                       plot_duration)
    whole_steps("plot_duration", t_plot, s.h)
    written = []
    figures: list[str] = []
    if plots:
        trajs: dict[tuple[str, str], Trajectory] = {}
        for r in results:
            trajs[(r.controller, r.model)] = simulate(
                r.model, (r.policy), z0, t_plot, s.params, h=s.h,
                voltage_limit=s.voltage_limit, check_finite=False)
        slugs: dict[str, str] = {}
        for c in dict.fromkeys(r.controller for r in results):
            slug, k = _slug(c), 2
            while slug in slugs.values():
                slug, k = f"{_slug(c)}_{k}", k + 1
            slugs[c] = slug
            pairs = [(r.model, trajs[(c, r.model)]) for r in results if r.controller == c]
            p = out / f"trajectories_{slug}.png"
            _plot_controller(c, pairs, s, z0, p)
            figures.append(p.name)
        p = out / "trajectories_grid.png"
        _plot_grid(results, trajs, s, z0, p)
        figures.append(p.name)
        written += [out / f for f in figures]
    atomic_write_text(out / "metrics.csv", metrics_csv(results))
    atomic_write_text(out / "metrics.md", metrics_markdown(results, figures))
    return [out / "metrics.csv", out / "metrics.md", *written]
