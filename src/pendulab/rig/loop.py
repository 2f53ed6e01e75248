r"""The rig loop: one implementation for every backend (:mod:`pendulab.rig.backend`).

Each controller period ``k`` (``T = 1 / rate``, the backend's clock):

1. **wait** for the sample instant (the board's clock; the virtual plant's period);
2. **read** the encoders and calibrate: :math:`x = s_x q_x c_x`,
   :math:`\alpha = \pi + s_\alpha q_\alpha c_\alpha` (counts zeroed with the cart centred
   and the pendulum hanging, so upright is 0; computed as
   :math:`q_\alpha (s_\alpha c_\alpha + \pi / q_\alpha)` where a half turn is a whole
   number of counts, so the angle lies exactly on the encoder's grid);
3. **estimate** the velocities with the rig's filter
   (:func:`pendulab.sensing.velocity_filter`, :func:`~pendulab.sensing.filter_step`),
   run on every sample from the first, so it is warm when the controller engages;
4. **engage** once :math:`|\alpha|` is within ``engage_angle`` of upright (plus half an
   encoder count, the measurement's own error); until then 0 V, nothing logged;
5. **watchdog** (armed from engagement): :math:`|x| > x_{lim}` or
   :math:`|\alpha| > \alpha_{lim}` cuts the motor and ends the run; so does a
   **deadline**: on a board that keeps its clock (``backend.realtime``), a sample read
   more than ``max_hold`` periods after its tick (:meth:`~pendulab.rig.backend.Backend.
   behind`), for the board then held the last voltage longer than the rig file allows
   (reason ``deadline``, watchdog code 4; up to ``max_hold`` the late loop goes on with
   the stale sample, the board holding the voltage meanwhile, and ``rig.json`` counts
   the ``late`` samples and the worst ``behind``);
6. **policy** ``u = pi(x, x_dot, alpha, alpha_dot)`` (plus an identification
   experiment's ``e_j``, :class:`Excitation`), **clamp** to +/-``voltage_limit``,
   **write** (0 V in a dry run, at a trip, or when ``u`` is not finite), log the row.

An experiment with the pendulum hanging (:class:`Excitation`, ``mounting = "hanging"``)
engages at the first sample and arms only the cart's watchdog (the pendulum swings
freely); the track limit and the clamp hold as for balancing. A run that starts hanging
(``start = "hanging"``, a swing-up) engages at the first sample too, with the swing-up
watchdog (the cart's only: the angle is free while it swings); once the pendulum has
stayed within ``alpha_limit`` of upright (wrapped: it may have gone round) for
:data:`CATCH_HOLD`, the balance watchdog arms as well, unless ``reswing`` leaves the
angle free for good (a fall is then swung up again).

:func:`~pendulab.rig.guard.motor_guard` writes 0 V on every way out (the end, the
watchdog, an exception in the policy, Ctrl-C, SIGTERM) before the board is closed.

Before the board is armed, the filter and the policy are compiled ahead of time and
:func:`warm_up` runs them twice on representative inputs, so nothing compiles inside the
loop (the first engaged period used to hold 0 V for the seconds the policy took to
compile); ``rig.json``'s ``compiled_in_loop`` counts every XLA program the process
compiled after the board opened all the same (0 expected).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.budget import check_disk
from pendulab._internal.io import atomic_write_text
from pendulab._internal.lock import RunLock, refuse_other_runs
from pendulab._internal.validate import check_choice, check_positive
from pendulab.controllers import Policy, is_jax_controller
from pendulab.errors import PendulabError
from pendulab.models import wrap_angle
from pendulab.mpc import HostController
from pendulab.rig.backend import Backend
from pendulab.rig.config import RigConfig, calibration
from pendulab.rig.guard import Terminated, motor_guard
from pendulab.rig.hygiene import hygiene, parse_steps
from pendulab.rig.logfile import LogWriter
from pendulab.rig.marks import Marks
from pendulab.rig.timing import LoopTiming
from pendulab.safety import SafetyFilter
from pendulab.sensing import filter_rest_state, filter_step, velocity_filter, warm_filter
from pendulab.simulation import steps_in
from pendulab.telemetry import TeeLog, live_stats, open_live, parse_sink, view_limits

__all__ = ["REASONS", "TRIP_CODES", "Excitation", "Marks", "RigResult", "Terminated",
           "motor_guard", "run_rig", "warm_up"]

#: How a run ends.
REASONS = ("completed", "watchdog-x", "watchdog-alpha", "non-finite-voltage", "deadline",
           "not-engaged", "interrupted", "terminated")
#: Bytes of one log row (ten numbers as shortest repr, at most about 20 characters each).
ROW_BYTES = 220


@dataclass(frozen=True)
class RigResult:
    """How a rig run went: ``reason`` (:data:`REASONS`), ``rows`` logged, ``engaged_at``
    (s after the first sample; None: never), the engaged time ``duration`` (s), the
    ``log`` and ``summary`` files, ``dry_run``, and the loop timing measured between
    successive samples (``period_max`` s, ``period_p99`` s, ``missed``: periods over 1.5
    T; on the lockstep virtual board these measure the computer, not a clock;
    ``period_max_engaged``: the longest after engagement), ``compiled_in_loop``: XLA
    programs compiled after the board opened (0: everything the periods run was compiled
    before), and on a board that keeps its clock ``late`` (samples read one or more
    periods after their tick), ``behind_max`` (the most periods), ``max_hold`` (the rule)
    and ``board_timing`` (the board's own timing, :meth:`~pendulab.rig.clocked.ClockedBackend.
    timing`), and ``hygiene``: the steps :func:`pendulab.rig.hygiene.hygiene` applied to
    the loop's process or was refused; ``cost_*``: the loop's own work in an engaged
    period, from its sample to its voltage written (median, p99, max; s), against the
    period ``T``; ``solver``: a QP controller's counts over the run (the MPC's
    :class:`~pendulab.mpc.QPStats`: solves, failures, each failure's voltage the LQR's);
    ``live``: with a live view, its sink and the samples sent to and dropped for the viewer
    (:class:`~pendulab.telemetry.LiveSink`; the log keeps every row either way)."""

    reason: str
    rows: int
    engaged_at: float | None
    duration: float
    log: str
    summary: str
    dry_run: bool
    period_max: float
    period_p99: float
    missed: int
    compiled_in_loop: int = 0
    period_max_engaged: float = 0.0
    late: int = 0
    behind_max: int = 0
    max_hold: int | None = None
    board_timing: dict = field(default_factory=dict)
    hygiene: dict = field(default_factory=dict)
    cost_median: float = 0.0
    cost_p99: float = 0.0
    cost_max: float = 0.0
    solver: dict = field(default_factory=dict)
    live: dict = field(default_factory=dict)
    #: From hanging (``start = "hanging"``): when the balance watchdog armed (s after
    #: engagement: the pendulum held within ``alpha_limit`` for :data:`CATCH_HOLD`);
    #: None: never (or ``reswing``: it never arms).
    caught_at: float | None = None

    @property
    def survived(self) -> bool:
        """The whole duration balanced, motor never cut."""
        return self.reason == "completed"


class _Estimator:
    """Counts -> calibrated positions -> filtered velocities (one state per channel)."""

    def __init__(self, backend: Backend, rig: RigConfig) -> None:
        T = 1.0 / backend.rate
        self.filt = velocity_filter(2 * math.pi * rig.cutoff_hz, rig.damping, T)
        self.arrays = tuple(jnp.asarray(a) for a in self.filt.arrays())
        self.np_arrays = tuple(np.asarray(a, dtype=float) for a in self.filt.arrays())
        self.rest = filter_rest_state(self.filt, 1.0)
        # compiled ahead of time, before the board is armed: the same program as
        # jax.jit(filter_step) (so the lab's equality holds), at half the dispatch cost
        self.step = jax.jit(filter_step).lower(
            np.zeros((2, *np.shape(self.rest))), np.zeros(2), *self.np_arrays).compile()
        cal = calibration(rig, backend.resolutions)
        self.scale = np.array(cal.scale)
        self.half_turn = cal.half_turn
        self.w: Any = None
        if backend.approach is not None:
            pos, vel, n_hist, q = backend.approach
            self.w = warm_filter(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(q),
                                 jnp.asarray(self.rest), self.arrays, n_hist, T)[0]

    def __call__(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions (x, alpha), velocity estimates (x_dot, alpha_dot))."""
        if self.half_turn is None:
            y = self.scale * counts + np.array([0.0, math.pi])
        else:
            signs = np.sign(self.scale)
            y = np.abs(self.scale) * (signs * counts + np.array([0.0, self.half_turn]))
        if self.w is None:
            self.w = y[:, None] * self.rest[None]
        self.w, v = self.step(self.w, y, *self.np_arrays)
        return y, np.asarray(v)


_COMPILES = [0]


def _count_compiles(event: str, _seconds: float, **_kwargs: Any) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_compiles)


def _compiled() -> int:
    """XLA programs this process has compiled so far (any function: JAX reports each)."""
    return _COMPILES[0]


def warm_up(act: Callable[[np.ndarray], float], est: _Estimator) -> None:
    """Run every function of a period on representative inputs before the board is
    armed, three times; refuse to arm where the last round still compiles.

    The first call of a jitted function compiles it: in the first engaged period that
    was seconds of 0 V right after the pendulum was let go (issue 25). The estimator's
    state is not touched (the filter runs on a copy of the shape it will have)."""
    y = np.zeros(2)
    # the state the loop starts from (a NumPy array, or the approach's JAX array), then
    # the step's own output, as every period after the first passes it
    w = y[:, None] * est.rest[None] if est.w is None else est.w
    for round_ in range(3):
        before = _compiled()
        w, v = est.step(w, y, *est.np_arrays)
        v = np.asarray(v)
        u = act(np.array([y[0], v[0], y[1], v[1]]))
        if round_ == 2 and _compiled() != before:
            raise PendulabError("rig: the period's functions still compile after the warm-up "
                                "(the policy's input or output changes type between "
                                "calls): the board is not armed")
        if not math.isfinite(u):
            raise PendulabError(f"rig: the policy gives {u} V at the upright rest state: "
                                "the board is not armed")


def _solver_counts(policy: Any) -> dict | None:
    """A QP controller's counts now (None: the controller has no solver)."""
    stats = getattr(policy, "stats", None)
    return None if stats is None else asdict(stats)


def _solver_delta(policy: Any, before: dict | None) -> dict:
    """The counts since ``before`` (the maximum iterations: the run's own where it grew)."""
    now = _solver_counts(policy)
    if now is None or before is None:
        return {}
    out = {k: now[k] - before[k] for k in now if k != "max_iterations"}
    out["max_iterations"] = now["max_iterations"]
    return out


def _policy_fn(policy: Callable) -> Callable[[np.ndarray], float]:
    """The policy as state (4,) -> volts: a :class:`Policy` or a safety filter compiled
    ahead of time (the program ``jax.jit`` makes of it, the network's weights as its
    arguments), the MPC's host solve as is, else called as is."""
    if isinstance(policy, Policy | SafetyFilter) or is_jax_controller(policy):
        # compiled once, as the lab's kernel has it (the swing-up law op by op would be
        # a millisecond of dispatch per period, and round differently)
        compiled = jax.jit(lambda p, s: p(s)).lower(policy, np.zeros(4)).compile()
        return lambda s: float(compiled(policy, s))
    if isinstance(policy, HostController):
        # the MPC's QP on NumPy, warm-started from the period before (no JAX round trip)
        return policy.scalar
    return lambda s: float(np.asarray(policy(jnp.asarray(s))).reshape(()))


@dataclass(frozen=True)
class Excitation:
    """An identification experiment on the rig (:mod:`pendulab.virtual_lab.excite`):
    ``volts[j]`` added to the controller's output at engaged sample ``j`` (0 past its
    end), the ``mounting`` (``hanging``: engaged from the first sample, the pendulum
    watchdog off) and a description for the log's notes."""

    volts: np.ndarray
    mounting: str = "upright"
    description: str = ""


#: From hanging: how long the pendulum stays within ``alpha_limit`` before the balance
#: watchdog arms (s; the virtual lab's "balanced at the end" window).
CATCH_HOLD = 1.0


#: The log's ``watchdog`` code of each way a run is cut (0: armed, quiet).
TRIP_CODES = {"watchdog-x": 1, "watchdog-alpha": 2, "non-finite-voltage": 3, "deadline": 4}


def _loop(backend: Backend, rig: RigConfig, act: Callable, est: _Estimator, log: LogWriter,
          n: int, dry_run: bool, state: dict, timing: LoopTiming, marks: Marks,
          excitation: Excitation | None = None) -> None:
    """The periods (module docstring) until the duration, a trip or a timeout."""
    T = 1.0 / backend.rate
    engage = calibration(rig, backend.resolutions).engage
    hanging = excitation is not None and excitation.mounting == "hanging"
    swing = state.get("start") == "hanging"
    extra = np.zeros(0) if excitation is None else np.asarray(excitation.volts, float)
    alpha_limit = math.inf if hanging or swing else rig.alpha_limit
    catch_n, held = steps_in(CATCH_HOLD, T), 0
    if hanging or swing:
        state["engaged_k"] = timing.engaged = 0
    state["compiled"] = _compiled()      # the board is open: nothing may compile now
    k = 0
    while True:
        backend.wait()
        period = timing.tick(backend.paused() if hasattr(backend, "paused") else 0.0)
        lag = backend.behind() if backend.realtime else 0
        y, v = est(backend.read())
        if state["engaged_k"] is None:
            if abs(y[1]) <= engage:
                state["engaged_k"] = timing.engaged = k
            elif k * T >= rig.engage_timeout:
                state["reason"] = "not-engaged"
                return
            else:
                backend.write(0.0)
                timing.behind(lag)
                k += 1
                continue
        j = k - state["engaged_k"]
        angle = wrap_angle(y[1]) if swing else y[1]
        if swing and alpha_limit == math.inf and not state.get("reswing"):
            held = held + 1 if abs(angle) <= rig.alpha_limit else 0
            if held >= catch_n:          # caught: from now on the balance watchdog too
                alpha_limit, state["caught_k"] = rig.alpha_limit, j
        u = act(np.array([y[0], v[0], y[1], v[1]]))
        if j < len(extra):
            u = u + float(extra[j])
        if backend.realtime:           # again: a policy that overran is late by now
            lag = max(lag, backend.behind())
        timing.behind(lag)
        trip = ("deadline" if lag > rig.max_hold else
                "watchdog-x" if abs(y[0]) > rig.x_limit else
                "watchdog-alpha" if abs(angle) > alpha_limit else None)
        if trip is None and not math.isfinite(u):
            trip = "non-finite-voltage"
        V = 0.0 if (trip or dry_run) else min(max(u, -rig.voltage_limit), rig.voltage_limit)
        backend.write(V)
        timing.wrote()
        mark, scheduled = marks.at(j)
        if scheduled and backend.approach is None:  # a real rig: the operator's cue
            print(f"pendulab rig: tap now (t = {j * T:.2f} s)", file=sys.stderr, flush=True)
        log.append(j / backend.rate, y[0], y[1], V, v[0], v[1], u if math.isfinite(u) else 0.0,
                   TRIP_CODES.get(trip, 0), period, mark)
        state["rows"] = j + 1
        if trip is not None or j + 1 >= n:
            state["reason"] = trip or "completed"
            return
        k += 1


def run_rig(policy: Callable, backend: Backend, rig: RigConfig, out: str | Path, *,
            duration: float, dry_run: bool = False, notes: str = "",
            taps: Sequence[float] = (), keys: bool = False,
            excitation: Excitation | None = None,
            realtime: str | Sequence[str] | None = (),
            live: str | None = None, start: str = "upright",
            reswing: bool = False) -> RigResult:
    """Run ``policy`` on ``backend`` for ``duration`` seconds after engagement.

    Parameters
    ----------
    policy
        A :class:`~pendulab.controllers.Policy` (or any callable state (4,) -> volts),
        evaluated on ``(x, x_dot_est, alpha, alpha_dot_est)`` once per period.
    backend
        The rig (:func:`pendulab.rig.backend.open_backend`), not yet opened.
    rig
        The rig file (limits, engage angle, filter, signs).
    out
        Folder for ``rig.csv`` (``pendulab.log/1``, written as the run goes) and
        ``rig.json`` (this result).
    duration
        Seconds of balancing after engagement (s).
    dry_run
        Read and compute everything, write 0 V.
    notes
        Appended to the log's notes.
    taps, keys
        Tap times (s after engagement) marked in the log's ``mark`` column (and announced
        on a real board), and whether the operator's Enter marks a sample (:class:`Marks`).
    excitation
        An identification experiment (:class:`Excitation`): its volts added to the
        policy's output, its mounting in the log (hanging: engaged at once, the pendulum
        watchdog off).
    realtime
        The process-hygiene steps that need a permission (:func:`pendulab.rig.hygiene.
        parse_steps`: ``affinity``, ``fifo``, ``mlock`` or ``all``; read the hazard in
        :mod:`pendulab.rig.hygiene` first); each is reported in ``rig.json``, applied or
        refused. The garbage collector is paused in any case.
    live
        Stream every sample to a live view (:func:`pendulab.telemetry.parse_sink`:
        ``spawn``, a viewer URL or ``FILE.rrd``), from a process of its own that the loop
        never waits for (:mod:`pendulab.telemetry`); started before the board is armed.
    start, reswing
        ``upright`` (engaged once the pendulum is raised within ``engage_angle``) or
        ``hanging`` (a swing-up: engaged at once, the balance watchdog armed after the
        catch, or never with ``reswing``; module docstring).

    Returns
    -------
    RigResult
        Ctrl-C and SIGTERM end the run with reason ``interrupted`` / ``terminated``;
        any other exception propagates, after 0 V was written and the log closed.
    """
    duration = check_positive("rig", "duration", duration, "s")
    check_choice("rig", "start", start, ("upright", "hanging"))
    if start == "hanging" and excitation is not None:
        raise PendulabError("rig: start = 'hanging' is a swing-up; an identification "
                            "experiment has its own mounting (not both)")
    realtime = parse_steps(realtime)
    if live is not None:
        live = parse_sink(live, "live", "rig")
    if not callable(policy):
        raise PendulabError(f"rig: policy: expected a Policy or a callable state (4,) -> "
                            f"volts, got {type(policy).__name__}")
    if not isinstance(rig, RigConfig):
        raise PendulabError(f"rig: rig: expected a RigConfig (pendulab.rig.load_rig), got "
                            f"{type(rig).__name__}")
    out = Path(out)
    refuse_other_runs(out, "rig: --out", "the rig run")
    out.mkdir(parents=True, exist_ok=True)
    T = 1.0 / backend.rate
    n = steps_in(duration, T)
    # exact encoders (a virtual ideal board, resolution 0) have no resolution to state
    meta = {**{f"{c}_resolution": q for c, q in zip(("x", "alpha"), backend.resolutions,
                                                   strict=True) if q > 0},
            "rate_hz": backend.rate,
            "mounting": "upright" if excitation is None else excitation.mounting,
            "voltage_delay": backend.voltage_delay,
            "notes": f"pendulab rig on {backend.name}" + (" (dry run: 0 V written)"
                                                          if dry_run else "")
            + (f"; {excitation.description}" if excitation and excitation.description
               else "") + ("; started hanging (a swing-up)" if start == "hanging" else "")
            + (f"; {notes}" if notes else "")}
    state: dict[str, Any] = {"engaged_k": None, "rows": 0, "reason": "error",
                             "compiled": None, "start": start, "reswing": reswing}
    timing = LoopTiming()
    act = _policy_fn(policy)
    est = _Estimator(backend, rig)
    warm_up(act, est)               # before the board is armed: nothing compiles after
    state["solver"], state["policy"] = _solver_counts(policy), policy
    log_path, summary = out / "rig.csv", out / "rig.json"
    # the log's rows before the board is armed: a disk that cannot hold them is refused
    # now, not when it fills in the middle of a balance
    check_disk("rig", "--duration", duration, ROW_BYTES * n + 8192, out,
               "shorten --duration or free disk space")
    # two runs on one folder would interleave rig.csv
    limits = view_limits(rig.x_limit, rig.alpha_limit, start == "hanging" or (
        excitation is not None and excitation.mounting == "hanging"))
    with RunLock(out, "rig run"), open_live(live, f"pendulab rig {out.name}", limits) as sink, \
            hygiene(realtime) as report:
        state["hygiene"], state["live"] = report, sink
        return _run_locked(backend, rig, act, est, log_path, summary, meta, n, dry_run,
                           state, timing, Marks(taps, T, keys), excitation)


def _run_locked(backend: Backend, rig: RigConfig, act: Callable, est: _Estimator,
                log_path: Path, summary: Path, meta: dict, n: int, dry_run: bool,
                state: dict, timing: LoopTiming, marks: Marks,
                excitation: Excitation | None) -> RigResult:
    T = 1.0 / backend.rate
    failed = False
    try:
        with LogWriter(log_path, meta) as log, motor_guard(backend):
            sink = state.get("live")
            _loop(backend, rig, act, est, log if sink is None else TeeLog(log, sink), n,
                  dry_run, state, timing, marks, excitation)
    except KeyboardInterrupt:
        state["reason"] = "interrupted"
    except Terminated:
        state["reason"] = "terminated"
    except BaseException:
        failed = True
        raise
    finally:
        pmax, p99, missed, p_engaged = timing.stats(T)
        k_e = state["engaged_k"]
        clocked = bool(backend.realtime)
        board = backend.timing() if hasattr(backend, "timing") else {}
        result = RigResult(state["reason"], state["rows"], None if k_e is None else k_e * T,
                           state["rows"] * T, str(log_path), str(summary), dry_run, pmax,
                           p99, missed, 0 if state["compiled"] is None
                           else _compiled() - state["compiled"], p_engaged, timing.late,
                           timing.behind_max, rig.max_hold if clocked else None, board,
                           dict(state.get("hygiene", {})), *timing.cost(),
                           _solver_delta(state.get("policy"), state.get("solver")),
                           live_stats(state.get("live")),
                           None if state.get("caught_k") is None else state["caught_k"] * T)
        try:
            atomic_write_text(summary, json.dumps({"board": backend.name, **asdict(result)},
                                                  indent=2) + "\n")
        except OSError:
            if not failed:       # else the error that ended the run (rig.csv) is the one
                raise
    return result
