"""Local sensitivity trajectories of the closed loop to the 12 model parameters.

The paper (section 4, eq. ``sensitivity_matrix``) defines the scaled sensitivity of state
``z_j`` to parameter ``p_k`` at the nominal parameters ``p*`` as

    S[t, j, k] = p*_k dz_j(t)/dp_k (p*),      in short S = p* dz/dp,

i.e. the change of ``z_j`` per *relative* change of ``p_k``. Scaling by the nominal value
makes parameters of very different magnitude (``J_m = 3.9e-7``, ``g = 9.8``) comparable;
a parameter whose nominal value is 0 (allowed for ``B_p``, ``B_c``, ``J_m``, ``K_m``,
``g``) therefore has sensitivity 0 by definition.

We differentiate with respect to the relative perturbation ``u`` in
``p = p* (1 + u)`` at ``u = 0``, so that ``dz/du_k = p*_k dz/dp_k = S[., ., k]``
directly. The trajectory is the *same* discrete simulation as
:func:`pendulab.simulation.simulate` (the same :func:`~pendulab.simulation.control_step`,
integrator and step, in a ``lax.scan``), so the sensitivities are those of the simulated
trajectory, not of a re-derived continuous model. Four methods:

``forward``
    forward-mode AD, ``jax.jacfwd`` (12 tangents pushed through one scan);
``reverse``
    reverse-mode AD, ``jax.jacrev`` (the paper's JAX comparison). It stores the scan and
    needs one backward pass per *output*, 4 (T+1) of them, against 12 inputs, so it is
    the slowest by far on long horizons (about 6 s for 40 s on 2 CPU cores, against
    ~30 ms for the others): the right tool for a scalar cost, not for trajectories.
    ``jacrev`` pulls back the whole identity of the outputs at once, ``(4 (T+1))^2``
    numbers (4.3 GB peak for 40 s); ``reverse_block=B`` pulls back ``B`` rows per pass
    of the same tape (0.5 GB for B = 256, the same numbers to rounding);
``complex-step``
    eq. ``complex_diff``: for ``f`` real-analytic, ``f(p + i h) = f(p) + i h f'(p) +
    O(h^2)``, so ``df/dp ~ Im f(p + i h) / h`` (error ``O(h^2)``); here
    ``dz/du_k ~ Im z(p* (1 + i s e_k)) / s`` with ``s = step`` (1e-30). All twelve
    perturbations run as ONE batched complex simulation: every parameter leaf is a
    complex array of shape (12,) whose k-th entry carries the perturbation of parameter k.
    Since every model is holomorphic and pendulab's ReLU and saturation branch on the
    real part, this is exact to rounding (no subtractive cancellation, so ``s`` can be
    tiny);
``complex-step-naive``
    the paper's failure mode: the same complex step, but the controller's ReLU and
    voltage clip are evaluated the way a naive port to complex numbers does it, on the
    real and imaginary parts separately (the "CReLU" of complex-valued networks,
    ``max(Re h, 0) + i max(Im h, 0)``, and ``clip(Re V) + i clip(Im V)``). They are exact
    on reals, but the imaginary part carries the derivative, so a ReLU passes only
    positive derivatives, whichever side of the kink the unit is on, and the clip passes
    the derivative of a *saturated* voltage, whose true derivative is 0. The paper does
    not print its implementation; this variant reproduces what its ``K_t`` figure shows:
    in the controlled linear system the complex-step curves of the cart and pendulum
    velocities leave the AD ones at the beginning of the trajectory, while the voltage
    saturates, and rejoin them afterwards (for ``controllers.linear_as_mlp`` the paired
    ReLU units cancel CReLU's error, so the clip alone breaks it; a trained network is
    wrong throughout). The uncontrolled system (``controllers.zero()``, V = 0 with no
    dependence on the state) has no ReLU in the loop and stays exact.

:func:`compare_methods` reports the relative mean square error between methods and their
wall time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import (
    check_choice,
    check_integer,
    check_number,
    check_positive,
    check_state,
)
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import Model, get_model
from pendulab.params import NAMES, Params
from pendulab.sensitivity.checks import check_policy, nominal_params
from pendulab.sensitivity.limits import (
    MAX_REPEATS,
    MAX_REVERSE_BLOCK,
    check_horizon,
    check_local_memory,
    policy_widths,
)
from pendulab.simulation import DEFAULT_H, DEFAULT_VOLTAGE_LIMIT, control_step

__all__ = ["METHODS", "LocalSensitivity", "MethodComparison", "compare_methods",
           "local_sensitivity", "naive_clip", "naive_relu", "plot_sensitivity",
           "plot_sensitivity_grid", "prepare", "relative_mse"]

METHODS: tuple[str, ...] = ("forward", "reverse", "complex-step", "complex-step-naive")


@dataclass(frozen=True)
class LocalSensitivity:
    """Sensitivity trajectories: ``S[k, j, i] = p*_i dz_j/dp_i`` at time ``t[k]``.

    ``t`` (T+1,), ``z`` (T+1, 4) the nominal trajectory, ``S`` (T+1, 4, 12) with the
    parameter axis in :data:`pendulab.params.NAMES` order.
    """

    t: np.ndarray
    z: np.ndarray
    S: np.ndarray
    method: str

    def column(self, param: str) -> np.ndarray:
        """``S[:, :, k]`` for parameter ``param``: shape (T+1, 4)."""
        return self.S[:, :, _param_index("LocalSensitivity.column", param)]


def _param_index(where: str, param: str) -> int:
    return NAMES.index(check_choice(where, "param", param, NAMES))


# -- the naive complex evaluation of the controller --------------------------------
def naive_relu(h: Any) -> Any:
    """``max(Re h, 0) + i max(Im h, 0)``: max(h, 0) on reals; in a complex step the
    derivative is 1 for a positive perturbation on both sides of the kink (true: 0 or 1)."""
    h = jnp.asarray(h)
    if not jnp.iscomplexobj(h):
        return jnp.maximum(h, 0)
    return jnp.maximum(h.real, 0) + 1j * jnp.maximum(h.imag, 0)


def naive_clip(V: Any, limit: float) -> Any:
    """``clip(Re V) + i clip(Im V)``: clip(V, -L, L) on reals; in a complex step the
    tiny imaginary part passes unclipped, so a saturated voltage keeps derivative 1
    (true: 0)."""
    V = jnp.asarray(V)
    if not jnp.iscomplexobj(V):
        return jnp.clip(V, -limit, limit)
    return jnp.clip(V.real, -limit, limit) + 1j * jnp.clip(V.imag, -limit, limit)


def _naive_controller(policy: Policy):
    """The policy's network evaluated with :func:`naive_relu` and :func:`naive_clip`."""
    policy.require_state("sensitivity")

    def call(z):
        h = z
        for W, b, act in zip(policy.weights, policy.biases, policy.activations,
                             strict=True):
            h = h @ jnp.swapaxes(jnp.asarray(W), 0, 1) + b
            if act == "relu":
                h = naive_relu(h)
        return naive_clip(policy.output_scale * h[..., 0], policy.voltage_limit)
    return call


