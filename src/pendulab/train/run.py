r"""REINFORCE training of the paper's Gaussian ReLU policy (paper sections 2.3, 3.1).

Read :class:`TrainConfig` top to bottom: it is the whole algorithm's configuration, with
the paper's choices as defaults (the ``paper`` preset). In short, per seed:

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

The compiled kernel is in :mod:`pendulab.train.reinforce`; this module runs it over seeds and
devices, and owns the run directory:

* ``config.toml``: the configuration (everything to rerun it), pendulab's version;
* ``metrics.csv``: ``seed, episode, return, length, wall_time_s`` per episode (episodes
  counted from 0; ``wall_time_s`` is training time when the compiled call holding that
  episode returned);
* ``checkpoint.npz``: the complete training state (parameters, NAdam state, episode
  counters, the last ``window`` returns, convergence flags), written atomically every
  ``checkpoint_every`` episodes. The random stream is a pure function of (seed, episode
  index), so the counters *are* the RNG state. :func:`resume` continues a run from it
  and reaches the very same final policies as an uninterrupted run (tested);
* ``policy-seed<N>.json`` per converged seed: the deterministic mean network, format
  ``pendulab.policy/1`` (``V = 10 clip(mu(s), -1, 1)``, eq. ``control_implemented``);
* ``curves.png`` (return per episode, running mean, threshold) and ``summary.json``.

Non-finite parameters, gradients or states stop the run with :class:`TrainingDiverged`
(naming seed and episode); no policy is written then.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text, read_toml
from pendulab._internal.version import VERSION
from pendulab.errors import PendulabError
from pendulab.integrators import INTEGRATORS
from pendulab.models import get_model
from pendulab.params import Params
from pendulab.train import reinforce as R
from pendulab.train.log import (  # noqa: F401  (read_metrics is public API here)
    METRICS_HEADER,
    _append_metrics,
    _Progress,
    _truncate_metrics,
    plot_curves,
    read_metrics,
)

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

CHECKPOINT_FORMAT = "pendulab.train-checkpoint/1"


class TrainingDiverged(PendulabError):
    """A parameter, gradient or state became NaN or inf; no policy was written."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on. Defaults = the paper (preset ``paper``)."""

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
    # -- execution (speed and bookkeeping) ---------------------------------------------
    dtype: str = "float32"          # float32 (fast, like PyTorch) or float64
    updates_per_call: int = 20      # updates per compiled call (amortises dispatch)
    checkpoint_every: int = 500     # episodes between checkpoints (whole calls)

    # -- derived ---------------------------------------------------------------------
    @property
    def learning_rate(self) -> float:
        return LEARNING_RATES.get(self.model, DEFAULT_LR) if self.lr is None else self.lr

    @property
    def episodes_per_call(self) -> int:
        return self.updates_per_call * self.episodes_per_update

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def resolved(self) -> TrainConfig:
        """Validated, with ``lr`` filled in and ``checkpoint_every`` on a call boundary."""
        validate(self)
        per = self.episodes_per_call
        floats = {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)
                  if f.type in ("float", "float | None") and getattr(self, f.name) is not None}
        return self.replace(**floats, seeds=tuple(int(s) for s in self.seeds),
                            checkpoint_every=per * math.ceil(self.checkpoint_every / per),
                            params={k: float(v) for k, v in self.params.items()},
                            hidden=tuple(int(n) for n in self.hidden)).replace(
                                lr=float(self.learning_rate))

    def to_toml(self) -> str:
        import tomli_w

        body = dataclasses.asdict(self)
        body["seeds"], body["hidden"] = list(self.seeds), list(self.hidden)
        return tomli_w.dumps({"pendulab": _version_table(), "train": body})

    @classmethod
    def from_mapping(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise PendulabError(f"{source}: unknown training option {unknown[0]!r}; "
                                f"allowed: {', '.join(sorted(names))}")
        values = dict(data)
        for key in ("seeds", "hidden"):
            if key in values and isinstance(values[key], list):
                values[key] = tuple(values[key])
        cfg = cls(**values)
        validate(cfg, source)
        return cfg


PRESETS: dict[str, TrainConfig] = {"paper": TrainConfig()}


def preset(name: str) -> TrainConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise PendulabError(f"preset {name!r}: choose one of {', '.join(PRESETS)}") from None


def _version_table() -> dict[str, str]:
    return {"version": VERSION, "jax": jax.__version__}


# -- validation --------------------------------------------------------------------------
def _number(cfg: TrainConfig, name: str, low: float, high: float, *, open_low: bool = True,
            open_high: bool = False, integer: bool = False, source: str = "config") -> None:
    v = getattr(cfg, name)
    lo, hi = ("(" if open_low else "["), (")" if open_high else "]")
    kind = "an integer" if integer else "a finite number"
    allowed = f"{kind} in {lo}{low:g}, {high:g}{hi}"
    ok = not isinstance(v, bool) and isinstance(v, int if integer else (int, float))
    if ok:
        ok = math.isfinite(v) and (v > low if open_low else v >= low) and (
            v < high if open_high else v <= high)
    if not ok:
        raise PendulabError(f"{source}: {name} must be {allowed}, got {v!r}")


def validate(cfg: TrainConfig, source: str = "config") -> None:
    """Raise a one-line :class:`PendulabError` naming the first bad field."""
    get_model(cfg.model)
    if not isinstance(cfg.params, dict):
        raise PendulabError(f"{source}: params must be a table of parameter overrides, got "
                            f"{cfg.params!r}")
    try:
        Params(**cfg.params)
    except PendulabError as err:
        raise PendulabError(f"{source}: params: {err}") from None
    seeds = cfg.seeds
    if (not isinstance(seeds, tuple | list) or not seeds or any(
            isinstance(s, bool) or not isinstance(s, int | np.integer) or not 0 <= s < 2**31
            for s in seeds)):
        raise PendulabError(f"{source}: seeds must be a non-empty list of integers in "
                            f"[0, 2^31), got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise PendulabError(f"{source}: seeds must be distinct, got {list(seeds)}")
    if cfg.integrator not in INTEGRATORS:
        raise PendulabError(f"{source}: integrator must be one of {', '.join(INTEGRATORS)}, "
                            f"got {cfg.integrator!r}")
    big = 1e12
    _number(cfg, "h", 0, 1.0, source=source)
    _number(cfg, "horizon", 0, 1_000_000, integer=True, source=source)
    for name in ("x_threshold", "alpha_threshold", "action_scale"):
        _number(cfg, name, 0, big, source=source)
    for name in ("init_low", "init_high"):
        _number(cfg, name, -big, big, source=source)
    if cfg.init_low > cfg.init_high:
        raise PendulabError(f"{source}: init_low ({cfg.init_low:g}) must be <= init_high "
                            f"({cfg.init_high:g})")
    if (not isinstance(cfg.hidden, tuple | list) or not cfg.hidden or any(
            isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 4096
            for n in cfg.hidden)):
        raise PendulabError(f"{source}: hidden must be a non-empty list of layer widths in "
                            f"[1, 4096], got {cfg.hidden!r}")
    _number(cfg, "std_floor", 0, 1.0, open_low=False, source=source)
    _number(cfg, "gamma", 0, 1.0, open_low=False, source=source)
    if cfg.lr is not None:
        _number(cfg, "lr", 0, big, source=source)
    for name in ("b1", "b2"):
        _number(cfg, name, 0, 1.0, open_low=False, open_high=True, source=source)
    _number(cfg, "eps", 0, 1.0, open_low=False, source=source)
    _number(cfg, "threshold", -big, big, source=source)
    _number(cfg, "window", 0, 100_000, integer=True, source=source)
    _number(cfg, "max_episodes", 0, 10**9, integer=True, source=source)
    _number(cfg, "episodes_per_update", 0, 1024, integer=True, source=source)
    if not isinstance(cfg.normalize_returns, bool):
        raise PendulabError(f"{source}: normalize_returns must be true or false, got "
                            f"{cfg.normalize_returns!r}")
    _number(cfg, "entropy_coef", 0, big, open_low=False, source=source)
    if cfg.dtype not in ("float32", "float64"):
        raise PendulabError(f"{source}: dtype must be 'float32' or 'float64', got "
                            f"{cfg.dtype!r}")
    _number(cfg, "updates_per_call", 0, 100_000, integer=True, source=source)
    _number(cfg, "checkpoint_every", 0, 10**9, integer=True, source=source)
    if cfg.window > cfg.max_episodes:
        raise PendulabError(f"{source}: window ({cfg.window}) must be <= max_episodes "
                            f"({cfg.max_episodes}): the running mean needs that many "
                            "episodes")


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0-7"``, ``"0,3,5"`` or ``"0-3,8"`` -> a tuple of distinct seeds."""
    seeds: list[int] = []
    try:
        for part in str(text).replace(" ", "").split(","):
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                if b < a:
                    raise ValueError
                seeds.extend(range(a, b + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise PendulabError(f"--seeds: expected a list like 0-7 or 0,3,5 (integers >= 0, "
                            f"ranges low-high), got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) >= 2**31:
        raise PendulabError(f"--seeds: expected distinct integers in [0, 2^31), got {text!r}")
    if len(seeds) > 4096:
        raise PendulabError(f"--seeds: at most 4096 seeds, got {len(seeds)}")
    return tuple(seeds)


# -- the compiled chunk over devices -------------------------------------------------------
def _divisor_at_most(n: int, cap: int) -> int:
    return max(d for d in range(1, min(n, cap) + 1) if n % d == 0)


def kernel_spec(cfg: TrainConfig) -> R.KernelSpec:
    """The structure the kernel compiles for (a new one only when these change)."""
    return R.KernelSpec(
        model=get_model(cfg.model), integrator=cfg.integrator, h=float(cfg.h),
        horizon=cfg.horizon, hidden=tuple(cfg.hidden),
        episodes_per_update=cfg.episodes_per_update, updates_per_call=cfg.updates_per_call,
        normalize_returns=cfg.normalize_returns, window=cfg.window, dtype=cfg.dtype,
        unroll=_divisor_at_most(cfg.horizon, 50), grad_block=_divisor_at_most(cfg.horizon, 200))


def hyper(cfg: TrainConfig) -> R.Hyper:
    """The numeric hyperparameters (traced: changing them does not recompile)."""
    return R.Hyper.make(
        cfg.dtype, gamma=cfg.gamma, std_floor=cfg.std_floor, action_scale=cfg.action_scale,
        x_threshold=cfg.x_threshold, alpha_threshold=cfg.alpha_threshold,
        init_low=(cfg.init_low,) * 4, init_high=(cfg.init_high,) * 4,
        lr=cfg.learning_rate, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
        entropy_coef=cfg.entropy_coef, threshold=cfg.threshold,
        max_episodes=cfg.max_episodes)


_EXECUTABLES: dict[tuple, Any] = {}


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


def _call(spec: R.KernelSpec, hp: R.Hyper, physics: Params, seeds: np.ndarray,
          state: R.TrainState, n_dev: int):
    """Run a chunk with the seeds split over ``n_dev`` CPU devices.

    Not ``shard_map``: each device runs the *same* single-device program on its share
    (dispatch is asynchronous, so the devices run concurrently). A partitioned program
    is compiled differently, and a seed's result would depend on the device count.
    """
    per = len(seeds) // n_dev
    args = [jax.device_put((hp, physics, seeds[d * per:(d + 1) * per],
                            jax.tree.map(lambda x, d=d: x[d * per:(d + 1) * per], state)), dev)
            for d, dev in enumerate(jax.devices()[:n_dev])]
    outs = jax.device_get([ex(*a) for ex, a in zip(_executables(spec, args), args,
                                                     strict=True)])
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *[o[0] for o in outs]), \
        jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *[o[1] for o in outs])


def _devices(n_seeds: int, devices: int | None) -> int:
    """Default: one device per 4 seeds, at most all. A device runs 8 lanes whatever the
    seeds, but the gradients are per seed, so splitting pays from about 5 seeds on;
    each device compiles its own executable (in parallel)."""
    have = len(jax.devices())
    if devices is None:
        return max(1, min(have, math.ceil(n_seeds / 4)))
    if isinstance(devices, bool) or not isinstance(devices, int) or not 1 <= devices <= have:
        raise PendulabError(f"devices must be an integer in [1, {have}] (see "
                            f"pendulab.batch.configure_cpu_devices), got {devices!r}")
    return devices


def _pad(state: R.TrainState, seeds: np.ndarray, n: int, max_episodes: int):
    """Pad to ``n`` seeds with inert copies (episode = max: they never train)."""
    extra = n - len(seeds)
    if extra == 0:
        return state, seeds
    state = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], extra, 0)]), state)
    state = state._replace(episode=state.episode.copy())
    state.episode[-extra:] = max_episodes
    return state, np.concatenate([seeds, np.repeat(seeds[-1:], extra)])


