"""The compiled loop of the virtual lab: one ``jax.lax.scan`` over controller periods per
run, vmapped over runs (the steps of a period are listed in :mod:`pendulab.virtual_lab.lab`).

Each stage of a period is its own small function (tap, sample, estimate, watchdog,
actuate, plant), all pure JAX on per-run scalars so that ``jax.vmap`` batches the runs.
The plant is :func:`pendulab.simulation.integrate_held` (the zero-order hold of every
closed loop in pendulab) on the registered model and integrator, one plant step at a time
so that each step is checked for a stop at a track end or a non-finite state (see
:func:`_plant` for why that layout).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from pendulab.controllers import saturate
from pendulab.models import Model
from pendulab.params import Params
from pendulab.sensing import (
    delay_push,
    filter_rest_state,
    filter_step,
    quantize,
    velocity_filter,
    warm_filter,
)
from pendulab.simulation import integrate_held
from pendulab.virtual_lab.config import LabConfig
from pendulab.virtual_lab.effects import (
    approach_seen,
    has_effects,
    held_volts,
    late_draws,
    measure,
    plant_inputs,
    sensor_inputs,
)
from pendulab.virtual_lab.taps import tap_impulses

__all__ = ["DIVERGED", "TRACK_END", "WATCHDOG_ALPHA", "WATCHDOG_X", "LoopStatic", "plant_period",
           "run_kernel", "shared_inputs"]

#: Status codes of a run (see :data:`pendulab.virtual_lab.metrics.REASONS`).
WATCHDOG_X, WATCHDOG_ALPHA, TRACK_END, DIVERGED = 1, 2, 3, 4


@dataclass(frozen=True)
class LoopStatic:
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
    #: 0: the delay is ``delay``, compiled in (a FIFO). ``> 0``: the delay is traced,
    #: ``shared["delay"]`` samples (at most ``ring``, which must then exceed it), read from a
    #: ring buffer of ``ring + 1`` samples, so one compiled program serves every delay
    #: (the mismatch atlas bisects over it); the same applied voltages either way.
    ring: int = 0
    #: Add a per-run, per-sample voltage ``e_k`` to the controller's output,
    #: ``u_k = controller(measured) + e_k``, before the delay, DAC and saturation (the
    #: identification experiments of :mod:`pendulab.virtual_lab.excite`). False: the
    #: program has no such input at all, so every other program is unchanged bit for bit.
    excite: bool = False
    #: The rig's unmodelled effects (:mod:`pendulab.virtual_lab.effects`): the plant is
    #: ``with_rig_effects(model)`` driven by ``(volts, shared["effects"])``, the encoders
    #: read through :func:`~pendulab.virtual_lab.effects.measure`, each voltage update is
    #: late by the run's jitter draws. False: none of it is in the program.
    effects: bool = False


def shared_inputs(cfg: LabConfig, kicks: Sequence[float]) -> dict[str, Any]:
    """The arrays every run of ``cfg`` shares: filter matrices, resolutions, limits, taps,
    and (where ``cfg`` has any) the unmodelled effects' values."""
    se, sa = cfg.sensors, cfg.safety
    filt = velocity_filter(2 * math.pi * se.filter_cutoff_hz, se.filter_damping, cfg.period,
                           se.filter_method)
    off = math.inf
    extra = {} if not has_effects(cfg.effects) else {
        "effects": plant_inputs(cfg), "sensing": sensor_inputs(cfg.effects),
        "jitter": jnp.asarray(cfg.effects.jitter)}
    return {
        "filter": tuple(jnp.asarray(a) for a in filt.arrays()),
        "rest": jnp.asarray(filter_rest_state(filt, 1.0)),
        "q": jnp.asarray([se.x_resolution, se.alpha_resolution]),
        "noise": jnp.asarray([se.x_noise, se.alpha_noise]),
        # from hanging the angle is free (a swing-up passes every angle): the track only
        "watchdog": jnp.asarray([sa.x_limit, off if cfg.protocol.start == "hanging"
                                 else sa.alpha_limit] if sa.watchdog else [off, off]),
        "track": jnp.asarray(sa.track_limit),
        "dac": jnp.asarray(cfg.actuator.dac_resolution),
        "vlim": jnp.asarray(cfg.actuator.voltage_limit),
        "coulomb": jnp.asarray(cfg.plant.coulomb_friction),
        "smoothing": jnp.asarray(cfg.plant.friction_smoothing),
        "kicks": jnp.asarray(tap_impulses(cfg, kicks)),
        **extra,
    }


