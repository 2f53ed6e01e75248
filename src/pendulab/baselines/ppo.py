r"""The PPO baseline (Stable-Baselines3) on the paper's task: :func:`train_ppo`.

One agent per seed of a :class:`~pendulab.baselines.ppo_config.PPOConfig`, trained one
after the other on ``n_envs`` copies of ``pendulab/LabCartPole-v0`` (or the model's env),
each wrapped as

    gymnasium.make(id, max_episode_steps=horizon) -> RescaleAction([-1, 1]) -> Monitor

under ``VecNormalize(norm_obs, norm_reward, clip_obs=inf)``. A seed stops when the mean
undiscounted return of its last ``window`` finished training episodes reaches
``threshold`` (:class:`EpisodeLog`, checked after every finished episode as REINFORCE's
criterion is), or at ``total_timesteps``. The run folder then holds, like a REINFORCE
run's (``docs/ppo.md``):

* ``config.toml``: the configuration;
* ``metrics.csv``: ``seed, episode, return, length, wall_time_s`` per finished episode
  (the layout of :mod:`pendulab.train.log`; ``wall_time_s`` from the start of the seed,
  building the agent included);
* ``policy-seed<N>.json``: the deterministic actor, converted exactly
  (:func:`~pendulab.baselines.sb3_policy.policy_from_sb3`), for every seed (metadata
  ``converged`` says whether it reached the threshold);
* ``ppo-seed<N>.zip`` (SB3's ``model.save``) and ``obs-norm-seed<N>.npz`` (the
  VecNormalize statistics: mean, var, count, epsilon) to continue training in SB3;
* ``summary.json``: per seed converged, episodes, timesteps and the wall time to the
  threshold.

Every file is written atomically; SB3 and torch are imported lazily, only here.
"""

from __future__ import annotations

import csv
import io
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text, npz_bytes
from pendulab._internal.lock import RunLock
from pendulab._internal.progress import ProgressRows
from pendulab._internal.version import VERSION
from pendulab.baselines.ppo_config import PPOConfig
from pendulab.baselines.sb3_policy import policy_from_sb3, require_sb3
from pendulab.envs import ENV_IDS, SWINGUP_ID, register_envs
from pendulab.envs.swingup import TRAINING_TASK
from pendulab.errors import PendulabError

__all__ = ["METRICS_HEADER", "EpisodeLog", "PPOResult", "PPOSeedResult", "env_id",
           "make_agent", "make_env", "train_ppo"]

#: The columns of metrics.csv (as :mod:`pendulab.train.log` writes them).
METRICS_HEADER = ("seed", "episode", "return", "length", "wall_time_s")
_WHERE = "train_ppo"


@dataclass
class PPOSeedResult:
    """How one seed's training ended."""

    seed: int
    converged: bool
    episodes: int                        # finished training episodes
    timesteps: int                       # environment steps taken
    converged_at: int | None             # episodes when the threshold was reached
    timesteps_to_threshold: int | None   # steps when it was reached
    wall_time_to_threshold_s: float | None
    running_mean: float | None           # mean return of the last `window` episodes
    wall_time_s: float                   # the seed's whole time (agent built, trained)
    policy: Path
    model: Path


@dataclass
class PPOResult:
    """What :func:`train_ppo` returns (and ``summary.json`` records)."""

    out_dir: Path
    config: PPOConfig
    wall_time_s: float
    seeds: list[PPOSeedResult] = field(default_factory=list)

    @property
    def converged(self) -> list[PPOSeedResult]:
        """The seeds that reached the threshold."""
        return [s for s in self.seeds if s.converged]


