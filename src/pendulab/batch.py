"""Fast batched closed-loop simulation that keeps no trajectories.

:func:`rollout` runs N closed loops (controller sampled every control period, voltage
saturated, zero-order hold, ``substeps`` plant steps, exactly as
:func:`pendulab.simulation.control_step`) and returns the final states plus whatever a
*reducer* accumulated on the way. Memory is O(N), not O(N x T) as in
:func:`pendulab.simulation.simulate`, so the region-of-attraction estimate (81,000 initial
conditions x 4,000 steps), sensitivity sweeps and domain randomization can use it.
The physics is the core's: every plant step calls the registered integrator, which
calls ``model.accelerations``; nothing is re-derived here.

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
chunk size and of the number of devices (the tests check it). :class:`ROACriteria` is
the paper's region-of-attraction test (section 4): ``|x| <= 0.2 m`` at every step and
``|alpha| < 0.05 rad`` throughout the final second; :func:`roa_labels` runs it.

Batching
--------
``z0`` has shape (N, 4), or (4,) for one state shared by all. Each parameter of
:class:`~pendulab.params.Params` may be a scalar or an array of N (one parameter set per
trajectory: domain randomization, sensitivity sweeps). A
:class:`~pendulab.controllers.Policy` may have unbatched weights (``(out, in)``) or one
network per trajectory (``(N, out, in)``, biases ``(N, out)``), array by array. Any
other callable ``controller(z) -> V`` (``z`` of shape (n, 4)) works too, unbatched and
at the speed of whatever it does.

Why it is fast (measured on the project's 2-core AVX-512 machine; see
``benchmarks/bench_batch.py``)
------------------------------------------------------------------------------------
The paper's 4-36-10 ReLU net on the lab model, N = 81,000, 1,000 steps: about 1.4-1.6e8
closed-loop steps/s in float32 and 7.5-8e7 in float64 on two CPU devices, half that on
one (NumPy: 4e6 / 1.8e6; gymnax CartPole-v1 under ``vmap``: 1.3e7). One step of the
net costs about 1,180 floating-point operations (XLA:CPU keeps IEEE semantics, so no
fused multiply-adds), i.e. ~37 cycles per trajectory with 16 float32 lanes: the kernel
runs at that arithmetic ceiling, ~8e7 steps/s per core. What it took:

* **Structure of arrays.** The state is four arrays of n (2.5x faster than an n x 4
  array), and the network is evaluated from those four arrays, one output unit at a
  time, as scalar-weight x vector products: the whole 4-36-10-1 ReLU net becomes
  plain elementwise arithmetic that XLA fuses into one vectorized loop, with no small
  matrix products (a 10 x 36 ``dot`` per step was 1.3x slower).
* **The voltage is carried in the loop.** Written naively (V computed from z at the top
  of the step), XLA duplicates the whole network into both of the fused loops that
  produce the two new velocities, so the network runs twice per step. Computing the
  next voltage at the *end* of each period and carrying it makes V a loop variable,
  computed once (1.4x).
* **Vectorizable sin/cos.** XLA:CPU lowers ``sin``/``cos`` to scalar libm calls
  (2.8 ns per element in float32, against 0.05 ns for a multiply), which made the
  trigonometry of the lab model cost more than the network. With ``vector_trig=True``
  (default) the model is called with an array namespace whose ``sin``/``cos`` are
  Cephes' polynomials with Cody-Waite reduction by pi/2: plain arithmetic that
  vectorizes (1.7x). Accuracy (tested): within 1.5 ulp(1) of libm, absolute, for
  ``|alpha| <= 1e5`` rad in float64 and ``<= 8192`` rad in float32; beyond that the
  reduction slowly loses digits (a pendulum at 8192 rad has spun 1,300 times).
  ``vector_trig=False`` calls ``jnp.sin``/``jnp.cos``.
* **512-bit vectors.** The kernel is compiled with ``xla_cpu_prefer_vector_width=512``
  (LLVM's default on x86 is 256; 1.1-1.2x here). A per-computation compiler option:
  nothing global changes. (``xla_cpu_enable_fast_math`` would add ~10 % through
  contraction and reassociation; not used, results would depend on the compiler.)
* **Chunks.** Trajectories go through the kernel ``chunk_size`` per device at a time
  (default: balanced chunks of at most 32,768, so a step's working set stays in L2);
  chunks bound memory and do not change answers (bitwise; tested).
* **float32** is twice as fast as float64 (16 lanes instead of 8). pendulab computes in
  float64 unless told otherwise (``dtype=jnp.float32``); the tests show that float32 and
  float64 give the same region-of-attraction labels (>= 99.9 % of random initial
  conditions in the paper's box; in fact all of 8,000), so :func:`roa_labels` defaults
  to float32.

Devices and threads
-------------------
XLA:CPU runs one of these loops on one thread (earlier measurements: its intra-op
threading made small scan loops 2-4x *slower* than one pinned core, and it does not
split these loops anyway), so to use several cores the batch is split across several
CPU devices with ``jax.shard_map`` (2.0x on two cores). JAX creates one CPU device
unless asked for more before its backend starts (at the first JAX operation of the
process; importing pendulab does not start it), so either

* call :func:`configure_cpu_devices` right after ``import pendulab`` (it sets
  ``jax_num_cpu_devices``, by default to the number of cores this process may use) --
  programs and command-line entry points should do this before any computation; or
* set ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` before Python starts.

If the backend already runs with another count, :func:`configure_cpu_devices` warns
and leaves it; :func:`rollout` uses the devices there are (``devices=None``: all local
devices of the default backend), and on one device it still makes ~7e7 float32
steps/s. Accelerator backends take the same code path but are untested.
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

from pendulab._internal.devices import configure_cpu_devices
from pendulab._internal.validate import count as _check_count
from pendulab._internal.validate import positive as _check_positive
from pendulab._internal.vecmath import vector_math
from pendulab.controllers import Policy, relu, saturate
from pendulab.errors import PendulabError
from pendulab.integrators import State, get_integrator
from pendulab.models import Model, get_model
from pendulab.params import NAMES, Params
from pendulab.simulation import DEFAULT_H, DEFAULT_VOLTAGE_LIMIT, positive_seconds, whole_steps

__all__ = [
    "FunctionReducer",
    "ROACriteria",
    "Reducer",
    "RolloutResult",
    "configure_cpu_devices",
    "roa_labels",
    "rollout",
    "vector_math",
]

#: Largest number of trajectories one device takes per kernel call by default.
MAX_CHUNK = 32_768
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


@dataclass(frozen=True)
class ROACriteria:
    """The paper's region-of-attraction success test (section 4, "Region of Attraction").

    A trajectory succeeds when the cart stays within ``x_limit`` of the centre at every
    plant step, the initial state included (``|x| <= 0.2`` m: "at no time ... more than
    0.2 m away"), and the pendulum is within ``alpha_limit`` of upright at every plant
    step of the final window (``|alpha| < 0.05`` rad at ``t`` in ``[T - 1 s, T]``).
    ``alpha`` is not wrapped: the paper's controllers are not periodic in ``alpha``.
    A diverged (NaN) trajectory fails both tests.

    Build it with :meth:`for_duration`; :func:`rollout` checks that ``n_plant_steps``
    matches the run. ``finalize`` returns ``{"success", "cart_ok", "angle_ok"}``, boolean
    arrays of n.
    """

    n_plant_steps: int
    window_steps: int
    x_limit: float = 0.2
    alpha_limit: float = 0.05

    def __post_init__(self) -> None:
        for name in ("n_plant_steps", "window_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise PendulabError(f"ROACriteria.{name} must be an integer >= 0, got {v!r}")
        if self.window_steps > self.n_plant_steps:
            raise PendulabError(f"ROACriteria: the final window ({self.window_steps} steps) "
                                f"is longer than the run ({self.n_plant_steps} steps)")
        for name in ("x_limit", "alpha_limit"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise PendulabError(f"ROACriteria.{name} must be a finite number > 0, "
                                    f"got {v!r}")

    @classmethod
    def for_duration(cls, duration: float = 40.0, h: float = DEFAULT_H, *,
                     final_window: float = 1.0, x_limit: float = 0.2,
                     alpha_limit: float = 0.05) -> ROACriteria:
        """Criteria for a run of ``duration`` seconds with plant step ``h``."""
        n = whole_steps("ROACriteria: duration", positive_seconds("duration", duration),
                        positive_seconds("h", h))
        w = whole_steps("ROACriteria: final_window",
                        positive_seconds("final_window", final_window), h)
        return cls(n_plant_steps=n, window_steps=w, x_limit=float(x_limit),
                   alpha_limit=float(alpha_limit))

    @property
    def window_start(self) -> int:
        """First plant step (0 = initial state) inside the final window."""
        return self.n_plant_steps - self.window_steps

    def init(self, z0: State) -> tuple[Any, Any]:
        cart_ok = jnp.abs(z0[0]) <= self.x_limit
        angle_ok = jnp.abs(z0[2]) < self.alpha_limit
        if self.window_start > 0:
            angle_ok = jnp.ones_like(angle_ok)
        return cart_ok, angle_ok

    def update(self, carry: tuple[Any, Any], step: Any, z: State, V: Any) -> tuple[Any, Any]:
        cart_ok, angle_ok = carry
        cart_ok = cart_ok & (jnp.abs(z[0]) <= self.x_limit)
        upright = jnp.abs(z[2]) < self.alpha_limit
        angle_ok = angle_ok & (upright | (step < self.window_start))
        return cart_ok, angle_ok

    def finalize(self, carry: tuple[Any, Any]) -> dict[str, Any]:
        cart_ok, angle_ok = carry
        return {"success": cart_ok & angle_ok, "cart_ok": cart_ok, "angle_ok": angle_ok}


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
            limit: float, reducer: Any, vector_trig: bool) -> tuple[State, Any, Any]:
    """n_steps control periods on one shard: (z_final, V_final, reducer result)."""
    xp = vector_math if vector_trig else jnp
    step = get_integrator(integrator)

    def volts(z: State) -> Any:
        if isinstance(controller, _PolicyStatic):
            V = _policy_soa(controller, weights, biases, z)
        else:
            V = controller(jnp.stack(z, axis=-1))
        V = saturate(jnp.broadcast_to(jnp.asarray(V, z[0].dtype), z[0].shape), limit)
        return V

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
    return z, V, result


_STATIC = ("model", "controller", "integrator", "n_steps", "substeps", "h", "limit",
           "reducer", "vector_trig", "mesh", "specs")


@partial(jax.jit, static_argnames=_STATIC, compiler_options=_COMPILER_OPTIONS)
def _sharded_kernel(z0, params, weights, biases, *, model, controller, integrator, n_steps,
                    substeps, h, limit, reducer, vector_trig, mesh, specs):
    body = partial(_kernel, model=model, controller=controller, integrator=integrator,
                   n_steps=n_steps, substeps=substeps, h=h, limit=limit, reducer=reducer,
                   vector_trig=vector_trig)
    return jax.shard_map(body, mesh=mesh, in_specs=specs.value, out_specs=P("batch"),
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
    if devices is None:
        return list(jax.local_devices())
    if isinstance(devices, int | np.integer) and not isinstance(devices, bool):
        have = jax.local_devices()
        if not 1 <= devices <= len(have):
            raise PendulabError(f"devices must be between 1 and {len(have)} (the local "
                                f"devices; see configure_cpu_devices), got {devices}")
        return list(have[:devices])
    try:
        devs = list(devices)
    except TypeError:
        raise PendulabError(f"devices must be None, a count or a list of JAX devices, "
                            f"got {devices!r}") from None
    if not devs or not all(isinstance(d, jax.Device) for d in devs):
        raise PendulabError("devices must be a non-empty list of JAX devices")
    return devs


def _chunking(n: int, n_dev: int, chunk_size: int | None) -> tuple[int, int]:
    """(trajectories per device per call, number of calls)."""
    if chunk_size is None:
        calls = math.ceil(n / (n_dev * MAX_CHUNK))
        per = math.ceil(n / (calls * n_dev))
        per = min(MAX_CHUNK, _ALIGN * math.ceil(per / _ALIGN))
    else:
        per = _check_count("chunk_size", chunk_size)
    return per, math.ceil(n / (per * n_dev))


def _batch_size(z0: np.ndarray, params: Params | None, controller: Any) -> int:
    """N: the largest of z0's rows, the parameters' and the Policy weights' leading axes."""
    sizes = [z0.shape[0]]
    if isinstance(params, Params):
        sizes += [np.shape(getattr(params, k))[0] for k in NAMES
                  if np.ndim(getattr(params, k)) == 1]
    if isinstance(controller, Policy):
        sizes += [np.shape(W)[0] for W in controller.weights if np.ndim(W) == 3]
    return max(sizes)


def _pad_to(a: np.ndarray, length: int, axis: int) -> np.ndarray:
    """Pad with copies of the last entry (valid parameters, finite states)."""
    extra = length - a.shape[axis]
    if extra == 0:
        return a
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, extra)
    return np.pad(a, pad, mode="edge")