# -- the simulation, as a function of the relative parameter perturbation ----------
def _rollout(model, controller, p_leaves, z0, *, n, substeps, h, integrator, limit):
    """States at every plant step, (n*substeps + 1, *batch, 4)."""
    params = Params.tree_unflatten(None, p_leaves)
    dtype = jnp.result_type(*p_leaves, z0)
    batch = jnp.broadcast_shapes(*(jnp.shape(x) for x in p_leaves))
    zc = tuple(jnp.broadcast_to(z0[i].astype(dtype), batch) for i in range(4))

    def period(z, _):
        z_next, _, states = control_step(model, controller, params, z, h=h,
                                         substeps=substeps, integrator=integrator,
                                         voltage_limit=limit)
        return z_next, jnp.stack([jnp.stack(s, axis=-1) for s in states])

    _, zs = jax.lax.scan(period, zc, None, length=n)
    zs = zs.reshape((n * substeps, *batch, 4))
    return jnp.concatenate([jnp.stack(zc, -1)[None], zs], axis=0)


def _blocked_jacrev(traj, u0, block):
    """The Jacobian of ``traj`` at ``u0`` by reverse mode, ``block`` output rows per
    backward pass: one forward pass stores the tape, then ``lax.map`` pulls back the
    one-hot rows in blocks, each made inside its pass. ``jax.jacrev`` instead builds the
    whole identity over the ``rows = 4 (T+1)`` outputs and pulls it back at once:
    ``rows^2`` numbers, 2 GB for 40 s, twice over."""
    z, pullback = jax.vjp(traj, u0)
    rows = z.size
    blocks = -(-rows // block)

    def pull(b):
        idx = b * block + jnp.arange(block)
        onehot = (jnp.arange(rows)[None, :] == idx[:, None]).astype(z.dtype)
        return jax.vmap(pullback)(onehot.reshape(block, *z.shape))[0]

    J = jax.lax.map(pull, jnp.arange(blocks)).reshape(blocks * block, u0.size)
    return z, J[:rows].reshape(*z.shape, u0.size)


@lru_cache(maxsize=64)
def _kernel(method, model, n, substeps, h, integrator, limit, step, reverse_block=None):
    """A jitted ``(z0, p_star (12,), policy) -> (z (T+1, 4), S (T+1, 4, 12))``."""
    kw = dict(n=n, substeps=substeps, h=h, integrator=integrator, limit=limit)

    if method == "reverse" and reverse_block is not None:
        def run(z0, p_star, policy):
            def traj(u):
                return _rollout(model, policy, tuple(p_star * (1.0 + u)), z0, **kw)
            return _blocked_jacrev(traj, jnp.zeros(len(NAMES)), reverse_block)
    elif method in ("forward", "reverse"):
        jac = jax.jacfwd if method == "forward" else jax.jacrev

        def run(z0, p_star, policy):
            def traj(u):
                leaves = tuple(p_star * (1.0 + u))
                return _rollout(model, policy, leaves, z0, **kw)
            u0 = jnp.zeros(len(NAMES))
            return traj(u0), jac(traj)(u0)
    else:
        naive = method == "complex-step-naive"

        def run(z0, p_star, policy):
            ctrl = _naive_controller(policy) if naive else policy
            # leaf k: shape (12,), entry i = p*_k (1 + i step delta_ik)
            pert = p_star[:, None] * (1.0 + 1j * step * jnp.eye(len(NAMES)))
            zs = _rollout(model, ctrl, tuple(pert), z0, **kw)  # (T+1, 12, 4)
            return jnp.real(zs[:, 0, :]), jnp.swapaxes(jnp.imag(zs), 1, 2) / step

    return jax.jit(run)


def _check_options(where: str, method: str, integrator: str, step: float,
                   voltage_limit: float, reverse_block: int | None) -> int | None:
    check_choice(where, "method", method, METHODS)
    get_integrator(integrator)
    check_number(where, "step", step, low=0.0, high=1e-6, low_open=True)
    check_positive(where, "voltage_limit", voltage_limit, "V")
    if reverse_block is None:
        return None
    return check_integer(where, "reverse_block", reverse_block, low=1, high=MAX_REVERSE_BLOCK)


def prepare(model: str | Model, controller: Policy, z0: Any, horizon: float,
            params: Params | None = None, *, method: str = "forward", h: float = DEFAULT_H,
            integrator: str = "semi-implicit-euler", step: float = 1e-30,
            control_period: float | None = None,
            voltage_limit: float = DEFAULT_VOLTAGE_LIMIT, reverse_block: int | None = None,
            where: str = "local_sensitivity"):
    """The checked, jitted computation of :func:`local_sensitivity`, not yet run.

    Returns ``(kernel, args, t)``: ``kernel(*args)`` gives the nominal trajectory ``z``
    (T+1, 4) and ``S`` (T+1, 4, 12) as JAX arrays (compiled on the first call), ``t``
    (T+1,) the times. For timing the methods without their checks and conversions
    (:func:`compare_methods`, ``benchmarks/bench_sensitivity.py``). The horizon is
    bounded (:func:`~pendulab.sensitivity.limits.check_horizon`) and the run's memory
    estimated before anything is allocated.
    """
    block = _check_options(where, method, integrator, step, voltage_limit, reverse_block)
    f = get_model(model)
    check_policy(where, controller)
    n, substeps = check_horizon(where, horizon, h, control_period)
    z = check_state(where, "z0", z0)
    p_star = np.asarray(nominal_params(where, params).as_array(), dtype=float)
    if method != "reverse" or block is None:
        block = None
    else:  # a block beyond the output rows would pull back padding only
        block = min(block, 4 * (n * substeps + 1))
    check_local_memory(where, method, n * substeps, policy_widths(controller), block,
                       horizon)
    kernel = _kernel(method, f, n, substeps, float(h), integrator, float(voltage_limit),
                     float(step), block)
    t = np.arange(n * substeps + 1) * float(h)
    return kernel, (jnp.asarray(z), jnp.asarray(p_star), controller), t


def _result(z: Any, S: Any, t: np.ndarray, method: str) -> LocalSensitivity:
    z, S = np.asarray(z), np.asarray(S)
    # the naive complex step may overflow its (wrong) sensitivities; that is its
    # failure to report, so only its nominal trajectory must stay finite
    ok = np.all(np.isfinite(z), axis=1)
    if method != "complex-step-naive":
        ok &= np.all(np.isfinite(S), axis=(1, 2))
    if not np.all(ok):
        k = int(np.argmax(~ok))
        raise PendulabError(f"sensitivity simulation diverged: non-finite value at "
                            f"t = {t[k]:g} s")
    return LocalSensitivity(t=t, z=z, S=S, method=method)


def local_sensitivity(model: str | Model, controller: Policy, z0: Any, horizon: float,
                      params: Params | None = None, *, method: str = "forward",
                      h: float = DEFAULT_H, integrator: str = "semi-implicit-euler",
                      step: float = 1e-30, control_period: float | None = None,
                      voltage_limit: float = DEFAULT_VOLTAGE_LIMIT,
                      reverse_block: int | None = None) -> LocalSensitivity:
    """Scaled sensitivity trajectories of the closed loop (eq. ``sensitivity_matrix``).

    ``S[t, j, k] = p*_k dz_j(t)/dp_k (p*)``: the change of state ``z_j`` per relative
    change of parameter ``p_k``, along the run of ``model`` + ``controller`` from ``z0``
    over ``horizon`` seconds, simulated exactly as :func:`pendulab.simulation.simulate`.

    Parameters
    ----------
    model : str or Model
        The plant (see ``pendulab models``).
    controller : Policy
        One policy; the derivatives go through its network.
    z0 : 4 numbers
        The initial state ``(x, x_dot, alpha, alpha_dot)``.
    horizon : float
        Seconds, a multiple of the control period, at most
        :data:`~pendulab.sensitivity.limits.MAX_HORIZON` (and
        :data:`~pendulab.sensitivity.limits.MAX_STEPS` plant steps).
    params : Params, optional
        The nominal parameters ``p*`` (default: the paper's table).
    method : str
        One of :data:`METHODS` (module docstring): ``forward`` / ``reverse`` AD, or
        ``complex-step``, ``dz/du_k ~ Im z(p* (1 + i s e_k)) / s`` (exact to rounding:
        no subtraction), or ``complex-step-naive``.
    h, integrator, control_period, voltage_limit
        As in :func:`pendulab.simulation.simulate`.
    step : float
        The complex step ``s``, in (0, 1e-6].
    reverse_block : int, optional
        Reverse mode only. ``None``: ``jax.jacrev``, every output row pulled back at once,
        memory quadratic in the horizon (4.3 GB for 40 s); ``B`` in ``[1,``
        :data:`~pendulab.sensitivity.limits.MAX_REVERSE_BLOCK` ``]``: ``B`` rows per
        backward pass of one stored tape, the same numbers to rounding in about
        ``3 B 4 (T+1) 8`` bytes (:data:`~pendulab.sensitivity.limits.LIGHT_REVERSE_BLOCK`
        = 256: 0.5 GB for 40 s).

    Returns
    -------
    LocalSensitivity
        ``t`` (T+1,), the nominal ``z`` (T+1, 4) and ``S`` (T+1, 4, 12).

    Raises
    ------
    PendulabError
        For bad input (one line, ``local_sensitivity: <field> = <value> is out of
        range: ...``), a run that would not fit in memory (one line with the estimate),
        or a diverged run.
    """
    kernel, args, t = prepare(model, controller, z0, horizon, params, method=method, h=h,
                              integrator=integrator, step=step,
                              control_period=control_period, voltage_limit=voltage_limit,
                              reverse_block=reverse_block)
    z, S = kernel(*args)
    return _result(z, S, t, method)


def relative_mse(S_a: np.ndarray, S_b: np.ndarray) -> float:
    """``sum_{t,j,k} (S_a - S_b)^2 / sum_{t,j,k} S_b^2``: the squared error of ``S_a``
    relative to the energy of the reference ``S_b`` over the whole trajectory (``inf``
    if either is not finite, or if ``S_b = 0`` and ``S_a`` is not).

    >>> relative_mse([1.0, 2.0], [1.0, 2.0]), relative_mse([1.0, 1.0], [1.0, 2.0])
    (0.0, 0.2)
    """
    S_a, S_b = np.asarray(S_a), np.asarray(S_b)
    if not (np.all(np.isfinite(S_a)) and np.all(np.isfinite(S_b))):
        return math.inf
    denom = float(np.sum(S_b**2))
    num = float(np.sum((S_a - S_b) ** 2))
    return num / denom if denom > 0 else (0.0 if num == 0 else math.inf)


@dataclass(frozen=True)
class MethodComparison:
    """``errors[(a, b)]`` = :func:`relative_mse` of method ``a`` against reference ``b``
    (every ordered pair); ``seconds[m]`` = median wall time of one run of method ``m``
    after compilation; ``results[m]`` the sensitivities."""

    errors: dict[tuple[str, str], float]
    seconds: dict[str, float]
    results: dict[str, LocalSensitivity]


def _median_seconds(kernel: Any, args: tuple[Any, ...], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(kernel(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def compare_methods(model: str | Model, controller: Policy, z0: Any, horizon: float,
                    params: Params | None = None, *,
                    methods: Sequence[str] = ("forward", "reverse", "complex-step"),
                    repeats: int = 3, **kwargs: Any) -> MethodComparison:
    """Run each method, time it and compute the relative MSE of every ordered pair.

    Compile time is excluded: the first call of each method (which gives its result)
    compiles, then the median of ``repeats`` timed calls. The errors are
    ``sum (S_a - S_b)^2 / sum S_b^2`` over t, j and k (:func:`relative_mse`);
    ``kwargs`` are those of :func:`local_sensitivity` (``reverse_block`` for a
    memory-light reverse mode); ``repeats`` at most
    :data:`~pendulab.sensitivity.limits.MAX_REPEATS`.
    """
    where = "compare_methods"
    repeats = check_integer(where, "repeats", repeats, low=1, high=MAX_REPEATS)
    if isinstance(methods, str) or not methods:
        raise PendulabError(f"{where}: methods: give one or more of {', '.join(METHODS)}")
    for m in methods:
        check_choice(where, "method", m, METHODS)
    # every method checked (and its memory estimated) before the first one runs
    runs = {m: prepare(model, controller, z0, horizon, params, method=m, where=where,
                       **kwargs) for m in methods}
    results = {m: _result(*kernel(*args), t, m) for m, (kernel, args, t) in runs.items()}
    seconds = {m: _median_seconds(kernel, args, repeats)
               for m, (kernel, args, _) in runs.items()}
    errors = {(a, b): relative_mse(results[a].S, results[b].S)
              for a in methods for b in methods if a != b}
    return MethodComparison(errors=errors, seconds=seconds, results=results)


def _some_results(where: str, results: Any) -> list[LocalSensitivity]:
    if isinstance(results, LocalSensitivity):
        return [results]
    if not results:
        raise PendulabError(f"{where}: need at least one result")
    return list(results)


def plot_sensitivity(results: Sequence[LocalSensitivity], param: str,
                     path: str | Path, *, title: str | None = None) -> None:
    """Every state's scaled sensitivity to ``param`` over time, one panel per state,
    the methods overlaid (solid first, dashed after), like the paper's ``K_t`` figure."""
    from pendulab._internal.figures import pyplot, save_figure
    from pendulab.models import STATE_NAMES

    results = _some_results("plot_sensitivity", results)
    k = _param_index("plot_sensitivity", param)
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    styles = ["-", "--", ":", "-."]
    for i, r in enumerate(results):
        for j, ax in enumerate(axes.flat):
            ax.plot(r.t, r.S[:, j, k], ls=styles[i % len(styles)], lw=1.4,
                    label=r.method)
    for j, ax in enumerate(axes.flat):
        ax.set_title(f"{param} * d{STATE_NAMES[j]}/d{param}")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    axes.flat[0].legend()
    fig.suptitle(f"Scaled local sensitivity to {param}" + (f": {title}" if title else ""))
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_sensitivity_grid(results: Sequence[LocalSensitivity], path: str | Path) -> None:
    """All 12 parameters at once: one row per parameter, one column per state (so the
    figure reads at page width), the y-axis shared down each column so that the rows
    compare the parameters directly; several methods are overlaid (solid first, dashed
    after)."""
    from pendulab._internal.figures import pyplot, save_figure
    from pendulab.models import STATE_NAMES, STATE_UNITS

    results = _some_results("plot_sensitivity_grid", results)
    plt = pyplot()
    fig, axes = plt.subplots(len(NAMES), 4, figsize=(10, 1.15 * len(NAMES) + 1.2),
                             sharex=True, sharey="col")
    styles = ["-", "--", ":", "-."]
    for i, r in enumerate(results):
        for k in range(len(NAMES)):
            for j in range(4):
                axes[k, j].plot(r.t, r.S[:, j, k], ls=styles[i % len(styles)], lw=1.2,
                                label=r.method)
    for j in range(4):
        axes[0, j].set_title(f"{STATE_NAMES[j]} [{STATE_UNITS[j]}]", fontsize=10)
        axes[-1, j].set_xlabel("t [s]")
    for k, name in enumerate(NAMES):
        axes[k, 0].set_ylabel(name, rotation=0, ha="right", va="center", fontsize=10)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    axes[0, -1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Scaled local sensitivities S = p* dz/dp: every parameter (rows), every "
                 "state (columns)", fontsize=11)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
