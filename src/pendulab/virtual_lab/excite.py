r"""Experiments that identify: the runs a user records so that ``pendulab identify`` can fit
the model's parameters (issue 15; ``docs/virtual-lab.md``, "Experiments that identify").

Four signals, each a deterministic function of time and a seed (:func:`waveform`):

* ``chirp``: a logarithmic sweep :math:`s(t) = A \sin\phi(t)` whose frequency
  :math:`f(t) = f_0 (f_1 / f_0)^{t / D}` goes from :math:`f_0 = 0.2` to :math:`f_1 = 5` Hz
  over the run's duration :math:`D`, so
  :math:`\phi(t) = 2\pi f_0 D (\,(f_1/f_0)^{t/D} - 1) / \ln(f_1 / f_0)`; equal time per
  octave (no random part: the seed varies only the initial state);
* ``prbs``: a maximal-length pseudo-random binary sequence :math:`\pm A` from a 10-bit
  linear-feedback shift register (:math:`x^{10} + x^7 + 1`, period 1023 bits), a bit every
  0.1 s, the register's start drawn from the seed: a flat spectrum up to about
  0.44 / bit = 4.4 Hz;
* ``steps``: a staircase of levels drawn uniformly in :math:`[-A, A]`, each held 2 s
  (the low frequencies and the step responses a fit of inertia and damping needs);
* ``free-swing``: no input; the pendulum is released from an angle.

Two mountings (:func:`run_experiment`):

* ``hanging`` (the gantry experiment, the pendulum free below the cart, alpha near pi):
  the cart is position-controlled, :math:`V = k_p (r(t) - x_{meas})` with
  :data:`POSITION_GAIN` ``k_p = 50`` V/m and the signal as the reference :math:`r` (m).
  The loop is the cart's mass :math:`m \approx m_c + m_p + J_m K_g^2 / r_{mp}^2
  \approx 1.3` kg, its damping :math:`b = B_c + K_g^2 K_t K_m / (R_m r_{mp}^2) \approx
  13` N s/m (the back-EMF is more than half of it) and the stiffness :math:`G k_p` with the motor
  gain :math:`G = K_g K_t / (R_m r_{mp}) = 1.72` N/V: :math:`\omega_n = \sqrt{G k_p / m}
  \approx 2\pi \cdot 1.3` Hz, :math:`\zeta = b / (2 \sqrt{G k_p m}) \approx 0.6`, well
  damped, fast enough to follow the chirp's lower octaves and the steps, slow enough that a
  5 cm reference asks only 2.5 V (no saturation). Free swing: released at
  :math:`\alpha = \pi \pm 20°` (the side and :math:`\pm 25\,\%` of the angle drawn per
  run), the cart held at :math:`r = 0` by the same loop rather than left at 0 V: the cart
  then stays centred over a long decay, one model of the loop serves every hanging
  experiment, and less of the swing's energy drains into the cart's damping through the
  coupling (``B_p`` is about a third of the decay rate held, a quarter at 0 V). The
  watchdog is off (its alpha limit is about upright); a track end still stops a run.
* ``upright``: a balancing controller (default the LQR designed on the lab model) plus the
  signal as an added voltage (A in volts), the watchdog as configured, the protocol's
  start (:func:`~pendulab.virtual_lab.draws.initial_states`). ``free-swing`` upright is
  the balancing controller alone, caught from the protocol's start.

The excitation enters the compiled loop as ``u_k = controller(measured) + e_k`` before the
delay, DAC and saturation (:class:`~pendulab.virtual_lab.kernel.LoopStatic` ``excite``);
hanging runs are the loop ``controller = -k_p x`` with ``e_k = k_p r(t_k)``. Run ``i`` with
seed ``s`` draws its initial state from ``fold_in(PRNGKey(s), i)`` (as the protocol does)
and its signal from ``numpy.random.default_rng((s, i))``, so repeated experiments with
other seeds are independent even without sensor noise. The true plant is the config's
(``[plant] param_offset``, ``param_spread``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from pendulab._internal.validate import (
    check_choice,
    check_integer,
    check_number,
    check_seed,
    out_of_range,
)
from pendulab.controllers import Policy, linear
from pendulab.params import Params
from pendulab.runlog import RunLog
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.draws import initial_states, run_keys
from pendulab.virtual_lab.lab import LabRun, run_lab

__all__ = [
    "CHIRP_BAND", "DEFAULT_AMPLITUDE", "DEFAULT_DURATION", "MOUNTINGS", "POSITION_GAIN",
    "PRBS_BIT", "PRBS_REGISTER", "RELEASE_ANGLE", "SIGNALS", "STEP_HOLD", "Experiment",
    "chirp", "chirp_frequency", "hanging_states", "plan_experiment", "position_loop", "prbs",
    "prbs_bits", "run_experiment", "steps", "waveform",
]

SIGNALS = ("chirp", "prbs", "steps", "free-swing")
MOUNTINGS = ("hanging", "upright")
#: V/m of the hanging runs' position loop (module docstring: ~1.3 Hz, zeta ~0.6).
POSITION_GAIN = 50.0
#: Hz: the chirp's first and last frequency.
CHIRP_BAND = (0.2, 5.0)
#: s per bit of the PRBS; the register's length (bits) and its feedback taps.
PRBS_BIT = 0.1
PRBS_REGISTER = 10
_PRBS_TAPS = (10, 7)
#: s each level of ``steps`` is held.
STEP_HOLD = 2.0
#: rad: the free swing's release angle from hanging (each run: +/-25 % of it, either side).
RELEASE_ANGLE = math.radians(20.0)
_RELEASE_SPREAD = 0.25
#: V: the position loop's own clip, out of reach (a constant, so that every hanging run of
#: a rig shares one compiled program whatever its track).
_LOOP_CLIP = 1e6
#: Per mounting: the reference's amplitude (m) hanging, the added voltage's (V) upright.
DEFAULT_AMPLITUDE = {"hanging": 0.05, "upright": 1.0}
#: s per run, per signal (the chirp: 6 s per octave; free swing: ~14 periods).
DEFAULT_DURATION = {"chirp": 30.0, "prbs": 20.0, "steps": 20.0, "free-swing": 20.0}


def chirp_frequency(t: Any, duration: float, band: tuple[float, float] = CHIRP_BAND
                    ) -> np.ndarray:
    """The chirp's instantaneous frequency ``f0 (f1 / f0)^(t / duration)`` (Hz)."""
    f0, f1 = band
    return f0 * (f1 / f0) ** (np.asarray(t, dtype=float) / duration)