def _warm_filter(z0: jax.Array, shared: dict, s: LoopStatic) -> tuple[jax.Array, jax.Array]:
    """(filter state, last measurement) after the approach before engagement: the
    estimator sees the hand's linear motion to ``z0``, encoder-quantized (through the
    encoders' scale and zero errors where ``s.effects``)."""
    pos, vel = jnp.stack([z0[0], z0[2]]), jnp.stack([z0[1], z0[3]])
    if s.effects:
        pos, vel = approach_seen(z0, shared["sensing"])
    return warm_filter(pos, vel, shared["q"], shared["rest"], shared["filter"], s.n_hist, s.T)


def _estimate(w, y, y_prev, z, shared: dict, s: LoopStatic):
    """(filter state, velocity estimates): the filter, a backward difference or exact."""
    if s.velocity == "filter":
        return filter_step(w, y, *shared["filter"])
    if s.velocity == "difference":
        return w, (y - y_prev) / s.T
    return w, jnp.stack([z[1], z[3]])


def _watchdog(y, status, fail_t, t, limits):
    """Stop a live run whose measured ``|x|`` or ``|alpha|`` is past its limit (x first)."""
    alive = status == 0
    trip_x, trip_a = jnp.abs(y[0]) > limits[0], jnp.abs(y[1]) > limits[1]
    status = jnp.where(alive & trip_x, WATCHDOG_X,
                       jnp.where(alive & trip_a, WATCHDOG_ALPHA, status))
    return status, jnp.where(alive & (trip_x | trip_a), t, fail_t)


def _actuate(u, buf, k, engaged, shared: dict, s: LoopStatic):
    """(applied voltage, FIFO): ``u`` through ``delay`` samples, the DAC and the
    saturation; 0 V once the run has stopped. With ``s.ring``, sample ``k`` writes slot
    ``k mod (ring + 1)`` and reads slot ``(k - delay) mod (ring + 1)``: zero (never
    written) for ``k < delay``, as the FIFO's initial zeros."""
    if s.ring:
        buf = buf.at[k % (s.ring + 1)].set(u)
        u = buf[(k - shared["delay"]) % (s.ring + 1)]
    else:
        u, buf = delay_push(buf, u)
    V = saturate(quantize(u, shared["dac"]), shared["vlim"])
    return jnp.where(engaged, V, 0.0), buf


def plant_period(z, V, status, fail_t, k, params: Params, shared: dict, s: LoopStatic):
    """One controller period of the true plant: ``T / h`` plant steps with ``V`` held;
    ``(z, status, fail_t)``. The one plant period of the lab's kernel and of the rig's
    virtual board (:mod:`pendulab.rig.virtual`), which gives the lab's runs bit for bit.
    ``shared["track"]`` is the track's half-length; ``k`` the period's index.

    Each step is :func:`pendulab.simulation.integrate_held` (one step), inside a
    ``jax.lax.scan`` over the period's steps rather than one held call of ``T / h`` steps:
    every plant step is checked (the first at a track end or non-finite stops the run at
    its time and freezes the state, the last finite one, so no NaN enters the record), and
    an unrolled period would compile in time growing with ``T / h`` (20 RK4 steps: 3x).
    ``tests/test_virtual_lab.py`` checks the result against
    :func:`pendulab.simulation.simulate` with several plant steps per period.

    With ``s.effects``, ``V`` is ``(V_now, V_prev, late, inputs)``: the plant steps hold
    :func:`~pendulab.virtual_lab.effects.held_volts` (the update ``late`` s into the
    period) and drive the effects' model with ``inputs``."""

    def plant_step(carry, xs):
        z, status, fail_t = carry
        j, V = xs
        alive = status == 0
        z_new = integrate_held(s.model, params, z, V, h=s.h, integrator=s.integrator)[0]
        finite = jnp.all(jnp.isfinite(jnp.stack(z_new)))
        hit = jnp.abs(z_new[0]) >= shared["track"]
        status = jnp.where(alive & ~finite, DIVERGED,
                           jnp.where(alive & hit, TRACK_END, status))
        fail_t = jnp.where(alive & (~finite | hit), (j + 1) * s.h, fail_t)
        z = tuple(jnp.where(alive & finite, a, b) for a, b in zip(z_new, z, strict=True))
        return (z, status, fail_t), None

    # V rides along as a scanned input (one copy per step), not as a closed-over constant,
    # which XLA fuses differently: the last bit of the records would change.
    def along(tree):
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (s.substeps,)), tree)

    if s.effects:
        V_now, V_prev, late, inputs = V
        held = (held_volts(V_now, V_prev, late, s.h, s.substeps), along(inputs))
    else:
        held = along(V)
    js = k * s.substeps + jnp.arange(s.substeps)
    return jax.lax.scan(plant_step, (z, status, fail_t), (js, held))[0]


