r"""The mismatch atlas: for each controller and knob, the smallest change at which success
falls below a level.

For a controller and a knob (:mod:`pendulab.robustness.knobs`: a parameter up or down,
or a rig imperfection), with ``n`` runs at every point and ``k(v)`` of them successful at
change ``v``, the breaking value is the smallest evaluated ``v`` with

.. math:: \hat s(v) = k(v) / n < \ell \qquad (\ell \in (0, 1), \text{ default } 0.5),

found by lock-step bisection (:mod:`pendulab.robustness.bisect`: every knob's midpoint in
one batched call per iteration), with the 95 % Clopper-Pearson interval of ``k / n``
there. A knob whose search end still succeeds is *not broken within the range*.

Success (``success=``):

* ``criterion`` (default) - the paper's criterion as ``pendulab evaluate`` defines it
  (inside ``|x| <= 0.2 m``, ``|alpha| <= 0.2 rad`` for all 20 s) from the evaluation's
  starts (uniform on ``(-0.08, 0.08)^4``, seeded). Parameter knobs run the evaluation's
  simulation (the ``lab`` model, semi-implicit Euler at 100 Hz, exact state) with the
  changed true parameters, batched through :func:`pendulab.batch.rollout`; the
  imperfections run the virtual lab (the preset, no preset taps) from the same starts
  for 20 s with its watchdog set to the criterion's bounds (on the encoder readings:
  within half a count, and the noise, of the true state).
* ``protocol`` - survival of the virtual-lab protocol of the preset (its starts,
  duration and taps), every knob (parameters as ``param_offset``) in the lab.

The atlas also evaluates every knob at its plausible size
(:mod:`pendulab.robustness.uncertainty`), searches the joint worst case over the corners
of the plausible parameter box (every corner screened with the criterion on 16 starts in
float32, ranked by successes then by the mean peak ``|x|``; the worst corner then checked
with the chosen success and all runs), and finds the largest tap every protocol run survives
(bisection with "broken" = any run fails; the peak deflection from the lab's metrics).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pendulab._internal.progress import ProgressRows
from pendulab._internal.validate import check_choice, check_integer, check_number, check_seed
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.evaluate.core import DEFAULT_BOX, eval_settings, initial_states
from pendulab.params import Params
from pendulab.robustness.atlas_runs import (
    criterion_successes,
    lab_base,
    lab_point,
    lab_successes,
)
from pendulab.robustness.bisect import bisect_lockstep
from pendulab.robustness.knobs import Knob, select_knobs
from pendulab.robustness.uncertainty import Uncertainty, load_uncertainty
from pendulab.stats import clopper_pearson
from pendulab.virtual_lab.config import CART_COUNT, PENDULUM_COUNT, LabConfig, load_config
from pendulab.virtual_lab.draws import initial_states as lab_initial_states
from pendulab.virtual_lab.lab import run_lab
from pendulab.virtual_lab.sections import Tap

__all__ = ["SUCCESS", "Atlas", "AtlasRow", "JointWorst", "TapLimit", "imperfection_config",
           "run_atlas"]

SUCCESS = ("criterion", "protocol")
#: Most runs per point.
MAX_RUNS = 100_000
#: Starts per corner in the joint worst-case screen.
SCREEN_RUNS = 16


@dataclass(frozen=True)
class AtlasRow:
    """One controller x knob. ``status``: broken, not broken (within the range), or
    broken at nominal (success below the level with no change at all)."""

    controller: str
    knob: Knob
    status: str
    value: float
    successes: int
    runs: int
    ci: tuple[float, float]
    last_ok: float
    plausible: float
    plausible_successes: int
    breaks_at_plausible: bool


@dataclass(frozen=True)
class JointWorst:
    """The worst corner of the plausible parameter box for one controller."""

    controller: str
    corner: dict[str, float]
    successes: int
    runs: int
    ci: tuple[float, float]
    breaks: bool
    corners: int


@dataclass(frozen=True)
class TapLimit:
    """The largest energy-calibrated tap (deg) all protocol runs survive, and the peak
    deflection it causes (max over runs, deg); NaN where not even the smallest does."""

    controller: str
    angle_deg: float
    peak_deg: float
    broken_deg: float
    runs: int


@dataclass(frozen=True)
class Atlas:
    rows: list[AtlasRow]
    joint: list[JointWorst]
    taps: list[TapLimit]
    settings: dict[str, Any]
    config: LabConfig
    uncertainty: Uncertainty = field(repr=False)


def imperfection_config(cfg: LabConfig, knob: Knob, value: float) -> tuple[LabConfig, float]:
    """``cfg`` with one imperfection at ``value``, and the extra tap (deg) it asks for."""
    src = f"atlas {knob.label}={value:g}"
    name = knob.name
    if name == "delay":
        return cfg.replace(src, loop={"delay": int(value)}), 0.0
    if name == "cutoff":
        return cfg.replace(src, sensors={"velocity": "filter", "filter_cutoff_hz": value}), 0.0
    if name in ("encoder", "noise"):
        keys = ("x_resolution", "alpha_resolution") if name == "encoder" else (
            "x_noise", "alpha_noise")
        return cfg.replace(src, sensors={keys[0]: value * CART_COUNT,
                                         keys[1]: value * PENDULUM_COUNT}), 0.0
    if name == "friction":
        return cfg.replace(src, plant={"coulomb_friction": value}), 0.0
    if name == "dac":
        return cfg.replace(src, actuator={"dac_resolution": value}), 0.0
    if name == "rate":  # the run: the whole periods that fit in the duration (and history)
        T = int(value) * cfg.plant.h
        pr = cfg.protocol
        return cfg.replace(src, loop={"rate": 1.0 / T}, protocol={
            "duration": max(1, math.floor(pr.duration / T + 1e-9)) * T,
            "history": math.floor(pr.history / T + 1e-9) * T}), 0.0
    if name == "tap":
        return cfg, value
    raise PendulabError(f"atlas: {knob.label} is not an imperfection")


class _Runner:
    """Evaluates (controller, knob, value) points, batched by plant."""

    def __init__(self, controllers: list[Policy], cfg: LabConfig, nominal: Params,
                 runs: int, seed: int, success: str) -> None:
        self.controllers, self.nominal, self.success = controllers, nominal, success
        self.settings = eval_settings(episodes=runs, seed=seed, params=nominal)
        self.z0 = initial_states(runs, DEFAULT_BOX, seed)
        s = self.settings
        pcfg = cfg.replace("atlas", protocol={"runs": runs, "seed": seed})
        if success == "criterion":
            ccfg = cfg.replace("atlas", protocol={"runs": runs, "seed": seed, "taps": (),
                                                  "duration": s.duration},
                               safety={"watchdog": True, "x_limit": s.x_bound,
                                       "alpha_limit": s.alpha_bound})
            self.lab = lab_base(ccfg, nominal, self.z0, controllers)
        else:
            self.lab = lab_base(pcfg, nominal, lab_initial_states(pcfg), controllers)
        self.protocol = lab_base(pcfg, nominal, lab_initial_states(pcfg), controllers)
        self.widths: dict = {}

    def __call__(self, points: list[tuple[int, Knob | None, float]],
                 base: Any = None) -> np.ndarray:
        """Successes per point; ``knob=None``: the nominal point of the knob's plant."""
        base = base or self.lab
        out = np.zeros(len(points), dtype=np.int64)
        crit, lab = [], []
        for j, (ci, knob, value) in enumerate(points):
            if (self.success == "criterion" and base is self.lab and knob is not None
                    and knob.kind == "parameter"):
                crit.append((j, (ci, {knob.name: value})))
            elif knob is None or knob.kind == "parameter":
                deltas = {} if knob is None else {knob.name: value}
                lab.append((j, lab_point(base, ci, deltas=deltas)))
            else:
                cfg, tap = imperfection_config(base.config, knob, value)
                lab.append((j, lab_point(base, ci, cfg, tap_deg=tap)))
        if crit:
            k, _ = criterion_successes(self.controllers, self.nominal, self.z0,
                                       self.settings, [c for _, c in crit],
                                       widths=self.widths)
            out[[j for j, _ in crit]] = k
        if lab:
            out[[j for j, _ in lab]] = lab_successes(base, [p for _, p in lab],
                                                     self.widths)
        return out

    def reserve(self, knobs: list[Knob]) -> None:
        """Size the batched calls for the first (largest) iteration, so that the nominal
        and later, smaller calls reuse their compilations."""
        n = len(self.controllers)
        n_par = sum(k.kind == "parameter" for k in knobs)
        if self.success == "criterion":
            for ci in range(n):
                self.widths[(ci, len(self.z0))] = max(n_par, 1)
        traced = n_par * (self.success == "protocol") + sum(
            k.kind == "imperfection" and k.name not in ("delay", "rate") for k in knobs)
        s = lab_point(self.lab, 0).static
        n_dev = len(jax.local_devices())
        for ci in range(n):
            self.widths[(s, (ci,))] = n_dev * math.ceil(max(traced, 1) / n_dev)

    def nominal_successes(self) -> list[dict[str, int]]:
        """Per controller, successes with no change: ``parameter`` and ``imperfection``
        plants (the same in protocol mode)."""
        n = len(self.controllers)
        lab = self([(ci, None, 0.0) for ci in range(n)])
        if self.success == "protocol":
            return [{"parameter": int(k), "imperfection": int(k)} for k in lab]
        k, _ = criterion_successes(self.controllers, self.nominal, self.z0, self.settings,
                                   [(ci, {}) for ci in range(n)], widths=self.widths)
        return [{"parameter": int(a), "imperfection": int(b)} for a, b in zip(k, lab,
                                                                              strict=True)]