def chirp(t: Any, amplitude: float, duration: float,
          band: tuple[float, float] = CHIRP_BAND) -> np.ndarray:
    r"""``A sin(phi(t))``, :math:`\phi = 2\pi f_0 D ((f_1/f_0)^{t/D} - 1) / \ln(f_1/f_0)`:
    the phase whose derivative is :math:`2\pi` :func:`chirp_frequency`; it starts at 0."""
    f0, f1 = band
    ratio = f1 / f0
    t = np.asarray(t, dtype=float)
    phase = 2 * np.pi * f0 * duration / math.log(ratio) * (ratio ** (t / duration) - 1.0)
    return amplitude * np.sin(phase)


def prbs_bits(n: int, start: int) -> np.ndarray:
    """``n`` bits (0/1) of the maximal-length sequence of the Fibonacci shift register of
    :data:`PRBS_REGISTER` stages with feedback from the stages in ``_PRBS_TAPS``, started
    at the nonzero state ``start`` (its period is ``2**PRBS_REGISTER - 1``)."""
    reg = [(start >> i) & 1 for i in range(PRBS_REGISTER)]
    a, b = (k - 1 for k in _PRBS_TAPS)
    out = np.empty(n, dtype=np.int8)
    for j in range(n):
        out[j] = reg[-1]
        reg = [reg[a] ^ reg[b], *reg[:-1]]
    return out


def _index(t: np.ndarray, width: float) -> np.ndarray:
    # the sample times are k T in floating point: a tolerance keeps t = 2 * 0.1 in bit 2
    return np.floor(t / width + 1e-9).astype(np.int64)


def prbs(t: Any, amplitude: float, rng: np.random.Generator, bit: float = PRBS_BIT
         ) -> np.ndarray:
    """``+/-amplitude``, a new bit of :func:`prbs_bits` every ``bit`` s, the register's
    start drawn from ``rng``."""
    t = np.asarray(t, dtype=float)
    k = _index(t, bit)
    start = int(rng.integers(1, 2**PRBS_REGISTER))
    return amplitude * (2.0 * prbs_bits(int(k.max()) + 1, start)[k] - 1.0)