# -- the run directory ------------------------------------------------------------------------
@dataclass
class SeedResult:
    seed: int
    converged: bool
    episodes: int                    # episodes trained
    converged_at: int | None         # episodes when the threshold was reached
    running_mean: float | None       # mean return of the last `window` episodes
    wall_time_s: float | None        # training time when the seed finished
    policy: Path | None = None       # policy-seed<N>.json (converged seeds only)
    balance_fraction: float | None = None  # independent check, see balance_fraction()


@dataclass
class TrainResult:
    out_dir: Path
    config: TrainConfig
    status: str                      # "complete" or "stopped" (callback / interrupt)
    wall_time_s: float
    seeds: list[SeedResult]

    @property
    def converged(self) -> list[SeedResult]:
        return [s for s in self.seeds if s.converged]


@dataclass
class ChunkInfo:
    """What a ``callback`` sees after every compiled call; return False to stop."""

    episodes: np.ndarray             # (S,) episodes done per seed
    running_mean: np.ndarray         # (S,) NaN until `window` episodes
    done: np.ndarray                 # (S,) bool
    wall_time_s: float
    calls: int


def _digest(cfg: TrainConfig) -> str:
    return hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()
                          ).hexdigest()[:16]


def save_checkpoint(path: Path, cfg: TrainConfig, state: R.TrainState, wall: float,
                    calls: int) -> None:
    """Atomically write the training state (npz: leaves + a JSON header)."""
    leaves = jax.tree.leaves(state)
    meta = {"format": CHECKPOINT_FORMAT, "config": _digest(cfg), "wall_time_s": wall,
            "calls": calls, "leaves": len(leaves)}
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
             **{f"leaf{i:03d}": np.asarray(x) for i, x in enumerate(leaves)})
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, cfg: TrainConfig) -> tuple[R.TrainState, float, int]:
    """Inverse of :func:`save_checkpoint`, checked against the config."""
    template = R.init_state(kernel_spec(cfg), np.asarray(cfg.seeds))
    t_leaves, treedef = jax.tree.flatten(template)
    try:
        with np.load(path) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            leaves = [data[f"leaf{i:03d}"] for i in range(meta["leaves"])]
    except FileNotFoundError:
        raise PendulabError(f"checkpoint {path}: not found") from None
    except (OSError, ValueError, KeyError) as err:
        raise PendulabError(f"checkpoint {path}: unreadable ({err})") from None
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("config") != _digest(cfg):
        raise PendulabError(f"checkpoint {path}: does not belong to this config.toml")
    if len(leaves) != len(t_leaves) or any(a.shape != b.shape or a.dtype != b.dtype
                                           for a, b in zip(leaves, t_leaves, strict=False)):
        raise PendulabError(f"checkpoint {path}: state does not match the configuration")
    return jax.tree.unflatten(treedef, leaves), float(meta["wall_time_s"]), int(meta["calls"])


