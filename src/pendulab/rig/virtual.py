"""The virtual backend: the virtual lab's true plant of a preset, in lockstep with the
rig loop, one controller period per :meth:`VirtualBackend.wait`.

It is run ``run`` of the lab's protocol with the same seed (:mod:`pendulab.virtual_lab.draws`):
the same initial state, true parameters and sensor-noise draws, the same model, integrator
and plant step ``h`` (the lab kernel's own plant period,
:func:`pendulab.virtual_lab.kernel.plant_period`: a step that reaches a track end or a
non-finite state freezes the cart there, as the lab stops its run), the preset's loop
delay (the voltage written at sample ``k`` is held from sample ``k + delay``), DAC
quantization and output limit, Coulomb friction, and the preset's unmodelled effects
(:mod:`pendulab.virtual_lab.effects`: the plant's in its plant period, the encoders'
play, scale and zero errors here, the timing jitter from the lab's draws). The encoders
count

.. math:: c_x = s_x\\,\\mathrm{round}((x + n_x) / q_x), \\qquad
          c_\\alpha = s_\\alpha\\,\\mathrm{round}((\\alpha + n_\\alpha - \\pi) / q_\\alpha),

zero with the pendulum hanging, as a rig's encoders zeroed at start (``s`` the rig
file's signs, undone by the loop). A preset with exact sensors (resolution 0) counts at
the rig file's resolutions without rounding. The protocol's taps (the preset's, or
``--taps``) land as the lab's do: an ``alpha_dot`` jump at the first sample at or after
each tap's time, sized by energy (the closed-loop calibration needs the controller and is
refused).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.rig.config import RigConfig
from pendulab.sensing import quantize
from pendulab.simulation import steps_in
from pendulab.virtual_lab.config import load_config
from pendulab.virtual_lab.draws import initial_states, run_keys, true_params
from pendulab.virtual_lab.effects import (
    approach_seen,
    late_draws,
    measure,
    plant_inputs,
    sensor_inputs,
)
from pendulab.virtual_lab.kernel import plant_period
from pendulab.virtual_lab.lab import check_friction_step, loop_static
from pendulab.virtual_lab.taps import tap_impulses, tap_velocities

__all__ = ["VirtualBackend"]


#: The lab's plant period compiled once per loop structure (a period per call).
_plant_period = jax.jit(plant_period, static_argnames=("s",))


class VirtualBackend:
    """The true plant of a virtual-lab preset as a rig (see the module docstring).
    It waits for the loop (``realtime`` False); :class:`~pendulab.rig.clocked.
    ClockedBackend` runs it on the wall clock.

    Parameters
    ----------
    preset
        ``quanser-ip02``, ``ideal`` or a lab TOML file.
    rig
        The rig file (its signs; its resolutions where the preset's sensors are exact).
    duration, seed, run
        The protocol's duration (s; the noise draws depend on it) and seed, and the run.
    params
        Nominal parameters (default: the paper's table).
    taps
        The taps that land on the plant (None: the preset's).
    z0
        The plant's state at the first sample instead of the protocol's draw (an
        identification experiment's start, :func:`pendulab.virtual_lab.excite.
        plan_experiment`).
    """

    realtime = False

    def __init__(self, preset: Any, rig: RigConfig, *, duration: float, seed: int = 0,
                 run: int = 0, params: Params | None = None, taps: Any = None,
                 z0: Any = None) -> None:
        base = load_config(preset, "--board virtual:PRESET", "rig")
        changes = {"duration": duration, "seed": seed,
                   "runs": max(base.protocol.runs, run + 1)}
        if taps is not None:
            changes["taps"] = taps
        cfg = base.replace("--board", protocol=changes)
        if cfg.protocol.taps and cfg.protocol.tap_calibration != "energy":
            raise PendulabError(f"rig --board virtual:{preset}: [protocol] tap_calibration = "
                                f"{cfg.protocol.tap_calibration!r} needs the controller; the "
                                "virtual rig sizes taps by energy (the same push for every "
                                "controller): set tap_calibration = \"energy\"")
        self.config, self.run, self.rig = cfg, run, rig
        self.name = f"virtual lab preset {cfg.name}, run {run + 1}, seed {seed}"
        self.rate = cfg.loop.rate
        self.voltage_delay = cfg.loop.delay
        se = cfg.sensors
        self._q = np.array([se.x_resolution, se.alpha_resolution])
        self.resolutions = tuple(float(q) if q > 0 else r for q, r in
                                 zip(self._q, (rig.x_resolution, rig.alpha_resolution),
                                     strict=True))
        self._signs = np.array([rig.x_sign, rig.alpha_sign], dtype=float)
        p_all = true_params(cfg, Params() if params is None else params)
        check_friction_step(cfg, p_all)
        self.true_params = jax.tree.map(lambda a: a[run], p_all)
        self.z0 = initial_states(cfg)[run] if z0 is None else np.asarray(z0, dtype=float)
        key = run_keys(seed, run + 1)[run][2]
        self._noise = np.asarray(jax.random.normal(key, (cfg.n_samples, 2))) * np.array(
            [se.x_noise, se.alpha_noise])
        nominal = Params() if params is None else params
        # the lab's tap schedule: an alpha_dot jump at the first sample at or after each
        # tap, sized by energy on the nominal plant (tap_velocities without a controller)
        self.taps = cfg.protocol.taps
        self.kicks = tap_impulses(cfg, tap_velocities(cfg, nominal)) if cfg.protocol.taps \
            else np.zeros(cfg.n_samples)
        self._static = loop_static(cfg)
        self._friction = self._static.friction
        self._effects = self._static.effects
        seen = (self.z0[[0, 2]], self.z0[[1, 3]])
        if self._effects:
            # the lab kernel's inputs, as floats: the same IEEE operations in NumPy
            self._sensing = {k: float(v) for k, v in sensor_inputs(cfg.effects).items()}
            self._inputs = plant_inputs(cfg)
            self._late = np.asarray(late_draws(key, cfg.n_samples, cfg.effects.jitter,
                                               cfg.period))
            seen = approach_seen(self.z0, self._sensing, xp=np)
        self.approach = (*seen, steps_in(cfg.protocol.history, cfg.period), self._q)
        self.z: tuple = ()
        self.k = -1
        self.stopped = False
        self.writes: list[float] = []
        self._fifo: list[float] = []
        self._held = 0.0
        self._prev = 0.0
        self._play = float(self.z0[0])
        self._seen = np.zeros(2)

    def open(self) -> None:
        """Put the plant at the run's initial state (the lab's protocol start), its period
        compiled first (a real board has no program to compile: the loop's timing starts
        from the first sample, not the simulator's compilation)."""
        self.z = tuple(jnp.asarray(v) for v in self.z0)
        self.k, self.stopped, self._held, self._prev = -1, False, 0.0, 0.0
        self._period(0)                       # compiled, result dropped
        # a tap's alpha_dot jump is one array addition: compiled now, not at the tap
        (self.z[3] + np.float64(0.0)).block_until_ready()
        self._play = float(self.z0[0])
        self._fifo = [0.0] * self.config.loop.delay

    def _period(self, k: int) -> tuple[tuple, bool]:
        """The plant's state after one controller period from sample ``k`` with the held
        voltage, and whether it stopped: the lab kernel's own plant period (a step at a
        track end or non-finite keeps the last finite state and stops the plant)."""
        V: Any = jnp.asarray(self._held)
        if self._effects:
            late = self._late[k] if k < len(self._late) else 0.0
            V = (V, jnp.asarray(self._prev), jnp.asarray(late), self._inputs)
        elif self._friction:
            pl = self.config.plant
            V = (V, jnp.asarray(pl.coulomb_friction), jnp.asarray(pl.friction_smoothing))
        z, status, _ = _plant_period(
            self.z, V, jnp.asarray(0), jnp.asarray(jnp.nan), k, self.true_params,
            {"track": jnp.asarray(self.config.safety.track_limit)}, s=self._static)
        return z, bool(status != 0)

    def wait(self) -> None:
        """Advance to the next sample: the plant runs one controller period with the
        held voltage (nothing before the first sample)."""
        if self.k >= 0 and not self.stopped:
            self.z, self.stopped = self._period(self.k)
            self._prev = self._held
        self.k += 1
        # as the lab's period: the tap lands before the sample, on a plant still running
        if 0 <= self.k < len(self.kicks) and self.kicks[self.k] != 0 and not self.stopped:
            self.z = (*self.z[:3], self.z[3] + np.float64(self.kicks[self.k]))
        x, alpha = float(self.z[0]), float(self.z[2])
        if self._effects:
            x, alpha, self._play = measure(x, alpha, self._play, self._sensing, xp=np)
        self._seen = np.array([x, alpha])

    def read(self) -> np.ndarray:
        """Encoder counts at the current sample (noise row ``k``; none past the draws)."""
        pos = self._seen
        noise = self._noise[self.k] if self.k < len(self._noise) else np.zeros(2)
        measured = np.asarray(quantize(pos + noise, self._q, xp=np))
        counts = np.array([measured[0] / self.resolutions[0],
                           (measured[1] - math.pi) / self.resolutions[1]])
        counts = np.where(self._q > 0, np.round(counts), counts)
        return self._signs * counts

    def write(self, volts: float) -> None:
        """Queue ``volts`` through the loop delay, then the DAC and its output limit."""
        self.writes.append(float(volts))
        self._fifo.append(float(volts))
        self.hold(self._fifo.pop(0))

    def hold(self, volts: float) -> None:
        """The DAC and its output limit: ``volts`` held from the next period on (what
        :meth:`write` does after the loop delay; the clocked board calls it at its
        ticks, :mod:`pendulab.rig.clocked`)."""
        act = self.config.actuator
        V = float(quantize(np.float64(volts), np.float64(act.dac_resolution), xp=np))
        self._held = min(max(V, -act.voltage_limit), act.voltage_limit)

    def behind(self) -> int:
        """0: this board waits for the loop (the plant moves only at :meth:`wait`)."""
        return 0

    def close(self) -> None:
        """Nothing to release."""