def steps(t: Any, amplitude: float, rng: np.random.Generator, hold: float = STEP_HOLD
          ) -> np.ndarray:
    """A staircase: levels uniform in ``[-amplitude, amplitude]``, each held ``hold`` s."""
    t = np.asarray(t, dtype=float)
    k = _index(t, hold)
    return rng.uniform(-amplitude, amplitude, int(k.max()) + 1)[k]


def waveform(name: str, t: Any, amplitude: float, seed: int = 0, run: int = 0, *,
           duration: float | None = None) -> np.ndarray:
    """The excitation ``name`` (:data:`SIGNALS`) at the times ``t`` (s, from 0).

    Parameters
    ----------
    name
        ``chirp``, ``prbs``, ``steps`` or ``free-swing`` (zeros).
    t
        Sample times, nondecreasing, from 0.
    amplitude
        The signal's amplitude, in the unit it is used in (m of a reference, V).
    seed, run
        The random part (PRBS register start, step levels) is drawn from
        ``numpy.random.default_rng((seed, run))``: reproducible, another seed or run gives
        another realisation.
    duration
        The chirp's sweep time (default: ``t[-1]``).

    Returns
    -------
    numpy.ndarray
        One value per time.
    """
    check_choice("waveform", "name", name, SIGNALS)
    amplitude = check_number("waveform", "amplitude", amplitude, low=0.0)
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)) or np.any(t < 0):
        raise out_of_range("waveform", "t", f"shape {t.shape}",
                           "one or more finite times >= 0")
    rng = np.random.default_rng((check_seed("waveform", seed),
                                 check_seed("waveform", run, "run")))
    if name == "chirp":
        return chirp(t, amplitude, float(t[-1]) if duration is None else duration)
    if name == "prbs":
        return prbs(t, amplitude, rng)
    if name == "steps":
        return steps(t, amplitude, rng)
    return np.zeros_like(t)


def hanging_states(cfg: LabConfig, release: float | None = None) -> np.ndarray:
    """Initial states of hanging runs, one per run of ``cfg``, drawn from run ``i``'s
    initial-state key (:func:`~pendulab.virtual_lab.draws.run_keys`).

    ``release`` None: near rest, ``z0 = (0, 0, pi, 0) + b u`` with the half-widths
    ``b = [protocol] initial_box``, ``u ~ U(-1, 1)^4``. ``release`` (rad): at rest at
    ``x ~ U(-b_x, b_x)``, ``alpha = pi +/- release (1 + 0.25 u)`` (random side).

    Returns
    -------
    numpy.ndarray
        ``(runs, 4)``.
    """
    pr = cfg.protocol
    box = np.asarray(pr.initial_box)
    out = []
    for k_init, _, _ in run_keys(pr.seed, pr.runs):
        u = np.asarray(jax.random.uniform(k_init, (6,), minval=-1.0, maxval=1.0))
        if release is None:
            out.append(np.array([0.0, 0.0, math.pi, 0.0]) + box * u[:4])
        else:
            side = 1.0 if u[4] >= 0 else -1.0
            angle = release * (1.0 + _RELEASE_SPREAD * u[5])
            out.append([box[0] * u[0], 0.0, math.pi + side * angle, 0.0])
    return np.asarray(out, dtype=float)


def position_loop(gain: float = POSITION_GAIN) -> Policy:
    """``V = -gain x_meas`` (the hanging runs add ``gain r(t)``), with a clip of its own
    (:data:`_LOOP_CLIP`) that no cart position on a track reaches: the actuator's
    saturation is the only one, so the applied voltage is ``sat(gain (r - x))`` as on the
    rig."""
    gain = check_number("position_loop", "gain", gain, low=0.0, low_open=True, unit="V/m")
    return linear([gain, 0.0, 0.0, 0.0], voltage_limit=_LOOP_CLIP,
                  metadata={"name": "position loop", "gain_V_per_m": gain})