# -- export and evaluation ------------------------------------------------------------------
def export_policy(cfg: TrainConfig, params: Any, meta: dict[str, Any]):
    """The deterministic controller V = scale * clip(mu(s), -1, 1) as a Policy."""
    from pendulab.controllers import Policy

    layers = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in params]
    layers[-1] = (layers[-1][0][:1], layers[-1][1][:1])  # the mean row only
    acts = ["relu"] * (len(layers) - 1) + ["none"]
    return Policy([W for W, _ in layers], [b for _, b in layers], acts,
                  output_scale=cfg.action_scale, voltage_limit=cfg.action_scale,
                  metadata=meta)


def balance_fraction(policy: Any, model: str = "lab", n: int = 200, *, seed: int = 12345,
                     duration: float = 20.0, params: Params | None = None, low: float = -0.08,
                     high: float = 0.08, x_limit: float = 0.2,
                     alpha_limit: float = 0.2) -> float:
    """Fraction of ``n`` random starts in ``[low, high]^4`` from which ``policy`` keeps
    ``|x| <= x_limit`` and ``|alpha| <= alpha_limit`` for ``duration`` seconds.

    Independent of the training code: :func:`pendulab.simulation.simulate` in float64.
    """
    from pendulab.simulation import simulate

    z0 = np.random.default_rng(seed).uniform(low, high, (n, 4))
    traj = simulate(model, policy, z0, duration, params, check_finite=False)
    z = traj.z
    ok = (np.abs(z[..., 0]) <= x_limit) & (np.abs(z[..., 2]) <= alpha_limit)
    return float(np.mean(ok.all(axis=-1)))