def _period(controller: Callable, params: Params, shared: dict, s: LoopStatic, carry, xs):
    """Controller period ``k``: tap, sample, estimate, watchdog, controller (plus the
    excitation ``e_k`` where ``s.excite``), plant. With ``s.effects`` the carry also
    holds the encoder pinion's play and the voltage held in the previous period, and the
    last input is the period's lateness."""
    z, w, y_prev, buf, status, fail_t, *rig = carry
    k, noise, kick = xs[:3]
    z = (z[0], z[1], z[2], z[3] + jnp.where(status == 0, kick, 0.0))
    if s.effects:
        play, V_prev = rig
        x_seen, alpha_seen, play = measure(z[0], z[2], play, shared["sensing"])
        y = quantize(jnp.stack([x_seen, alpha_seen]) + noise, shared["q"])
    else:
        y = quantize(jnp.stack([z[0], z[2]]) + noise, shared["q"])
    w, v = _estimate(w, y, y_prev, z, shared, s)
    status, fail_t = _watchdog(y, status, fail_t, k * s.T, shared["watchdog"])
    u = controller(jnp.stack([y[0], v[0], y[1], v[1]]))
    if s.excite:
        u = u + xs[3]
    engaged = status == 0
    V, buf = _actuate(u, buf, k, engaged, shared, s)
    if s.effects:
        V_in = (V, V_prev, xs[-1], shared["effects"])
    elif s.friction:
        V_in = (V, shared["coulomb"], shared["smoothing"])
    else:
        V_in = V
    z_next, status, fail_t = plant_period(z, V_in, status, fail_t, k, params, shared, s)
    carry = (z_next, w, y, buf, status, fail_t) + ((play, V) if s.effects else ())
    return carry, (jnp.stack(z), y, v, u, V, engaged)


def _run_one(controller, shared, params, z0, key, e=None, *, s: LoopStatic):
    """One run: the per-sample record and the final status and failure time; ``e`` the
    run's excitation ``(n,)`` (V) where ``s.excite``."""
    w0, y_prev0 = _warm_filter(z0, shared, s)
    noise = jax.random.normal(key, (s.n, 2)) * shared["noise"]
    carry0 = (tuple(z0[i] for i in range(4)), w0, y_prev0,
              jnp.zeros(s.ring + 1 if s.ring else s.delay),
              jnp.asarray(0), jnp.asarray(jnp.nan))
    xs = (jnp.arange(s.n), noise, shared["kicks"], *((e,) if s.excite else ()))
    if s.effects:
        # the pinion starts centred on the cart; 0 V held before the first period
        carry0 = (*carry0, z0[0], jnp.zeros_like(z0[0]))
        xs = (*xs, late_draws(key, s.n, shared["jitter"], s.T))
    carry, rec = jax.lax.scan(partial(_period, controller, params, shared, s), carry0, xs)
    return rec, carry[4], carry[5]


@partial(jax.jit, static_argnames=("s",))
def run_kernel(controller: Callable, shared: dict, params: Params, z0: jax.Array,
               keys: jax.Array, e: jax.Array | None = None, *, s: LoopStatic):
    """All runs at once: ``(record, status, fail_time)`` with a leading axis of runs;
    ``record`` = (true state, measured positions, velocity estimates, controller output,
    applied voltage, engaged) per controller sample. ``e``: ``(runs, n)`` volts added to
    the controller's output, required with ``s.excite`` and ignored without (the record's
    controller output is then the sum)."""
    run = partial(_run_one, controller, shared, s=s)
    if s.excite:
        return jax.vmap(run)(params, z0, keys, e)
    return jax.vmap(run)(params, z0, keys)