def _amplitude(signal_name: str, mounting: str, amplitude: Any, cfg: LabConfig) -> float:
    """The amplitude checked for its experiment (m, V or the release angle in rad)."""
    where = "run_experiment"
    if signal_name == "free-swing":
        if mounting == "upright":
            if amplitude is not None:
                raise out_of_range(where, "amplitude", amplitude, "none for free-swing "
                                   "upright (the balancing controller alone)")
            return 0.0
        value = RELEASE_ANGLE if amplitude is None else amplitude
        # the largest draw, release (1 + spread), stays within 90 deg of hanging
        return check_number(where, "amplitude", value, low=0.0,
                            high=math.pi / 2 / (1 + _RELEASE_SPREAD), low_open=True,
                            unit="rad (the release angle from hanging)")
    if amplitude is None:
        return DEFAULT_AMPLITUDE[mounting]
    if mounting == "hanging":
        return check_number(where, "amplitude", amplitude, low=0.0,
                            high=cfg.safety.track_limit / 2, low_open=True,
                            unit="m (the cart's reference, within half the track)")
    return check_number(where, "amplitude", amplitude, low=0.0,
                        high=cfg.actuator.voltage_limit, low_open=True,
                        unit="V (added to the controller's output)")


def _experiment_config(cfg: LabConfig, signal_name: str, mounting: str, duration: Any,
                       seed: Any, runs: Any) -> LabConfig:
    """``cfg`` with the experiment's duration, runs and seed, no taps, and (hanging) the
    watchdog off."""
    where = "run_experiment"
    protocol: dict[str, Any] = {"taps": (), "duration": DEFAULT_DURATION[signal_name]}
    if duration is not None:
        protocol["duration"] = check_number(where, "duration", duration, low=0.0,
                                            high=3600.0, low_open=True, unit="s")
    if seed is not None:
        protocol["seed"] = check_seed(where, seed)
    if runs is not None:
        protocol["runs"] = check_integer(where, "runs", runs, low=1, high=10_000)
    changes: dict[str, Any] = {"protocol": protocol}
    if mounting == "hanging":
        changes["safety"] = {"watchdog": False}
    return cfg.replace(where, **changes)


def _controller(mounting: str, controller: Any, nominal: Params, name: str | None
                ) -> tuple[Policy, str]:
    """(the loop's controller, its name): the position loop hanging, the balancing
    controller (default: the LQR designed on the lab model) upright."""
    where = "run_experiment"
    if mounting == "hanging":
        if controller is not None:
            raise out_of_range(where, "controller", type(controller).__name__,
                               "None for hanging runs (the position loop V = k_p (r - x))")
        return position_loop(), name or "position-loop"
    if controller is None:
        from pendulab import lqr

        return lqr.design("lab", nominal), name or "lqr"
    if not isinstance(controller, Policy):
        raise out_of_range(where, "controller", type(controller).__name__,
                           "a pendulab Policy (the balancing controller) or None (lqr)")
    return controller, name or "controller"


def _describe(signal: str, mounting: str, amplitude: float, cfg: LabConfig,
              name: str) -> str:
    """One line saying what the experiment was (the logs' notes)."""
    what = {"chirp": f"chirp {CHIRP_BAND[0]:g}-{CHIRP_BAND[1]:g} Hz (logarithmic over "
                     f"{cfg.protocol.duration:g} s)",
            "prbs": f"prbs (bit {PRBS_BIT:g} s)", "steps": f"steps (held {STEP_HOLD:g} s)"}
    if mounting == "hanging":
        loop = f"position loop V = {POSITION_GAIN:g} V/m (r - x)"
        if signal == "free-swing":
            return (f"free swing, hanging, released at pi +/- {math.degrees(amplitude):.3g} "
                    f"deg (+/-{100 * _RELEASE_SPREAD:g} %), cart held at r = 0 by the {loop}")
        return (f"{what[signal]} of the cart's reference, amplitude {amplitude:g} m, "
                f"hanging, {loop}")
    if signal == "free-swing":
        return (f"free swing, upright: {name} alone from the protocol's start "
                f"({cfg.protocol.start})")
    return (f"{what[signal]} added to {name}'s voltage, amplitude {amplitude:g} V, upright")


