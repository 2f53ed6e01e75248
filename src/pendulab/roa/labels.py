"""Success labels of a study's systems from given initial conditions, with the early exit.

Each system is simulated by :func:`pendulab.batch.rollout` (compiled, vectorized, memory
O(kernel chunk)) in *segments* of ``segment`` seconds (:meth:`~pendulab.roa.config.
ROAConfig.segments`): after each segment the trajectories whose cart has left
``|x| <= x_limit`` (or whose state is no longer finite, which fails the cart test at the
next step) are dropped, so they stop costing work. In the paper's box most initial
velocities carry the cart past 0.2 m within a fraction of a second, so after the first
second only a few per cent remain. The labels are exactly those of
:func:`pendulab.roa.criteria.roa_labels` (:func:`plain_labels`; tested). Simulation is in
float32 by default: the tests show float32 and float64 labels agree on >= 99.9 % of
samples of the box. A float32 system that overflows (non-finite states or voltages, or a
controller whose numbers exceed float32's range) is run again in float64, with a
warning, so overflow never shows up as failures.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab.batch import rollout
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.roa.config import ROAConfig, System, warn
from pendulab.roa.criteria import ROACriteria, roa_labels
from pendulab.roa.sampling import chunk_samples

__all__ = ["evaluate_samples", "fits_float32", "plain_labels", "run_chunk"]


def _dtype(config: ROAConfig) -> Any:
    return jnp.float32 if config.dtype == "float32" else jnp.float64


def fits_float32(controller: Any) -> bool:
    """Whether a Policy's numbers are finite in float32 (|w| <= 3.4e38); other
    controllers are taken to be."""
    if not isinstance(controller, Policy):
        return True
    big = float(np.finfo(np.float32).max)
    arrays = [*controller.weights, *controller.biases, np.asarray(controller.output_scale)]
    return all(np.all(np.abs(np.asarray(a, dtype=float)) <= big) for a in arrays)


def _labels_one(config: ROAConfig, system: System, z0: np.ndarray, dtype: Any
                ) -> tuple[np.ndarray, bool]:
    """Success labels of one system from z0 (m, 4), with the early exit, and whether
    every state and voltage stayed finite."""
    common = dict(h=config.h, substeps=config.substeps, integrator=config.integrator,
                  voltage_limit=config.voltage_limit, dtype=dtype,
                  chunk_size=config.kernel_chunk, devices=config.devices)
    ok = np.zeros(len(z0), dtype=bool)
    alive = np.arange(len(z0))
    z = np.asarray(z0, dtype=float)
    finite = True
    segments = config.segments()
    for i, periods in enumerate(segments):
        if alive.size == 0:
            break
        # Every segment uses the same reducer shape (cart over the segment, angle over its
        # last window steps), so all but a longer last segment share one compiled kernel.
        crit = ROACriteria(periods * config.substeps, config.window_steps,
                           x_limit=float(config.x_limit),
                           alpha_limit=float(config.alpha_limit),
                           wrap_angle=config.wrap_angle)
        res = rollout(system.model, system.controller, z, periods, system.params,
                      reducer=crit, **common)
        # NaN and inf stick (semi-implicit Euler carries them into x), so the final
        # states and voltages of a segment show any overflow on the way
        state_ok = np.all(np.isfinite(res.z), axis=1) & np.isfinite(res.V)
        finite = finite and bool(state_ok.all())
        if i == len(segments) - 1:
            ok[alive] = res.reduced["success"]
            break
        # A non-finite state fails the cart test within two steps, so it is dropped with
        # the trajectories already out.
        keep = res.reduced["cart_ok"] & state_ok
        alive, z = alive[keep], res.z[keep]
    return ok, finite


def _system_labels(config: ROAConfig, system: System, z0: np.ndarray) -> np.ndarray:
    """One system's labels; a float32 run that overflows is run again in float64."""
    if config.dtype == "float32" and not fits_float32(system.controller):
        warn(f"roa: system {system.label!r}: its controller's numbers overflow float32; its "
             "labels are computed in float64")
        labels, finite = _labels_one(config, system, z0, jnp.float64)
    else:
        labels, finite = _labels_one(config, system, z0, _dtype(config))
        if not finite and config.dtype == "float32":
            warn(f"roa: system {system.label!r}: float32 states or voltages became "
                 "non-finite (overflow); its labels are computed in float64")
            labels, finite = _labels_one(config, system, z0, jnp.float64)
    if not finite:
        warn(f"roa: system {system.label!r}: some trajectories became non-finite in "
             "float64 (diverged, or the controller overflows); they count as failures")
    return labels


def evaluate_samples(config: ROAConfig, z0: Any) -> np.ndarray:
    """Success labels (n_systems, m) of every system of ``config`` from z0 (m, 4).

    Identical to :func:`pendulab.roa.criteria.roa_labels` with the same settings (the
    early exit only skips work whose outcome is already decided), except that a float32
    system whose states or voltages become non-finite (overflow: a controller with huge
    weights) is run again in float64, with a :class:`~pendulab.roa.config.ROAWarning`:
    float32 would count such trajectories as failures and report a wrong fraction.
    """
    z0 = np.asarray(z0, dtype=float)
    if z0.ndim != 2 or z0.shape[1] != 4 or not np.all(np.isfinite(z0)):
        raise PendulabError(f"evaluate_samples: z0 must be finite initial states of shape "
                            f"(m, 4), got shape {z0.shape}")
    if len(z0) == 0:
        return np.zeros((len(config.systems), 0), dtype=bool)
    return np.stack([_system_labels(config, s, z0) for s in config.systems])


def plain_labels(config: ROAConfig, z0: Any) -> np.ndarray:
    """The same labels without the early exit, straight from
    :func:`pendulab.roa.criteria.roa_labels` (the reference the tests compare with)."""
    return np.stack([roa_labels(s.model, s.controller, z0, s.params, duration=config.duration,
                                h=config.h, substeps=config.substeps,
                                final_window=config.final_window, x_limit=config.x_limit,
                                alpha_limit=config.alpha_limit, dtype=_dtype(config),
                                wrap_angle=config.wrap_angle,
                                integrator=config.integrator,
                                voltage_limit=config.voltage_limit,
                                chunk_size=config.kernel_chunk, devices=config.devices)
                     for s in config.systems])


def run_chunk(config: ROAConfig, seed: int, chunk_index: int) -> np.ndarray:
    """Labels (n_systems, m) of one chunk: a pure function of its three arguments.

    The unit of work of a study (uniform and sobol): same arguments, same labels, on any
    machine and in any order. Its samples are
    :func:`~pendulab.roa.sampling.chunk_samples`.
    """
    return evaluate_samples(config, chunk_samples(config, seed, chunk_index))
