r"""The atlas's batched runs: many (controller, knob, value) points in one compiled call.

Two evaluators, one per success definition's plant:

* :func:`criterion_successes` - the paper's criterion (:mod:`pendulab.evaluate.metrics`:
  ``|x| <= 0.2 m`` and ``|alpha| <= 0.2 rad`` at every step of 20 s) from the
  evaluation's starts, on the nominal model (``lab``) with each point's true parameters
  ``p = p_nominal (1 + delta)``: all points of a controller in ONE
  :func:`pendulab.batch.rollout` with per-trajectory parameters.
* :func:`lab_successes` - runs of the virtual lab (:func:`pendulab.virtual_lab.kernel.
  run_kernel`, the lab's own compiled loop, unchanged), every point's configuration
  arrays (filter matrices, resolutions, noise, friction, DAC, taps, watchdog) and true
  parameters batched with ``jax.vmap`` on top of the kernel's own vmap over runs, the
  points split over the CPU devices with ``jax.shard_map``. Points whose configuration
  changes the compiled program (the loop delay, the controller rate, the velocity
  estimator) are grouped by that static part, one call per group. The controllers ride
  along as one :class:`Switch`: every controller is evaluated and the point's is
  selected, so all controllers share one compilation.

Point counts are padded (copies of the last point) to the largest count a call has had,
so that shrinking batches reuse compiled programs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from pendulab._internal.budget import check_memory
from pendulab.batch import rollout
from pendulab.controllers import Policy
from pendulab.evaluate.core import EvalSettings
from pendulab.evaluate.metrics import EpisodeMetrics
from pendulab.params import NAMES, Params
from pendulab.simulation import steps_in
from pendulab.virtual_lab.config import RECORD_BYTES, LabConfig
from pendulab.virtual_lab.draws import run_keys, true_params
from pendulab.virtual_lab.kernel import LoopStatic, run_kernel, shared_inputs
from pendulab.virtual_lab.lab import loop_static
from pendulab.virtual_lab.sensors import tap_velocity
from pendulab.virtual_lab.taps import CALIBRATION_WINDOW, tap_impulses, tap_velocities

__all__ = ["LabBase", "LabPoint", "Switch", "criterion_successes", "lab_base", "lab_point",
           "lab_successes", "mid_run_sample", "peak_window", "shift_params"]


@jax.tree_util.register_pytree_node_class
class Switch:
    """Several controllers as one: ``u = (pi_0(y), pi_1(y), ...)[index]``."""

    def __init__(self, policies: Sequence[Policy], index: Any) -> None:
        self.policies, self.index = tuple(policies), index

    def tree_flatten(self):
        return (self.policies, self.index), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)

    def __call__(self, y: Any) -> Any:
        if len(self.policies) == 1:
            return self.policies[0](y)
        return jnp.stack([p(y) for p in self.policies])[self.index]


@dataclass(frozen=True)
class LabBase:
    """What every lab point shares: the base configuration, nominal and drawn true
    parameters, the runs' initial states and noise keys, the controllers."""

    config: LabConfig
    nominal: Params
    true: Params
    z0: np.ndarray
    keys: np.ndarray
    controllers: tuple[Policy, ...]


@dataclass(frozen=True)
class LabPoint:
    """One point: controller index, static loop, shared arrays, true parameters."""

    controller: int
    static: LoopStatic
    shared: dict
    params: Params


def lab_base(cfg: LabConfig, nominal: Params, z0: Any, controllers: Sequence[Policy]
             ) -> LabBase:
    """The base of lab points; ``z0`` (runs, 4) replaces the drawn initial states."""
    keys = np.stack([np.asarray(k[2]) for k in run_keys(cfg.protocol.seed, cfg.protocol.runs)])
    return LabBase(cfg, nominal, true_params(cfg, nominal), np.asarray(z0, float), keys,
                   tuple(controllers))


def shift_params(p: Params, nominal: Params, deltas: Mapping[str, float]) -> Params:
    """``p`` with ``nominal * delta`` added to each named parameter (a change of the
    virtual lab's ``param_offset`` by ``delta``)."""
    leaves = [np.asarray(getattr(p, n), float) + float(getattr(nominal, n)) * deltas.get(n, 0.0)
              if n in deltas else np.asarray(getattr(p, n), float) for n in NAMES]
    return Params.tree_unflatten(None, leaves)


def mid_run_sample(cfg: LabConfig) -> int:
    """The sample of the atlas's extra tap: mid-run."""
    return min(math.ceil(0.5 * cfg.n_samples), cfg.n_samples - 1)