# -- the API ----------------------------------------------------------------------------------
def train(config: TrainConfig, out_dir: str | Path, *, progress: bool = False,
          devices: int | None = None,
          callback: Callable[[ChunkInfo], bool | None] | None = None) -> TrainResult:
    """Train one controller per seed of ``config`` into the new run directory ``out_dir``.

    ``devices``: CPU devices to split the seeds over (default: one per 4 seeds, at most
    all; results do not depend on it). ``callback(info)`` runs after every compiled call; returning
    False stops the run after a checkpoint (status "stopped"; :func:`resume` continues).
    """
    cfg = config.resolved()
    out = Path(out_dir)
    if (out / "config.toml").exists():
        raise PendulabError(f"output folder {out} already holds a training run; resume it "
                            "(--resume) or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.toml", cfg.to_toml())
    state = R.init_state(kernel_spec(cfg), np.asarray(cfg.seeds))
    return _run(cfg, out, state, 0.0, 0, progress, devices, callback)


def load_config(out_dir: str | Path) -> TrainConfig:
    path = Path(out_dir) / "config.toml"
    data = read_toml(path, str(path), missing_hint=" (not a training run folder)")
    if not isinstance(data.get("train"), dict):
        raise PendulabError(f"{path}: missing the [train] table")
    return TrainConfig.from_mapping(data["train"], source=str(path)).resolved()


