r"""The virtual lab: a sim-to-real stress harness and the paper's lab protocol.

The paper's decisive evidence is five runs of each controller on the physical rig
(section 3.3 and the appendix). :func:`run_lab` is the closest honest stand-in: it runs a
controller on a plant that differs from the training simulation the way a real rig does,
each difference switchable (:mod:`pendulab.virtual_lab.config`, ``docs/virtual-lab.md``).

One controller period ``k`` (``t_k = k T``, ``T = 1 / rate``) of the compiled loop:

1. **tap**: a tap due in ``(t_{k-1}, t_k]`` adds its ``alpha_dot`` impulse;
2. **sample** the true state: encoder positions ``y = q round((pos + noise) / q)``;
3. **estimate** velocities: the rig's filter ``H(s) = wc^2 s / (s^2 + 2 zeta wc s + wc^2)``
   discretised at ``T``, a backward difference, or the exact velocities;
4. **watchdog** on the measured ``y``: ``|x| > x_limit`` or ``|alpha| > alpha_limit``
   stops the run at ``t_k`` (the motor is cut: V = 0 from then on, the record ends);
5. **controller** ``u_k = policy(y_x, v_x, y_alpha, v_alpha)``, through a FIFO of
   ``delay`` samples (``V`` applied at ``k`` is ``u_{k - delay}``; 0 V before engagement),
   DAC quantization and the +/-``voltage_limit`` saturation, zero-order hold;
6. **plant**: ``T / h`` steps of the registered integrator on the registered model (the
   same function as training and :func:`pendulab.simulation.simulate`) with the true
   parameters; Coulomb friction enters as its equivalent voltage; the cart hitting
   a track end (``|x| >= track_limit``, true state) or a non-finite state stops the run.

The whole run is one jit-compiled ``jax.lax.scan`` over controller periods
(:mod:`pendulab.virtual_lab.kernel`; each plant step is
:func:`pendulab.simulation.integrate_held`), vmapped over runs: five 40 s runs at 1 kHz
take a fraction of a second after compilation. Before ``t = 0`` the hand brings the
pendulum in (protocol ``start``): the estimator sees ``history`` seconds of the linear
approach to ``z0``, the controller is engaged at ``t = 0``.

Run ``i`` of a protocol with seed ``s`` draws its initial state, true parameters and noise
from ``fold_in(PRNGKey(s), i)`` (:mod:`pendulab.virtual_lab.draws`): the same for every
controller (paired comparison), and independent of how many runs there are. Taps:
:mod:`pendulab.virtual_lab.taps`; metrics: :mod:`pendulab.virtual_lab.metrics`; sweeps:
:mod:`pendulab.virtual_lab.sweeps`. The ``ideal`` preset (semi-implicit Euler,
``h = T = 0.01`` s, exact state, no delay, no quantization) reproduces
:func:`pendulab.simulation.simulate` to rounding (a test checks it).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import out_of_range
from pendulab.controllers import Policy, is_jax_controller
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES, get_model
from pendulab.mpc import HostController
from pendulab.params import Params
from pendulab.runlog import RunLog
from pendulab.safety import SafetyFilter, interventions
from pendulab.simulation import steps_in
from pendulab.virtual_lab.config import LabConfig, check_resources, load_config
from pendulab.virtual_lab.draws import initial_states, run_keys, true_params
from pendulab.virtual_lab.effects import has_effects, with_rig_effects
from pendulab.virtual_lab.kernel import LoopStatic, run_kernel, shared_inputs
from pendulab.virtual_lab.metrics import RunMetrics, run_metrics
from pendulab.virtual_lab.sensors import with_coulomb_friction
from pendulab.virtual_lab.taps import tap_samples, tap_velocities

__all__ = ["LabRun", "check_friction_step", "loop_static", "run_lab", "run_protocol"]


@dataclass(frozen=True)
class LabRun:
    """All runs of one controller. Arrays have a leading axis of runs and one row per
    controller sample ``t[k] = k T``: true state ``z``, measured positions ``y`` (x, alpha),
    estimated velocities ``v`` (x_dot, alpha_dot), controller output ``V_cmd`` and applied
    voltage ``V`` (after delay, DAC and saturation; held over ``[t_k, t_{k+1})``), and
    ``active`` (False from the sample where the run stopped). ``kicks``: the alpha_dot jump
    of each tap (rad/s). An identification experiment
    (:func:`pendulab.virtual_lab.excite.run_experiment`) also sets ``experiment`` (its
    description), ``mounting`` (``hanging`` or ``upright``) and ``excitation``, the volts
    added to the controller's output per run and sample (``V_cmd`` includes them)."""

    name: str
    config: LabConfig
    params: Params
    true_params: Params
    t: np.ndarray
    z0: np.ndarray
    z: np.ndarray
    y: np.ndarray
    v: np.ndarray
    V_cmd: np.ndarray
    V: np.ndarray
    active: np.ndarray
    status: np.ndarray
    fail_time: np.ndarray
    kicks: tuple[float, ...]
    metrics: tuple[RunMetrics, ...]
    experiment: str = ""
    mounting: str = "upright"
    excitation: np.ndarray | None = None
    #: Behind a safety filter (:mod:`pendulab.safety`): the filtered controller's own
    #: voltage per run and sample (``V_cmd`` is the filter's); None without a filter.
    V_policy: np.ndarray | None = None

    def intervened(self, i: int) -> np.ndarray:
        """Run ``i``'s engaged samples where the safety filter changed the controller's
        voltage (all False without a filter)."""
        act = self.active[i]
        if self.V_policy is None:
            return np.zeros(int(act.sum()), bool)
        return interventions(self.V_cmd[i, act], self.V_policy[i, act])

    @property
    def intervention_share(self) -> float | None:
        """Share of the engaged samples, over all runs, where the filter intervened
        (None: no filter)."""
        if self.V_policy is None:
            return None
        hits = [self.intervened(i) for i in range(len(self.status))]
        n = sum(len(h) for h in hits)
        return sum(int(h.sum()) for h in hits) / n if n else 0.0

    @property
    def survived(self) -> int:
        """How many runs survived the whole duration."""
        return sum(m.survived for m in self.metrics)

    def rows(self, i: int) -> int:
        """Samples recorded for run ``i``: up to and including the one where it stopped."""
        act = self.active[i]
        return len(act) if act.all() else int(np.argmin(act)) + 1

    def log(self, i: int, reveal: bool = False) -> RunLog:
        """Run ``i`` as a ``pendulab.log/1`` record (:mod:`pendulab.runlog`), rows up to
        and including the sample where it stopped: ``x``, ``alpha`` measured (the
        encoders), ``V`` applied, ``x_dot``, ``alpha_dot`` the estimates the controller
        saw, and the extra columns ``V_cmd``, ``mark`` (3 at each tap's sample: a simulated tap,
        exactly there; only with taps) and ``true_x ... true_alpha_dot`` (not for a hidden
        rig, ``unknown:SEED``, unless ``reveal``: a real rig's log has no true
        state). Metadata: the loop rate, the mounting, the encoder resolutions (where not
        0: exact) and notes naming the experiment, preset, controller, run and seed."""
        k = self.rows(i)
        cfg, pr = self.config, self.config.protocol
        meta: dict[str, Any] = {"rate_hz": cfg.loop.rate, "mounting": self.mounting}
        for key in ("x_resolution", "alpha_resolution"):
            if getattr(cfg.sensors, key) > 0:
                meta[key] = getattr(cfg.sensors, key)
        what = (f"virtual lab experiment: {self.experiment}" if self.experiment
                else "virtual lab protocol")
        meta["notes"] = (f"{what}; preset {cfg.name}, controller {self.name}, run {i + 1} "
                         f"of {pr.runs}, seed {pr.seed}")
        extra = {"V_cmd": self.V_cmd[i, :k]}
        if pr.taps:
            # mark 3, a simulated tap at exactly this sample (the rig's 1 is an announced
            # one, the operator's push comes later): identify restarts its segments here
            mark = np.zeros(k)
            for j in tap_samples(cfg):
                if j < k:
                    mark[j] = 3.0
            extra["mark"] = mark
        if self.V_policy is not None:
            extra["V_policy"] = self.V_policy[i, :k]
        if reveal or not cfg.hidden:
            extra.update({f"true_{n}": self.z[i, :k, j] for j, n in enumerate(STATE_NAMES)})
        return RunLog(self.t[:k], self.y[i, :k, 0], self.y[i, :k, 1], self.V[i, :k],
                      self.v[i, :k, 0], self.v[i, :k, 1], meta, "", extra)