def peak_window(cfg: LabConfig) -> tuple[int, int]:
    """Samples ``(k0, k1)`` in which the extra tap's peak deflection is measured: the
    virtual lab's swing-out window (:data:`~pendulab.virtual_lab.taps.CALIBRATION_WINDOW`)
    from the tap, as in :func:`pendulab.virtual_lab.metrics.recovery`."""
    k0 = mid_run_sample(cfg)
    return k0, min(k0 + steps_in(CALIBRATION_WINDOW, cfg.period), cfg.n_samples)


def lab_point(base: LabBase, controller: int, cfg: LabConfig | None = None,
              deltas: Mapping[str, float] | None = None, tap_deg: float = 0.0) -> LabPoint:
    """A point: ``cfg`` (default the base's), the true parameters shifted by ``deltas``,
    and an extra energy-calibrated counter-clockwise tap of ``tap_deg`` at mid-run."""
    cfg = base.config if cfg is None else cfg
    ctrl = base.controllers[controller]
    kicks = tap_impulses(cfg, tap_velocities(cfg, base.nominal, ctrl))
    if tap_deg:
        kicks[mid_run_sample(cfg)] += tap_velocity(math.radians(tap_deg), base.nominal)
    shared = shared_inputs(cfg, [0.0] * len(cfg.protocol.taps))
    shared["kicks"] = jnp.asarray(kicks)
    p = shift_params(base.true, base.nominal, deltas or {})
    # the delay traced through a ring buffer: one compiled program for every delay the
    # bisection tries (compiled in, each value was its own compilation, ~2-3 s)
    ring = max(DELAY_RING, cfg.loop.delay)
    static = dataclasses.replace(loop_static(cfg, friction=True), delay=0, ring=ring)
    shared["delay"] = jnp.asarray(cfg.loop.delay)
    return LabPoint(controller, static, shared, p)


#: Ring-buffer length of the traced loop delay (samples): above the delay knob's search
#: end (150 ms at 500 Hz is 75 samples); a longer delay gets a longer ring.
DELAY_RING = 128


def _padded(n: int, multiple: int) -> int:
    return multiple * math.ceil(max(n, 1) / multiple)


@partial(jax.jit, static_argnames=("s", "mesh", "window"))
def _group_kernel(policies, index, shared, params, z0, keys, *, s: LoopStatic, mesh: Mesh,
                  window: tuple[int, int] | None = None):
    """Survival (status 0) of every run of every point of one static group; with
    ``window = (k0, k1)`` also the largest true ``alpha`` of any run over samples
    ``k0 <= k < k1`` (a tap's peak deflection, as :mod:`pendulab.virtual_lab.metrics`
    measures it)."""

    def body(policies, index, shared, params, z0, keys):
        def one(i, sh, p):
            rec, status, _ = run_kernel(Switch(policies, i), sh, p, z0, keys, s=s)
            alive = jnp.sum(status == 0)
            if window is None:
                return alive, jnp.zeros(())
            return alive, jnp.max(rec[0][:, window[0]:window[1], 2])
        return jax.vmap(one)(index, shared, params)

    return jax.shard_map(body, mesh=mesh, in_specs=(P(), P("p"), P("p"), P("p"), P(), P()),
                         out_specs=(P("p"), P("p")), check_vma=False)(
        policies, index, shared, params, z0, keys)


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


#: A static group of at least this many points runs one call per controller (each
#: evaluates only its own controller); smaller groups share one call (and compilation)
#: through a :class:`Switch` of all controllers.
SPLIT_POINTS = 4


def _groups(points: Sequence[LabPoint], widths: dict, split: bool = False
            ) -> list[tuple[LoopStatic, tuple[int, ...] | None, list[int]]]:
    """(static, controllers in the call or None for all, point indices) of every call: a
    group is split by controller when large, when its split calls exist already or when
    ``split``."""
    by_static: dict[LoopStatic, list[int]] = {}
    for i, pt in enumerate(points):
        by_static.setdefault(pt.static, []).append(i)
    out = []
    for s, idx in by_static.items():
        ctrls = sorted({points[i].controller for i in idx})
        known = all((s, (c,)) in widths for c in ctrls)
        if (len(idx) >= SPLIT_POINTS or known or split) and len(ctrls) > 1:
            out += [(s, (c,), [i for i in idx if points[i].controller == c]) for c in ctrls]
        else:
            out.append((s, None, idx))
    return out


