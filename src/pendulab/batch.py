"""Fast batched closed-loop simulation that keeps no trajectories.

:func:`rollout` runs N closed loops (as :func:`pendulab.simulation.control_step`) and
returns the final states plus whatever a *reducer* accumulated on the way: memory O(N),
not O(N x T) as in :func:`pendulab.simulation.simulate`, for the region of attraction
(81,000 initial conditions x 4,000 steps), sensitivity sweeps and domain randomization.
Every plant step calls the registered integrator and ``model.accelerations``: the
physics is the core's, nothing is re-derived here (the kernel's layout differs, below).

Reducers
--------
A reducer is a hashable object with three methods (it is a static argument of the
compiled kernel, so use a frozen dataclass or :class:`FunctionReducer`; a plain
``(init, update[, finalize])`` tuple of functions works too)::

    init(z0) -> carry                 # z0: the 4 state components, arrays of n
    update(carry, step, z, V) -> carry  # after plant step `step` (1-based, t = step * h)
    finalize(carry) -> result

``z`` is the state after plant step ``step``, ``V`` the voltage held during that step.
Every leaf of ``carry`` and ``result`` must be *per trajectory*: leading axis of length
n, no reduction across trajectories. That is what makes the answer independent of the
chunk size and of the number of devices (the tests check it). The paper's
region-of-attraction test is one: :class:`pendulab.roa.criteria.ROACriteria`.

Why it is fast
--------------
Measured on the project's 2-core AVX-512 machine (``benchmarks/bench_batch.py``): the
paper's 4-36-10 ReLU net on the lab model, N = 81,000, 1,000 steps: about 1.4-1.6e8
closed-loop steps/s in float32 and 7.5-8e7 in float64 on two CPU devices, half that on
one (NumPy: 4e6 / 1.8e6; gymnax CartPole-v1 under ``vmap``: 1.3e7). One step of the
net costs about 1,180 floating-point operations (IEEE semantics, no fused multiply-adds),
~37 cycles per trajectory with 16 float32 lanes: the arithmetic ceiling. What it took:

* **Structure of arrays.** The state is four arrays of n (2.5x faster than n x 4), and
  the network is evaluated from them one output unit at a time (scalar weight x vector):
  elementwise arithmetic that XLA fuses into one vectorized loop (a 10 x 36 ``dot`` was
  1.3x slower).
* **The voltage is carried in the loop.** Computed from z at the top of the step, XLA
  duplicated the network into both fused loops of the new velocities; computing the next
  voltage at the *end* of each period and carrying it runs it once (1.4x).
* **Vectorizable sin/cos.** XLA:CPU calls scalar libm (2.8 ns per float32 element, against
  0.05 ns for a multiply). With ``vector_trig=True`` (default) the model gets
  :data:`~pendulab._internal.vecmath.vector_math`: Cephes' polynomials that vectorize
  (1.7x), within 1.5 ulp(1) of libm for ``|alpha| <= 1e5`` rad (float64), ``<= 8192`` rad
  (float32); tested. ``vector_trig=False`` calls ``jnp.sin``/``jnp.cos``.
* **512-bit vectors** (``xla_cpu_prefer_vector_width=512``, per computation; LLVM's x86
  default is 256): 1.1-1.2x. Fast math (~10 %) is not used: results would depend on the
  compiler.
* **Chunks** of ``chunk_size`` trajectories per device (default: balanced, at most 32,768,
  so a step's working set stays in L2) bound memory and do not change answers (bitwise;
  tested).
* **float32** is twice as fast as float64 (16 lanes instead of 8); pendulab computes in
  float64 unless told otherwise. float32 gives the float64 region-of-attraction labels
  (>= 99.9 % of the paper's box, tested), so the ROA study defaults to it.

Devices and threads
-------------------
XLA:CPU runs one of these loops on one thread (its intra-op threading made small scan
loops 2-4x *slower* than one pinned core), so the batch is split across several CPU
devices with ``jax.shard_map`` (2.0x on two cores): call :func:`configure_cpu_devices`
right after ``import pendulab`` (before JAX's backend starts; the CLI does), or set
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` before Python starts. Otherwise
:func:`rollout` uses the devices there are (``devices=None``: all local devices), ~7e7
float32 steps/s on one. Accelerators take the same path (untested).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from pendulab._internal.budget import check_memory
from pendulab._internal.devices import configure_cpu_devices
from pendulab._internal.validate import check_bool, check_integer, check_positive, out_of_range
from pendulab._internal.vecmath import vector_math
from pendulab.controllers import Policy, relu, saturate
from pendulab.errors import PendulabError
from pendulab.integrators import State, get_integrator
from pendulab.models import Model, get_model
from pendulab.params import NAMES, Params, as_params
from pendulab.simulation import DEFAULT_H, DEFAULT_VOLTAGE_LIMIT, check_controller, check_output

__all__ = ["MAX_CHUNK", "MAX_CHUNK_SIZE", "MAX_STEPS", "FunctionReducer", "Reducer",
           "RolloutResult", "configure_cpu_devices", "rollout", "vector_math"]

#: Largest number of trajectories one device takes per kernel call by default.
MAX_CHUNK = 32_768
#: Largest ``chunk_size`` accepted (trajectories per device per kernel call).
MAX_CHUNK_SIZE = 2**22
#: Most plant steps (n_steps x substeps) of a rollout; it keeps no trajectory: a time bound.
MAX_STEPS = 10**9
#: Per-device chunks are rounded up to a multiple of this (whole vector iterations).
_ALIGN = 128
#: Compiler options of the kernel (per computation, not process-wide).
_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


# -- reducers ---------------------------------------------------------------------------
class Reducer(Protocol):
    """What :func:`rollout` accumulates per trajectory (see the module docstring)."""

    def init(self, z0: State) -> Any: ...

    def update(self, carry: Any, step: Any, z: State, V: Any) -> Any: ...

    def finalize(self, carry: Any) -> Any: ...


@dataclass(frozen=True)
class FunctionReducer:
    """A reducer from plain functions (hashed by identity: define them once)."""

    init_fn: Callable[[State], Any]
    update_fn: Callable[[Any, Any, State, Any], Any]
    finalize_fn: Callable[[Any], Any] | None = None

    def init(self, z0: State) -> Any:
        return self.init_fn(z0)

    def update(self, carry: Any, step: Any, z: State, V: Any) -> Any:
        return self.update_fn(carry, step, z, V)

    def finalize(self, carry: Any) -> Any:
        return carry if self.finalize_fn is None else self.finalize_fn(carry)


# -- the kernel -------------------------------------------------------------------------
@dataclass(frozen=True)
class _PolicyStatic:
    """The static part of a Policy (what the compiled kernel specializes on)."""

    activations: tuple[str, ...]
    output_scale: float
    voltage_limit: float


def _policy_soa(spec: _PolicyStatic, weights: Sequence[Any], biases: Sequence[Any],
                z: State) -> Any:
    """The network on the four state arrays, one unit at a time (see module docstring).

    ``weights[l][k, i]`` is a scalar (one network) or an array of n (one per trajectory),
    so the same code serves both; the terms are those of ``Policy.net``, summed in order.
    """
    h: list[Any] = list(z)
    for W, b, act in zip(weights, biases, spec.activations, strict=True):
        n_out, n_in = W.shape[0], W.shape[1]
        out = []
        for k in range(n_out):
            acc = b[k]
            for i in range(n_in):
                acc = acc + W[k, i] * h[i]
            out.append(relu(acc) if act == "relu" else acc)
        h = out
    return saturate(spec.output_scale * h[0], spec.voltage_limit)


def _kernel(z0: State, params: Params, weights: Any, biases: Any, *, model: Model,
            controller: Any, integrator: str, n_steps: int, substeps: int, h: float,
            limit: float, reducer: Any, vector_trig: bool) -> tuple[State, Any, Any, Any]:
    """n_steps control periods on one shard: (z_final, V_final, reducer result, V_0)."""
    xp = vector_math if vector_trig else jnp
    step = get_integrator(integrator)

    def volts(z: State) -> Any:
        if isinstance(controller, _PolicyStatic):
            V = _policy_soa(controller, weights, biases, z)
        else:
            V = controller(jnp.stack(z, axis=-1))
        return saturate(jnp.broadcast_to(jnp.asarray(V, z[0].dtype), z[0].shape), limit)

    def period(carry: Any, _: Any) -> tuple[Any, None]:
        z, V, k, acc = carry
        for s in range(substeps):
            z = step(model, z, V, params, h, xp)
            if reducer is not None:
                acc = reducer.update(acc, k * substeps + (s + 1), z, V)
        # The next period's voltage, computed here and carried: see the module docstring.
        return (z, volts(z), k + 1, acc), None

    acc0 = reducer.init(z0) if reducer is not None else ()
    init = (tuple(z0), volts(tuple(z0)), jnp.zeros((), jnp.int32), acc0)
    (z, V, _, acc), _ = jax.lax.scan(period, init, None, length=n_steps)
    result = reducer.finalize(acc) if reducer is not None else None
    return z, V, result, init[1]  # V_0: free, and what check_policy looks at


_STATIC = ("model", "controller", "integrator", "n_steps", "substeps", "h", "limit",
           "reducer", "vector_trig", "mesh", "specs")


@partial(jax.jit, static_argnames=_STATIC, compiler_options=_COMPILER_OPTIONS)
def _sharded_kernel(z0, params, weights, biases, *, model, controller, integrator, n_steps,
                    substeps, h, limit, reducer, vector_trig, mesh, specs):
    body = partial(_kernel, model=model, controller=controller, integrator=integrator,
                   n_steps=n_steps, substeps=substeps, h=h, limit=limit, reducer=reducer,
                   vector_trig=vector_trig)
    p_spec = Params.tree_unflatten(None, [P("batch") if b else P() for b in specs[0]])
    in_specs = ((P("batch"),) * 4, p_spec, [P(None, None, "batch") if b else P()
                                            for b in specs[1]],
                [P(None, "batch") if b else P() for b in specs[2]])
    return jax.shard_map(body, mesh=mesh, in_specs=in_specs, out_specs=P("batch"),
                         check_vma=False)(z0, params, weights, biases)


# -- the API ----------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutResult:
    """``z``: final states (N, 4); ``V``: the voltage the controller commands at ``z``
    (saturated), shape (N,); ``reduced``: the reducer's result (NumPy arrays with
    leading axis N), or None without a reducer."""

    z: np.ndarray
    V: np.ndarray
    reduced: Any


def _resolve_devices(devices: Any) -> list[Any]:
    have = jax.local_devices()
    if devices is None:
        return list(have)
    if isinstance(devices, int | np.integer) and not isinstance(devices, bool):
        if not 1 <= devices <= len(have):
            raise out_of_range("rollout", "devices", devices,
                               f"an integer in [1, {len(have)}] (the local devices; see "
                               "configure_cpu_devices)")
        return list(have[:devices])
    try:
        devs = list(devices)
    except TypeError:
        raise out_of_range("rollout", "devices", devices,
                           "None, a count or a list of JAX devices") from None
    if not devs or not all(isinstance(d, jax.Device) for d in devs):
        raise PendulabError("rollout: devices must be a non-empty list of JAX devices")
    return devs


def _chunking(n: int, n_dev: int, chunk_size: int | None) -> tuple[int, int]:
    """(trajectories per device per call, number of calls)."""
    if chunk_size is None:
        calls = math.ceil(n / (n_dev * MAX_CHUNK))
        per = math.ceil(n / (calls * n_dev))
        per = min(MAX_CHUNK, _ALIGN * math.ceil(per / _ALIGN))
    else:
        per = check_integer("rollout", "chunk_size", chunk_size, low=1, high=MAX_CHUNK_SIZE)
    return per, math.ceil(n / (per * n_dev))


def _batched(z0: np.ndarray, params: Params | None, controller: Any) -> tuple[np.ndarray, int]:
    """``(z0 (N, 4), N)``: N is the largest of z0's rows, the parameters' and the Policy
    weights' leading axes; one row of z0 is shared by all."""
    sizes = [z0.shape[0]]
    if isinstance(params, Params):
        sizes += [np.shape(getattr(params, k))[0] for k in NAMES
                  if np.ndim(getattr(params, k)) == 1]
    if isinstance(controller, Policy):
        sizes += [np.shape(W)[0] for W in controller.weights if np.ndim(W) == 3]
    n = max(sizes)
    if z0.shape[0] not in (1, n):
        raise PendulabError(f"rollout: z0 has {z0.shape[0]} rows but the parameters or the "
                            f"controller are batched over {n}; allowed 1 or {n}")
    return np.broadcast_to(z0, (n, 4)), n


