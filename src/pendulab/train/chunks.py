"""The compiled chunk of :mod:`pendulab.train.reinforce`, run over the seeds and devices.

A configuration becomes the kernel's static structure (:func:`kernel_spec`) and its
traced numbers (:func:`hyper`); :class:`ChunkRunner` pads the seeds to whole lane groups
per device, runs one compiled call of ``updates_per_call`` updates on every device and
returns the unpadded state and metrics. Compiled executables are cached per device and
argument layout (:func:`clear_executables` empties the cache, for timing compilation).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import jax
import numpy as np

from pendulab._internal.validate import check_integer
from pendulab.models import get_model
from pendulab.params import Params
from pendulab.train import reinforce as R
from pendulab.train.config import TrainConfig
from pendulab.train.transfer import transfer_spec

__all__ = ["ChunkRunner", "call_chunk", "choose_devices", "clear_executables", "hyper",
           "initial_state", "kernel_spec", "pad_seeds"]


def _divisor_at_most(n: int, cap: int) -> int:
    return max(d for d in range(1, min(n, cap) + 1) if n % d == 0)


def kernel_spec(cfg: TrainConfig) -> R.KernelSpec:
    """The structure the kernel compiles for (a new one only when these change)."""
    return R.KernelSpec(
        model=get_model(cfg.model), integrator=cfg.integrator, h=float(cfg.h),
        horizon=cfg.horizon, hidden=tuple(cfg.hidden),
        episodes_per_update=cfg.episodes_per_update, updates_per_call=cfg.updates_per_call,
        normalize_returns=cfg.normalize_returns, window=cfg.window, dtype=cfg.dtype,
        unroll=_divisor_at_most(cfg.horizon, 50), grad_block=_divisor_at_most(cfg.horizon, 200),
        transfer=transfer_spec(cfg))


def hyper(cfg: TrainConfig) -> R.Hyper:
    """The numeric hyperparameters (traced: changing them does not recompile)."""
    return R.Hyper.make(
        cfg.dtype, gamma=cfg.gamma, std_floor=cfg.std_floor, action_scale=cfg.action_scale,
        x_threshold=cfg.x_threshold, alpha_threshold=cfg.alpha_threshold,
        init_low=(cfg.init_low,) * 4, init_high=(cfg.init_high,) * 4,
        lr=cfg.learning_rate, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
        entropy_coef=cfg.entropy_coef, threshold=cfg.threshold,
        max_episodes=cfg.max_episodes)


def initial_state(cfg: TrainConfig) -> R.TrainState:
    """The training state before the first episode of every seed of ``cfg``."""
    return R.init_state(kernel_spec(cfg), np.asarray(cfg.seeds))


_EXECUTABLES: dict[tuple, Any] = {}


def clear_executables() -> None:
    """Forget the compiled chunks (the next call compiles, as in a fresh process)."""
    _EXECUTABLES.clear()


def _executables(spec: R.KernelSpec, args: list[tuple]) -> list[Any]:
    """The compiled chunk for each device's arguments (cached).

    One compilation per device (an executable is bound to its device); they run in
    parallel threads, since XLA compiles without holding the GIL.
    """
    from concurrent.futures import ThreadPoolExecutor

    fn = jax.jit(partial(R.chunk, spec))
    keys = [(spec, next(iter(jax.tree.leaves(a)[0].devices())),
             jax.tree.structure(a), tuple((x.shape, x.dtype) for x in jax.tree.leaves(a)))
            for a in args]
    todo = [(k, a) for k, a in zip(keys, args, strict=True) if k not in _EXECUTABLES]
    if todo:
        with ThreadPoolExecutor(len(todo)) as pool:
            done = list(pool.map(lambda ka: fn.lower(*ka[1]).compile(), todo))
        if len(_EXECUTABLES) > 64:
            _EXECUTABLES.clear()
        _EXECUTABLES.update({k: c for (k, _), c in zip(todo, done, strict=True)})
    return [_EXECUTABLES[k] for k in keys]


def call_chunk(spec: R.KernelSpec, hp: R.Hyper, physics: Params, seeds: np.ndarray,
               state: R.TrainState, n_dev: int) -> tuple[R.TrainState, dict[str, np.ndarray]]:
    """Run a chunk with the seeds split over ``n_dev`` CPU devices.

    Not ``shard_map``: each device runs the *same* single-device program on its share
    (dispatch is asynchronous, so the devices run concurrently). A partitioned program
    is compiled differently, and a seed's result would depend on the device count.
    ``len(seeds)`` must be a multiple of ``n_dev * spec.lanes`` (see :func:`pad_seeds`).
    """
    per = len(seeds) // n_dev
    args = [jax.device_put((hp, physics, seeds[d * per:(d + 1) * per],
                            jax.tree.map(lambda x, d=d: x[d * per:(d + 1) * per], state)), dev)
            for d, dev in enumerate(jax.devices()[:n_dev])]
    outs = jax.device_get([ex(*a) for ex, a in zip(_executables(spec, args), args,
                                                     strict=True)])
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *[o[0] for o in outs]), \
        jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *[o[1] for o in outs])


def choose_devices(n_seeds: int, devices: int | None, where: str = "train") -> int:
    """The CPU devices to split ``n_seeds`` over: ``devices``, checked against those
    there are (see :func:`pendulab._internal.devices.configure_cpu_devices`), or by
    default one per 4 seeds, at most all. A device runs 8 lanes whatever the seeds, but
    the gradients are per seed, so splitting pays from about 5 seeds on; each device
    compiles its own executable (in parallel)."""
    have = len(jax.devices())
    if devices is None:
        return max(1, min(have, math.ceil(n_seeds / 4)))
    return check_integer(where, "devices", devices, low=1, high=have)


def pad_seeds(state: R.TrainState, seeds: np.ndarray, n: int, max_episodes: int
              ) -> tuple[R.TrainState, np.ndarray]:
    """Pad to ``n`` seeds with inert copies (episode = max: they never train)."""
    extra = n - len(seeds)
    if extra == 0:
        return state, seeds
    state = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], extra, 0)]), state)
    state = state._replace(episode=state.episode.copy())
    state.episode[-extra:] = max_episodes
    return state, np.concatenate([seeds, np.repeat(seeds[-1:], extra)])


class ChunkRunner:
    """One configuration's compiled calls: ``runner(state) -> (state, metrics)``.

    ``state`` and the returned state hold the configuration's seeds only; metrics are
    ``(updates_per_call, S[, E])`` arrays: ``return``, ``length``, ``trained`` (the seed
    trained in that update) and ``running`` (mean of the last ``window`` returns, NaN
    before ``window`` episodes).
    """

    def __init__(self, cfg: TrainConfig, n_dev: int) -> None:
        self.cfg, self.n_dev = cfg, n_dev
        self.spec, self.hp = kernel_spec(cfg), hyper(cfg)
        self.seeds = np.asarray(cfg.seeds, np.int64)
        lanes = n_dev * self.spec.lanes
        self.n_pad = lanes * math.ceil(len(self.seeds) / lanes)
        self.physics = R.physics_leaves(Params(**cfg.params), self.spec.np_dtype)

    def __call__(self, state: R.TrainState) -> tuple[R.TrainState, dict[str, np.ndarray]]:
        S = len(self.seeds)
        padded, seeds_p = pad_seeds(state, self.seeds, self.n_pad, self.cfg.max_episodes)
        new, m = call_chunk(self.spec, self.hp, self.physics, seeds_p, padded, self.n_dev)
        new = jax.tree.map(lambda x: np.asarray(x)[:S], new)
        return new, {k: np.asarray(v)[:, :S] for k, v in m.items()}
