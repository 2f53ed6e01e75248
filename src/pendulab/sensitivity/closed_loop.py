"""The closed loop whose parameter sensitivity the global analysis measures, and its DGSM.

The quantities of interest are one per state: the L2 norm over time of the state
trajectory from a fixed initial condition (the paper's "l2 cost"),

    Y_j(p) = ( int_0^T z_j(t; p)^2 dt )^(1/2),   trapezoidal rule on the simulation grid,

simulated exactly as :func:`pendulab.simulation.simulate` (same ``control_step``,
integrator and step). The derivatives ``dY_j/dp_k`` are exact: forward-mode AD through
the simulation, 12 tangents.

With an ``executor`` (:mod:`pendulab._internal.executor`) the sample is cut into units
of :data:`CHUNK` points, exactly the batches :meth:`ClosedLoop.evaluate` compiles (the
last padded the same way): XLA's numbers change in the last bits with the batch shape,
so a smaller unit would not reproduce the in-process results. The sample is drawn once,
here; each unit gets its slice, and the slices come back in block order
(:func:`evaluate_on`, :func:`global_sensitivities`).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.executor import UnitExecutor, UnitsFailed, map_units
from pendulab._internal.validate import check_integer, check_positive, check_state
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import STATE_NAMES, Model, get_model
from pendulab.params import NAMES, Params
from pendulab.sensitivity.blocks import BlockStore
from pendulab.sensitivity.box import ParameterBox
from pendulab.sensitivity.checks import check_policy
from pendulab.sensitivity.estimator import (
    CONFIDENCE,
    DGSM,
    check_bootstrap,
    dgsm,
    structural_ties,
)
from pendulab.sensitivity.limits import MAX_SAMPLES, check_horizon, global_bytes
from pendulab.simulation import DEFAULT_H, DEFAULT_VOLTAGE_LIMIT, control_step

__all__ = ["CHUNK", "ClosedLoop", "GlobalSensitivity", "closed_loop", "evaluate_block",
           "evaluate_on", "global_sensitivities", "global_sensitivity"]

#: Parameter sets per compiled call of :meth:`ClosedLoop.evaluate`, and per unit of an
#: executor: the same batches, so a unit gives the in-process numbers bit for bit.
CHUNK = 1024


def _l2_norms(model, controller, p_vec, z0, *, n, substeps, h, integrator, limit):
    """``Y_j = (int_0^T z_j^2 dt)^(1/2)`` by the trapezoidal rule on the plant steps."""
    params = Params.tree_unflatten(None, tuple(p_vec[k] for k in range(len(NAMES))))
    zc = tuple(z0[i].astype(p_vec.dtype) for i in range(4))

    def period(carry, _):
        z, acc = carry
        z_next, _, states = control_step(model, controller, params, z, h=h,
                                         substeps=substeps, integrator=integrator,
                                         voltage_limit=limit)
        acc = acc + sum(jnp.stack(s) ** 2 for s in states)
        return (z_next, acc), None

    (z_end, acc), _ = jax.lax.scan(period, (zc, jnp.zeros(4, p_vec.dtype)), None, length=n)
    first, last = jnp.stack(zc) ** 2, jnp.stack(z_end) ** 2
    return jnp.sqrt(h * (acc + 0.5 * first - 0.5 * last))


@lru_cache(maxsize=32)
def _qoi_kernel(model, n, substeps, h, integrator, limit, with_grad):
    kw = dict(n=n, substeps=substeps, h=h, integrator=integrator, limit=limit)

    def one(p_vec, z0, policy):
        return _l2_norms(model, policy, p_vec, z0, **kw)

    if with_grad:
        def one_grad(p_vec, z0, policy):
            jac, y = jax.jacfwd(lambda p: (one(p, z0, policy),) * 2, has_aux=True)(p_vec)
            return y, jac
        return jax.jit(jax.vmap(one_grad, in_axes=(0, None, None)))
    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def _padded(P: np.ndarray, chunk: int):
    """``(block, keep)`` chunks of ``P``; the last is padded to one compiled shape."""
    for start in range(0, P.shape[0], chunk):
        block = P[start:start + chunk]
        pad = chunk - block.shape[0] if P.shape[0] > chunk else 0
        if pad:
            block = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)])
        yield block, block.shape[0] - pad


def _block_values(kernel, block: np.ndarray, keep: int, z0, controller: Policy,
                  with_grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """``Y`` (and ``dY/dp``) of the first ``keep`` rows of one padded block."""
    out = kernel(jnp.asarray(block), z0, controller)
    y, g = (out if with_grad else (out, None))
    return np.asarray(y)[:keep], (np.asarray(g)[:keep] if with_grad else None)


def _parameter_sets(where: str, P: Any) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[1] != len(NAMES):
        raise PendulabError(f"{where}: P must be (N, {len(NAMES)}) parameter "
                            f"sets, got shape {P.shape}")
    return P


def _check_finite(P: np.ndarray, Y: np.ndarray, G: np.ndarray | None) -> None:
    bad = ~np.all(np.isfinite(Y), axis=1)
    if G is not None:
        bad |= ~np.all(np.isfinite(G), axis=(1, 2))
    if np.any(bad):
        k = int(np.argmax(bad))
        shown = ", ".join(f"{nm}={v:.4g}" for nm, v in zip(NAMES, P[k], strict=True))
        raise PendulabError(f"the closed loop diverged (non-finite l2 norm) at "
                            f"parameter set {k}: {shown}")


@dataclass(frozen=True)
class ClosedLoop:
    """One closed-loop system and the run its quantities of interest are measured on.
    Build it with :func:`closed_loop`, which checks every field."""

    model: Model
    controller: Policy
    z0: tuple[float, float, float, float]
    horizon: float
    h: float = DEFAULT_H
    integrator: str = "semi-implicit-euler"
    control_period: float | None = None
    voltage_limit: float = DEFAULT_VOLTAGE_LIMIT

    def _kernel(self, with_grad: bool):
        n, substeps = check_horizon("ClosedLoop", self.horizon, self.h, self.control_period)
        return _qoi_kernel(self.model, n, substeps, float(self.h), self.integrator,
                           float(self.voltage_limit), with_grad)

    def evaluate(self, P: np.ndarray, *, with_grad: bool = False, chunk: int = CHUNK,
                 progress: Callable[[int], None] | None = None):
        """``Y`` (N, 4) at the parameter sets ``P`` (N, 12); with ``with_grad`` also
        ``dY/dp`` (N, 4, 12). ``progress(k)`` is called after each chunk of k points."""
        P = _parameter_sets("ClosedLoop.evaluate", P)
        chunk = check_integer("ClosedLoop.evaluate", "chunk", chunk, low=1)
        kernel = self._kernel(with_grad)
        z0 = jnp.asarray(self.z0, dtype=float)
        ys, gs = [], []
        for block, keep in _padded(P, chunk):
            y, g = _block_values(kernel, block, keep, z0, self.controller, with_grad)
            ys.append(y)
            if with_grad:
                gs.append(g)
            if progress is not None:
                progress(keep)
        Y = np.concatenate(ys)
        G = np.concatenate(gs) if with_grad else None
        _check_finite(P, Y, G)
        return (Y, G) if with_grad else Y


def closed_loop(model: str | Model, controller: Policy, z0: Any = (0.0, 0.0, 0.1, 0.0),
                horizon: float = 1.0, **kwargs: Any) -> ClosedLoop:
    """A validated :class:`ClosedLoop`: ``model`` + ``controller`` (one Policy) from
    ``z0`` for ``horizon`` seconds; the keywords (``h``, ``integrator``,
    ``control_period``, ``voltage_limit``) are those of :class:`ClosedLoop`.

    >>> from pendulab import zero
    >>> sys = closed_loop("lab", zero(), (0.0, 0.0, 0.1, 0.0), horizon=0.5)
    >>> sys.horizon, sys.z0
    (0.5, (0.0, 0.0, 0.1, 0.0))
    """
    where = "closed_loop"
    f = get_model(model)
    check_policy(where, controller)
    z = tuple(float(v) for v in check_state(where, "z0", z0))
    get_integrator(kwargs.get("integrator", "semi-implicit-euler"))
    sys = ClosedLoop(model=f, controller=controller, z0=z, horizon=horizon, **kwargs)
    check_horizon(where, sys.horizon, sys.h, sys.control_period)
    check_positive(where, "voltage_limit", sys.voltage_limit, "V")
    return sys


@dataclass(frozen=True)
class GlobalSensitivity:
    """The DGSM of one closed loop: ``measures`` (outputs = states), the samples and the
    pointwise derivatives, and the :func:`~pendulab.sensitivity.estimator.structural_ties`
    they show."""

    label: str
    measures: DGSM
    box: ParameterBox
    samples: np.ndarray
    values: np.ndarray
    grads: np.ndarray
    ties: tuple[tuple[str, ...], ...]


def global_sensitivity(system: ClosedLoop, box: ParameterBox | None = None, *,
                       samples: int = 1024, seed: int = 0, n_bootstrap: int = 1000,
                       confidence: float = CONFIDENCE, label: str = "",
                       progress: Callable[[int], None] | None = None,
                       executor: UnitExecutor | None = None,
                       store: str | Path | None = None) -> GlobalSensitivity:
    """DGSM of the four l2 norms of ``system`` over ``box``.

    Parameters
    ----------
    system : ClosedLoop
        From :func:`closed_loop`.
    box : ParameterBox, optional
        Default +/-10 % around the paper's parameters.
    samples : int
        Scrambled-Sobol points of the box, in ``[2,``
        :data:`~pendulab.sensitivity.limits.MAX_SAMPLES` ``]`` (a power of two keeps it
        balanced); their memory is estimated before they are drawn.
    seed, n_bootstrap, confidence
        The Sobol scrambling and the bootstrap of :func:`~pendulab.sensitivity.estimator.dgsm`.
    label : str
        The system's name in tables and figures.
    progress : callable, optional
        Called with the number of points done after each chunk.
    executor : UnitExecutor, optional
        Where the runs go (:func:`pendulab._internal.executor.open_executor`), one unit
        per :data:`CHUNK` points (:func:`evaluate_on`); default (or ``local``): here, in
        order. The result is the same, bit for bit, whatever the executor.

    Returns
    -------
    GlobalSensitivity
        ``nu_k = E[(dY_j/dp_k)^2]`` and the bound
        ``S_k^tot <= (b_k - a_k)^2 nu_k / (pi^2 Var Y_j)`` for every state ``j``.
    """
    plan = _plan(system, box, samples, seed, n_bootstrap, confidence, label)
    if executor is None or executor.spec.kind == "local":
        Y, G = system.evaluate(plan.samples, with_grad=True, progress=progress)
    else:
        step = None if progress is None else lambda _j, k: progress(k)
        (Y, G), = evaluate_on(executor, [(system, plan.samples, True)], labels=[label],
                              progress=step, where="global_sensitivity", store=store)
    return plan.finish(Y, G)


def global_sensitivities(systems: Sequence[tuple[str, ClosedLoop]],
                         box: ParameterBox | None = None, *, samples: int = 1024,
                         seed: int = 0, n_bootstrap: int = 1000,
                         confidence: float = CONFIDENCE,
                         progress: Callable[[int, int], None] | None = None,
                         executor: UnitExecutor | None = None,
                         store: str | Path | None = None) -> list[GlobalSensitivity]:
    """:func:`global_sensitivity` of every ``(label, system)``, all on the same sample of
    ``box``; ``progress(i, k)``: k more points of system ``i`` are done.

    Without an executor (or ``local``) the systems run one after the other, as that many
    calls of :func:`global_sensitivity`; with one, the blocks of every system are the
    units of one :func:`evaluate_on`, so the workers are kept busy across systems. Each
    system's sample is drawn (and its memory checked) before any run.
    """
    if executor is None or executor.spec.kind == "local":
        return [global_sensitivity(
            sys, box, samples=samples, seed=seed, n_bootstrap=n_bootstrap,
            confidence=confidence, label=name,
            progress=None if progress is None else lambda k, i=i: progress(i, k))
            for i, (name, sys) in enumerate(systems)]
    plans = [_plan(sys, box, samples, seed, n_bootstrap, confidence, name)
             for name, sys in systems]
    values = evaluate_on(executor, [(sys, plan.samples, True) for (_, sys), plan
                                    in zip(systems, plans, strict=True)],
                         labels=[name for name, _ in systems], progress=progress,
                         where="global_sensitivity", store=store)
    return [plan.finish(Y, G) for plan, (Y, G) in zip(plans, values, strict=True)]


@dataclass(frozen=True)
class _Plan:
    """The checked settings of one global analysis and its sample, before any run."""

    label: str
    box: ParameterBox
    samples: np.ndarray
    n_bootstrap: int
    confidence: float
    seed: int

    def finish(self, Y: np.ndarray, G: np.ndarray) -> GlobalSensitivity:
        measures = dgsm(Y, G, self.box.width, inputs=NAMES, outputs=STATE_NAMES,
                        n_bootstrap=self.n_bootstrap, confidence=self.confidence,
                        seed=self.seed)
        return GlobalSensitivity(label=self.label, measures=measures, box=self.box,
                                 samples=self.samples, values=Y, grads=G,
                                 ties=structural_ties(self.samples, G))


def _plan(system: ClosedLoop, box: ParameterBox | None, samples: int, seed: int,
          n_bootstrap: int, confidence: float, label: str) -> _Plan:
    where = "global_sensitivity"
    box = ParameterBox.around() if box is None else box
    n = check_integer(where, "samples", samples, low=2, high=MAX_SAMPLES)
    n_bootstrap, confidence, seed = check_bootstrap(where, n_bootstrap, confidence, seed)
    # the count as given: check_memory shows numbers as %g (4.1943e+06)
    check_memory(where, "samples", str(n), global_bytes(n, 0, n_bootstrap),
                 "lower samples (or n_bootstrap)")
    return _Plan(label, box, box.sample(n, seed), n_bootstrap, confidence, seed)


def evaluate_block(system: ClosedLoop, block: np.ndarray, keep: int, with_grad: bool
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """One unit: ``Y`` (and ``dY/dp``, else None) of the first ``keep`` rows of ``block``,
    one padded batch of :meth:`ClosedLoop.evaluate` (the same compiled kernel). Not
    checked for finiteness: :func:`evaluate_on` checks the whole sample, so a divergence
    names the same parameter set as in process."""
    kernel = system._kernel(with_grad)
    return _block_values(kernel, np.asarray(block, dtype=float), int(keep),
                         jnp.asarray(system.z0, dtype=float), system.controller, with_grad)


def evaluate_on(executor: UnitExecutor, jobs: Sequence[tuple[ClosedLoop, np.ndarray, bool]],
                *, labels: Sequence[str] | None = None,
                progress: Callable[[int, int], None] | None = None,
                where: str = "evaluate_on", retries: int = 2,
                store: str | Path | None = None) -> list[Any]:
    """``[system.evaluate(P, with_grad=with_grad) for system, P, with_grad in jobs]``,
    computed on ``executor``.

    The units are the :data:`CHUNK`-point blocks of every job, padded as
    :meth:`ClosedLoop.evaluate` pads them, so the numbers are those of the in-process
    loop bit for bit; the blocks are put back together in block order, whatever order
    they finished in. ``progress(j, k)``: k more points of job ``j`` are done. A unit
    that still fails after ``retries`` resubmissions ends in one
    :class:`~pendulab._internal.executor.UnitsFailed` line naming its points.
    ``store``: a folder where each finished block is kept as it arrives
    (:class:`~pendulab.sensitivity.blocks.BlockStore`); the blocks found there are not
    computed again.
    """
    names = list(labels) if labels is not None else [f"job {j}" for j in range(len(jobs))]
    units, owner, spans = [], [], []
    for j, (system, P, with_grad) in enumerate(jobs):
        _sendable(where, executor, names[j], system)
        P = _parameter_sets(where, P)
        for b, (block, keep) in enumerate(_padded(P, CHUNK)):
            units.append((system, block, keep, bool(with_grad)))
            owner.append(j)
            spans.append(f"{names[j] or f'job {j}'}: points {b * CHUNK}-{b * CHUNK + keep - 1}")
    blocks = None if store is None else BlockStore(store)
    keys = [] if blocks is None else [blocks.key(u) for u in units]
    found = {} if blocks is None else {
        i: v for i, key in enumerate(keys) if (v := blocks.load(key)) is not None}
    todo = [i for i in range(len(units)) if i not in found]
    for i in found:
        if progress is not None:
            progress(owner[i], units[i][2])

    def done(j: int, value: Any) -> None:
        i = todo[j]
        if blocks is not None:
            blocks.save(keys[i], value)
        if progress is not None:
            progress(owner[i], units[i][2])

    try:
        new = map_units(executor, evaluate_block, [units[i] for i in todo], retries=retries,
                        on_done=done, name=lambda j: spans[todo[j]])
    except UnitsFailed as err:
        kept = f"; the finished blocks are in {blocks.folder}: rerun to resume" \
            if blocks is not None else ""
        raise UnitsFailed(f"{where}: {err}{kept}", err.results, err.failures) from None
    found.update(zip(todo, new, strict=True))
    parts = [found[i] for i in range(len(units))]
    out = []
    for j, (_, P, with_grad) in enumerate(jobs):
        mine = [part for part, o in zip(parts, owner, strict=True) if o == j]
        Y = np.concatenate([y for y, _ in mine])
        G = np.concatenate([g for _, g in mine]) if with_grad else None
        _check_finite(np.asarray(P, dtype=float), Y, G)
        out.append((Y, G) if with_grad else Y)
    return out


def _sendable(where: str, executor: UnitExecutor, label: str, system: ClosedLoop) -> None:
    try:
        pickle.dumps(system)
    except Exception as err:  # what a lambda, a local function or a device raises
        raise PendulabError(f"{where}: system {label!r} cannot be sent to the workers of "
                            f"{executor.spec.text} ({type(err).__name__})") from None