def _pad_to(a: np.ndarray, length: int, axis: int) -> np.ndarray:
    """Pad with copies of the last entry (valid parameters, finite states)."""
    extra = length - a.shape[axis]
    if extra == 0:
        return a
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, extra)
    return np.pad(a, pad, mode="edge")


def _prepare_params(params: Params, n: int, dtype: Any) -> tuple[dict, dict]:
    """Split parameter leaves into scalars and per-trajectory arrays of n."""
    scalars, batched = {}, {}
    for name in NAMES:
        leaf = np.asarray(getattr(params, name))
        if leaf.dtype.kind == "c":
            raise PendulabError(f"rollout: parameter {name}: rollout simulates real values; "
                                "complex (complex-step) parameters need pendulab.simulation")
        if leaf.ndim == 0 or leaf.shape == (1,):
            scalars[name] = leaf.reshape(()).astype(dtype)
        elif leaf.shape == (n,):
            batched[name] = leaf.astype(dtype)
        else:
            raise out_of_range("rollout", f"params.{name} shape", leaf.shape,
                               f"() or ({n},) (the batch)")
    return scalars, batched


def _prepare_controller(controller: Any, n: int, dtype: Any):
    """-> (static spec, [(array, batched?)] weights, same for biases)."""
    # a network of the state runs in the kernel's own layout; one of other features
    # (a swing-up's sin/cos) runs as any callable controller, compiled into the kernel
    if isinstance(controller, Policy) and controller.features == "state":
        spec = _PolicyStatic(tuple(controller.activations), float(controller.output_scale),
                             float(controller.voltage_limit))
        weights, biases = [], []
        for i, (W, b) in enumerate(zip(controller.weights, controller.biases, strict=True)):
            W, b = np.asarray(W), np.asarray(b)
            w_ok = W.ndim == 2 or (W.ndim == 3 and W.shape[0] == n)
            b_ok = b.ndim == 1 or (b.ndim == 2 and b.shape[0] == n)
            if not (w_ok and b_ok and W.shape[-2] == b.shape[-1]):
                raise PendulabError(f"rollout: controller layer {i}: weight shape {W.shape} / bias "
                                    f"shape {b.shape}; allowed (out, in) or ({n}, out, in) "
                                    f"/ (out,) or ({n}, out)")
            # one network per trajectory: trajectory axis last (structure of arrays)
            weights.append((np.moveaxis(W, 0, -1).astype(dtype), True) if W.ndim == 3
                           else (W.astype(dtype), False))
            biases.append((np.moveaxis(b, 0, -1).astype(dtype), True) if b.ndim == 2
                          else (b.astype(dtype), False))
        return spec, weights, biases
    check_controller("rollout", controller, (n,), dtype)
    try:
        hash(controller)
    except TypeError:
        raise PendulabError("rollout: controller: a callable controller must be hashable "
                            "(it is compiled into the kernel)") from None
    return controller, [], []


