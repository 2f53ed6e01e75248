"""Cross-evaluation: every controller on every model, from the same initial states.

The paper's section 3.2 ("Training Results and Simulations") compares a controller
trained on the LTI model with one trained on the lab model by simulating each on both
models from one initial condition. One trajectory cannot say how often a controller
fails, so :func:`evaluate` runs each controller x model pair from ``episodes`` initial
states drawn uniformly from the training box (``(-0.08, 0.08)^4``, the paper's training
distribution), the *same* states for every pair (a paired comparison: differences between
pairs are differences of controller or model, not of luck), with the paper's simulation
(semi-implicit Euler, ``h = 0.01`` s, control period ``h``, ``+/-10`` V).
:func:`pendulab.evaluate.report.write_report` writes the table and the figures.

The closed loops run through :func:`pendulab.batch.rollout` with the per-trajectory
reducer :class:`~pendulab.evaluate.metrics.EpisodeMetrics` (O(N) memory, no trajectories
kept; the per-run metrics are defined in :mod:`pendulab.evaluate.metrics`). Everything
is seeded: the same inputs give the same numbers, bit for bit.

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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.validate import (
    check_integer,
    check_number,
    check_positive,
    check_seed,
    out_of_range,
)
from pendulab.batch import rollout
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.evaluate.limits import MAX_EPISODES, check_duration, evaluate_bytes
from pendulab.evaluate.metrics import (
    ALPHA_BOUND,
    SETTLE_ALPHA,
    SETTLE_HOLD,
    X_BOUND,
    EpisodeMetrics,
    episode_metrics,
)
from pendulab.models import Model, get_model
from pendulab.params import Params
from pendulab.simulation import (
    DEFAULT_H,
    DEFAULT_VOLTAGE_LIMIT,
    parse_box,
    positive_seconds,
    steps_in,
    whole_steps,
)
from pendulab.stats import clopper_pearson

__all__ = ["CONFIDENCE", "CSV_COLUMNS", "DEFAULT_BOX", "EvalSettings", "PairMetrics",
           "eval_settings", "evaluate", "initial_states", "pair_metrics"]

#: The paper's training distribution of initial states: uniform on (-0.08, 0.08)^4.
DEFAULT_BOX: tuple[float, float] = (-0.08, 0.08)
#: Confidence level of the success-rate interval.
CONFIDENCE = 0.95

#: Columns of ``metrics.csv``, in order.
CSV_COLUMNS: tuple[str, ...] = (
    "controller", "path", "model", "n", "successes", "success_rate", "ci_low", "ci_high",
    "n_steps", "mean_steps", "max_abs_x", "rms_voltage", "voltage_tv_per_s",
    "settling_time", "settled_fraction", "n_diverged",
)


# -- settings -------------------------------------------------------------------------------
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

    # eval_settings made both spans whole multiples of h, so steps_in is exact here
    @property
    def n_steps(self) -> int:
        """Plant steps of one run, ``duration / h``."""
        return steps_in(self.duration, self.h)

    @property
    def settle_hold_steps(self) -> int:
        """Plant steps the settling band must hold at the end, ``settle_hold / h``."""
        return steps_in(self.settle_hold, self.h)


def eval_settings(*, episodes: int = 200, duration: float = 20.0, seed: int = 0,
                  box: Any = DEFAULT_BOX, params: Params | None = None, h: float = DEFAULT_H,
                  voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, x_bound: float = X_BOUND,
                  alpha_bound: float = ALPHA_BOUND, settle_alpha: float = SETTLE_ALPHA,
                  settle_hold: float = SETTLE_HOLD) -> EvalSettings:
    """Validate the settings of :func:`evaluate`; every error is a one-line PendulabError
    ``evaluate: <field> = <value> is out of range: allowed <range>``.

    ``duration`` (at most :data:`~pendulab.evaluate.limits.MAX_DURATION` s and
    :data:`~pendulab.evaluate.limits.MAX_STEPS` steps) and ``settle_hold`` (in
    ``[0, duration]``) must be whole multiples of ``h``; ``episodes`` is at most
    :data:`~pendulab.evaluate.limits.MAX_EPISODES`; ``box`` is read by
    :func:`pendulab.simulation.parse_box`.

    >>> s = eval_settings(duration=2.0, settle_hold=0.5)
    >>> s.n_steps, s.settle_hold_steps
    (200, 50)
    >>> eval_settings(duration=1e9)
    Traceback (most recent call last):
    ...
    pendulab.errors.PendulabError: evaluate: duration = 1e+09 is out of range: allowed (0, 3600] s
    """
    where = "evaluate"
    h = positive_seconds(where, "h", h)
    n = check_duration(where, "duration", duration, h)
    hold = check_number(where, "settle_hold", settle_hold, low=0.0, high=n * h, unit="s")
    if hold > 0:
        whole_steps(where, "settle_hold", hold, h)
    if params is not None and not isinstance(params, Params):
        raise PendulabError(f"{where}: params: expected a pendulab Params or None, got "
                            f"{type(params).__name__}")
    low, high = parse_box(box)
    return EvalSettings(
        episodes=check_integer(where, "episodes", episodes, low=1, high=MAX_EPISODES),
        duration=n * h,
        seed=check_seed(where, seed), box_low=tuple(map(float, low)),
        box_high=tuple(map(float, high)), h=h,
        voltage_limit=check_positive(where, "voltage_limit", voltage_limit, "V"),
        x_bound=check_positive(where, "x_bound", x_bound, "m"),
        alpha_bound=check_positive(where, "alpha_bound", alpha_bound, "rad"),
        settle_alpha=check_positive(where, "settle_alpha", settle_alpha, "rad"),
        settle_hold=hold, params=params)


def initial_states(episodes: int, box: Any = DEFAULT_BOX, seed: int = 0) -> np.ndarray:
    """``episodes`` initial states (episodes, 4), uniform on the box, from ``seed``.

    NumPy's PCG64 (``default_rng(seed)``): the same seed gives the same states on every
    machine, so a table can be reproduced from its settings.

    >>> z0 = initial_states(3, (-0.08, 0.08), seed=0)
    >>> z0.shape, bool(abs(z0).max() < 0.08)
    ((3, 4), True)
    """
    n = check_integer("initial_states", "episodes", episodes, low=1, high=MAX_EPISODES)
    s = check_seed("initial_states", seed)
    low, high = parse_box(box)
    return np.random.default_rng(s).uniform(low, high, (n, 4))


# -- the result of one pair -----------------------------------------------------------------
@dataclass(frozen=True)
class PairMetrics:
    """The metrics of one controller on one model (see the module docstring).

    The success-rate interval ``[ci_low, ci_high]`` is Clopper-Pearson's (exact) for
    ``k = successes`` of ``n``: with ``a = 1 - confidence``,
    ``ci_low = B^-1(a/2; k, n - k + 1)`` and ``ci_high = B^-1(1 - a/2; k + 1, n - k)``,
    ``B^-1`` the Beta quantile (0 and 1 at ``k = 0`` and ``k = n``).

    ``per_run`` holds the per-run arrays of
    :func:`~pendulab.evaluate.metrics.episode_metrics`; ``initial_states`` the (n, 4)
    states every pair of the evaluation started from; ``policy`` the controller (for the
    figures). Use :meth:`as_row` to compare two evaluations (NaN-safe there).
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