def _plausible(knob: Knob, unc: Uncertainty) -> float:
    """The knob's value at its plausible size (its start when the table allows none)."""
    if knob.kind == "parameter":
        lo, hi = unc.parameters[knob.name]
        return hi if knob.direction == "+" else lo
    v = unc.imperfections[knob.name]
    if knob.name == "rate":
        v = float(max(1, round(1.0 / (v * knob.step))))
    elif knob.name == "delay":
        v = float(round(v))
    rising = knob.end > knob.start
    return v if (v > knob.start if rising else v < knob.start) else knob.start


def _check_settings(level: Any, runs: Any, success: Any, iterations: Any, seed: Any
                    ) -> tuple[float, int, str, int, int]:
    where = "atlas"
    return (check_number(where, "level", level, low=0.0, high=1.0, low_open=True,
                         high_open=True),
            check_integer(where, "runs", runs, low=1, high=MAX_RUNS),
            check_choice(where, "success", success, SUCCESS),
            check_integer(where, "iterations", iterations, low=1, high=30),
            check_seed(where, seed))


def _rows(names: list[str], searches: list[tuple[int, Knob]], results: list, nominal: list,
          plaus: dict, runs: int, broken) -> list[AtlasRow]:
    rows = []
    for (ci, knob), res in zip(searches, results, strict=True):
        k0 = nominal[ci][knob.kind]
        pv, pk = plaus.get((ci, knob.label), (knob.start, k0))
        if broken(k0, runs):
            status, value, k, last = "broken at nominal", knob.start, k0, math.nan
        elif res.broken:
            status, value, k, last = "broken", res.value, res.successes, res.last_ok
            # the plausible point, evaluated too, may tighten the bracket
            inside = min(last, value) < pv < max(last, value)
            if inside and broken(pk, runs):
                value, k = pv, pk
            elif inside:
                last = pv
        else:
            status, value, k, last = "not broken", res.value, res.successes, res.value
        rows.append(AtlasRow(names[ci], knob, status, value, k, runs, clopper_pearson(k, runs),
                             last, pv, pk, broken(pk, runs)))
    return rows