def _check_dtype(dtype: Any) -> np.dtype:
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise out_of_range("rollout", "dtype", dtype, "one of float32, float64") from None
    if dt not in (np.float32, np.float64):
        raise out_of_range("rollout", "dtype", dt, "one of float32, float64")
    if dt == np.float64 and not jax.config.jax_enable_x64:
        raise PendulabError("rollout: dtype float64 needs jax_enable_x64 (pendulab turns it "
                            "on at import; something turned it off)")
    return dt


def _check_z0(z0: Any) -> np.ndarray:
    z0 = np.asarray(z0)
    if z0.ndim == 1:
        z0 = z0[None, :]
    if z0.ndim != 2 or z0.shape[1] != 4 or z0.shape[0] < 1 or z0.dtype.kind not in "iuf":
        raise PendulabError(f"rollout: z0 must be a real array of shape (N, 4) or (4,) (x, "
                            f"x_dot, alpha, alpha_dot), got shape {z0.shape} and dtype "
                            f"{z0.dtype}")
    if not np.all(np.isfinite(z0)):
        raise PendulabError("rollout: z0: initial states must be finite")
    return z0


def _check_reducer(reducer: Any, plant_steps: int) -> Any:
    if isinstance(reducer, tuple) and len(reducer) in (2, 3) and all(map(callable, reducer)):
        reducer = FunctionReducer(*reducer)  # an (init, update[, finalize]) tuple
    if reducer is None:
        return None
    for method in ("init", "update", "finalize"):
        if not callable(getattr(reducer, method, None)):
            raise PendulabError(f"rollout: reducer must have init, update and finalize "
                                f"methods; {type(reducer).__name__} has no {method}()")
    try:
        hash(reducer)
    except TypeError:
        raise PendulabError("rollout: reducer must be hashable (a frozen dataclass or "
                            "FunctionReducer)") from None
    expected = getattr(reducer, "n_plant_steps", None)
    if expected is not None and expected != plant_steps:
        raise PendulabError(f"rollout: reducer expects {expected} plant steps, the run has "
                            f"{plant_steps} (n_steps x substeps)")
    return reducer


