"""The virtual backend: the virtual lab's true plant of a preset, in lockstep with the
rig loop, one controller period per :meth:`VirtualBackend.wait`.

It is run ``run`` of the lab's protocol with the same seed (:mod:`pendulab.virtual_lab.draws`):
the same initial state, true parameters and sensor-noise draws, the same model, integrator
and plant step ``h`` (the lab kernel's own plant period,
:func:`pendulab.virtual_lab.kernel.plant_period`: a step that reaches a track end or a
non-finite state freezes the cart there, as the lab stops its run), the preset's loop
delay (the voltage written at sample ``k`` is held from sample ``k + delay``), DAC
quantization and output limit, and Coulomb friction. The encoders count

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
from pendulab.virtual_lab.kernel import plant_period
from pendulab.virtual_lab.lab import check_friction_step, loop_static
from pendulab.virtual_lab.taps import tap_impulses, tap_velocities

__all__ = ["VirtualBackend"]


#: The lab's plant period compiled once per loop structure (a period per call).
_plant_period = jax.jit(plant_period, static_argnames=("s",))


class VirtualBackend:
    """The true plant of a virtual-lab preset as a rig (see the module docstring).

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
    """

    def __init__(self, preset: str, rig: RigConfig, *, duration: float, seed: int = 0,
                 run: int = 0, params: Params | None = None, taps: Any = None) -> None:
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
        self.z0 = initial_states(cfg)[run]
        key = run_keys(seed, run + 1)[run][2]
        self._noise = np.asarray(jax.random.normal(key, (cfg.n_samples, 2))) * np.array(
            [se.x_noise, se.alpha_noise])
        nominal = Params() if params is None else params
        # the lab's tap schedule: an alpha_dot jump at the first sample at or after each
        # tap, sized by energy on the nominal plant (tap_velocities without a controller)
        self.taps = cfg.protocol.taps
        self.kicks = tap_impulses(cfg, tap_velocities(cfg, nominal)) if cfg.protocol.taps \
            else np.zeros(cfg.n_samples)
        self.approach = (self.z0[[0, 2]], self.z0[[1, 3]],
                         steps_in(cfg.protocol.history, cfg.period), self._q)
        self._static = loop_static(cfg)
        self._friction = self._static.friction
        self.z: tuple = ()
        self.k = -1
        self.stopped = False
        self.writes: list[float] = []
        self._fifo: list[float] = []
        self._held = 0.0

    def open(self) -> None:
        """Put the plant at the run's initial state (the lab's protocol start)."""
        self.z = tuple(jnp.asarray(v) for v in self.z0)
        self.k, self.stopped, self._held = -1, False, 0.0
        self._fifo = [0.0] * self.config.loop.delay

    def wait(self) -> None:
        """Advance to the next sample: the plant runs one controller period with the
        held voltage (nothing before the first sample)."""
        if self.k >= 0 and not self.stopped:
            V: Any = jnp.asarray(self._held)
            if self._friction:
                pl = self.config.plant
                V = (V, jnp.asarray(pl.coulomb_friction), jnp.asarray(pl.friction_smoothing))
            # the lab kernel's own plant period: a step at a track end or non-finite
            # keeps the last finite state and stops the plant
            self.z, status, _ = _plant_period(
                self.z, V, jnp.asarray(0), jnp.asarray(jnp.nan), self.k, self.true_params,
                {"track": jnp.asarray(self.config.safety.track_limit)}, s=self._static)
            self.stopped = bool(status != 0)
        self.k += 1
        # as the lab's period: the tap lands before the sample, on a plant still running
        if 0 <= self.k < len(self.kicks) and self.kicks[self.k] != 0 and not self.stopped:
            self.z = (*self.z[:3], self.z[3] + self.kicks[self.k])

    def read(self) -> np.ndarray:
        """Encoder counts at the current sample (noise row ``k``; none past the draws)."""
        pos = np.array([float(self.z[0]), float(self.z[2])])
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
        u = self._fifo.pop(0)
        act = self.config.actuator
        V = float(quantize(np.float64(u), np.float64(act.dac_resolution), xp=np))
        self._held = min(max(V, -act.voltage_limit), act.voltage_limit)

    def close(self) -> None:
        """Nothing to release."""