def check_friction_step(cfg: LabConfig, p: Params) -> None:
    """Friction's tanh bands are stiff: on the cart ``F / (v_eps m)`` (1/s, ``F`` the larger
    of the Coulomb and breakaway forces), at the pivot ``T_c / (w_eps J)`` (``J`` at least
    the pendulum's inertia about its centre, ``m_p l_p^2 / 3``), times ``h``, must stay
    well inside the integrator's stability region (RK4: 2.8 on the real axis)."""
    pl, ef = cfg.plant, cfg.effects
    force = max(pl.coulomb_friction, ef.stiction)
    if force > 0:
        D0 = (4 * p.m_c + p.m_p) * p.r_mp**2 + 4 * p.J_m * p.K_g**2
        m_eff = float(np.min(D0 / (4 * p.r_mp**2)))  # cart + reflected motor inertia
        stiff = pl.h * force / (pl.friction_smoothing * m_eff)
        if stiff > 1.0:
            raise out_of_range("virtual lab [plant]", "friction_smoothing",
                               pl.friction_smoothing,
                               f">= {pl.h * force / m_eff:.3g} m/s for h = {pl.h:g} s and "
                               f"a friction force of {force:g} N (h F / (v_eps m) <= 1; "
                               f"here {stiff:.3g})")
    if ef.pivot_friction > 0:
        J = float(np.min(p.m_p * p.l_p**2 / 3.0))
        stiff = pl.h * ef.pivot_friction / (ef.pivot_smoothing * J)
        if stiff > 1.0:
            raise out_of_range("virtual lab [effects]", "pivot_smoothing", ef.pivot_smoothing,
                               f">= {pl.h * ef.pivot_friction / J:.3g} rad/s for h = "
                               f"{pl.h:g} s and pivot_friction = {ef.pivot_friction:g} N m "
                               f"(h T_c / (w_eps J) <= 1; here {stiff:.3g})")