def _prepare_params(params: Params | None, n: int, dtype: Any) -> tuple[dict, dict]:
    """Split parameter leaves into scalars and per-trajectory arrays of n."""
    p = Params() if params is None else params
    if not isinstance(p, Params):
        raise PendulabError(f"params must be a pendulab Params, got {type(p).__name__}")
    scalars, batched = {}, {}
    for name in NAMES:
        leaf = np.asarray(getattr(p, name))
        if leaf.dtype.kind == "c":
            raise PendulabError(f"parameter {name}: rollout simulates real values; complex "
                                "(complex-step) parameters need pendulab.simulation")
        if leaf.ndim == 0 or leaf.shape == (1,):
            scalars[name] = leaf.reshape(()).astype(dtype)
        elif leaf.shape == (n,):
            batched[name] = leaf.astype(dtype)
        else:
            raise PendulabError(f"parameter {name}: shape {leaf.shape} does not match the "
                                f"batch; allowed () or ({n},)")
    return scalars, batched


def _prepare_controller(controller: Any, n: int, dtype: Any):
    """-> (static spec, [(array, batched?)] weights, same for biases)."""
    if isinstance(controller, Policy):
        spec = _PolicyStatic(tuple(controller.activations), float(controller.output_scale),
                             float(controller.voltage_limit))
        weights, biases = [], []
        for i, (W, b) in enumerate(zip(controller.weights, controller.biases, strict=True)):
            W, b = np.asarray(W), np.asarray(b)
            w_ok = W.ndim == 2 or (W.ndim == 3 and W.shape[0] == n)
            b_ok = b.ndim == 1 or (b.ndim == 2 and b.shape[0] == n)
            if not (w_ok and b_ok and W.shape[-2] == b.shape[-1]):
                raise PendulabError(f"controller layer {i}: weight shape {W.shape} / bias "
                                    f"shape {b.shape}; allowed (out, in) or ({n}, out, in) "
                                    f"/ (out,) or ({n}, out)")
            # one network per trajectory: trajectory axis last (structure of arrays)
            weights.append((np.moveaxis(W, 0, -1).astype(dtype), True) if W.ndim == 3
                           else (W.astype(dtype), False))
            biases.append((np.moveaxis(b, 0, -1).astype(dtype), True) if b.ndim == 2
                          else (b.astype(dtype), False))
        return spec, weights, biases
    if not callable(controller):
        raise PendulabError(f"controller must be a Policy or a callable z -> V, got "
                            f"{type(controller).__name__}")
    try:
        hash(controller)
    except TypeError:
        raise PendulabError("controller: a callable controller must be hashable (it is "
                            "compiled into the kernel)") from None
    return controller, [], []


