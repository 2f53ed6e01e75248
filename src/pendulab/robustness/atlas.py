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

Controllers never share a point, so the atlas cuts into independent units for an
executor (:mod:`pendulab._internal.executor`): per controller, its searches of each kind
of knob (nominal, lock-step bisection and plausible points of its parameter knobs, or of
its imperfection knobs: one batched call per iteration, as here), its joint worst case
and its largest tap. Every unit draws the starts, true parameters and noise from the
seed alone, and the atlas is assembled in unit order, so its files are the same on
every executor. With none (or ``local``) it runs here as one batch of all controllers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.executor import UnitExecutor, UnitsFailed, map_units
from pendulab._internal.progress import ProgressRows
from pendulab._internal.validate import (
    check_choice,
    check_integer,
    check_number,
    check_seed,
    out_of_range,
)
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.mpc import HostController
from pendulab.params import Params
from pendulab.robustness import corners
from pendulab.robustness.atlas_points import PointRunner, imperfection_config
from pendulab.robustness.atlas_runs import (
    criterion_successes,
    lab_point,
    lab_successes,
    mid_run_sample,
)
from pendulab.robustness.bisect import bisect_lockstep
from pendulab.robustness.knobs import Knob, select_knobs
from pendulab.robustness.uncertainty import Uncertainty, load_uncertainty
from pendulab.safety import SafetyFilter
from pendulab.stats import clopper_pearson
from pendulab.virtual_lab.config import LabConfig, load_config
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
    #: The corners screened: all of them up to
    #: :data:`~pendulab.robustness.corners.ENUMERATE_CORNERS`, else those the local search
    #: visited (:func:`~pendulab.robustness.corners.worst_corner`).
    screened: int = 0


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


def _joint(runner: PointRunner, names: list[str], unc: Uncertainty, level: float,
           rows: ProgressRows) -> list[JointWorst]:
    """Worst corner of the plausible parameter box, per controller (module docstring)."""
    box = unc.box()
    ends = {p: sorted(set(b)) for p, b in box.items()}
    params = [p for p in box if len(ends[p]) == 2]      # a one-sided range has one end
    fixed = {p: ends[p][0] for p in box if len(ends[p]) == 1}
    n_corners = 2 ** len(params)
    n = len(runner.z0)
    screen = runner.z0[:min(SCREEN_RUNS, n)]
    how = "every corner" if n_corners <= corners.ENUMERATE_CORNERS else "local search"
    task = rows.add("joint worst case", len(names), f"{n_corners} corners, {how}")
    out = []
    for ci, name in enumerate(names):
        def corner_of(bits: tuple[int, ...]) -> dict[str, float]:
            return {**fixed, **{p: ends[p][b] for p, b in zip(params, bits, strict=True)}}

        def evaluate(bits_list, ci=ci):
            k, score = criterion_successes(runner.controllers, runner.nominal, screen,
                                           runner.settings,
                                           [(ci, corner_of(b)) for b in bits_list],
                                           dtype=np.float32)
            return [(int(a), -float(b)) for a, b in zip(k, score, strict=True)]

        bits, screened = corners.worst_corner(evaluate, len(params), seed=ci)
        worst = {p: corner_of(bits)[p] for p in box}
        if runner.success == "criterion":
            kk = int(criterion_successes(runner.controllers, runner.nominal, runner.z0,
                                         runner.settings, [(ci, worst)])[0][0])
        else:
            kk = int(lab_successes(runner.lab, [lab_point(runner.lab, ci, deltas=worst)],
                                   runner.widths)[0])
        out.append(JointWorst(name, worst, kk, n, clopper_pearson(kk, n), kk / n < level,
                              n_corners, screened))
        rows.advance(task)
    return out


def _taps(runner: PointRunner, names: list[str], knob: Knob, iterations: int,
          rows: ProgressRows) -> list[TapLimit]:
    """The largest tap every protocol run survives, and its peak deflection."""
    base = runner.protocol
    n = base.z0.shape[0]
    task = rows.add("largest tap", iterations + 1)
    seen: dict = {}     # (controller, angle) -> peak deflection (rad), from the same runs
    res = bisect_lockstep(
        [knob] * len(names),
        lambda pts: runner([(i, knob, v) for i, v in pts], base, peaks=seen), n,
        lambda k, m: k < m, iterations=iterations,
        on_iteration=lambda d, t: rows.update(task, d))
    out = []
    cfg = base.config
    t_tap = mid_run_sample(cfg) * cfg.period
    for ci, (name, r) in enumerate(zip(names, res, strict=True)):
        angle = r.last_ok if r.broken else r.value
        peak = math.nan
        if angle > 0 and (ci, angle) in seen:
            # the bisection ran this angle: every run survived it (it is the last one
            # that did), and its runs measured the peak
            peak = math.degrees(seen[(ci, angle)])
        elif angle > 0:
            c = cfg.replace("atlas tap", protocol={
                "taps": (*cfg.protocol.taps, Tap(t_tap, math.radians(angle))),
                "tap_calibration": "energy"})
            lab = run_lab(runner.controllers[ci], c, runner.nominal, name=name)
            peaks = [m.tap_peaks[-1] for m in lab.metrics]
            peak = math.degrees(float(np.nanmax(peaks))) if lab.survived == n else math.nan
        out.append(TapLimit(name, angle if angle > 0 else math.nan, peak,
                            r.value if r.broken else math.nan, n))
    return out


