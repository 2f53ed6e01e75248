"""The closed loop whose parameter sensitivity the global analysis measures, and its DGSM.

The quantities of interest are one per state: the L2 norm over time of the state
trajectory from a fixed initial condition (the paper's "l2 cost"),

    Y_j(p) = ( int_0^T z_j(t; p)^2 dt )^(1/2),   trapezoidal rule on the simulation grid,

simulated exactly as :func:`pendulab.simulation.simulate` (same ``control_step``,
integrator and step). The derivatives ``dY_j/dp_k`` are exact: forward-mode AD through
the simulation, 12 tangents.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.validate import check_integer, check_positive, check_state
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import STATE_NAMES, Model, get_model
from pendulab.params import NAMES, Params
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

__all__ = ["ClosedLoop", "GlobalSensitivity", "closed_loop", "global_sensitivity"]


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

    def evaluate(self, P: np.ndarray, *, with_grad: bool = False, chunk: int = 1024,
                 progress: Callable[[int], None] | None = None):
        """``Y`` (N, 4) at the parameter sets ``P`` (N, 12); with ``with_grad`` also
        ``dY/dp`` (N, 4, 12). ``progress(k)`` is called after each chunk of k points."""
        P = np.asarray(P, dtype=float)
        if P.ndim != 2 or P.shape[1] != len(NAMES):
            raise PendulabError(f"ClosedLoop.evaluate: P must be (N, {len(NAMES)}) parameter "
                                f"sets, got shape {P.shape}")
        chunk = check_integer("ClosedLoop.evaluate", "chunk", chunk, low=1)
        kernel = self._kernel(with_grad)
        z0 = jnp.asarray(self.z0, dtype=float)
        ys, gs = [], []
        for block, keep in _padded(P, chunk):
            out = kernel(jnp.asarray(block), z0, self.controller)
            y, g = (out if with_grad else (out, None))
            ys.append(np.asarray(y)[:keep])
            if with_grad:
                gs.append(np.asarray(g)[:keep])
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
                       progress: Callable[[int], None] | None = None) -> GlobalSensitivity:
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

    Returns
    -------
    GlobalSensitivity
        ``nu_k = E[(dY_j/dp_k)^2]`` and the bound
        ``S_k^tot <= (b_k - a_k)^2 nu_k / (pi^2 Var Y_j)`` for every state ``j``.
    """
    where = "global_sensitivity"
    box = ParameterBox.around() if box is None else box
    n = check_integer(where, "samples", samples, low=2, high=MAX_SAMPLES)
    n_bootstrap, confidence, seed = check_bootstrap(where, n_bootstrap, confidence, seed)
    # the count as given: check_memory shows numbers as %g (4.1943e+06)
    check_memory(where, "samples", str(n), global_bytes(n, 0, n_bootstrap),
                 "lower samples (or n_bootstrap)")
    P = box.sample(n, seed)
    Y, G = system.evaluate(P, with_grad=True, progress=progress)
    measures = dgsm(Y, G, box.width, inputs=NAMES, outputs=STATE_NAMES,
                    n_bootstrap=n_bootstrap, confidence=confidence, seed=seed)
    return GlobalSensitivity(label=label, measures=measures, box=box, samples=P, values=Y,
                             grads=G, ties=structural_ties(P, G))