def rollout(model: str | Model, controller: Any, z0: Any, n_steps: int,
            params: Params | None = None, *, h: float = DEFAULT_H, substeps: int = 1,
            integrator: str = "semi-implicit-euler",
            voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, dtype: Any = jnp.float64,
            chunk_size: int | None = None, reducer: Reducer | None = None,
            devices: Any = None, vector_trig: bool = True) -> RolloutResult:
    """Run ``n_steps`` control periods of the closed loop from each row of ``z0`` (N, 4).

    ``z0`` may also be one state ((4,) or (1, 4)), shared by N parameter sets or
    controllers. The control period is ``substeps * h``; the reducer sees every plant
    step. ``params`` and a :class:`~pendulab.controllers.Policy` controller may be
    batched (leading axis N). ``dtype``: ``jnp.float64`` (default) or ``jnp.float32``
    (2x faster; use it where a test shows the answer does not change). ``chunk_size``:
    trajectories per device per kernel call; ``devices``: None (all local devices), a
    count, or a list. Neither changes the result. ``reducer``: a :class:`Reducer` or an
    ``(init, update[, finalize])`` tuple of functions. The final states are not checked for
    finiteness: a diverged trajectory ends as NaN/inf (a reducer can flag it).

    Returns a :class:`RolloutResult` (final states, final voltages, reducer result).
    """
    f = get_model(model)
    get_integrator(integrator)
    n_steps = _check_count("n_steps", n_steps)
    substeps = _check_count("substeps", substeps)
    h = _check_positive("h", h)
    limit = _check_positive("voltage_limit", voltage_limit)
    dt = np.dtype(dtype)
    if dt not in (np.float32, np.float64):
        raise PendulabError(f"dtype must be float32 or float64, got {dt}")
    if dt == np.float64 and not jax.config.jax_enable_x64:
        raise PendulabError("dtype float64 needs jax_enable_x64 (pendulab turns it on at "
                            "import; something turned it off)")
    z0 = np.asarray(z0)
    if z0.ndim == 1:
        z0 = z0[None, :]
    if z0.ndim != 2 or z0.shape[1] != 4 or z0.shape[0] < 1 or z0.dtype.kind not in "iuf":
        raise PendulabError(f"z0 must be a real array of shape (N, 4) or (4,) (x, x_dot, "
                            f"alpha, alpha_dot), got shape {z0.shape} and dtype {z0.dtype}")
    if not np.all(np.isfinite(z0)):
        raise PendulabError("z0: initial states must be finite")
    if isinstance(reducer, tuple) and len(reducer) in (2, 3) and all(map(callable, reducer)):
        reducer = FunctionReducer(*reducer)  # an (init, update[, finalize]) tuple
    if reducer is not None:
        for method in ("init", "update", "finalize"):
            if not callable(getattr(reducer, method, None)):
                raise PendulabError(f"reducer must have init, update and finalize methods; "
                                    f"{type(reducer).__name__} has no {method}()")
        try:
            hash(reducer)
        except TypeError:
            raise PendulabError("reducer must be hashable (a frozen dataclass or "
                                "FunctionReducer)") from None
        expected = getattr(reducer, "n_plant_steps", None)
        if expected is not None and expected != n_steps * substeps:
            raise PendulabError(f"reducer expects {expected} plant steps, the run has "
                                f"{n_steps * substeps} (n_steps x substeps)")
    if not isinstance(vector_trig, bool):
        raise PendulabError(f"vector_trig must be True or False, got {vector_trig!r}")

    n = _batch_size(z0, params, controller)
    if z0.shape[0] == 1:
        z0 = np.broadcast_to(z0, (n, 4))
    elif z0.shape[0] != n:
        raise PendulabError(f"z0 has {z0.shape[0]} rows but the parameters or the "
                            f"controller are batched over {n}; allowed 1 or {n}")
    devs = _resolve_devices(devices)
    per, calls = _chunking(n, len(devs), chunk_size)
    width = per * len(devs)
    total = width * calls
    mesh = Mesh(np.array(devs), ("batch",))

    scal, bat = _prepare_params(params, n, dt)
    ctrl, weights, biases = _prepare_controller(controller, n, dt)
    z_cols = [_pad_to(z0[:, i].astype(dt), total, 0) for i in range(4)]
    bat = {k: _pad_to(v, total, 0) for k, v in bat.items()}
    weights = [(_pad_to(w, total, -1) if b else w, b) for w, b in weights]
    biases = [(_pad_to(w, total, -1) if b else w, b) for w, b in biases]

    p_spec = Params.tree_unflatten(None, [P("batch") if k in bat else P() for k in NAMES])
    w_spec = [P(None, None, "batch") if b else P() for _, b in weights]
    b_spec = [P(None, "batch") if b else P() for _, b in biases]
    specs = ((P("batch"),) * 4, p_spec, w_spec, b_spec)
    static = dict(model=f, controller=ctrl, integrator=integrator, n_steps=n_steps,
                  substeps=substeps, h=h, limit=limit, reducer=reducer,
                  vector_trig=vector_trig, mesh=mesh, specs=_Hashable(specs))

    outs = []
    for c in range(calls):  # dispatch is asynchronous: all chunks are queued at once
        sl = slice(c * width, (c + 1) * width)
        zc = tuple(col[sl] for col in z_cols)
        pc = Params.tree_unflatten(None, [bat[k][sl] if k in bat else scal[k] for k in NAMES])
        wc = [w[..., sl] if b else w for w, b in weights]
        bc = [w[..., sl] if b else w for w, b in biases]
        outs.append(_sharded_kernel(zc, pc, wc, bc, **static))
    z = np.concatenate([np.stack([np.asarray(a) for a in o[0]], axis=-1) for o in outs])[:n]
    V = np.concatenate([np.asarray(o[1]) for o in outs])[:n]
    reduced = None
    if reducer is not None:
        reduced = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n],
                               *[o[2] for o in outs])
    return RolloutResult(z=z, V=V, reduced=reduced)