def _reduce_over(values: np.ndarray, keep: np.ndarray, reduce=np.mean) -> float:
    return float(reduce(values[keep])) if keep.any() else math.nan


def _aggregate(name: str, path: str, model: str, per: dict[str, np.ndarray],
               s: EvalSettings, z0: np.ndarray, policy: Any) -> PairMetrics:
    n = len(per["success"])
    k = int(per["success"].sum())
    lo, hi = clopper_pearson(k, n, CONFIDENCE)
    ok, settled = ~per["diverged"], per["settled"]
    return PairMetrics(
        controller=name, path=path, model=model, n=n, successes=k, success_rate=k / n,
        ci_low=lo, ci_high=hi, n_steps=s.n_steps, mean_steps=float(per["steps"].mean()),
        max_abs_x=float(per["max_abs_x"].max()),
        rms_voltage=_reduce_over(per["rms_voltage"], ok),
        voltage_tv_per_s=_reduce_over(per["voltage_tv_per_s"], ok),
        settling_time=_reduce_over(per["settling_time"], settled, np.median),
        settled_fraction=float(settled.mean()), n_diverged=int((~ok).sum()),
        settings=s, per_run=per, initial_states=z0, policy=policy)


# -- the evaluation -------------------------------------------------------------------------
def _models(models: Any) -> list[Model]:
    if isinstance(models, str | Model):
        models = [models]
    try:
        items = list(models)
    except TypeError:
        raise PendulabError(f"evaluate: models: expected a list of model names, got "
                            f"{models!r}") from None
    if not items:
        raise PendulabError("evaluate: models: give at least one model (e.g. lab, lti)")
    out = [get_model(m) for m in items]
    names = [m.name for m in out]
    dup = next((m for m in names if names.count(m) > 1), None)
    if dup is not None:
        raise PendulabError(f"evaluate: models: {dup!r} is given twice; each model once")
    return out


