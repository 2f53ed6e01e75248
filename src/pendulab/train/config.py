r"""The training configuration: :class:`TrainConfig`, its presets and its checks.

Read :class:`TrainConfig` top to bottom: it is the whole algorithm's configuration, with
the paper's choices as defaults (the ``paper`` preset, paper sections 2.3 and 3.1). In
short, per seed:

1. ``theta`` = a 4-36-10-2 ReLU network, PyTorch ``nn.Linear`` initialisation.
2. Each episode: ``s_0 ~ U(-0.08, 0.08)^4``; at every step ``a_t ~ N(mu, sigma^2)`` with
   ``(mu, softplus(raw) + sigma_min)`` the network's outputs at ``s_t``; the voltage
   ``10 clip(a_t, -1, 1)`` is held for one semi-implicit Euler step of ``h = 0.01`` s of
   the chosen model; reward ``r_t = 1`` while the *next* state has ``|x| <= 0.2`` and
   ``|alpha| <= 0.2``; the episode ends at the first step that leaves those bounds or
   after 2000 steps (20 s).
3. One NAdam step on ``L = -sum_t log pi(a_t|s_t) G_t``, ``G_t = sum_k gamma^(k-t) r_k``.
4. The seed is done when the mean undiscounted return of its last ``window`` (100)
   episodes reaches ``threshold`` (1950, the paper's 95 % of 2000), or at
   ``max_episodes`` (then reported as not converged).

>>> cfg = preset("paper").replace(model="lti", seeds=(0, 1))
>>> cfg.resolved().learning_rate
0.0005
>>> TrainConfig(gamma=1.5).resolved()
Traceback (most recent call last):
...
pendulab.errors.PendulabError: TrainConfig: gamma = 1.5 is out of range: allowed [0, 1]
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import jax

from pendulab._internal.validate import (
    check_bool,
    check_choice,
    check_integer,
    check_keys,
    check_number,
    out_of_range,
    parse_ints,
)
from pendulab._internal.version import VERSION
from pendulab.integrators import INTEGRATORS
from pendulab.models import MODELS
from pendulab.params import NAMES, Params
from pendulab.train.transfer import VELOCITIES

__all__ = ["DEFAULT_LR", "LEARNING_RATES", "MAX_DELAY", "MAX_EPISODES",
           "MAX_EPISODES_PER_UPDATE", "MAX_HORIZON", "MAX_LAYERS", "MAX_SEEDS",
           "MAX_UPDATES_PER_CALL", "MAX_WIDTH", "MAX_WINDOW", "PRESETS", "SENSORS", "SYMMETRIES",
           "TrainConfig", "parse_seeds", "preset", "validate", "version_table"]

#: Default NAdam learning rate per model (``lr = None`` picks it; the paper tuned it per
#: model but does not give it). Chosen by sweeps of 8 seeds with the paper preset: at
#: 5e-4 every seed converged on both models (``benchmarks/bench_train.py``: lab median
#: ~5900 episodes, range 3500-7400; lti ~4400, 2550-5200); 1e-3 is faster where it
#: converges but lost 1 of 8 seeds on each model, 2e-3 lost 2-3, and 3e-4 had none
#: converged after 5000 episodes (lab). Other models get DEFAULT_LR.
#: (optax.nadam keeps b1 constant; PyTorch's NAdam, the paper's, also warms the momentum
#: up through ``momentum_decay``: same method, slightly different trajectories.)
LEARNING_RATES: dict[str, float] = {"lab": 5e-4, "lti": 5e-4}
DEFAULT_LR = 5e-4

# Hard upper bounds of the size-like settings (far beyond any real run; a run near them
# is also checked against this machine's memory and disk, pendulab.train.resources).
#: Seeds of one run at most (each is a controller trained side by side).
MAX_SEEDS = 4096
#: ``max_episodes`` at most (the episode counters are int32).
MAX_EPISODES = 10**9
#: ``horizon`` (steps per episode) at most: 10^4 s at the paper's h = 0.01 s.
MAX_HORIZON = 10**6
#: Hidden layers at most, and units per hidden layer at most.
MAX_LAYERS, MAX_WIDTH = 16, 4096
#: ``window`` at most (the running mean keeps that many returns per seed).
MAX_WINDOW = 100_000
#: ``episodes_per_update`` and ``updates_per_call`` at most.
MAX_EPISODES_PER_UPDATE, MAX_UPDATES_PER_CALL = 1024, 100_000
#: ``delay`` at most (controller samples; 1 s at the paper's h = 0.01 s).
MAX_DELAY = 100
#: The policy's symmetry: none (the paper's network) or odd (mean(-s) = -mean(s)).
SYMMETRIES = ("none", "odd")
#: Seeds are ``jax.random.key`` seeds, kept in int32 range.
_SEED_LIMIT = 2**31
#: Upper bound of the "any positive number" fields: finite, and far beyond any use.
_BIG = 1e12


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on. Defaults = the paper (preset ``paper``).

    Build one with keyword arguments or from :data:`PRESETS`; :meth:`resolved` validates
    it (one-line :class:`~pendulab.errors.PendulabError` naming the first bad field).
    Size-like fields have hard upper bounds: ``seeds`` at most :data:`MAX_SEEDS`
    (4096), ``max_episodes`` :data:`MAX_EPISODES` (10^9), ``horizon``
    :data:`MAX_HORIZON` (10^6 steps), ``hidden`` :data:`MAX_LAYERS` (16) layers of at
    most :data:`MAX_WIDTH` (4096) units, ``window`` :data:`MAX_WINDOW` (10^5),
    ``episodes_per_update`` 1024, ``updates_per_call`` 10^5, ``checkpoint_every`` 10^9.

    >>> TrainConfig(seeds=(0, 2), max_episodes=500).episodes_per_call
    20
    """

    # -- what to train on -----------------------------------------------------------
    model: str = "lab"              # any registered model (pendulab.MODELS)
    params: dict[str, float] = field(default_factory=dict)  # overrides of the paper's table
    seeds: tuple[int, ...] = (0,)   # one controller per seed, trained side by side
    # -- the environment (paper, section 2.3; the envs' semantics) --------------------
    h: float = 0.01                 # semi-implicit Euler step [s], one step per action
    integrator: str = "semi-implicit-euler"
    horizon: int = 2000             # steps per episode at most (20 s)
    x_threshold: float = 0.2        # |x| <= 0.2 m ...
    alpha_threshold: float = 0.2    # ... and |alpha| <= 0.2 rad, else the episode ends
    init_low: float = -0.08         # s_0 ~ U(init_low, init_high)^4
    init_high: float = 0.08
    # -- the policy (Fig. 2) -----------------------------------------------------------
    hidden: tuple[int, ...] = (36, 10)   # ReLU layers; output layer: (mean, raw std)
    std_floor: float = 1e-6         # std = softplus(raw) + std_floor (as Gymnasium's eps)
    action_scale: float = 10.0      # volts = action_scale * clip(a, -1, 1)
    # -- REINFORCE + NAdam (Algorithm 1) ------------------------------------------------
    gamma: float = 0.99             # discount of G_t
    lr: float | None = None         # NAdam learning rate; None: LEARNING_RATES[model]
    b1: float = 0.9                 # optax.nadam's decay rates and epsilon
    b2: float = 0.999
    eps: float = 1e-8
    # -- when a seed is done --------------------------------------------------------------
    threshold: float = 1950.0       # mean undiscounted return of the last `window` ...
    window: int = 100               # ... episodes that completes training
    max_episodes: int = 20_000      # give up (not converged) after this many episodes
    # -- beyond the paper: all off in the `paper` preset -------------------------------
    episodes_per_update: int = 1    # E > 1: average the loss of E episodes per step
    normalize_returns: bool = False  # G_t -> (G_t - mean) / std over the update's steps
    entropy_coef: float = 0.0       # c > 0: loss -= c * sum_t H(pi(.|s_t)) (exploration)
    # -- training that transfers (pendulab.train.transfer): all off in `paper` ----------
    randomize: dict[str, Any] = field(default_factory=dict)  # per-episode true params:
    #                                 name -> w (delta ~ U(-w, w)) or [low, high]
    delay: int = 0                  # controller samples from observation to voltage
    x_resolution: float = 0.0       # encoders [m/count], [rad/count]; 0: exact
    alpha_resolution: float = 0.0
    velocity: str = "exact"         # the policy's velocities: exact | filter | difference
    filter_cutoff_hz: float = 10.0  # the velocity filter's cut-off [Hz] and damping
    filter_damping: float = 0.9
    x_noise: float = 0.0            # sensor noise standard deviations [m], [rad]
    alpha_noise: float = 0.0
    tap_rate: float = 0.0           # taps per second (at random steps), each up to ...
    tap_angle: float = 0.0          # ... the push of an energy-calibrated tap of this [rad]
    reward_x: float = 0.0           # r = 1 - reward_x (x/x_threshold)^2
    reward_alpha: float = 0.0       #       - reward_alpha (alpha/alpha_threshold)^2
    reward_voltage: float = 0.0     #       - reward_voltage (V/action_scale)^2
    symmetry: str = "none"          # none | odd: the policy's mean is odd by construction
    # -- execution (speed and bookkeeping) ---------------------------------------------
    dtype: str = "float32"          # float32 (fast, like PyTorch) or float64
    updates_per_call: int = 20      # updates per compiled call (amortises dispatch)
    checkpoint_every: int = 500     # episodes between checkpoints (whole calls)

    # -- derived ---------------------------------------------------------------------
    @property
    def learning_rate(self) -> float:
        """``lr``, or the model's default from :data:`LEARNING_RATES`."""
        return LEARNING_RATES.get(self.model, DEFAULT_LR) if self.lr is None else self.lr

    @property
    def episodes_per_call(self) -> int:
        """Episodes per seed in one compiled call (``updates_per_call * E``)."""
        return self.updates_per_call * self.episodes_per_update

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with ``changes`` (not validated: see :meth:`resolved`)."""
        return dataclasses.replace(self, **changes)

    def resolved(self) -> TrainConfig:
        """Validated, with ``lr`` filled in and ``checkpoint_every`` on a call boundary."""
        validate(self)
        per = self.episodes_per_call
        # plain Python numbers: numpy scalars would change config.toml and the digest
        kinds = {"float": float, "float | None": float, "int": int}
        plain = {f.name: kinds[f.type](getattr(self, f.name)) for f in dataclasses.fields(self)
                 if f.type in kinds and getattr(self, f.name) is not None}
        plain.update(seeds=tuple(int(s) for s in self.seeds),
                     checkpoint_every=per * math.ceil(self.checkpoint_every / per),
                     params={k: float(v) for k, v in self.params.items()},
                     hidden=tuple(int(n) for n in self.hidden), lr=float(self.learning_rate),
                     randomize={k: [float(x) for x in v] if isinstance(v, list | tuple)
                                else float(v) for k, v in self.randomize.items()})
        return self.replace(**plain)

    def to_toml(self) -> str:
        """The ``config.toml`` of a run folder: ``[pendulab]`` versions and ``[train]``."""
        import tomli_w

        body = dataclasses.asdict(self)
        body["seeds"], body["hidden"] = list(self.seeds), list(self.hidden)
        return tomli_w.dumps({"pendulab": version_table(), "train": body})

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "TrainConfig"
                     ) -> TrainConfig:
        """From a ``[train]`` table (lists for ``seeds`` and ``hidden``), validated;
        ``source`` names it in error messages (e.g. the ``config.toml`` path)."""
        check_keys(source, data, [f.name for f in dataclasses.fields(cls)])
        values = dict(data)
        for key in ("seeds", "hidden"):
            if key in values and isinstance(values[key], list):
                values[key] = tuple(values[key])
        cfg = cls(**values)
        validate(cfg, source)
        return cfg


#: ``--sensors``: the policy's sensing chain by name. ``rig``: the Quanser IP02's encoders
#: (4096 counts per turn; the cart's 2.27485e-5 m per count) and its velocity estimator
#: (10 Hz, damping 0.9, bilinear), as the virtual lab's ``quanser-ip02`` preset (a test
#: checks they agree). The rig's loop delay, 1 sample at 500 Hz (2 ms), is under a
#: fifth of the training step h = 10 ms, so ``delay`` stays 0.
SENSORS: dict[str, dict[str, Any]] = {
    "none": {"velocity": "exact", "x_resolution": 0.0, "alpha_resolution": 0.0,
             "x_noise": 0.0, "alpha_noise": 0.0},
    "rig": {"velocity": "filter", "x_resolution": 2.27485e-05,
            "alpha_resolution": 2 * math.pi / 4096, "filter_cutoff_hz": 10.0,
            "filter_damping": 0.9, "x_noise": 0.0, "alpha_noise": 0.0},
}

#: The recipes: ``paper`` (the paper's algorithm, the default), ``symmetric`` (the paper's
#: with the odd-symmetric policy) and ``robust`` (trained to survive the rig's tap
#: protocol; docs/training.md has the measurements behind each choice): 14 deg taps at
#: random times (0.2 per second, sizes up to that) so that the policy learns to catch
#: them; an x bound of 0.25 m, tighter than the rig's 0.3 m watchdog, because the rig's
#: filter and delay add about 15 % to a tap's cart travel; a reward for staying centred
#: and upright (the paper's reward never penalises the cart's offset, and a pendulum that
#: deflects further needs more travel to be caught); the odd-symmetric policy (the plant
#: is symmetric, and so is the protocol's pair of taps); the threshold lowered to the
#: shaped reward's 1700, which a centred, upright policy earns; randomized plants over
#: the plausible-uncertainty box (``robustness/uncertainty.toml``, copied here because
#: training sits below robustness; a test checks they agree), at no measurable cost.
PLAUSIBLE_BOX: dict[str, float] = {
    "m_c": 0.02, "m_p": 0.02, "l_p": 0.02, "g": 0.001, "r_mp": 0.01, "R_m": 0.15,
    "B_p": 0.5, "B_c": 0.5, "K_g": 0.01, "K_m": 0.1, "K_t": 0.1, "J_m": 0.2}
PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    "symmetric": TrainConfig(symmetry="odd"),
    "robust": TrainConfig(x_threshold=0.25, reward_x=1.0, reward_alpha=2.0, tap_rate=0.2,
                          tap_angle=math.radians(14), threshold=1700.0, symmetry="odd",
                          randomize=dict(PLAUSIBLE_BOX)),
}


def preset(name: str) -> TrainConfig:
    """The named configuration of :data:`PRESETS` (``paper``: the paper's algorithm)."""
    return PRESETS[check_choice("preset", "name", name, PRESETS)]


def version_table() -> dict[str, str]:
    """The versions a run records (``config.toml``, policy metadata)."""
    return {"version": VERSION, "jax": jax.__version__}


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: ``"0-7"``, ``"0,3,5"`` or ``"0-3,8"`` -> a tuple of distinct seeds.

    Seeds lie in ``[0, 2^31)``; at most :data:`MAX_SEEDS` of them.

    >>> parse_seeds("0-2,8")
    (0, 1, 2, 8)
    """
    seeds = parse_ints(str(text), "--seeds", low=0)
    if max(seeds) >= _SEED_LIMIT:
        raise out_of_range("", "--seeds", text, "seeds in [0, 2^31)")
    if len(seeds) > MAX_SEEDS:
        raise out_of_range("", "--seeds", text, f"at most {MAX_SEEDS} seeds")
    return tuple(seeds)


# -- validation --------------------------------------------------------------------------
class _Checker:
    """The checks of :func:`validate` for one config: ``where`` names the config (class,
    file), ``fields`` maps a field to the name the user gave it (a CLI option)."""

    def __init__(self, cfg: TrainConfig, where: str, fields: Mapping[str, str]) -> None:
        self.cfg, self.where, self.fields = cfg, where, fields

    def name(self, field_name: str) -> str:
        return self.fields.get(field_name, field_name)

    def number(self, field_name: str, low: float, high: float, *, low_open: bool = True,
               high_open: bool = False, unit: str | None = None) -> None:
        check_number(self.where, self.name(field_name), getattr(self.cfg, field_name),
                     low=low, high=high, low_open=low_open, high_open=high_open, unit=unit)

    def integer(self, field_name: str, high: int) -> None:
        check_integer(self.where, self.name(field_name), getattr(self.cfg, field_name),
                      low=1, high=high)

    def integers(self, field_name: str, low: int, high: int, allowed: str, *,
                 distinct: bool = True) -> None:
        """A non-empty list of (``distinct``) integers in ``[low, high]``."""
        values, name = getattr(self.cfg, field_name), self.name(field_name)
        if not isinstance(values, tuple | list) or not values:
            raise out_of_range(self.where, name, values, allowed)
        for i, v in enumerate(values):
            check_integer(self.where, f"{name}[{i}]", v, low=low, high=high)
        if distinct and len(set(values)) != len(values):
            raise out_of_range(self.where, name, list(values), allowed)


def validate(cfg: TrainConfig, where: str = "TrainConfig",
             fields: Mapping[str, str] | None = None) -> None:
    """Raise a one-line :class:`~pendulab.errors.PendulabError` naming the first bad field.

    Parameters
    ----------
    cfg : TrainConfig
        The configuration to check.
    where : str
        Where it was given, the head of the message (``TrainConfig``, a ``config.toml``).
    fields : mapping, optional
        Field name -> the name the user gave it (``{"lr": "--lr"}`` for the CLI).
    """
    c = _Checker(cfg, where, fields or {})
    _check_task(c)
    _check_environment(c)
    _check_algorithm(c)
    _check_transfer(c)


def _check_task(c: _Checker) -> None:
    cfg = c.cfg
    check_choice(c.where, c.name("model"), cfg.model, MODELS)
    if not isinstance(cfg.params, dict):
        raise out_of_range(c.where, c.name("params"), cfg.params,
                           "a table of parameter overrides")
    Params.from_mapping(cfg.params, source=f"{c.where} {c.name('params')}".strip())
    if isinstance(cfg.seeds, tuple | list) and len(cfg.seeds) > MAX_SEEDS:
        raise out_of_range(c.where, f"len({c.name('seeds')})", len(cfg.seeds),
                           f"at most {MAX_SEEDS} seeds")
    # distinct: two identical seeds would train the same controller twice
    c.integers("seeds", 0, _SEED_LIMIT - 1, "a non-empty list of distinct integers in "
               "[0, 2^31)")
    check_choice(c.where, c.name("integrator"), cfg.integrator, INTEGRATORS)
    check_choice(c.where, c.name("dtype"), cfg.dtype, ("float32", "float64"))


def _check_environment(c: _Checker) -> None:
    cfg = c.cfg
    c.number("h", 0, 1.0, unit="s")
    c.integer("horizon", MAX_HORIZON)
    for name in ("x_threshold", "alpha_threshold", "action_scale"):
        c.number(name, 0, _BIG)
    c.number("init_high", -_BIG, _BIG)
    c.number("init_low", -_BIG, cfg.init_high)


def _check_algorithm(c: _Checker) -> None:
    cfg = c.cfg
    allowed = f"a non-empty list of at most {MAX_LAYERS} layer widths in [1, {MAX_WIDTH}]"
    if isinstance(cfg.hidden, tuple | list) and len(cfg.hidden) > MAX_LAYERS:
        raise out_of_range(c.where, f"len({c.name('hidden')})", len(cfg.hidden),
                           f"at most {MAX_LAYERS} hidden layers")
    c.integers("hidden", 1, MAX_WIDTH, allowed, distinct=False)  # (64, 64) is a network
    c.number("std_floor", 0, 1.0, low_open=False)
    c.number("gamma", 0, 1.0, low_open=False)
    if cfg.lr is not None:
        c.number("lr", 0, _BIG)
    for name in ("b1", "b2"):
        c.number(name, 0, 1.0, low_open=False, high_open=True)
    c.number("eps", 0, 1.0, low_open=False)
    c.number("threshold", -_BIG, _BIG)
    c.integer("max_episodes", MAX_EPISODES)
    c.integer("window", MAX_WINDOW)
    if cfg.window > cfg.max_episodes:  # the running mean needs that many episodes
        raise out_of_range(c.where, c.name("window"), cfg.window,
                           f"an integer in [1, {c.name('max_episodes')} = {cfg.max_episodes}]")
    c.integer("episodes_per_update", MAX_EPISODES_PER_UPDATE)
    check_bool(c.where, c.name("normalize_returns"), cfg.normalize_returns)
    c.number("entropy_coef", 0, _BIG, low_open=False)
    c.integer("updates_per_call", MAX_UPDATES_PER_CALL)
    c.integer("checkpoint_every", 10**9)


def _check_randomize(c: _Checker) -> None:
    """``randomize``: parameter names, each a half-width in [0, 1) or [low, high] with
    -1 < low <= 0 <= high <= 10 (every drawn parameter stays positive and in its range)."""
    table, name = c.cfg.randomize, c.name("randomize")
    if not isinstance(table, dict):
        raise out_of_range(c.where, name, table, "a table of relative half-widths")
    check_keys(f"{c.where} {name}".strip(), table, NAMES)
    for key, v in table.items():
        if isinstance(v, list | tuple):
            if len(v) != 2:
                raise out_of_range(c.where, f"{name}.{key}", v, "a half-width or [low, high]")
            check_number(c.where, f"{name}.{key}[0]", v[0], low=-1.0, high=0.0)
            check_number(c.where, f"{name}.{key}[1]", v[1], low=0.0, high=10.0,
                         low_open=False)
        else:
            check_number(c.where, f"{name}.{key}", v, low=0.0, high=1.0, low_open=False,
                         high_open=True)


def _check_transfer(c: _Checker) -> None:
    cfg = c.cfg
    _check_randomize(c)
    check_integer(c.where, c.name("delay"), cfg.delay, low=0, high=MAX_DELAY)
    for name in ("x_resolution", "alpha_resolution", "x_noise", "alpha_noise"):
        c.number(name, 0, 1.0, low_open=False)
    check_choice(c.where, c.name("velocity"), cfg.velocity, VELOCITIES)
    # the filter is discretised at the training step: its cut-off below Nyquist
    c.number("filter_cutoff_hz", 0, 0.5 / cfg.h, high_open=True, unit="Hz")
    c.number("filter_damping", 0, 10.0)
    c.number("tap_rate", 0, 1.0 / cfg.h, low_open=False, unit="1/s")
    c.number("tap_angle", 0, math.pi / 2, low_open=False, unit="rad")
    for name in ("reward_x", "reward_alpha", "reward_voltage"):
        c.number(name, 0, 1000.0, low_open=False)
    check_choice(c.where, c.name("symmetry"), cfg.symmetry, SYMMETRIES)
