r"""The judgements of one controller: cross-evaluation, margins, the atlas, the virtual
lab's tap protocol in both calibrations, the largest survivable tap in each.

:func:`judge` returns one flat dictionary of numbers per controller (its keys are
:data:`METRICS` plus notes), so a unit's judgement is one JSON file of the run folder and
one row of ``results.csv``:

* ``eval_<model>``: success rate of the paper's criterion (``|x| <= 0.2`` m,
  ``|alpha| <= 0.2`` rad for 20 s) from ``eval_episodes`` starts in the training box
  (:func:`pendulab.evaluate.evaluate`, the same starts for every controller);
* ``margin_*``: linear margins at upright of the rig's loop (sampled at the preset's
  rate, its delay and velocity filter; :func:`pendulab.robustness.margins_study.
  controller_margins`): ``disk`` (symmetric disk margin alpha), ``delay_ms``, ``pm_deg``,
  ``gain_low``/``gain_high`` (the stable gain interval);
* ``atlas_*``: the mismatch atlas (:func:`pendulab.robustness.atlas.run_atlas`, criterion
  success, level 0.5): ``breaks_plausible`` knobs broken within their plausible size,
  ``joint_breaks`` the worst corner of the plausible parameter box breaks it (0/1);
* ``<cal>_survived``: surviving runs of the protocol (``preset`` with ``taps``) in the
  calibration ``energy`` or ``closed`` (closed-loop), as a fraction of its runs;
  ``<cal>_recovery_ccw_s``/``_cw_s``: mean recovery time over the recovered
  counter-clockwise/clockwise taps (NaN: none recovered), ``<cal>_peak_ccw_deg``/``cw``:
  mean peak deflection;
* ``<cal>_largest_tap_deg``: the largest angle ``theta`` at which every run of the
  protocol with its taps set to ``+/-theta`` (signs and times kept) survives; lock-step
  bisection (:func:`pendulab.robustness.bisect.bisect_lockstep`) on the atlas's ``tap``
  knob coordinate up to ``tap_end_deg``. In the closed-loop calibration, an angle that
  cannot be calibrated (the controller lets the pendulum drift past it without a tap, or
  no push up to 4096 energy taps reaches it) counts as not survived;
* ``interventions_free``/``interventions_energy`` (a controller behind the safety
  filter, ``RECIPE+filter``; NaN for any other): the share of the engaged samples in
  which the filter changed the controller's voltage, in the protocol's runs without
  taps and in the energy protocol.

Every judgement takes the nominal plant ``params`` (:class:`~pendulab.params.Params`;
None, the default: the paper's table): the cross-evaluation's models, the virtual lab's
true plants (drawn around it, and the energy calibration's push sized on it), the
margins' linearization, the atlas's changes of its parameters and the tap bound's model.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from pendulab.controllers import Policy, linear
from pendulab.errors import PendulabError
from pendulab.evaluate.core import evaluate
from pendulab.mpc import MPC, HostController
from pendulab.params import Params
from pendulab.robustness.atlas import run_atlas
from pendulab.robustness.bisect import bisect_lockstep
from pendulab.robustness.knobs import select_knobs
from pendulab.robustness.margins_study import controller_margins
from pendulab.safety import SafetyFilter
from pendulab.virtual_lab.config import LabConfig, load_config, parse_taps
from pendulab.virtual_lab.lab import LabRun, run_lab

__all__ = ["CAL_KEYS", "METRICS", "atlas_summary", "failed_judgement", "filter_summary", "judge",
           "largest_tap", "margins_summary", "metric_names", "protocol_config",
           "protocol_summary", "tap_bound_summary"]

#: Short keys of the calibrations in metric names.
CAL_KEYS = {"energy": "energy", "closed-loop": "closed"}
#: Per calibration: metric suffix -> higher is better.
_PROTOCOL = {"survived": True, "recovery_ccw_s": False, "recovery_cw_s": False,
             "peak_ccw_deg": False, "peak_cw_deg": False, "largest_tap_deg": True}
_MARGINS = {"margin_disk": True, "margin_delay_ms": True, "margin_pm_deg": True,
            "margin_gain_low": False, "margin_gain_high": True}
_ATLAS = {"atlas_breaks_plausible": False, "atlas_joint_breaks": False}
#: A safety filter's interventions: share of the engaged samples where it changed the
#: controller's voltage, in the protocol without taps and in the energy protocol.
_FILTER = {"interventions_free": False, "interventions_energy": False}


def metric_names(eval_models: Sequence[str]) -> dict[str, bool]:
    """Every judged metric -> whether higher is better, in report order."""
    out = {"reached_threshold": True, "train_wall_s": False}
    out.update({f"eval_{m}": True for m in eval_models})
    for cal in CAL_KEYS.values():
        out.update({f"{cal}_{k}": v for k, v in _PROTOCOL.items()})
    out.update(_MARGINS)
    out.update(_ATLAS)
    out.update(_FILTER)
    return out


#: The metrics with the default evaluation models.
METRICS = metric_names(("lab", "lti"))


# -- the virtual lab -----------------------------------------------------------------------
def protocol_config(preset: str | LabConfig, taps: str, calibration: str,
                    angle_deg: float | None = None) -> LabConfig:
    """The protocol: ``preset`` with ``taps`` in ``calibration``; ``angle_deg`` replaces
    every tap's size by that angle (its sign and time kept)."""
    cfg = load_config(preset)
    parsed = parse_taps(taps, "taps", "compare")
    if angle_deg is not None:
        parsed = tuple(dataclasses.replace(t, angle=math.copysign(math.radians(angle_deg),
                                                                  t.angle)) for t in parsed)
    return cfg.replace("compare", protocol={"taps": parsed, "tap_calibration": calibration})