class _Layout:
    """The kernel's inputs padded to ``calls`` chunks of ``width`` trajectories, and their
    sharding: per-trajectory leaves split along ``batch``, shared ones replicated."""

    def __init__(self, z0: np.ndarray, params: Params | None, controller: Any, n: int,
                 n_dev: int, chunk_size: int | None, dt: np.dtype) -> None:
        per, self.calls = _chunking(n, n_dev, chunk_size)
        self.width = per * n_dev
        total = self.width * self.calls
        self.scal, bat = _prepare_params(params, n, dt)
        self.controller, weights, biases = _prepare_controller(controller, n, dt)
        # held at once: the padded inputs, the kernel's outputs and their NumPy copies
        per_traj = 5 + len(bat) + sum(w.size // n for w, b in weights + biases if b)
        check_memory("rollout", "chunk_size" if chunk_size else "trajectories",
                     chunk_size or n, 3 * total * dt.itemsize * per_traj,
                     "lower chunk_size or roll out fewer trajectories at a time")
        self.z_cols = [_pad_to(z0[:, i].astype(dt), total, 0) for i in range(4)]
        self.bat = {k: _pad_to(v, total, 0) for k, v in bat.items()}
        self.weights = [(_pad_to(w, total, -1) if b else w, b) for w, b in weights]
        self.biases = [(_pad_to(w, total, -1) if b else w, b) for w, b in biases]
        # which leaves are per trajectory: hashable, a static argument of the kernel
        self.specs = (tuple(k in self.bat for k in NAMES), tuple(b for _, b in self.weights),
                      tuple(b for _, b in self.biases))

    def chunk(self, c: int) -> tuple[Any, Any, Any, Any]:
        """The arguments ``(z0, params, weights, biases)`` of kernel call ``c``."""
        sl = slice(c * self.width, (c + 1) * self.width)
        zc = tuple(col[sl] for col in self.z_cols)
        pc = Params.tree_unflatten(None, [self.bat[k][sl] if k in self.bat else self.scal[k]
                                          for k in NAMES])
        wc = [w[..., sl] if b else w for w, b in self.weights]
        bc = [w[..., sl] if b else w for w, b in self.biases]
        return zc, pc, wc, bc


def _gather(outs: list[Any], n: int, reducer: Any) -> tuple[RolloutResult, np.ndarray]:
    """The kernel calls' outputs as one result of n trajectories (padding dropped), and
    the voltages at the initial states."""
    z = np.concatenate([np.stack([np.asarray(a) for a in o[0]], axis=-1) for o in outs])[:n]
    V, V0 = (np.concatenate([np.asarray(o[i]) for o in outs])[:n] for i in (1, 3))
    reduced = None
    if reducer is not None:
        reduced = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n],
                               *[o[2] for o in outs])
    return RolloutResult(z=z, V=V, reduced=reduced), V0