def _joint(runner: _Runner, names: list[str], unc: Uncertainty, level: float,
           rows: ProgressRows) -> list[JointWorst]:
    """Worst corner of the plausible parameter box, per controller (module docstring)."""
    box = unc.box()
    corners = [dict(zip(box, c, strict=True))
               for c in itertools.product(*[sorted(set(b)) for b in box.values()])]
    n = len(runner.z0)
    screen = runner.z0[:min(SCREEN_RUNS, n)]
    task = rows.add("joint worst case", len(names), f"{len(corners)} corners")
    out = []
    for ci, name in enumerate(names):
        k, score = criterion_successes(runner.controllers, runner.nominal, screen,
                                       runner.settings, [(ci, c) for c in corners],
                                       dtype=np.float32)
        worst = corners[int(np.lexsort((-score, k))[0])]
        if runner.success == "criterion":
            kk = int(criterion_successes(runner.controllers, runner.nominal, runner.z0,
                                         runner.settings, [(ci, worst)])[0][0])
        else:
            kk = int(lab_successes(runner.lab, [lab_point(runner.lab, ci, deltas=worst)],
                                   runner.widths)[0])
        out.append(JointWorst(name, worst, kk, n, clopper_pearson(kk, n), kk / n < level,
                              len(corners)))
        rows.advance(task)
    return out