def protocol_summary(run: LabRun) -> dict[str, float]:
    """Survival fraction, mean recovery time and peak (deg) of the counter-clockwise and
    clockwise taps (NaN where none recovered / none was reached) of one protocol."""
    taps = run.config.protocol.taps
    out: dict[str, float] = {"survived": run.survived / len(run.metrics)}
    for side, sign in (("ccw", 1.0), ("cw", -1.0)):
        idx = [i for i, t in enumerate(taps) if math.copysign(1.0, t.angle) == sign]
        rec = [m.tap_recoveries[i] for m in run.metrics for i in idx]
        peak = [m.tap_peaks[i] for m in run.metrics for i in idx]
        out[f"recovery_{side}_s"] = _mean(rec)
        out[f"peak_{side}_deg"] = math.degrees(_mean(peak))
        out[f"recovered_{side}"] = float(np.sum(np.isfinite(rec)))
        out[f"taps_{side}"] = float(len(rec))
    return out


def _mean(values: Sequence[float]) -> float:
    xs = np.asarray(values, dtype=float)
    xs = xs[np.isfinite(xs)]
    return float(xs.mean()) if xs.size else math.nan


def _run(policy: Policy, cfg_of, angle: float | None, name: str,
         params: Params | None = None) -> LabRun | None:
    """``run_lab`` of the protocol at ``angle`` on the nominal plant ``params``, None
    where it cannot be calibrated."""
    try:
        return run_lab(policy, cfg_of(angle), params, name=name)
    except PendulabError as err:
        if "tap calibration" in str(err):
            return None
        raise


def largest_tap(policy: Policy, preset: str | LabConfig, taps: str, calibration: str, *,
                iterations: int = 7, end_deg: float = 60.0, name: str = "controller",
                known: LabRun | None = None, params: Params | None = None
                ) -> dict[str, float]:
    """The largest ``theta`` (deg) at which every run of the protocol with its taps at
    ``+/-theta`` survives (module docstring), the first failing angle, and the largest
    peak deflection at the largest (deg). ``known``: the protocol itself, already run;
    where it survived at an angle between the bisection's bracket, that angle is the
    answer (the bracket's lower end is only the largest *evaluated* survivor).
    ``params``: the nominal plant the protocol's runs are drawn around (None: the
    paper's table)."""
    knob = select_knobs(load_config(preset), [f"tap={end_deg:g}"])[0]
    cfg_of = lambda a: protocol_config(preset, taps, calibration, a)  # noqa: E731
    runs: dict[float, LabRun | None] = {}

    def evaluate_points(points: list[tuple[int, float]]) -> list[int]:
        out = []
        for _, angle in points:
            if angle not in runs:
                runs[angle] = _run(policy, cfg_of, angle, name, params)
            out.append(0 if runs[angle] is None else runs[angle].survived)
        return out

    n = load_config(preset).protocol.runs
    (res,) = bisect_lockstep([knob], evaluate_points, n, lambda k, m: k < m,
                             iterations=iterations)
    angle = res.last_ok if res.broken else res.value
    best = runs.get(angle)
    sizes = set() if known is None else {abs(t.angle) for t in known.config.protocol.taps}
    if known is not None and len(sizes) == 1 and known.survived == len(known.metrics):
        theta = math.degrees(sizes.pop())    # the protocol is this search's point theta
        if angle < theta < (res.value if res.broken else math.inf):
            angle, best = theta, known
    peak = math.nan
    if best is not None and angle > 0:
        peak = math.degrees(float(np.nanmax([abs(p) for m in best.metrics
                                             for p in m.tap_peaks])))
    return {"largest_tap_deg": float(angle), "first_failing_tap_deg":
            float(res.value) if res.broken else math.nan, "largest_tap_peak_deg": peak}