def rollout(model: str | Model, controller: Any, z0: Any, n_steps: int,
            params: Params | None = None, *, h: float = DEFAULT_H, substeps: int = 1,
            integrator: str = "semi-implicit-euler",
            voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, dtype: Any = jnp.float64,
            chunk_size: int | None = None, reducer: Reducer | None = None,
            devices: Any = None, vector_trig: bool = True, check_policy: bool = False,
            ) -> RolloutResult:
    """Run ``n_steps`` control periods of the closed loop from each row of ``z0``.

    Each control period holds ``V = clip(pi(z), -V_max, V_max)`` for ``substeps`` plant
    steps ``z <- step(f, z, V, p, h)`` (:func:`pendulab.simulation.control_step`).

    Parameters
    ----------
    model, controller
        A model (name or :class:`~pendulab.models.Model`); a
        :class:`~pendulab.controllers.Policy`, array by array unbatched (``(out, in)``,
        ``(out,)``) or one network per trajectory (``(N, out, in)``, ``(N, out)``), or any
        hashable callable ``z (n, 4) -> V`` (unbatched, at its own speed).
    z0 : array (N, 4) or (4,)
        Initial states; one state is shared by N parameter sets or controllers.
    n_steps, params, h, substeps, integrator, voltage_limit
        The run: control period ``substeps * h``, at most :data:`MAX_STEPS` plant steps;
        each :class:`~pendulab.params.Params` leaf a scalar or an array of N (domain
        randomization, sensitivity sweeps); a mapping ``{name: value}`` is validated.
    dtype
        ``jnp.float64`` (default) or ``jnp.float32`` (2x faster; use it where a test shows
        the answer does not change).
    chunk_size, devices
        Trajectories per device per kernel call (at most :data:`MAX_CHUNK_SIZE`; the
        padded batch must fit in half the free memory); None (all local devices), a count
        or a list of devices. Neither changes the result.
    reducer
        A :class:`Reducer` (sees every plant step) or an ``(init, update[, finalize])`` tuple.
    vector_trig
        Call the model with the vectorizable sin/cos (see the module docstring).
    check_policy
        Raise a :class:`PendulabError` when the controller's output is NaN at a finite
        initial or final state (checked after the run, at no cost in the loop).

    Returns
    -------
    RolloutResult
        Final states (a diverged trajectory ends as NaN/inf, unchecked), final voltages,
        the reducer's result.
    """
    f = get_model(model)
    get_integrator(integrator)
    params = as_params(params, "rollout")
    substeps = check_integer("rollout", "substeps", substeps, low=1, high=MAX_STEPS)
    n_steps = check_integer("rollout", "n_steps", n_steps, low=1, high=MAX_STEPS // substeps)
    h = check_positive("rollout", "h", h, "s")
    limit = check_positive("rollout", "voltage_limit", voltage_limit, "V")
    dt = _check_dtype(dtype)
    z0 = _check_z0(z0)
    reducer = _check_reducer(reducer, n_steps * substeps)
    vector_trig = check_bool("rollout", "vector_trig", vector_trig)
    check_policy = check_bool("rollout", "check_policy", check_policy)
    z0, n = _batched(z0, params, controller)
    devs = _resolve_devices(devices)
    layout = _Layout(z0, params, controller, n, len(devs), chunk_size, dt)
    static = dict(model=f, controller=layout.controller, integrator=integrator,
                  n_steps=n_steps, substeps=substeps, h=h, limit=limit, reducer=reducer,
                  vector_trig=vector_trig, mesh=Mesh(np.array(devs), ("batch",)),
                  specs=layout.specs)
    # dispatch is asynchronous: all chunks are queued before the first result is read
    outs = [_sharded_kernel(*layout.chunk(c), **static) for c in range(layout.calls)]
    res, V0 = _gather(outs, n, reducer)
    if check_policy:
        check_output("rollout", z0, V0, "the initial ")
        check_output("rollout", res.z, res.V, "the final ")
    return res