def _initial_states(cfg: LabConfig, z0: Any) -> np.ndarray:
    """The drawn initial states, or ``z0`` checked against the runs."""
    runs = cfg.protocol.runs
    z0 = initial_states(cfg) if z0 is None else np.asarray(z0, dtype=float)
    if z0.shape != (runs, 4) or not np.all(np.isfinite(z0)):
        raise PendulabError(f"virtual lab: z0 must be finite with shape ({runs}, 4) "
                            f"(runs, state), got shape {z0.shape}")
    return z0


def _excitation(cfg: LabConfig, e: Any) -> np.ndarray | None:
    """``e`` checked against the runs and samples of ``cfg`` (None: no excitation)."""
    if e is None:
        return None
    shape = (cfg.protocol.runs, cfg.n_samples)
    e = np.asarray(e, dtype=float)
    if e.shape != shape or not np.all(np.isfinite(e)):
        raise PendulabError(f"virtual lab: excitation must be finite with shape {shape} "
                            f"(runs, samples), got shape {e.shape}")
    return e


def loop_static(cfg: LabConfig, friction: bool | None = None, excite: bool = False
                ) -> LoopStatic:
    """The static part of ``cfg``'s compiled loop (what a change recompiles).

    ``friction``: give the plant the Coulomb-friction input (None: where ``cfg`` has
    friction). With it always on, a zero force adds exactly 0 V, so configurations with
    and without friction share one compiled program (the mismatch atlas does that).
    ``excite``: the loop takes a per-sample voltage added to the controller's output.
    A configuration with unmodelled effects (``[effects]``) runs the effects' program,
    which carries the Coulomb friction too.
    """
    model = get_model(cfg.plant.model)
    effects = has_effects(cfg.effects)
    if friction is None:
        friction = cfg.plant.coulomb_friction > 0
    friction = friction and not effects
    if effects:
        model = with_rig_effects(model)
    elif friction:
        model = with_coulomb_friction(model)
    return LoopStatic(model, cfg.plant.integrator, cfg.plant.h, cfg.period, cfg.substeps,
                      cfg.n_samples, steps_in(cfg.protocol.history, cfg.period),
                      cfg.loop.delay, cfg.sensors.velocity, friction, excite=excite,
                      effects=effects)