class EpisodeLog:
    r"""The threshold criterion over finished episodes, and their metrics rows.

    A callable ``(locals, globals) -> bool`` as SB3's ``learn(callback=...)`` accepts
    (it wraps it in a ``ConvertCallback``): after every vectorised step it reads the
    Monitor's ``info["episode"]`` of the episodes that ended and returns False (stop)
    once

    .. math:: \frac{1}{W}\sum_{k=n-W+1}^{n} R_k \ge \text{threshold}

    over the last ``W = window`` returns, checked after each episode.

    >>> log = EpisodeLog(seed=0, window=2, threshold=10.0)
    >>> log.episode(5.0, 5, 100), log.episode(15.0, 15, 200), log.converged_at
    (True, False, 2)
    """

    def __init__(self, seed: int, window: int, threshold: float,
                 on_episode: Callable[[EpisodeLog], None] | None = None) -> None:
        self.seed, self.window, self.threshold = seed, window, threshold
        self.rows: list[tuple[int, int, float, int, float]] = []
        self.recent: deque[float] = deque(maxlen=window)
        self.converged_at: int | None = None
        self.timesteps_at: int | None = None
        self.wall_at: float | None = None
        self.timesteps = 0               # environment steps so far (SB3's num_timesteps)
        self.t0 = time.perf_counter()
        self.on_episode = on_episode

    @property
    def running_mean(self) -> float | None:
        """Mean of the last ``window`` returns (None before that many episodes)."""
        return float(np.mean(self.recent)) if len(self.recent) == self.window else None

    def episode(self, ret: float, length: int, timesteps: int) -> bool:
        """Record one finished episode; False once the threshold is reached."""
        wall = time.perf_counter() - self.t0
        self.rows.append((self.seed, len(self.rows), float(ret), int(length), wall))
        self.recent.append(float(ret))
        mean = self.running_mean
        if self.converged_at is None and mean is not None and mean >= self.threshold:
            self.converged_at, self.timesteps_at, self.wall_at = len(self.rows), timesteps, wall
        return self.converged_at is None

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> bool:
        go = True
        self.timesteps = steps = int(locals_["self"].num_timesteps)
        for info in locals_.get("infos", ()):
            ep = info.get("episode")
            if ep is not None and go:  # episodes after the stopping one are not counted
                go = self.episode(ep["r"], ep["l"], steps)
                if self.on_episode is not None:
                    self.on_episode(self)
        return go


def env_id(model: str) -> str:
    """The registered ID of a model's environment (``pendulab/LabCartPole-v0`` for lab);
    other models run on the lab ID with ``model=`` overriding it."""
    ids = {m: i for i, m in ENV_IDS.items()}
    return ids.get(model, "pendulab/LabCartPole-v0")


def make_env(cfg: PPOConfig) -> Any:
    """One environment as PPO sees it: the paper's task, actions in ``[-1, 1]``.

    ``RescaleAction`` maps ``a in [-1, 1]`` to ``V = voltage_limit * a`` (SB3 clips ``a``
    to the action space first), the paper's ``V = 10 clip(a, -1, 1)``.
    """
    import gymnasium as gym
    from gymnasium.wrappers import RescaleAction

    register_envs()
    options: dict[str, Any] = {"model": cfg.model, "voltage_limit": cfg.voltage_limit}
    if cfg.params:
        options["params"] = dict(cfg.params)
    name = env_id(cfg.model)
    if cfg.task == "swingup":
        name = SWINGUP_ID
        options.update(TRAINING_TASK, randomize=dict(cfg.randomize))
    env = gym.make(name, max_episode_steps=cfg.horizon, **options)
    one = np.ones(1, np.float32)
    return RescaleAction(env, -one, one)


def make_agent(cfg: PPOConfig, seed: int) -> tuple[Any, Any]:
    """``(model, vec_env)``: an untrained SB3 PPO agent of ``cfg`` for ``seed``.

    ``vec_env`` is the ``VecNormalize`` (or the plain ``DummyVecEnv`` when both
    normalisations are off); envs are seeded ``seed, seed + 1, ...`` (SB3's
    ``make_vec_env``), the agent (torch, NumPy, ``random``) with ``seed``.
    """
    require_sb3(_WHERE)
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    venv = make_vec_env(lambda: make_env(cfg), n_envs=cfg.n_envs, seed=seed)
    if cfg.normalize_obs or cfg.normalize_reward:
        # clip_obs = inf: the normalisation then folds exactly into the policy's layer 1
        venv = VecNormalize(venv, norm_obs=cfg.normalize_obs,
                            norm_reward=cfg.normalize_reward, clip_obs=np.inf,
                            gamma=cfg.gamma)
    kwargs = {"net_arch": {"pi": list(cfg.net_arch), "vf": list(cfg.vf_arch)},
              "activation_fn": torch.nn.ReLU, "log_std_init": cfg.log_std_init,
              "ortho_init": cfg.ortho_init}
    model = PPO("MlpPolicy", venv, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
                batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma,
                gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, policy_kwargs=kwargs,
                seed=seed, device="cpu", verbose=0)
    return model, venv


