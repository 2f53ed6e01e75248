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
samples of the box.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab.batch import rollout
from pendulab.errors import PendulabError
from pendulab.roa.config import ROAConfig, System
from pendulab.roa.criteria import ROACriteria, roa_labels
from pendulab.roa.sampling import chunk_samples

__all__ = ["evaluate_samples", "plain_labels", "run_chunk"]


def _dtype(config: ROAConfig) -> Any:
    return jnp.float32 if config.dtype == "float32" else jnp.float64


def _labels_one(config: ROAConfig, system: System, z0: np.ndarray) -> np.ndarray:
    """Success labels of one system from z0 (m, 4), with the early exit."""
    common = dict(h=config.h, substeps=config.substeps, integrator=config.integrator,
                  voltage_limit=config.voltage_limit, dtype=_dtype(config),
                  chunk_size=config.kernel_chunk, devices=config.devices)
    ok = np.zeros(len(z0), dtype=bool)
    alive = np.arange(len(z0))
    z = np.asarray(z0, dtype=float)
    segments = config.segments()
    for i, periods in enumerate(segments):
        if alive.size == 0:
            break
        # Every segment uses the same reducer shape (cart over the segment, angle over its
        # last window steps), so all but a longer last segment share one compiled kernel.
        crit = ROACriteria(periods * config.substeps, config.window_steps,
                           x_limit=float(config.x_limit),
                           alpha_limit=float(config.alpha_limit))
        res = rollout(system.model, system.controller, z, periods, system.params,
                      reducer=crit, **common)
        if i == len(segments) - 1:
            ok[alive] = res.reduced["success"]
            break
        # A non-finite state fails the cart test within two steps (semi-implicit Euler
        # carries it into x), so it is dropped with the trajectories already out.
        keep = res.reduced["cart_ok"] & np.all(np.isfinite(res.z), axis=1)
        alive, z = alive[keep], res.z[keep]
    return ok


def evaluate_samples(config: ROAConfig, z0: Any) -> np.ndarray:
    """Success labels (n_systems, m) of every system of ``config`` from z0 (m, 4).

    Identical to :func:`pendulab.roa.criteria.roa_labels` with the same settings (the
    early exit only skips work whose outcome is already decided).
    """
    z0 = np.asarray(z0, dtype=float)
    if z0.ndim != 2 or z0.shape[1] != 4 or not np.all(np.isfinite(z0)):
        raise PendulabError(f"evaluate_samples: z0 must be finite initial states of shape "
                            f"(m, 4), got shape {z0.shape}")
    if len(z0) == 0:
        return np.zeros((len(config.systems), 0), dtype=bool)
    return np.stack([_labels_one(config, s, z0) for s in config.systems])


def plain_labels(config: ROAConfig, z0: Any) -> np.ndarray:
    """The same labels without the early exit, straight from
    :func:`pendulab.roa.criteria.roa_labels` (the reference the tests compare with)."""
    return np.stack([roa_labels(s.model, s.controller, z0, s.params, duration=config.duration,
                                h=config.h, substeps=config.substeps,
                                final_window=config.final_window, x_limit=config.x_limit,
                                alpha_limit=config.alpha_limit, dtype=_dtype(config),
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