# -- margins and the atlas -------------------------------------------------------------------
def _unfiltered(policy: Any) -> Any:
    """The controller behind a safety filter; any other controller itself."""
    return policy.controller if isinstance(policy, SafetyFilter) else policy


def margins_summary(policy: Policy, name: str, preset: str | LabConfig,
                    params: Params | None = None) -> dict[str, float]:
    """The margins of the rig's loop (sampled, the preset's delay and filter) on the lab
    model of ``params`` (None: the paper's table); behind a safety filter, those of the
    controller it filters (where no limit is active, as at upright, the filter passes its
    voltage unchanged); of the MPC, those of its law where no limit is active."""
    cfg = load_config(preset)
    # a filtered controller's: its own (the filter is the identity around upright); the
    # MPC's: its law where no limit is active, the rig-rate LQR -K z (its derivative)
    inner = _unfiltered(policy)
    if isinstance(inner, MPC):
        inner = linear(np.asarray(inner.K, float), voltage_limit=inner.voltage_limit)
    rows = controller_margins({name: inner}, "lab", params, cfg, delay=cfg.loop.delay,
                              velocity_filter=True)
    m = rows[-1].margins
    return {"margin_disk": float(m.disk_alpha), "margin_delay_ms": 1e3 * float(m.delay_s),
            "margin_pm_deg": float(m.pm_deg), "margin_gain_low": float(m.k_low),
            "margin_gain_high": float(m.k_high), "margin_stable": float(bool(m.stable))}


def atlas_summary(policy: Policy, name: str, preset: str | LabConfig, *, runs: int,
                  iterations: int, knobs: Sequence[str] | None, joint: bool,
                  params: Params | None = None) -> dict[str, Any]:
    """Knobs broken within their plausible size, and the joint worst case, around the
    nominal plant ``params`` (None: the paper's table)."""
    atlas = run_atlas({name: policy}, preset, params, runs=runs, iterations=iterations,
                      knobs=None if knobs is None else list(knobs), joint=joint, tap=False)
    broken = [r.knob.label for r in atlas.rows if r.breaks_at_plausible]
    nominal = [r.knob.label for r in atlas.rows if r.status == "broken at nominal"]
    out: dict[str, Any] = {"atlas_breaks_plausible": float(len(broken)),
                           "atlas_knobs": float(len(atlas.rows)),
                           "atlas_broken_labels": broken, "atlas_broken_at_nominal": nominal}
    out["atlas_joint_breaks"] = float(atlas.joint[0].breaks) if atlas.joint else math.nan
    return out


# -- one controller --------------------------------------------------------------------------
def failed_judgement(eval_models: Sequence[str]) -> dict[str, Any]:
    """The judgement of a unit without a controller (a diverged run): every success 0,
    every time and margin NaN."""
    out: dict[str, Any] = {f"eval_{m}": 0.0 for m in eval_models}
    for cal in CAL_KEYS.values():
        out.update({f"{cal}_{k}": math.nan for k in _PROTOCOL})
        out[f"{cal}_survived"] = out[f"{cal}_largest_tap_deg"] = 0.0
    out.update({k: math.nan for k in _MARGINS})
    out.update({k: math.nan for k in _ATLAS})
    out.update({k: math.nan for k in _FILTER})
    return out


def filter_summary(policy: Any, preset: str | LabConfig, energy: LabRun | None,
                   name: str, params: Params | None = None) -> dict[str, float]:
    """A safety filter's interventions (:data:`_FILTER`; NaN for any other controller):
    in the protocol's runs without taps (the filter's cost where nothing threatens the
    track) and in the energy protocol ``energy`` (already run)."""
    if not isinstance(policy, SafetyFilter):
        return {k: math.nan for k in _FILTER}
    free = run_lab(policy, load_config(preset).replace("compare", protocol={"taps": ()}),
                   params, name=name)
    share = None if energy is None else energy.intervention_share
    return {"interventions_free": float(free.intervention_share),
            "interventions_energy": math.nan if share is None else float(share)}