# -- the run ---------------------------------------------------------------------------
def train_ppo(cfg: PPOConfig, out_dir: str | Path, *, progress: bool = False) -> PPOResult:
    """Train one PPO agent per seed of ``cfg`` into the new run folder ``out_dir``.

    Parameters
    ----------
    cfg : PPOConfig
        The experiment (validated here).
    out_dir : str or Path
        A folder that holds no run yet; created if missing.
    progress : bool
        Show a progress row per seed (timesteps, running mean return) on stderr.

    Returns
    -------
    PPOResult
        Per seed: converged, episodes, timesteps, wall time to the threshold, files.

    Raises
    ------
    PendulabError
        A bad configuration, a folder holding a run, SB3 or torch missing (one line).
    """
    cfg = cfg.resolved()
    require_sb3(_WHERE)
    out = Path(out_dir)
    result = PPOResult(out, cfg, 0.0)
    with RunLock(out, "PPO run"):
        if (out / "summary.json").exists() or (out / "metrics.csv").exists():
            raise PendulabError(f"{_WHERE}: {out} holds a run already: use another folder")
        atomic_write_text(out / "config.toml", cfg.to_toml())
        t0 = time.perf_counter()
        rows: list[tuple] = []
        with ProgressRows(progress, label_width=8, bar_width=24) as bars:
            for seed in cfg.seeds:
                task = bars.add(f"seed {seed:>3}", cfg.total_timesteps, "")
                res, log = _train_seed(cfg, seed, out, lambda lg, t=task:
                                       _show(bars, t, lg))
                rows.extend(log.rows)
                result.seeds.append(res)
                result.wall_time_s = time.perf_counter() - t0
                atomic_write_text(out / "metrics.csv", _metrics_text(rows))
                _write_summary(out, result, "running")
        _write_summary(out, result, "complete")
    return result


def _show(bars: ProgressRows, task: int, log: EpisodeLog) -> None:
    mean = log.running_mean
    done = f"done at {log.converged_at}" if log.converged_at else ""
    bars.update(task, log.timesteps, f"episodes {len(log.rows):>6} mean "
                f"{'-' if mean is None else f'{mean:.0f}':>5} {done}")


def _train_seed(cfg: PPOConfig, seed: int, out: Path,
                on_episode: Callable[[EpisodeLog], None]) -> tuple[PPOSeedResult, EpisodeLog]:
    """Build, train and save one seed's agent."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    try:
        log = EpisodeLog(seed, cfg.window, cfg.threshold, on_episode)
        model, venv = make_agent(cfg, seed)
        model.learn(cfg.total_timesteps, callback=log)
        wall = time.perf_counter() - log.t0
    finally:
        torch.set_num_threads(threads)
    conv = log.converged_at is not None
    meta = {"trained_by": "pendulab.baselines.ppo (Stable-Baselines3 PPO)",
            "model": cfg.model, "params": dict(cfg.params), "seed": seed,
            "converged": conv, "episodes": len(log.rows),
            "timesteps": int(model.num_timesteps), "running_mean_return": log.running_mean,
            "threshold": cfg.threshold, "window": cfg.window, "pendulab_version": VERSION,
            "sb3_version": _sb3_version()}
    norm = venv if cfg.normalize_obs else None
    policy = policy_from_sb3(model, norm, voltage_limit=cfg.voltage_limit, metadata=meta)
    policy_path, model_path = out / f"policy-seed{seed}.json", out / f"ppo-seed{seed}.zip"
    policy.save(policy_path)
    buf = io.BytesIO()
    model.save(buf)
    atomic_write_bytes(model_path, buf.getvalue())
    if cfg.normalize_obs or cfg.normalize_reward:
        rms = venv.obs_rms
        atomic_write_bytes(out / f"obs-norm-seed{seed}.npz", npz_bytes(
            mean=rms.mean, var=rms.var, count=np.float64(rms.count),
            epsilon=np.float64(venv.epsilon)))
    res = PPOSeedResult(seed, conv, len(log.rows), int(model.num_timesteps),
                        log.converged_at, log.timesteps_at, log.wall_at, log.running_mean,
                        wall, policy_path, model_path)
    return res, log


def _sb3_version() -> str:
    import stable_baselines3

    return str(stable_baselines3.__version__)


def _metrics_text(rows: list[tuple]) -> str:
    """metrics.csv: the header and one row per episode (the csv module's ``\\r\\n``, as
    REINFORCE's metrics.csv)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(METRICS_HEADER)
    w.writerows(rows)
    return buf.getvalue()


def _write_summary(out: Path, result: PPOResult, status: str) -> None:
    seeds = [{**asdict(s), "policy": s.policy.name, "model": s.model.name}
             for s in result.seeds]
    summary = {"status": status, "algorithm": "PPO (Stable-Baselines3 "
               f"{_sb3_version()})", "wall_time_s": result.wall_time_s,
               "converged": [s.seed for s in result.seeds if s.converged],
               "not_converged": [s.seed for s in result.seeds if not s.converged],
               "seeds": seeds}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