def run_experiment(signal: str, config: LabConfig | str = "quanser-ip02",
                   params: Params | None = None, *, mounting: str = "hanging",
                   controller: Policy | None = None, amplitude: float | None = None,
                   duration: float | None = None, seed: int | None = None,
                   runs: int | None = None, name: str | None = None
                   ) -> tuple[LabRun, list[RunLog]]:
    """Run an identification experiment (module docstring) in the virtual lab.

    Parameters
    ----------
    signal
        ``chirp``, ``prbs``, ``steps`` or ``free-swing``.
    config
        A preset name, a TOML path or a :class:`~pendulab.virtual_lab.config.LabConfig`:
        the rig and the true plant (``[plant] param_offset, param_spread``); its taps are
        dropped, its duration, runs and seed replaced by the arguments given.
    params
        The nominal parameters (default: the paper's table); the true ones are drawn
        around them as in :func:`~pendulab.virtual_lab.lab.run_lab`.
    mounting
        ``hanging`` (the position loop, watchdog off) or ``upright`` (balancing).
    controller
        Upright: the balancing :class:`~pendulab.controllers.Policy` (default: the LQR
        designed on the lab model with ``params``); hanging: must be None.
    amplitude
        Hanging: the reference's amplitude in m (default 0.05, at most half the track);
        free swing hanging: the release angle in rad (default 20 deg); upright: the added
        voltage's amplitude in V (default 1); upright free swing: none.
    duration
        Seconds per run (default :data:`DEFAULT_DURATION` of the signal).
    seed, runs
        Override ``[protocol] seed`` and ``runs``.
    name
        The controller's name in the result and the logs' notes.

    Returns
    -------
    tuple
        ``(LabRun, logs)``: the lab's record (``experiment``, ``mounting`` and
        ``excitation`` set) and one :class:`~pendulab.runlog.RunLog` per run, rows up to
        where the run stopped (:meth:`~pendulab.virtual_lab.lab.LabRun.log`).
    """
    plan = plan_experiment(signal, config, params, mounting=mounting, controller=controller,
                           amplitude=amplitude, duration=duration, seed=seed, runs=runs,
                           name=name)
    res = run_lab(plan.controller, plan.config, plan.nominal, name=plan.name, z0=plan.z0,
                  excitation=plan.volts)
    res = dataclasses.replace(res, mounting=mounting, experiment=plan.description)
    return res, [res.log(i) for i in range(plan.config.protocol.runs)]


@dataclass(frozen=True)
class Experiment:
    """An experiment's inputs, as :func:`run_experiment` runs them in the virtual lab and
    ``pendulab rig --excite`` on a board: the configuration (duration, runs, seed; taps
    dropped; watchdog off hanging), the checked amplitude, the loop's controller and its
    name, each run's initial state ``z0`` (runs, 4) and added volts (runs, samples)."""

    config: LabConfig
    nominal: Params
    amplitude: float
    controller: Policy
    name: str
    z0: np.ndarray
    volts: np.ndarray
    description: str


def plan_experiment(signal: str, config: LabConfig | str = "quanser-ip02",
                    params: Params | None = None, *, mounting: str = "hanging",
                    controller: Policy | None = None, amplitude: float | None = None,
                    duration: float | None = None, seed: int | None = None,
                    runs: int | None = None, name: str | None = None) -> Experiment:
    """The inputs of :func:`run_experiment` (same arguments), checked."""
    where = "run_experiment"
    check_choice(where, "signal", signal, SIGNALS)
    check_choice(where, "mounting", mounting, MOUNTINGS)
    if params is not None and not isinstance(params, Params):
        raise out_of_range(where, "params", type(params).__name__, "a pendulab Params or None")
    if name is not None and not (isinstance(name, str) and name.strip()):
        raise out_of_range(where, "name", name, "a non-empty string or None")
    cfg = _experiment_config(load_config(config, "config", where), signal, mounting,
                             duration, seed, runs)
    amp = _amplitude(signal, mounting, amplitude, cfg)
    nominal = Params() if params is None else params
    ctrl, name = _controller(mounting, controller, nominal, name)
    pr = cfg.protocol
    if mounting == "hanging":
        z0 = hanging_states(cfg, amp if signal == "free-swing" else None)
    else:
        z0 = initial_states(cfg)
    scale = POSITION_GAIN if mounting == "hanging" else 1.0
    t = np.arange(cfg.n_samples) * cfg.period
    e = np.stack([scale * waveform(signal, t, 0.0 if signal == "free-swing" else amp,
                                   pr.seed, i, duration=pr.duration) for i in range(pr.runs)])
    return Experiment(cfg, nominal, amp, ctrl, name, z0, e,
                      _describe(signal, mounting, amp, cfg, name))