def _taps(runner: _Runner, names: list[str], knob: Knob, iterations: int,
          rows: ProgressRows) -> list[TapLimit]:
    """The largest tap every protocol run survives, and its peak deflection."""
    base = runner.protocol
    n = base.z0.shape[0]
    task = rows.add("largest tap", iterations + 1)
    res = bisect_lockstep(
        [knob] * len(names),
        lambda pts: runner([(i, knob, v) for i, v in pts], base), n,
        lambda k, m: k < m, iterations=iterations,
        on_iteration=lambda d, t: rows.update(task, d))
    out = []
    cfg = base.config
    t_tap = math.ceil(0.5 * cfg.n_samples) * cfg.period
    for ci, (name, r) in enumerate(zip(names, res, strict=True)):
        angle = r.last_ok if r.broken else r.value
        peak = math.nan
        if angle > 0:
            c = cfg.replace("atlas tap", protocol={
                "taps": (*cfg.protocol.taps, Tap(t_tap, math.radians(angle))),
                "tap_calibration": "energy"})
            lab = run_lab(runner.controllers[ci], c, runner.nominal, name=name)
            peaks = [m.tap_peaks[-1] for m in lab.metrics]
            peak = math.degrees(float(np.nanmax(peaks))) if lab.survived == n else math.nan
        out.append(TapLimit(name, angle if angle > 0 else math.nan, peak,
                            r.value if r.broken else math.nan, n))
    return out


def run_atlas(controllers: Mapping[str, Policy], config: LabConfig | str | Path = "quanser-ip02",
              params: Params | None = None, *, level: float = 0.5, runs: int = 64,
              success: str = "criterion", iterations: int = 8, seed: int = 0,
              uncertainty: Uncertainty | str | Path | None = None,
              knobs: list[str] | None = None, joint: bool = True, tap: bool = True,
              progress: bool = False) -> Atlas:
    """The atlas of every controller over every knob.

    Parameters
    ----------
    controllers
        Name -> :class:`~pendulab.controllers.Policy`.
    config
        The virtual lab's preset, TOML file or config (the imperfections start from it).
    params
        The nominal parameters (default: the paper's table).
    level
        Success below ``level`` (in (0, 1)) is broken.
    runs
        Runs per point (the starts; the same at every point: paired).
    success
        ``criterion`` or ``protocol`` (module docstring).
    iterations
        Bisection steps per continuous knob (integers: until adjacent).
    seed
        Seed of the starts (and the lab's noise).
    uncertainty
        The plausible table (:func:`~pendulab.robustness.uncertainty.load_uncertainty`).
    knobs
        Knob specs (:func:`~pendulab.robustness.knobs.select_knobs`); default all.
    joint, tap
        Also the joint worst case and the largest survivable tap.
    progress
        Progress rows on stderr.

    Returns
    -------
    Atlas
    """
    level, runs, success, iterations, seed = _check_settings(level, runs, success,
                                                             iterations, seed)
    if not controllers:
        raise PendulabError("atlas: give at least one controller")
    cfg = load_config(config)
    unc = uncertainty if isinstance(uncertainty, Uncertainty) else load_uncertainty(uncertainty)
    chosen = select_knobs(cfg, knobs)
    names, ctrls = list(controllers), list(controllers.values())
    nominal = Params() if params is None else params
    runner = _Runner(ctrls, cfg, nominal, runs, seed, success)
    runner.reserve(chosen)
    broken = lambda k, n: k / n < level  # noqa: E731
    searches = [(ci, k) for ci in range(len(ctrls)) for k in chosen]
    with ProgressRows(progress) as rows:
        task = rows.add("nominal", 1)
        nom = runner.nominal_successes()
        rows.advance(task)
        live = [i for i, (ci, k) in enumerate(searches) if not broken(nom[ci][k.kind], runs)]
        task = rows.add("bisection", iterations + 1, f"{len(live)} searches")
        res = bisect_lockstep(
            [searches[i][1] for i in live],
            lambda pts: runner([(searches[live[i]][0], searches[live[i]][1], v)
                                for i, v in pts]),
            runs, broken, iterations=iterations,
            on_iteration=lambda d, t: rows.update(task, d))
        results: list[Any] = [None] * len(searches)
        for i, r in zip(live, res, strict=True):
            results[i] = r
        dummy = res[0] if res else None
        results = [r if r is not None else dummy for r in results]
        todo = [(ci, k, _plausible(k, unc)) for ci, k in searches]
        todo = [t for t in todo if t[2] != t[1].start]
        task = rows.add("plausible", 1, f"{len(todo)} points")
        counts = runner(todo) if todo else []
        plaus = {(ci, k.label): (v, int(c)) for (ci, k, v), c in zip(todo, counts, strict=True)}
        rows.advance(task)
        worst = _joint(runner, names, unc, level, rows) if joint and unc.box() else []
        tap_knob = next((k for k in select_knobs(cfg, ["tap"])), None)
        taps = _taps(runner, names, tap_knob, iterations, rows) if tap else []
    settings = {"level": level, "runs": runs, "success": success, "iterations": iterations,
                "seed": seed, "preset": cfg.name, "uncertainty": unc.source}
    return Atlas(_rows(names, searches, results, nom, plaus, runs, broken), worst, taps,
                 settings, cfg, unc)