@dataclass(frozen=True)
class _Study:
    """What every unit of one atlas shares; sent with each unit."""

    config: LabConfig
    nominal: Params
    level: float
    runs: int
    success: str
    iterations: int
    seed: int
    uncertainty: Uncertainty

    def broken(self, k: int, n: int) -> bool:
        return k / n < self.level

    def runner(self, ctrl: Policy) -> PointRunner:
        """A runner of one controller: the draws are the study's, whatever the others."""
        return PointRunner([ctrl], self.config, self.nominal, self.runs, self.seed,
                           self.success)


def run_atlas(controllers: Mapping[str, Policy], config: LabConfig | str | Path = "quanser-ip02",
              params: Params | None = None, *, level: float = 0.5, runs: int = 64,
              success: str = "criterion", iterations: int = 8, seed: int = 0,
              uncertainty: Uncertainty | str | Path | None = None,
              knobs: list[str] | None = None, joint: bool = True, tap: bool = True,
              progress: bool = False, executor: UnitExecutor | None = None) -> Atlas:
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
    executor
        Where the atlas runs (:func:`pendulab._internal.executor.open_executor`); default
        here, every controller's points batched together. On another executor each
        controller's searches of one kind (parameters, imperfections), its joint worst
        case and its largest tap are units (module docstring); the atlas is the same.

    Returns
    -------
    Atlas
    """
    level, runs, success, iterations, seed = _check_settings(level, runs, success,
                                                             iterations, seed)
    if not isinstance(controllers, Mapping) or not controllers:
        raise PendulabError("atlas: controllers: give a mapping of names to controllers, at "
                            "least one")
    for name, c in controllers.items():
        if not isinstance(c, Policy | SafetyFilter | HostController):
            raise out_of_range("atlas", f"controllers[{name!r}]", type(c).__name__,
                               "a pendulab Policy (pendulab.load_controller) or one behind "
                               "a safety filter (pendulab.safety.safety_filter)")
    cfg = load_config(config)
    unc = uncertainty if isinstance(uncertainty, Uncertainty) else load_uncertainty(uncertainty)
    chosen = select_knobs(cfg, knobs)
    names, ctrls = list(controllers), list(controllers.values())
    study = _Study(cfg, Params() if params is None else params, level, runs, success,
                   iterations, seed, unc)
    searches = [(ci, k) for ci in range(len(ctrls)) for k in chosen]
    joint = joint and bool(unc.box())
    if executor is None or executor.spec.kind == "local":
        found = _here(study, names, ctrls, chosen, joint, tap, progress)
    else:
        found = _on_executor(executor, study, names, ctrls, chosen, joint, tap, progress)
    nom, results, plaus, worst, taps = found
    settings = {"level": level, "runs": runs, "success": success, "iterations": iterations,
                "seed": seed, "preset": cfg.name, "uncertainty": unc.source}
    return Atlas(_rows(names, searches, results, nom, plaus, runs, study.broken), worst, taps,
                 settings, cfg, unc)


def _here(study: _Study, names: list[str], ctrls: list[Policy], chosen: list[Knob],
          joint: bool, tap: bool, progress: bool) -> tuple:
    """The atlas in this process: every controller's and knob's points of an iteration in
    one batched call (per compiled group)."""
    cfg, unc, runs, iterations = study.config, study.uncertainty, study.runs, study.iterations
    runner = PointRunner(ctrls, cfg, study.nominal, runs, study.seed, study.success)
    runner.reserve(chosen)
    broken = study.broken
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
        worst = _joint(runner, names, unc, study.level, rows) if joint else []
        tap_knob = next((k for k in select_knobs(cfg, ["tap"])), None)
        taps = _taps(runner, names, tap_knob, iterations, rows) if tap else []
    return nom, results, plaus, worst, taps


def _search_unit(study: _Study, runner: PointRunner, knobs: tuple[Knob, ...]) -> tuple:
    """One controller's searches of one kind: its nominal successes on that kind's plant,
    the lock-step bisection of its knobs (all of them in each batched call) and their
    plausible points -> ``(nominal, results or None where broken at nominal, {label:
    (plausible value, successes)})``."""
    runs, broken = study.runs, study.broken
    runner.reserve(list(knobs))
    if study.success == "criterion" and knobs[0].kind == "parameter":
        k0 = int(criterion_successes(runner.controllers, runner.nominal, runner.z0,
                                     runner.settings, [(0, {})], widths=runner.widths)[0][0])
    else:
        k0 = int(runner([(0, None, 0.0)])[0])
    results: list[Any] = [None] * len(knobs)
    if not broken(k0, runs):
        results = bisect_lockstep(list(knobs), lambda pts: runner([(0, knobs[i], v)
                                                                   for i, v in pts]),
                                  runs, broken, iterations=study.iterations)
    todo = [(0, k, _plausible(k, study.uncertainty)) for k in knobs]
    todo = [t for t in todo if t[2] != t[1].start]
    counts = runner(todo) if todo else []
    return k0, results, {k.label: (v, int(c)) for (_, k, v), c in zip(todo, counts,
                                                                      strict=True)}


def _unit(study: _Study, what: str, ctrl: Policy, name: str, knobs: tuple[Knob, ...]) -> Any:
    """One unit of :func:`_on_executor` on a runner of its controller alone. An error
    of the input (a batch too large for the memory) comes back as its value, so it is
    reported once, as in this process, instead of being retried."""
    try:
        runner = study.runner(ctrl)
        if what == "search":
            return _search_unit(study, runner, knobs)
        off = ProgressRows(False)
        if what == "joint":
            return _joint(runner, [name], study.uncertainty, study.level, off)[0]
        return _taps(runner, [name], knobs[0], study.iterations, off)[0]
    except PendulabError as err:
        return err


def _on_executor(executor: UnitExecutor, study: _Study, names: list[str],
                 ctrls: list[Policy], chosen: list[Knob], joint: bool, tap: bool,
                 progress: bool) -> tuple:
    """The atlas as units of ``executor``. Controllers never share a point, and a
    search, the joint worst case and the tap bisection of one controller share nothing
    but the draws, which every runner makes from the study's seed; so the units are one
    per controller and kind of knob (its nominal, its lock-step bisection and its
    plausible points: the batching of this process, over that controller's knobs), its
    joint worst case, and its largest tap, assembled here in unit order."""
    kinds = list(dict.fromkeys(k.kind for k in chosen))
    by_kind = {kind: tuple(k for k in chosen if k.kind == kind) for kind in kinds}
    units = [(study, "search", c, n, by_kind[kind]) for c, n in zip(ctrls, names, strict=True)
             for kind in kinds]
    if joint:
        units += [(study, "joint", c, n, ()) for c, n in zip(ctrls, names, strict=True)]
    tap_knob = next((k for k in select_knobs(study.config, ["tap"])), None)
    if tap:
        units += [(study, "tap", c, n, (tap_knob,)) for c, n in zip(ctrls, names, strict=True)]
    label = lambda i: f"{units[i][1]} of {units[i][3]}" + (  # noqa: E731
        f" ({units[i][4][0].kind} knobs)" if units[i][1] == "search" else "")
    with ProgressRows(progress) as rows:
        task = rows.add(f"units ({executor.slots} w)", len(units))
        try:
            out = map_units(executor, _unit, units, name=label,
                            progress=lambda p: rows.update(task, p.done, p.text()))
        except UnitsFailed as err:
            raise UnitsFailed(f"atlas: {err}", err.results, err.failures) from None
    for r in out:  # the first bad input, in unit order
        if isinstance(r, PendulabError):
            raise r
    nom: list[dict[str, int]] = [{} for _ in ctrls]
    found: dict[tuple[int, str], Any] = {}
    plaus: dict[tuple[int, str], tuple[float, int]] = {}
    for i, (ci, kind) in enumerate((ci, kind) for ci in range(len(ctrls)) for kind in kinds):
        nom[ci][kind], res, pl = out[i]
        found.update({(ci, k.label): r for k, r in zip(by_kind[kind], res, strict=True)})
        plaus.update({(ci, lab): v for lab, v in pl.items()})
    results = [found[(ci, k.label)] for ci in range(len(ctrls)) for k in chosen]
    rest = out[len(ctrls) * len(kinds):]
    worst, taps = (rest[:len(ctrls)], rest[len(ctrls):]) if joint else ([], rest)
    return nom, results, plaus, list(worst), list(taps)