class _Hashable:
    """Wrap a pytree of PartitionSpecs (lists inside) as a static jit argument."""

    def __init__(self, value: Any) -> None:
        self.value = value
        self._key = repr(value)

    def __hash__(self) -> int:
        return hash(self._key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Hashable) and self._key == other._key


def roa_labels(model: str | Model, controller: Any, z0: Any, params: Params | None = None,
               *, duration: float = 40.0, h: float = DEFAULT_H, substeps: int = 1,
               final_window: float = 1.0, x_limit: float = 0.2, alpha_limit: float = 0.05,
               dtype: Any = jnp.float32, **kwargs: Any) -> np.ndarray:
    """Region-of-attraction labels (paper, section 4): True where the loop succeeds.

    Runs :func:`rollout` with :class:`ROACriteria` for ``duration`` seconds (control
    period ``substeps * h``). float32 by default: the tests show it gives the same labels
    as float64. Other keywords go to :func:`rollout`.
    """
    crit = ROACriteria.for_duration(duration, h, final_window=final_window, x_limit=x_limit,
                                    alpha_limit=alpha_limit)
    n_periods = crit.n_plant_steps // _check_count("substeps", substeps)
    if n_periods * substeps != crit.n_plant_steps:
        raise PendulabError(f"duration ({duration:g} s) must be a multiple of the control "
                            f"period ({substeps * h:g} s)")
    res = rollout(model, controller, z0, n_periods, params, h=h, substeps=substeps,
                  dtype=dtype, reducer=crit, **kwargs)
    return res.reduced["success"]