def resume(out_dir: str | Path, *, max_episodes: int | None = None, progress: bool = False,
           devices: int | None = None,
           callback: Callable[[ChunkInfo], bool | None] | None = None) -> TrainResult:
    """Continue the run in ``out_dir`` from its last checkpoint (after a crash, kill -9,
    a stop, or to raise ``max_episodes``). At most one checkpoint interval is redone;
    the result is identical to an uninterrupted run."""
    out = Path(out_dir)
    cfg = load_config(out)
    ckpt = out / "checkpoint.npz"
    if ckpt.exists():
        state, wall, calls = load_checkpoint(ckpt, cfg)
    else:  # killed before the first checkpoint
        state, wall, calls = R.init_state(kernel_spec(cfg), np.asarray(cfg.seeds)), 0.0, 0
    if max_episodes is not None and max_episodes != cfg.max_episodes:
        if max_episodes < cfg.max_episodes:
            raise PendulabError(f"--episodes: a resumed run can only raise the episode "
                                f"limit ({cfg.max_episodes}), got {max_episodes}")
        cfg = cfg.replace(max_episodes=max_episodes).resolved()
        atomic_write_text(out / "config.toml", cfg.to_toml())
        save_checkpoint(ckpt, cfg, state, wall, calls)
    _truncate_metrics(out / "metrics.csv", dict(zip(cfg.seeds, state.episode.tolist(),
                                                    strict=True)))
    return _run(cfg, out, state, wall, calls, progress, devices, callback)