def _controllers(controllers: Any) -> dict[str, Any]:
    if not isinstance(controllers, Mapping) or not controllers:
        raise PendulabError("evaluate: controllers: give at least one controller, as a "
                            "mapping name -> Policy")
    for name, ctrl in controllers.items():
        if not isinstance(name, str) or not name.strip():
            raise out_of_range("evaluate", "controller name", name, "a non-empty string")
        if not (isinstance(ctrl, Policy) or callable(ctrl)):
            raise PendulabError(f"evaluate: controller {name!r}: expected a pendulab Policy, "
                                f"got {type(ctrl).__name__}")
    return dict(controllers)


def evaluate(controllers: Mapping[str, Policy], models: Sequence[str | Model] = ("lab", "lti"),
             *, episodes: int = 200, duration: float = 20.0, seed: int = 0,
             box: Any = DEFAULT_BOX, params: Params | None = None,
             sources: Mapping[str, str] | None = None, **options: Any) -> list[PairMetrics]:
    """Every controller on every model, from the same ``episodes`` seeded initial states.

    Parameters
    ----------
    controllers : mapping
        name -> :class:`~pendulab.controllers.Policy`.
    models : sequence of str or Model
        Model names (see ``pendulab models``), each once.
    episodes, duration, seed : int, float, int
        Initial states per pair, seconds per run (a multiple of ``h``), their seed; the
        sizes are bounded (:mod:`pendulab.evaluate.limits`) and the memory the metrics
        need is checked before the first run.
    box : see :func:`pendulab.simulation.parse_box`
        Where the initial states are drawn (uniformly); default the training box.
    params : Params, optional
        The physical parameters of every model (default: the paper's table).
    sources : mapping, optional
        name -> file the controller came from (the ``path`` column).
    **options
        ``h``, ``voltage_limit``, ``x_bound``, ``alpha_bound``, ``settle_alpha``,
        ``settle_hold`` (see :func:`eval_settings`).

    Returns
    -------
    list of PairMetrics
        One per pair, controllers outer, models inner, in the order given; success rates
        with their Clopper-Pearson interval (see :class:`PairMetrics`).
    """
    ctrls = _controllers(controllers)
    fs = _models(models)
    s = eval_settings(episodes=episodes, duration=duration, seed=seed, box=box, params=params,
                      **options)
    sources = dict(sources or {})
    # the count as given: check_memory shows numbers as %g (4.1943e+06)
    check_memory("evaluate", "episodes", str(s.episodes),
                 evaluate_bytes(s.episodes, len(ctrls) * len(fs)), "lower episodes")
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
        raise PendulabError(f"pair_metrics: settings: expected an EvalSettings (from "
                            f"eval_settings()), got {type(s).__name__}")
    reducer = EpisodeMetrics(n_plant_steps=s.n_steps, x_bound=s.x_bound,
                             alpha_bound=s.alpha_bound, settle_alpha=s.settle_alpha)
    res = rollout(f, controller, z0, s.n_steps, s.params, h=s.h,
                  voltage_limit=s.voltage_limit, dtype=jnp.float64, reducer=reducer)
    per = episode_metrics(res.reduced, s.n_steps, s.h, s.settle_hold_steps)
    z0 = np.broadcast_to(np.asarray(z0, dtype=float), (len(per["success"]), 4))
    return _aggregate(name, path, f.name, per, s, z0, controller)