def judge(policy: Policy, name: str, settings: Any, eval_models: Sequence[str], *,
          params: Params | None = None) -> dict[str, Any]:
    """Every judgement of one controller (module docstring); ``settings`` a
    :class:`~pendulab.compare.config.JudgeSettings`, ``params`` the nominal plant (None:
    the paper's table). Warnings (ReLU kinks, ...) and analyses that cannot run on this
    controller are recorded in ``notes``."""
    s = settings
    out: dict[str, Any] = {}
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ev = evaluate({name: policy}, tuple(eval_models), episodes=s.eval_episodes,
                      params=params)
        out.update({f"eval_{r.model}": float(r.success_rate) for r in ev})
        ran: dict[str, LabRun | None] = {}
        for cal, key in CAL_KEYS.items():
            cfg_of = lambda a, c=cal: protocol_config(s.preset, s.taps, c, a)  # noqa: E731
            run = ran[key] = _run(policy, cfg_of, None, name, params)
            summary = protocol_summary(run) if run is not None else {"survived": 0.0}
            if run is None:
                notes.append(f"{cal}: the protocol's taps cannot be calibrated")
            out.update({f"{key}_{k}": v for k, v in summary.items()})
            out.update({f"{key}_{k}": v for k, v in largest_tap(
                policy, s.preset, s.taps, cal, iterations=s.tap_iterations,
                end_deg=s.tap_end_deg, name=name, known=run, params=params).items()})
        out.update(filter_summary(policy, s.preset, ran["energy"], name, params))
        out.update(_guarded("margins", notes, lambda: margins_summary(
            policy, name, s.preset, params), _MARGINS))
        if s.atlas_runs > 0 and isinstance(_unfiltered(policy), HostController):
            notes.append("atlas: not run for a controller solved on the host each sample "
                         "(the MPC's QP: the atlas's batched runs would take hours)")
            out.update({k: math.nan for k in _ATLAS})
        elif s.atlas_runs > 0:
            out.update(_guarded("atlas", notes, lambda: atlas_summary(
                policy, name, s.preset, runs=s.atlas_runs, iterations=s.atlas_iterations,
                knobs=s.atlas_knobs, joint=s.atlas_joint, params=params), _ATLAS))
    notes += sorted({" ".join(str(w.message).split()) for w in caught})
    out["notes"] = notes
    return out


def _guarded(what: str, notes: list[str], fn, keys) -> dict[str, Any]:
    """``fn()``, or NaN for ``keys`` and a note where this analysis refuses the
    controller (e.g. margins of a loop saturated at upright)."""
    try:
        return fn()
    except PendulabError as err:
        notes.append(f"{what}: {err}")
        return {k: math.nan for k in keys}


# -- the bound over every controller -----------------------------------------------------------
def tap_bound_summary(preset: str | LabConfig, horizon: float, angle_deg: float,
                      params: Params | None = None) -> dict[str, Any]:
    """What any controller could do against a tap (``pendulab.robustness.tap_bound``,
    trajectory optimisation over admissible voltages on the nominal lab model, that of
    ``params``, None: the paper's table, with the
    preset's watchdog and voltage limit): the largest survivable push as its
    energy-calibrated angle (``bound_energy_deg``), the largest deflection some
    controller still recovers (``bound_closed_deg``, the closed-loop calibration's
    answer) and the least cart travel with which a tap deflecting the pendulum by
    ``angle_deg`` is survived (``bound_travel_m``; survivable iff at most the watchdog).

    HOOK: the module's API is young; anything missing or failing leaves ``available``
    False with the reason, and the comparison goes on without the bound.
    """
    out: dict[str, Any] = {"available": False, "angle_deg": angle_deg, "notes": []}
    try:
        from pendulab.robustness import tap_bound as tb
    except ImportError as err:
        out["notes"].append(f"tap bound unavailable: {err}")
        return out
    cfg = load_config(preset)
    try:
        plant = {} if params is None else {"params": params}
        s = tb.BoundSettings(x_limit=cfg.safety.x_limit, alpha_limit=cfg.safety.alpha_limit,
                             voltage_limit=cfg.actuator.voltage_limit, horizon=horizon,
                             **plant)
    except (PendulabError, TypeError, AttributeError) as err:
        out["notes"].append(f"tap bound settings: {err}")
        return out
    steps = {"bound_energy_deg": lambda: math.degrees(tb.energy_angle(
                 tb.largest_survivable_kick(s).kick, params)),
             "bound_closed_deg": lambda: math.degrees(
                 tb.largest_recoverable_deflection(s).value),
             "bound_travel_m": lambda: float(tb.min_travel_for_deflection(
                 math.radians(angle_deg), settings=s).value)}
    for key, fn in steps.items():
        try:
            out[key] = float(fn())
        except (PendulabError, TypeError, AttributeError, ValueError) as err:
            out[key] = math.nan
            out["notes"].append(f"{key}: {' '.join(str(err).split())}")
    out["available"] = any(math.isfinite(out[k]) for k in steps)
    out["x_limit_m"] = cfg.safety.x_limit
    return out