def _run(cfg: TrainConfig, out: Path, state: R.TrainState, wall0: float, calls: int,
         progress: bool, devices: int | None,
         callback: Callable[[ChunkInfo], bool | None] | None) -> TrainResult:
    spec = kernel_spec(cfg)
    seeds = np.asarray(cfg.seeds, np.int64)
    S = len(seeds)
    n_dev = _devices(S, devices)
    n_pad = n_dev * spec.lanes * math.ceil(S / (n_dev * spec.lanes))
    physics = R.physics_leaves(Params(**cfg.params), spec.np_dtype)
    hp = hyper(cfg)
    calls_per_ckpt = cfg.checkpoint_every // cfg.episodes_per_call
    E = cfg.episodes_per_update
    pending: list[tuple] = []
    status = "complete"
    bar = _Progress(cfg, progress)
    t_start = time.perf_counter() - wall0

    def done_mask(st: R.TrainState) -> np.ndarray:
        return (st.converged_at >= 0) | (st.diverged_at >= 0) | (st.episode >= cfg.max_episodes)

    def checkpoint(st: R.TrainState, wall: float) -> None:
        if pending:
            _append_metrics(out / "metrics.csv", pending)
            pending.clear()
        save_checkpoint(out / "checkpoint.npz", cfg, st, wall, calls)

    try:
        with bar:
            while not done_mask(state).all():
                padded, seeds_p = _pad(state, seeds, n_pad, cfg.max_episodes)
                new, m = _call(spec, hp, physics, seeds_p, padded, n_dev)
                new = jax.tree.map(lambda x: np.asarray(x)[:S], new)
                m = {k: np.asarray(v)[:, :S] for k, v in m.items()}
                calls += 1
                wall = time.perf_counter() - t_start
                # a seed trains in a prefix of the call's updates (then it is done), so
                # update k of the call holds its episodes ep0 + k E ... ep0 + k E + E - 1
                ep0 = state.episode
                for k, i in zip(*np.nonzero(m["trained"]), strict=True):
                    for e in range(E):
                        pending.append((int(seeds[i]), int(ep0[i]) + k * E + e,
                                        float(m["return"][k, i, e]),
                                        int(m["length"][k, i, e]), round(wall, 4)))
                state = new
                if (state.diverged_at >= 0).any():
                    _raise_diverged(cfg, out, state, pending)
                done = done_mask(state)
                running = m["running"][-1]
                bar.update(state, running)
                if calls % calls_per_ckpt == 0 or done.all():
                    checkpoint(state, wall)
                if callback is not None and callback(ChunkInfo(
                        state.episode.copy(), running.copy(), done, wall, calls)) is False:
                    if not done.all():
                        checkpoint(state, wall)
                        status = "stopped"
                    break
    except KeyboardInterrupt:
        checkpoint(state, time.perf_counter() - t_start)
        raise
    wall = time.perf_counter() - t_start
    return _finish(cfg, out, state, status, wall)


def _raise_diverged(cfg: TrainConfig, out: Path, state: R.TrainState,
                    pending: list[tuple]) -> None:
    i = int(np.argmax(state.diverged_at >= 0))
    what = R.DIVERGED[int(state.diverged_what[i])]
    if pending:
        _append_metrics(out / "metrics.csv", pending)
    msg = (f"training diverged: non-finite {what} in seed {cfg.seeds[i]} at episode "
           f"{int(state.diverged_at[i])} (lr {cfg.learning_rate:g}); no policy written; "
           f"lower the learning rate (--lr)")
    atomic_write_text(out / "summary.json", json.dumps({"status": "diverged",
                                                        "error": msg}, indent=1) + "\n")
    raise TrainingDiverged(msg)


def _finish(cfg: TrainConfig, out: Path, state: R.TrainState, status: str,
            wall: float) -> TrainResult:
    metrics = read_metrics(out / "metrics.csv") if (out / "metrics.csv").exists() else {}
    results = []
    for i, seed in enumerate(cfg.seeds):
        conv = int(state.converged_at[i])
        ep = int(state.episode[i])
        running = float(state.recent[i].mean()) if ep >= cfg.window else None
        # training time when the seed finished: its last episode's row (also after resumes)
        done_at = float(metrics[seed]["wall_time_s"][-1]) if seed in metrics else None
        res = SeedResult(seed, conv >= 0, ep, conv if conv >= 0 else None, running, done_at)
        if status == "complete" and conv >= 0:
            params = jax.tree.map(lambda x, i=i: x[i], state.params)
            meta = {"trained_by": "pendulab.train.run (REINFORCE, NAdam)", "model": cfg.model,
                    "seed": seed, "episodes": ep, "converged": True,
                    "running_mean_return": running, "threshold": cfg.threshold,
                    "window": cfg.window, "lr": cfg.learning_rate, "gamma": cfg.gamma,
                    "params": dict(cfg.params), **{f"pendulab_{k}": v
                                                   for k, v in _version_table().items()}}
            policy = export_policy(cfg, params, meta)
            res.policy = out / f"policy-seed{seed}.json"
            policy.save(res.policy)
            res.balance_fraction = balance_fraction(
                policy, cfg.model, params=Params(**cfg.params), duration=cfg.horizon * cfg.h,
                low=cfg.init_low, high=cfg.init_high, x_limit=cfg.x_threshold,
                alpha_limit=cfg.alpha_threshold)
        results.append(res)
    if metrics:
        plot_curves(metrics, cfg, out / "curves.png",
                    {r.seed: r.converged_at for r in results})
    result = TrainResult(out, cfg, status, wall, results)
    summary = {"status": status, "wall_time_s": wall, "seeds": [
        {**dataclasses.asdict(r), "policy": r.policy.name if r.policy else None}
        for r in results]}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    return result
