r"""An LQR tuned for the tap protocol (issue 14, "Baselines"): the weights whose gain
survives the largest tap in the virtual lab.

Score of a controller (:func:`tap_survival`): the largest energy-calibrated tap (deg) that
every run of the lab protocol survives (the preset's runs and duration, one
counter-clockwise tap at mid-run), found by the atlas's lock-step bisection
(:func:`pendulab.robustness.bisect.bisect_lockstep` on its ``tap`` knob, the lab's own
compiled loop through :func:`pendulab.robustness.atlas_runs.lab_successes`); and its
**closed-loop** largest tap. Survival in the lab depends on the kick ``dv`` only, whatever
calibration named it, and the closed-loop calibration's peak grows with the kick, so the
largest closed-loop tap is the deflection the controller lets the largest survivable kick
cause in the training simulation (:func:`closed_loop_angle`, the calibration's own
simulation: nominal lab model, semi-implicit Euler at 100 Hz, exact state, 2 s).

Search (:func:`tune_tap_lqr`): compass search over the log-weights of
``Q = diag(q_x, q_xd, q_a, q_ad)`` at fixed ``R`` (only ``Q / R`` shapes the gain), from
the paper's weights (:data:`pendulab.lqr.DEFAULT_Q`): each round bisects the centre's
``2 d`` neighbours ``log10 q_i +- step`` in one lock-step search, moves to the best if it
beats the centre (energy tap, ties broken by the closed-loop tap), else halves ``step``.
Deterministic: the lab's runs are seeded and the same for every candidate (paired).

Also the tap bound's checks (:mod:`pendulab.robustness.tap_bound`): :func:`verify`
replays an optimal voltage sequence with another solver and hands it to the LQR;
:func:`plot_tap_trajectory` draws it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from pendulab._internal.figures import draw_bounds, pyplot, save_figure
from pendulab._internal.validate import check_choice, check_integer, check_number
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import solve_reference
from pendulab.lqr import DEFAULT_Q, DEFAULT_R, design
from pendulab.params import Params
from pendulab.robustness.atlas_runs import lab_base, lab_point, lab_successes
from pendulab.robustness.bisect import bisect_lockstep
from pendulab.robustness.knobs import select_knobs
from pendulab.robustness.tap_bound import BoundSettings, TapTrajectory
from pendulab.simulation import simulate
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.draws import initial_states
from pendulab.virtual_lab.sensors import tap_velocity
from pendulab.virtual_lab.taps import CALIBRATION_WINDOW

__all__ = ["DIMS", "Replay", "TapCandidate", "TapLQR", "closed_loop_angle",
           "plot_tap_trajectory", "tap_survival", "tune_tap_lqr", "verify"]

#: The :class:`TapTrajectory` problems with a peak node ``k*`` (the deflection ones).
_PEAK_PROBLEMS = ("max-deflection", "min-travel-deflection")

#: The searchable weights, in the order of ``Q``.
DIMS: tuple[str, ...] = ("x", "x_dot", "alpha", "alpha_dot")


@dataclass(frozen=True)
class TapCandidate:
    """One controller's tap survival: ``energy_deg`` the largest energy-calibrated tap
    every run survives (deg; 0 when even the nominal protocol fails, else at least the
    bisection's last good point), ``kick`` its alpha_dot jump (rad/s), ``closed_loop_deg``
    the largest closed-loop-calibrated tap (deg), ``broken_deg`` the smallest energy tap
    evaluated failing (NaN: none up to the search end), ``Q``, ``R`` where an LQR."""

    name: str
    energy_deg: float
    kick: float
    closed_loop_deg: float
    broken_deg: float
    Q: tuple[float, ...] | None = None
    R: float | None = None

    @property
    def score(self) -> tuple[float, float]:
        """What the search maximises: the energy tap, then the closed-loop tap."""
        return (round(self.energy_deg, 9), round(self.closed_loop_deg, 9))


@dataclass(frozen=True)
class TapLQR:
    """The tuned LQR: weights, gain ``K`` (``V = -K z``), the policy, its survival, the
    paper-weights LQR's survival on the same runs and every candidate evaluated."""

    Q: tuple[float, ...]
    R: float
    K: tuple[float, ...]
    policy: Policy = field(repr=False)
    tuned: TapCandidate
    paper: TapCandidate
    candidates: tuple[TapCandidate, ...] = field(repr=False)


def closed_loop_angle(controller: Policy, kick: float, params: Params | None = None,
                      model: str = "lab") -> float:
    """Peak ``alpha`` (rad) within the calibration window after the jump ``kick`` from
    upright at rest, in the closed-loop calibration's simulation
    (:func:`pendulab.virtual_lab.taps.closed_loop_tap_velocity` inverts it)."""
    p = Params() if params is None else params
    kick = check_number("closed_loop_angle", "kick", kick, low=0.0, high=100.0, unit="rad/s")
    tr = simulate(model, controller, np.array([0.0, 0.0, 0.0, kick]), CALIBRATION_WINDOW, p,
                  check_finite=False)
    a = np.asarray(tr.z)[:, 2]
    return float(np.max(np.where(np.isfinite(a), a, np.inf)))


def _protocol(config: LabConfig | str, runs: int | None, duration: float | None) -> LabConfig:
    cfg = load_config(config)
    changes = {}
    if runs is not None:
        changes["runs"] = check_integer("tap lqr", "runs", runs, low=1, high=1000)
    if duration is not None:
        changes["duration"] = check_number("tap lqr", "duration", duration, low=1.0,
                                           high=600.0, unit="s")
    return cfg.replace("tap lqr", protocol=changes) if changes else cfg


def tap_survival(controllers: Mapping[str, Policy], config: LabConfig | str = "quanser-ip02",
                 params: Params | None = None, *, runs: int | None = None,
                 duration: float | None = None, iterations: int = 10,
                 weights: Mapping[str, tuple[tuple[float, ...], float]] | None = None,
                 ) -> list[TapCandidate]:
    """The largest survivable tap of every controller in both calibrations (module
    docstring), all bisected in lock-step on the same runs.

    Parameters
    ----------
    controllers
        Name -> policy; at least one.
    config
        The lab preset or configuration (default ``quanser-ip02``).
    params
        Nominal parameters (default: the paper's table).
    runs, duration
        Override the preset's protocol (``None``: keep them).
    iterations
        Bisection steps on the tap knob (0 to 60 deg, log1p scale).
    weights
        Name -> ``(Q, R)`` recorded with LQR candidates.

    Returns
    -------
    list of TapCandidate
        In the order given.
    """
    if not controllers:
        raise PendulabError("tap lqr: give at least one controller")
    iterations = check_integer("tap lqr", "iterations", iterations, low=1, high=30)
    cfg = _protocol(config, runs, duration)
    nominal = Params() if params is None else params
    names, ctrls = list(controllers), list(controllers.values())
    base = lab_base(cfg, nominal, initial_states(cfg), ctrls)
    knob = select_knobs(cfg, ["tap"])[0]
    widths: dict = {}
    n = cfg.protocol.runs
    nominal_ok = lab_successes(base, [lab_point(base, i) for i in range(len(ctrls))], widths)
    res = bisect_lockstep(
        [knob] * len(ctrls),
        lambda pts: lab_successes(base, [lab_point(base, i, tap_deg=v) for i, v in pts], widths),
        n, lambda k, m: k < m, iterations=iterations, start_successes=nominal_ok)
    out = []
    for name, ctrl, ok, r in zip(names, ctrls, nominal_ok, res, strict=True):
        angle = 0.0 if ok < n else (r.last_ok if r.broken else r.value)
        kick = tap_velocity(math.radians(angle), nominal)
        cl = math.degrees(closed_loop_angle(ctrl, kick, nominal, cfg.plant.model)) if angle else 0.0
        Q, R = (weights or {}).get(name, (None, None))
        out.append(TapCandidate(name, float(angle), float(kick), cl,
                                float(r.value) if r.broken else math.nan, Q, R))
    return out


def _candidate_weights(center: np.ndarray, step: float, dims: Sequence[int]) -> list[np.ndarray]:
    """``log10 Q`` of the compass neighbours ``center +- step e_i``."""
    out = []
    for i in dims:
        for sign in (1.0, -1.0):
            c = center.copy()
            c[i] += sign * step
            out.append(c)
    return out


def _lqrs(logs: Sequence[np.ndarray], R: float, model: str, p: Params
          ) -> dict[str, tuple[Policy, tuple[tuple[float, ...], float]]]:
    """Name -> (policy, (Q, R)) of every design that exists (a weight set whose Riccati
    equation has no stabilising solution is dropped)."""
    out = {}
    for lq in logs:
        Q = tuple(float(f"{10.0 ** v:.6g}") for v in lq)
        try:
            out["Q=" + ",".join(f"{q:g}" for q in Q)] = (design(model, p, Q, R), (Q, R))
        except PendulabError:
            continue
    return out


def tune_tap_lqr(config: LabConfig | str = "quanser-ip02", params: Params | None = None, *,
                 start: Sequence[float] = DEFAULT_Q, R: float = DEFAULT_R,
                 step: float = 1.0, rounds: int = 6,
                 dims: Sequence[str] = DIMS, runs: int | None = None,
                 duration: float | None = None, iterations: int = 10) -> TapLQR:
    """Compass search of the LQR weights for the largest survivable tap (module docstring).

    Parameters
    ----------
    config, params, runs, duration, iterations
        As for :func:`tap_survival`.
    start, R
        The first centre's ``Q`` (default the paper's) and the fixed voltage weight.
    step
        The first step in ``log10 q`` (default a factor 10), halved when no neighbour beats
        the centre.
    rounds
        Compass rounds (each: ``2 len(dims)`` candidates, bisected together).
    dims
        The weights searched, a subset of :data:`DIMS`.

    Returns
    -------
    TapLQR
        The best weights found, the paper's LQR's survival, every candidate.
    """
    rounds = check_integer("tap lqr", "rounds", rounds, low=0, high=100)
    step = check_number("tap lqr", "step", step, low=0.0, high=3.0, low_open=True)
    R = check_number("tap lqr", "R", R, low=0.0, low_open=True)
    if not dims:
        raise PendulabError("tap lqr: dims = () is out of range: allowed a non-empty "
                            "subset of " + ", ".join(DIMS))
    idx = [DIMS.index(check_choice("tap lqr", "dims", d, DIMS)) for d in dims]
    cfg = _protocol(config, runs, duration)
    p = Params() if params is None else params
    model = cfg.plant.model
    center = np.log10(np.asarray([check_number("tap lqr", "start", q, low=0.0, low_open=True)
                                  for q in start], float))
    if center.shape != (4,):
        raise PendulabError(f"tap lqr: start has {center.size} weights, need 4 "
                            "(x, x_dot, alpha, alpha_dot)")
    paper = _lqrs([np.log10(np.asarray(DEFAULT_Q, float))], DEFAULT_R, model, p)
    first = _lqrs([center], R, model, p)
    if not first:
        raise PendulabError("tap lqr: the start weights give no stabilising LQR")
    found = _evaluate({**{"paper": next(iter(paper.values()))}, **first}, cfg, p, iterations)
    best, paper_c = found[1], found[0]
    every = list(found)
    for _ in range(rounds):
        cands = _lqrs(_candidate_weights(center, step, idx), R, model, p)
        scored = _evaluate(cands, cfg, p, iterations) if cands else []
        every += scored
        top = max(scored, key=lambda c: c.score, default=None)
        if top is not None and top.score > best.score:
            best, center = top, np.log10(np.asarray(top.Q, float))
        else:
            step /= 2.0
    pol = design(model, p, best.Q, best.R)
    return TapLQR(best.Q, best.R, tuple(float(k) for k in pol.metadata["K"]), pol, best,
                  paper_c, tuple(every))


def _evaluate(cands: Mapping[str, tuple[Policy, tuple[tuple[float, ...], float]]],
              cfg: LabConfig, p: Params, iterations: int) -> list[TapCandidate]:
    return tap_survival({k: v[0] for k, v in cands.items()}, cfg, p, iterations=iterations,
                        weights={k: v[1] for k, v in cands.items()})


@dataclass(frozen=True)
class Replay:
    """:func:`verify`'s second look. ``z`` (N+1, 4) the reference replay at the nodes;
    ``deviation`` max |z - z_opt| up to the peak and ``end_deviation`` at the horizon (the
    open-loop replay of an unstable plant drifts like ``e^(mu t)``); ``handover_*`` the
    paper's LQR (exact state, RK4 1 ms) for ``handover`` s from the replay's last state:
    peak |x| and |alpha|, and the final state's largest component."""

    z: np.ndarray = field(repr=False)
    deviation: float
    end_deviation: float
    peak_x: float
    peak_alpha: float
    handover_peak_x: float
    handover_peak_alpha: float
    handover_final: float

    def survives(self, s: BoundSettings) -> bool:
        """Within the watchdog throughout and balanced at the end (1e-3)."""
        return bool(max(self.peak_x, self.handover_peak_x) <= s.x_limit + 1e-6
                    and max(self.peak_alpha, self.handover_peak_alpha) <= s.alpha_limit + 1e-6
                    and self.handover_final <= 1e-3)


def verify(traj: TapTrajectory, handover: float = 5.0) -> Replay:
    r"""Replay ``traj.V`` (zero-order hold) from ``(0, 0, 0, kick)`` with another solver,
    diffrax's adaptive Dormand-Prince 8 (:func:`pendulab.integrators.solve_reference`,
    rtol = atol = 1e-10), then hand over to the paper's LQR (:func:`pendulab.lqr.design`)
    in :func:`pendulab.simulation.simulate` for ``handover`` s, holding the cart where the
    replay left it: the optimised sequence, integrated independently, survives and ends
    balanced."""
    s = traj.settings
    handover = check_number("verify", "handover", handover, low=0.0, high=60.0,
                            low_open=True, unit="s")
    U, T = jnp.asarray(traj.V), s.control_period

    def volts(t, z):
        return U[jnp.clip(jnp.floor(t / T + 1e-9).astype(int), 0, s.n - 1)]

    z = np.asarray(solve_reference(s.model, np.array([0.0, 0.0, 0.0, traj.kick]), traj.t,
                                   s.params, volts, rtol=1e-10, atol=1e-10))
    dev = np.max(np.abs(z - traj.z), axis=1)
    last = max(traj.peak_index, int(np.argmax(np.abs(traj.z[:, 0]))))
    # the LQR holds the cart where it stands (upright at rest is an equilibrium at every x
    # and the model does not depend on x): sending it back to the centre would first swing
    # it outward
    x_end = np.array([z[-1, 0], 0.0, 0.0, 0.0])
    ho = simulate(s.model, design(s.model, s.params), z[-1] - x_end, handover, s.params,
                  h=0.001, control_period=s.control_period, integrator="rk4",
                  voltage_limit=s.voltage_limit)
    hz = np.asarray(ho.z) + x_end
    return Replay(z, float(np.max(dev[:last + 1])), float(dev[-1]),
                  float(np.max(np.abs(z[:, 0]))), float(np.max(np.abs(z[:, 2]))),
                  float(np.max(np.abs(hz[:, 0]))), float(np.max(np.abs(hz[:, 2]))),
                  float(np.max(np.abs(hz[-1, 1:]))))


def plot_tap_trajectory(trajs: TapTrajectory | list[TapTrajectory], path,
                        labels: list[str] | None = None) -> None:
    """PNG: cart position, pendulum angle (deg) and voltage against time for each
    trajectory, with the watchdog's limits dashed red and the voltage limit; a dot marks
    the deflection problems' peak node."""
    trajs = [trajs] if isinstance(trajs, TapTrajectory) else list(trajs)
    if not trajs:
        raise PendulabError("plot_tap_trajectory: give at least one trajectory")
    labels = labels or [f"{t.problem}: kick {t.kick:.3g} rad/s" for t in trajs]
    s = trajs[0].settings
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7), sharex=True)
    for tr, lab in zip(trajs, labels, strict=True):
        line, = axes[0].plot(tr.t, tr.z[:, 0], label=lab)
        axes[1].plot(tr.t, np.degrees(tr.z[:, 2]), color=line.get_color())
        if tr.problem in _PEAK_PROBLEMS:
            # the deflection problems' peak node k*: alpha rises to it (the tap's swing)
            k = tr.peak_index
            axes[1].plot(tr.t[k], np.degrees(tr.z[k, 2]), "o", color=line.get_color(), ms=4)
        axes[2].step(tr.t[:-1], tr.V, where="post", color=line.get_color(), lw=1.0)
    draw_bounds(axes[0], s.x_limit)
    draw_bounds(axes[1], math.degrees(s.alpha_limit))
    draw_bounds(axes[2], s.voltage_limit)
    axes[0].set_ylabel("x (m)")
    axes[1].set_ylabel("alpha (deg)")
    axes[2].set_ylabel("V (V)")
    axes[2].set_xlabel("time after the tap (s)")
    axes[0].legend(fontsize=8, loc="best")
    axes[0].set_title("Tap trajectories at the bound (lab model, nominal parameters)")
    for ax in axes:
        ax.grid(alpha=0.3)
    save_figure(fig, path)
    plt.close(fig)