def lab_successes(base: LabBase, points: Sequence[LabPoint], widths: dict | None = None,
                  window: tuple[int, int] | None = None) -> np.ndarray:
    """Surviving runs at every point (one compiled call per static group, or per
    controller in a large group). ``widths`` (call -> padded width, updated) keeps a
    call's width across calls, so that a shrinking group reuses its compiled program.
    With ``window`` (samples ``k0, k1``) an array ``(points, 2)``: the surviving runs and
    the largest true ``alpha`` (rad) of any run in the window.

    Calls whose program is new (each controller rate the bisection tries is one, about
    2 s to compile) run in a worker thread beside the calls already compiled: pendulab
    turns JAX's asynchronous CPU dispatch off for the rig loop, so without the thread
    a compilation would wait for the runs before it."""
    widths = {} if widths is None else widths
    out = np.zeros((len(points), 2))
    devs = jax.local_devices()
    mesh = Mesh(np.array(devs), ("p",))
    runs = base.z0.shape[0]
    calls = []
    # a peak (a continuous value, unlike a count) is bit-identical only between two runs
    # of one program: one controller per call, as a unit on an executor runs it, ...
    for s, ctrls, idx in _groups(points, widths, split=window is not None):
        # ... and of the same width (the batch's size changes the arithmetic's order)
        key = (s, ctrls) if window is None else (s, ctrls, window)
        known = key in widths
        width = max(_padded(len(idx), len(devs)), widths.get(key, 0))
        widths[key] = width
        check_memory("atlas", "--runs", runs, width * runs * s.n * RECORD_BYTES,
                     "lower --runs or give fewer --knob")
        sel = idx + [idx[-1]] * (width - len(idx))
        policies = base.controllers if ctrls is None else tuple(
            base.controllers[c] for c in ctrls)
        index = jnp.asarray([0 if ctrls else points[i].controller for i in sel])
        args = (policies, index, _stack([points[i].shared for i in sel]),
                _stack([points[i].params for i in sel]), jnp.asarray(base.z0),
                jnp.asarray(base.keys))
        calls.append((known, idx, partial(_group_kernel, *args, s=s, mesh=mesh,
                                          window=window)))

    def run(call) -> None:
        _, idx, kernel = call
        alive, peak = kernel()
        out[idx] = np.stack([np.asarray(alive), np.asarray(peak)], axis=1)[:len(idx)]

    new = [c for c in calls if not c[0]]
    if len(new) < 2 and len(new) == len(calls):
        for c in calls:
            run(c)
        return _result(out, window)
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = [pool.submit(run, c) for c in new]
        for c in calls:
            if c[0]:
                run(c)
        for f in pending:
            f.result()
    return _result(out, window)


def _result(out: np.ndarray, window: tuple[int, int] | None) -> np.ndarray:
    return out if window is not None else out[:, 0].astype(np.int64)


def criterion_successes(controllers: Sequence[Policy], nominal: Params, z0: np.ndarray,
                        settings: EvalSettings,
                        points: Sequence[tuple[int, Mapping[str, float]]],
                        dtype: Any = jnp.float64, widths: dict | None = None,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Successes of the paper's criterion at every ``(controller, deltas)`` point.

    One :func:`~pendulab.batch.rollout` per controller of all its points x starts, the
    lab model with per-trajectory true parameters ``p_nominal (1 + delta)``, the
    evaluation's simulation (``settings``: semi-implicit Euler, ``h``, the voltage limit)
    and its reducer (:class:`~pendulab.evaluate.metrics.EpisodeMetrics`: inside the
    bounds at every step, finite). Returns the successes and, per point, the mean peak
    ``|x|`` over its runs (``inf`` if one diverged): a tie-break for rankings.
    """
    runs = z0.shape[0]
    widths = {} if widths is None else widths
    out = np.zeros(len(points), dtype=np.int64)
    score = np.zeros(len(points))
    reducer = EpisodeMetrics(n_plant_steps=settings.n_steps, x_bound=settings.x_bound,
                             alpha_bound=settings.alpha_bound,
                             settle_alpha=settings.settle_alpha)
    for ci, ctrl in enumerate(controllers):
        idx = [i for i, (c, _) in enumerate(points) if c == ci]
        if not idx:
            continue
        width = max(_padded(len(idx), 1), widths.get((ci, runs), 0))
        widths[(ci, runs)] = width
        sel = idx + [idx[-1]] * (width - len(idx))
        cols = {}
        for name in NAMES:
            nom = float(getattr(nominal, name))
            cols[name] = np.concatenate([np.full(runs, nom * (1.0 + points[i][1].get(name, 0.0)))
                                         for i in sel])
        res = rollout("lab", ctrl, np.tile(z0, (width, 1)), settings.n_steps,
                      Params.tree_unflatten(None, [cols[n] for n in NAMES]), h=settings.h,
                      voltage_limit=settings.voltage_limit, dtype=dtype, reducer=reducer)
        ok = np.asarray(res.reduced["alive"], bool) & np.asarray(res.reduced["finite"], bool)
        out[idx] = ok.reshape(width, runs).sum(axis=1)[:len(idx)]
        peak = np.where(np.asarray(res.reduced["finite"], bool),
                        np.asarray(res.reduced["max_abs_x"], float), np.inf)
        score[idx] = peak.reshape(width, runs).mean(axis=1)[:len(idx)]
    return out, score
