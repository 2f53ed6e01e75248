r"""The virtual lab: a sim-to-real stress harness and the paper's lab protocol.

The paper's decisive evidence is five runs of each controller on the physical rig
(section 3.3 and the appendix). :func:`run_lab` is the closest honest stand-in: it runs a
controller on a plant that differs from the training simulation the way a real rig does,
each difference switchable (:mod:`pendulab.virtual_lab.config`, ``docs/virtual-lab.md``).

One controller period ``k`` (``t_k = k T``, ``T = 1 / rate``) of the compiled loop:

1. **tap**: a tap due in ``(t_{k-1}, t_k]`` adds its ``alpha_dot`` impulse;
2. **sample** the true state: encoder positions ``y = q round((pos + noise) / q)``;
3. **estimate** velocities: the rig's filter ``H(s) = wc^2 s / (s^2 + 2 zeta wc s + wc^2)``
   discretised at ``T``, a backward difference, or the exact velocities;
4. **watchdog** on the measured ``y``: ``|x| > x_limit`` or ``|alpha| > alpha_limit``
   stops the run at ``t_k`` (the motor is cut: V = 0 from then on, the record ends);
5. **controller** ``u_k = policy(y_x, v_x, y_alpha, v_alpha)``, through a FIFO of
   ``delay`` samples (``V`` applied at ``k`` is ``u_{k - delay}``; 0 V before engagement),
   DAC quantization and the +/-``voltage_limit`` saturation, zero-order hold;
6. **plant**: ``T / h`` steps of the registered integrator on the registered model (the
   same function as training and :func:`pendulab.simulation.simulate`) with the true
   parameters; Coulomb friction enters as its equivalent voltage; the cart hitting
   a track end (``|x| >= track_limit``, true state) or a non-finite state stops the run.

The whole run is one jit-compiled ``jax.lax.scan`` over controller periods with an inner
scan over plant steps, vmapped over runs: five 40 s runs at 1 kHz take a fraction of a
second after compilation. Before ``t = 0`` the hand brings the pendulum in (protocol
``start``): the estimator sees ``history`` seconds of the linear approach to ``z0``, the
controller is engaged at ``t = 0``.

Run ``i`` of a protocol with seed ``s`` draws its initial state, true parameters and noise
from ``fold_in(PRNGKey(s), i)``: the same for every controller (paired comparison), and
independent of how many runs there are. The ``ideal`` preset (semi-implicit Euler,
``h = T = 0.01`` s, exact state, no delay, no quantization) reproduces
:func:`pendulab.simulation.simulate` to rounding (a test checks it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab.controllers import Policy, saturate
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import Model, get_model
from pendulab.params import PARAMETERS, Params, stack
from pendulab.simulation import simulate
from pendulab.stats import clopper_pearson
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.sensors import (
    filter_rest_state,
    filter_step,
    quantize,
    tap_velocity,
    velocity_filter,
    with_coulomb_friction,
)

__all__ = [
    "REASONS",
    "SWEEP_KNOBS",
    "LabRun",
    "RunMetrics",
    "SweepResult",
    "closed_loop_tap_velocity",
    "initial_states",
    "run_lab",
    "run_metrics",
    "run_protocol",
    "sweep",
    "sweep_config",
    "tap_impulses",
    "tap_velocities",
    "true_params",
]

#: Why a run stopped, by status code (0: it survived the whole duration).
REASONS: dict[int, str] = {0: "", 1: "watchdog x", 2: "watchdog alpha", 3: "track end",
                           4: "diverged"}


# -- per-run inputs ------------------------------------------------------------------------
def _run_keys(seed: int, runs: int) -> list[jax.Array]:
    base = jax.random.PRNGKey(seed)
    return [jax.random.split(jax.random.fold_in(base, i), 3) for i in range(runs)]


def initial_states(cfg: LabConfig, seed: int | None = None) -> np.ndarray:
    """Initial states ``(runs, 4)`` at engagement.

    ``near-upright``: uniform in the box of half-widths ``initial_box``. ``hand-raise``: the
    cart at rest at ``x ~ U(-box_x, box_x)``, the pendulum let go at ``|alpha| =
    engage_angle`` on a random side, still moving toward upright at ``raise_speed`` times
    ``U(0.5, 1.5)`` (the end of a slow raise by hand).
    """
    pr = cfg.protocol
    seed = pr.seed if seed is None else seed
    box = np.asarray(pr.initial_box)
    out = []
    for k_init, _, _ in _run_keys(seed, pr.runs):
        u = np.asarray(jax.random.uniform(k_init, (6,), minval=-1.0, maxval=1.0))
        if pr.start == "near-upright":
            out.append(box * u[:4])
        else:
            side = 1.0 if u[4] >= 0 else -1.0
            speed = pr.raise_speed * (1.0 + 0.5 * u[5])
            out.append([box[0] * u[0], 0.0, side * pr.engage_angle, -side * speed])
    return np.asarray(out, dtype=float)


def true_params(cfg: LabConfig, nominal: Params | None = None,
                seed: int | None = None) -> Params:
    """The runs' true parameters, batched ``(runs,)``:
    ``p = p_nominal (1 + offset + spread u)``, ``u ~ U(-1, 1)`` per run and parameter."""
    pl, pr = cfg.plant, cfg.protocol
    nominal = Params() if nominal is None else nominal
    if nominal.batch_shape != ():
        raise PendulabError("virtual lab: the nominal parameters must be one set, got batch "
                            f"shape {nominal.batch_shape}")
    seed = pr.seed if seed is None else seed
    sets = []
    for _, k_par, _ in _run_keys(seed, pr.runs):
        u = np.asarray(jax.random.uniform(k_par, (len(PARAMETERS),), minval=-1.0, maxval=1.0))
        values = {}
        for i, spec in enumerate(PARAMETERS):
            factor = 1.0 + pl.param_offset.get(spec.name, 0.0)
            factor += pl.param_spread.get(spec.name, 0.0) * u[i]
            nom = float(getattr(nominal, spec.name))
            values[spec.name] = nom if factor == 1.0 else nom * factor
        sets.append(Params(**values))
    return stack(sets)


#: Seconds after a tap within which the closed-loop calibration looks for the peak.
CALIBRATION_WINDOW = 2.0


def closed_loop_tap_velocity(controller: Policy, angle: float, p: Params,
                             model: str | Model = "lab") -> float:
    """The alpha_dot jump after which ``controller``, in the training simulation
    (:func:`pendulab.simulation.simulate`: nominal ``model``, semi-implicit Euler at 100 Hz,
    exact state) from upright at rest, lets the pendulum reach ``angle`` (signed) within
    :data:`CALIBRATION_WINDOW` s: the tap an experimenter gives to see that deflection.

    Solved on a grid: 33 geometric candidates from 1/16 to 4096 times the energy
    calibration (:func:`tap_velocity`) bracket it, three rounds of 33 linear candidates
    narrow it (relative resolution ~3e-5); the peak grows with the jump.
    """
    sign, target = math.copysign(1.0, angle), abs(angle)
    energy = abs(tap_velocity(angle, p))

    def peaks(w: np.ndarray) -> np.ndarray:
        z0 = np.zeros((len(w), 4))
        z0[:, 3] = sign * w
        tr = simulate(model, controller, z0, CALIBRATION_WINDOW, p, check_finite=False)
        pk = np.max(np.where(np.isfinite(tr.z[..., 2]), sign * tr.z[..., 2], np.inf), axis=1)
        return pk

    if peaks(np.zeros(1))[0] >= target:
        raise PendulabError(f"tap calibration: the controller lets the pendulum reach "
                            f"{math.degrees(target):.3g} deg without any tap (it does not hold "
                            "the upright pendulum at rest in the training simulation); use "
                            "[protocol] tap_calibration = \"energy\"")
    grid = energy * np.geomspace(1 / 16, 4096, 33)
    pk = peaks(grid)
    k = int(np.argmax(pk >= target))
    if pk[k] < target:
        raise PendulabError(f"tap calibration: no alpha_dot jump up to {grid[-1]:.3g} rad/s "
                            f"deflects the pendulum by {math.degrees(target):.3g} deg")
    lo, hi = (0.0 if k == 0 else grid[k - 1]), grid[k]
    for _ in range(3):
        grid = np.linspace(lo, hi, 33)
        pk = peaks(grid)
        k = int(np.argmax(pk >= target))
        lo, hi = grid[max(k - 1, 0)], grid[k]
    return sign * float(hi)


def tap_velocities(cfg: LabConfig, nominal: Params, controller: Policy | None = None
                   ) -> tuple[float, ...]:
    """The alpha_dot jump of every tap (rad/s), calibrated with the nominal parameters (a
    tap is the same push whatever the run's true parameters): by energy
    (:func:`tap_velocity`, the same for every controller) or, with ``tap_calibration =
    "closed-loop"``, per controller (:func:`closed_loop_tap_velocity`)."""
    pr = cfg.protocol
    if pr.tap_calibration == "energy":
        return tuple(tap_velocity(tap.angle, nominal) for tap in pr.taps)
    if controller is None:
        raise PendulabError("tap calibration: closed-loop needs the controller")
    return tuple(closed_loop_tap_velocity(controller, tap.angle, nominal, cfg.plant.model)
                 for tap in pr.taps)


def tap_impulses(cfg: LabConfig, kicks: Sequence[float]) -> np.ndarray:
    """``(n_samples,)`` alpha_dot jumps: tap ``i`` adds ``kicks[i]`` at the first controller
    sample at or after its time, just before the encoders are read (so with exact state
    the controller reacts at once, as in the calibration simulation)."""
    out = np.zeros(cfg.n_samples)
    for tap, kick in zip(cfg.protocol.taps, kicks, strict=True):
        out[min(math.ceil(tap.time / cfg.period - 1e-9), cfg.n_samples - 1)] += kick
    return out


# -- the compiled loop -------------------------------------------------------------------------
@dataclass(frozen=True)
class _Static:
    """Everything that changes the compiled program (shapes, branches)."""

    model: Model
    integrator: str
    h: float
    T: float
    substeps: int
    n: int
    n_hist: int
    delay: int
    velocity: str
    friction: bool


def _kernel_one(controller, shared, params, z0, key, *, s: _Static):
    """One run: returns the per-sample record and the final status and failure time."""
    step = get_integrator(s.integrator)
    A, B, C, D = shared["filter"]
    q, lim = shared["q"], shared["watchdog"]
    pos0, vel0 = jnp.stack([z0[0], z0[2]]), jnp.stack([z0[1], z0[3]])

    # The approach before engagement: the estimator sees the hand's linear motion to z0.
    ts = -(s.n_hist - jnp.arange(s.n_hist)) * s.T
    y_hist = quantize(pos0[None, :] + vel0[None, :] * ts[:, None], q)
    y_first = y_hist[0] if s.n_hist else quantize(pos0, q)
    w0 = y_first[:, None] * shared["rest"][None, :]
    w0 = jax.lax.scan(lambda w, y: (filter_step(w, y, A, B, C, D)[0], None), w0, y_hist)[0]
    y_prev0 = y_hist[-1] if s.n_hist else y_first
    noise = jax.random.normal(key, (s.n, 2)) * shared["noise"]

    def plant_step(c, xs):
        z, status, fail_t = c
        j, V = xs
        alive = status == 0
        z_new = step(s.model, z, V, params, s.h)
        finite = jnp.all(jnp.isfinite(jnp.stack(z_new)))
        hit = jnp.abs(z_new[0]) >= shared["track"]
        stop = alive & (~finite | hit)
        status = jnp.where(alive & ~finite, 4, jnp.where(alive & hit, 3, status))
        fail_t = jnp.where(stop, (j + 1) * s.h, fail_t)
        keep = alive & finite
        z = tuple(jnp.where(keep, a, b) for a, b in zip(z_new, z, strict=True))
        return (z, status, fail_t), None

    def period(c, xs):
        z, w, y_prev, buf, status, fail_t = c
        k, nz, kick = xs
        z = (z[0], z[1], z[2], z[3] + jnp.where(status == 0, kick, 0.0))
        y = quantize(jnp.stack([z[0], z[2]]) + nz, q)
        if s.velocity == "filter":
            w, v = filter_step(w, y, A, B, C, D)
        elif s.velocity == "difference":
            v = (y - y_prev) / s.T
        else:
            v = jnp.stack([z[1], z[3]])
        alive = status == 0
        trip_x, trip_a = jnp.abs(y[0]) > lim[0], jnp.abs(y[1]) > lim[1]
        status = jnp.where(alive & trip_x, 1, jnp.where(alive & trip_a, 2, status))
        fail_t = jnp.where(alive & (trip_x | trip_a), k * s.T, fail_t)
        u = controller(jnp.stack([y[0], v[0], y[1], v[1]]))
        if s.delay:
            V_out, buf = buf[0], jnp.concatenate([buf[1:], u[None]])
        else:
            V_out = u
        engaged = status == 0
        V = jnp.where(engaged, saturate(quantize(V_out, shared["dac"]), shared["vlim"]), 0.0)
        V_in = (V, shared["coulomb"], shared["smoothing"]) if s.friction else V
        js = k * s.substeps + jnp.arange(s.substeps)
        (z_next, status, fail_t), _ = jax.lax.scan(
            plant_step, (z, status, fail_t),
            (js, jax.tree.map(lambda a: jnp.broadcast_to(a, (s.substeps,)), V_in)))
        record = (jnp.stack(z), y, v, u, V, engaged)
        return (z_next, w, y, buf, status, fail_t), record

    carry0 = (tuple(z0[i] for i in range(4)), w0, y_prev0, jnp.zeros(s.delay),
              jnp.asarray(0), jnp.asarray(jnp.nan))
    (_, _, _, _, status, fail_t), rec = jax.lax.scan(
        period, carry0, (jnp.arange(s.n), noise, shared["kicks"]))
    return rec, status, fail_t


@partial(jax.jit, static_argnames=("s",))
def _kernel(controller, shared, params, z0, keys, *, s: _Static):
    one = partial(_kernel_one, controller, shared, s=s)
    return jax.vmap(one)(params, z0, keys)


# -- results -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunMetrics:
    """One run's metrics (see ``docs/virtual-lab.md``). Times in s, angles in rad; NaN
    means "does not apply" (``fail_time`` of a survivor, the recovery of a tap the
    pendulum did not recover from or that came after the failure)."""

    run: int
    survived: bool
    fail_time: float
    reason: str
    rms_x: float
    max_abs_x: float
    max_abs_alpha: float
    rms_voltage: float
    voltage_tv_per_s: float
    saturated_fraction: float
    tap_peaks: tuple[float, ...]
    tap_recoveries: tuple[float, ...]


@dataclass(frozen=True)
class LabRun:
    """All runs of one controller. Arrays have a leading axis of runs and one row per
    controller sample ``t[k] = k T``: true state ``z``, measured positions ``y`` (x, alpha),
    estimated velocities ``v`` (x_dot, alpha_dot), controller output ``V_cmd`` and applied
    voltage ``V`` (after delay, DAC and saturation; held over ``[t_k, t_{k+1})``), and
    ``active`` (False from the sample where the run stopped). ``kicks``: the alpha_dot jump
    of each tap (rad/s)."""

    name: str
    config: LabConfig
    params: Params
    true_params: Params
    t: np.ndarray
    z0: np.ndarray
    z: np.ndarray
    y: np.ndarray
    v: np.ndarray
    V_cmd: np.ndarray
    V: np.ndarray
    active: np.ndarray
    status: np.ndarray
    fail_time: np.ndarray
    kicks: tuple[float, ...]
    metrics: tuple[RunMetrics, ...]

    @property
    def survived(self) -> int:
        return sum(m.survived for m in self.metrics)

    def rows(self, i: int) -> int:
        """Samples recorded for run ``i``: up to and including the one where it stopped."""
        act = self.active[i]
        return len(act) if act.all() else int(np.argmin(act)) + 1


def _shared_inputs(cfg: LabConfig, kicks: Sequence[float]) -> dict[str, Any]:
    se, sa = cfg.sensors, cfg.safety
    filt = velocity_filter(2 * math.pi * se.filter_cutoff_hz, se.filter_damping, cfg.period,
                           se.filter_method)
    off = math.inf
    return {
        "filter": tuple(jnp.asarray(a) for a in filt.arrays()),
        "rest": jnp.asarray(filter_rest_state(filt, 1.0)),
        "q": jnp.asarray([se.x_resolution, se.alpha_resolution]),
        "noise": jnp.asarray([se.x_noise, se.alpha_noise]),
        "watchdog": jnp.asarray([sa.x_limit, sa.alpha_limit] if sa.watchdog else [off, off]),
        "track": jnp.asarray(sa.track_limit),
        "dac": jnp.asarray(cfg.actuator.dac_resolution),
        "vlim": jnp.asarray(cfg.actuator.voltage_limit),
        "coulomb": jnp.asarray(cfg.plant.coulomb_friction),
        "smoothing": jnp.asarray(cfg.plant.friction_smoothing),
        "kicks": jnp.asarray(tap_impulses(cfg, kicks)),
    }


def _check_friction_step(cfg: LabConfig, p: Params) -> None:
    """Coulomb friction's tanh band is stiff: ``F_c / (v_eps m)`` (1/s) times ``h`` must stay
    well inside the integrator's stability region (RK4: 2.8 on the real axis)."""
    pl = cfg.plant
    if pl.coulomb_friction == 0:
        return
    D0 = (4 * p.m_c + p.m_p) * p.r_mp**2 + 4 * p.J_m * p.K_g**2
    m_eff = float(np.min(D0 / (4 * p.r_mp**2)))  # cart + reflected motor inertia
    stiff = pl.h * pl.coulomb_friction / (pl.friction_smoothing * m_eff)
    if stiff > 1.0:
        raise PendulabError(f"[plant] friction_smoothing = {pl.friction_smoothing:g} m/s is "
                            f"too sharp for h = {pl.h:g} s: h F_c / (v_eps m) = {stiff:.3g} "
                            f"must be <= 1; allowed friction_smoothing >= "
                            f"{pl.h * pl.coulomb_friction / m_eff:.3g} m/s")


def run_lab(controller: Policy, config: LabConfig | str = "quanser-ip02",
            params: Params | None = None, *, name: str = "controller",
            z0: Any = None) -> LabRun:
    """Run the protocol of ``config`` (a preset name, a TOML path or a :class:`LabConfig`)
    with one controller. ``params`` are the nominal parameters (default: the paper's
    table); ``z0`` ``(runs, 4)`` overrides the drawn initial states."""
    if not isinstance(controller, Policy):
        raise PendulabError(f"virtual lab: the controller must be a Policy, got "
                            f"{type(controller).__name__}")
    cfg = load_config(config)
    nominal = Params() if params is None else params
    pr = cfg.protocol
    p_true = true_params(cfg, nominal)
    _check_friction_step(cfg, p_true)
    if z0 is None:
        z0 = initial_states(cfg)
    z0 = np.asarray(z0, dtype=float)
    if z0.shape != (pr.runs, 4) or not np.all(np.isfinite(z0)):
        raise PendulabError(f"virtual lab: z0 must be finite with shape ({pr.runs}, 4) "
                            f"(runs, state), got shape {z0.shape}")
    model = get_model(cfg.plant.model)
    friction = cfg.plant.coulomb_friction > 0
    s = _Static(with_coulomb_friction(model) if friction else model, cfg.plant.integrator,
                cfg.plant.h, cfg.period, cfg.substeps, cfg.n_samples,
                round(pr.history * cfg.loop.rate), cfg.loop.delay, cfg.sensors.velocity,
                friction)
    keys = jnp.stack([k[2] for k in _run_keys(pr.seed, pr.runs)])
    kicks = tap_velocities(cfg, nominal, controller)
    rec, status, fail_t = _kernel(controller, _shared_inputs(cfg, kicks), p_true,
                                  jnp.asarray(z0), keys, s=s)
    z, y, v, V_cmd, V, active = (np.asarray(a) for a in rec)
    t = np.arange(cfg.n_samples) * cfg.period
    status, fail_t = np.asarray(status), np.asarray(fail_t, dtype=float)
    metrics = tuple(run_metrics(cfg, i, t, z[i], V[i], active[i], int(status[i]),
                                float(fail_t[i])) for i in range(pr.runs))
    return LabRun(name, cfg, nominal, p_true, t, z0, z, y, v, V_cmd, V, active, status,
                  fail_t, kicks, metrics)


def run_protocol(controllers: Mapping[str, Policy], config: LabConfig | str = "quanser-ip02",
                 params: Params | None = None) -> dict[str, LabRun]:
    """:func:`run_lab` for every controller, on the same runs (initial states, true
    parameters, noise)."""
    if not controllers:
        raise PendulabError("virtual lab: give at least one controller")
    cfg = load_config(config)
    return {name: run_lab(c, cfg, params, name=name) for name, c in controllers.items()}


# -- metrics -------------------------------------------------------------------------------------
def _recovery(t: np.ndarray, alpha: np.ndarray, lo: int, hi: int, sign: float,
              band: float, hold: int, peak_len: int) -> tuple[float, float]:
    """(peak deflection in the tap's direction, recovery time) for a tap at sample ``lo``
    whose window ends at ``hi`` (the next tap, the stop or the end).

    Peak: ``max sign * alpha`` over the first ``peak_len`` samples of the window (the
    swing-out; later drift is not the tap's). Recovery: from the tap to the first sample
    at or after the peak from which ``|alpha| <= band`` holds for ``hold`` more samples,
    all inside the window; NaN if there is none."""
    seg = alpha[lo:hi]
    if seg.size == 0:
        return math.nan, math.nan
    k_peak = int(np.argmax(sign * seg[:peak_len]))
    ok = np.abs(seg) <= band
    run = np.zeros(len(ok) + 1, dtype=np.int64)  # run[k]: length of the run of ok from k
    for k in range(len(ok) - 1, -1, -1):
        run[k] = run[k + 1] + 1 if ok[k] else 0
    good = np.nonzero(run[k_peak:-1] > hold)[0]
    rec = math.nan if good.size == 0 else float(t[lo + k_peak + good[0]] - t[lo])
    return float(sign * seg[k_peak]), rec


def run_metrics(cfg: LabConfig, run: int, t: np.ndarray, z: np.ndarray, V: np.ndarray,
                active: np.ndarray, status: int, fail_time: float) -> RunMetrics:
    """Metrics of one run from its record (true state; ``active`` samples only).

    ``rms_x = sqrt(mean x^2)``; ``voltage_tv_per_s = sum |V_k - V_{k-1}| / (n T)`` (the
    chattering measure of :mod:`pendulab.evaluate.core`); ``saturated_fraction`` of samples
    at the voltage limit; per tap the peak signed deflection ``sign(theta) alpha`` within
    :data:`CALIBRATION_WINDOW` s and the recovery time (see :func:`_recovery`), NaN for
    taps at or after the failure."""
    act = np.asarray(active, bool)
    n = int(act.sum())
    x, alpha, Va = z[act, 0], z[act, 2], V[act]
    if n == 0:
        nan = math.nan
        rms_x = max_x = max_a = rms_v = tv = sat = nan
    else:
        rms_x = float(np.sqrt(np.mean(x * x)))
        max_x, max_a = float(np.max(np.abs(x))), float(np.max(np.abs(alpha)))
        rms_v = float(np.sqrt(np.mean(Va * Va)))
        tv = float(np.sum(np.abs(np.diff(Va))) / (n * cfg.period))
        sat = float(np.mean(np.abs(Va) >= cfg.actuator.voltage_limit * (1 - 1e-12)))
    pr = cfg.protocol
    hold = round(pr.recovery_hold * cfg.loop.rate)
    taps = pr.taps
    peaks, recs = [], []
    for i, tap in enumerate(taps):
        lo = int(np.searchsorted(t, tap.time - 1e-12))
        hi = int(np.searchsorted(t, taps[i + 1].time - 1e-12)) if i + 1 < len(taps) else len(t)
        if lo >= n:  # the run had stopped
            peaks.append(math.nan)
            recs.append(math.nan)
            continue
        peak, rec = _recovery(t, z[:, 2], lo, min(hi, n), math.copysign(1.0, tap.angle),
                              pr.recovery_band, hold, round(CALIBRATION_WINDOW * cfg.loop.rate))
        peaks.append(peak)
        recs.append(rec)
    return RunMetrics(run + 1, status == 0, fail_time if status else math.nan,
                      REASONS[status], rms_x, max_x, max_a, rms_v, tv, sat, tuple(peaks),
                      tuple(recs))


# -- sweeps ----------------------------------------------------------------------------------------
#: knob -> (what it sets, unit). Any parameter name is a knob too: the relative error of the
#: true value, p_true = p_nominal (1 + value).
SWEEP_KNOBS: dict[str, tuple[str, str]] = {
    "delay": ("loop delay", "samples"),
    "cutoff": ("velocity-filter cut-off", "Hz"),
    "friction": ("Coulomb friction on the cart", "N"),
    "rate": ("controller rate", "Hz"),
    "x_noise": ("cart-position noise (std)", "m"),
    "alpha_noise": ("pendulum-angle noise (std)", "rad"),
}


def knob_label(knob: str) -> tuple[str, str]:
    """(description, unit) of a sweep knob, or a PendulabError listing the knobs."""
    if knob in SWEEP_KNOBS:
        return SWEEP_KNOBS[knob]
    if knob in {p.name for p in PARAMETERS}:
        return (f"relative error of the true {knob}", "1")
    raise PendulabError(f"--sweep: unknown knob {knob!r}: choose one of "
                        f"{', '.join(SWEEP_KNOBS)} or a parameter name "
                        f"({', '.join(p.name for p in PARAMETERS)})")


def sweep_config(cfg: LabConfig, knob: str, value: float) -> LabConfig:
    """``cfg`` with one imperfection set to ``value`` (validated like a TOML field)."""
    knob_label(knob)
    src = f"--sweep {knob}={value:g}"
    if knob == "delay":
        if not float(value).is_integer():
            raise PendulabError(f"{src}: the delay is a whole number of samples")
        return cfg.replace(src, loop={"delay": int(value)})
    if knob == "cutoff":
        return cfg.replace(src, sensors={"velocity": "filter", "filter_cutoff_hz": value})
    if knob == "friction":
        return cfg.replace(src, plant={"coulomb_friction": value})
    if knob == "rate":
        return cfg.replace(src, loop={"rate": value})
    if knob in ("x_noise", "alpha_noise"):
        return cfg.replace(src, sensors={knob: value})
    offset = {**cfg.plant.param_offset, knob: value}
    return cfg.replace(src, plant={"param_offset": offset})


@dataclass(frozen=True)
class SweepResult:
    """Survival against one knob: ``survived[name][j]`` of ``runs`` at ``values[j]``."""

    knob: str
    values: tuple[float, ...]
    runs: int
    survived: dict[str, tuple[int, ...]]
    config: LabConfig

    def rate(self, name: str) -> np.ndarray:
        return np.asarray(self.survived[name], float) / self.runs

    def interval(self, name: str) -> np.ndarray:
        """95 % Clopper-Pearson interval per value, shape (len(values), 2)."""
        return np.asarray([clopper_pearson(k, self.runs) for k in self.survived[name]])


def sweep(controllers: Mapping[str, Policy], config: LabConfig | str, knob: str,
          values: Sequence[float], params: Params | None = None) -> SweepResult:
    """Survival of every controller at each value of one imperfection, the rest of
    ``config`` unchanged (the same runs for every value and controller)."""
    if not values:
        raise PendulabError(f"--sweep {knob}: give at least one value")
    cfg = load_config(config)
    configs = [sweep_config(cfg, knob, float(v)) for v in values]  # all checked up front
    survived: dict[str, list[int]] = {name: [] for name in controllers}
    for c in configs:
        for name, res in run_protocol(controllers, c, params).items():
            survived[name].append(res.survived)
    return SweepResult(knob, tuple(float(v) for v in values), cfg.protocol.runs,
                       {k: tuple(v) for k, v in survived.items()}, cfg)