def run_lab(controller: Policy, config: LabConfig | str = "quanser-ip02",
            params: Params | None = None, *, name: str = "controller",
            z0: Any = None, excitation: Any = None) -> LabRun:
    """Run the protocol of ``config`` with one controller.

    Parameters
    ----------
    controller
        A :class:`~pendulab.controllers.Policy` (or an MPC, a safety filter, a JAX
        controller such as :func:`pendulab.swingup.energy_swingup`), evaluated on the
        measured state ``(y_x, v_x, y_alpha, v_alpha)`` once per controller period.
    config
        A preset name, a TOML path or a :class:`~pendulab.virtual_lab.config.LabConfig`.
    params
        The nominal parameters (default: the paper's table); the true ones are drawn
        around them (:func:`~pendulab.virtual_lab.draws.true_params`).
    name
        The controller's name in the result.
    z0
        ``(runs, 4)`` initial states, instead of the drawn ones.
    excitation
        ``(runs, samples)`` volts added to the controller's output at each sample, before
        the delay, DAC and saturation (None: none, the protocol's compiled program).

    Returns
    -------
    LabRun
        The record of every run and its metrics.
    """
    if not (isinstance(controller, Policy | HostController | SafetyFilter)
            or is_jax_controller(controller)):
        raise PendulabError(f"virtual lab: the controller must be a Policy, an MPC, a "
                            f"safety filter or a JAX controller (a callable pytree of the "
                            f"state, as the swing-up), got {type(controller).__name__}")
    cfg = load_config(config)
    check_resources(cfg, 1, where="run_lab", flag="duration",
                    remedy="lower duration or runs")
    nominal = Params() if params is None else params
    p_true = true_params(cfg, nominal)
    check_friction_step(cfg, p_true)
    z0 = _initial_states(cfg, z0)
    e = _excitation(cfg, excitation)
    keys = jnp.stack([k[2] for k in run_keys(cfg.protocol.seed, cfg.protocol.runs)])
    kicks = tap_velocities(cfg, nominal, controller)
    rec, status, fail_t = run_kernel(controller, shared_inputs(cfg, kicks), p_true,
                                     jnp.asarray(z0), keys,
                                     None if e is None else jnp.asarray(e),
                                     s=loop_static(cfg, excite=e is not None))
    z, y, v, V_cmd, V, active = (np.asarray(a) for a in rec)
    t = np.arange(cfg.n_samples) / cfg.loop.rate   # k / rate: 0.018, not 0.018000000000000002
    status, fail_t = np.asarray(status), np.asarray(fail_t, dtype=float)
    metrics = tuple(run_metrics(cfg, i, t, z[i], V[i], active[i], int(status[i]),
                                float(fail_t[i])) for i in range(cfg.protocol.runs))
    return LabRun(name, cfg, nominal, p_true, t, z0, z, y, v, V_cmd, V, active, status,
                  fail_t, kicks, metrics, excitation=e, V_policy=_unfiltered(controller, y, v))


def _unfiltered(controller: Any, y: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """The filtered controller's own voltage for the states it saw (None: no filter);
    it is stateless, so this is what it asked for at each sample."""
    if not isinstance(controller, SafetyFilter):
        return None
    obs = jnp.stack([y[..., 0], v[..., 0], y[..., 1], v[..., 1]], axis=-1)
    return np.asarray(jax.jit(controller.controller)(obs))


def run_protocol(controllers: Mapping[str, Policy], config: LabConfig | str = "quanser-ip02",
                 params: Params | None = None) -> dict[str, LabRun]:
    """:func:`run_lab` for every controller, on the same runs (initial states, true
    parameters, noise).

    Parameters
    ----------
    controllers
        Name -> controller; at least one.
    config, params
        As for :func:`run_lab`.

    Returns
    -------
    dict
        Name -> :class:`LabRun`, in the order given.
    """
    if not controllers:
        raise PendulabError("virtual lab: give at least one controller")
    cfg = load_config(config)
    # every controller's records are kept until the caller writes its report
    check_resources(cfg, len(controllers), where="run_protocol", flag="duration",
                    remedy="lower duration or runs, or give fewer controllers")
    return {name: run_lab(c, cfg, params, name=name) for name, c in controllers.items()}
