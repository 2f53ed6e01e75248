r"""The PPO baseline's configuration: :class:`PPOConfig`, every hyper-parameter in one place.

CleanRL style: read :class:`PPOConfig` top to bottom and you have the whole experiment.
The task is the paper's (section 3, Algorithm 1), exactly as REINFORCE sees it:
``pendulab/LabCartPole-v0`` (episodes of at most 2000 steps of ``h = 0.01`` s, reward 1
per step while ``|x| <= 0.2`` m and ``|alpha| <= 0.2`` rad), and a seed is done when the
mean undiscounted return of its last ``window`` (100) training episodes reaches
``threshold`` (1950), or at ``total_timesteps`` (then reported as not converged).

The agent is Stable-Baselines3's PPO with a Gaussian policy whose mean network is the
paper's 4-36-10-1 ReLU shape (``net_arch``), so the deterministic actor converts exactly
into a ``pendulab.policy/1`` file (:func:`pendulab.baselines.sb3_policy.policy_from_sb3`).
Actions are rescaled from ``[-1, 1]`` to volts (``V = 10 clip(a, -1, 1)``, the paper's
parametrisation) and observations are normalised by running mean and variance without
clipping (``VecNormalize(clip_obs=inf)``), which folds exactly into the first layer;
``docs/ppo.md`` says why.

>>> PPOConfig(seeds=(0, 1)).resolved().rollout_size
2048
>>> PPOConfig(gamma=1.5).resolved()
Traceback (most recent call last):
...
pendulab.errors.PendulabError: PPOConfig: gamma = 1.5 is out of range: allowed [0, 1]
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pendulab._internal.validate import (
    check_bool,
    check_choice,
    check_integer,
    check_keys,
    check_number,
    out_of_range,
)
from pendulab._internal.version import VERSION
from pendulab.envs.swingup import check_box
from pendulab.models import MODELS
from pendulab.params import Params

__all__ = ["MAX_SEEDS", "MAX_TIMESTEPS", "TASKS", "PPOConfig", "validate"]

#: The tasks: the paper's balance, and the swing-up of ``pendulab/LabCartPoleSwingUp-v0``
#: (:data:`pendulab.envs.swingup.TRAINING_TASK`, the compiled PPO's task).
TASKS = ("balance", "swingup")

#: Seeds of one run at most (trained one after the other).
MAX_SEEDS = 4096
#: ``total_timesteps`` per seed at most.
MAX_TIMESTEPS = 10**10
_SEED_LIMIT = 2**31
_BIG = 1e12
_WHERE = "PPOConfig"


@dataclass(frozen=True)
class PPOConfig:
    """Everything a PPO baseline run depends on; :meth:`resolved` validates it.

    The defaults are the hyper-parameters measured to reach the paper's threshold on the
    lab model (``docs/ppo.md``: every seed tried converged; ``benchmarks/bench_ppo.py``).

    >>> PPOConfig().net_arch
    (36, 10)
    """

    # -- the task (the paper's; the envs' semantics) --------------------------------
    task: str = "balance"           # balance (the paper's) | swingup (issue 29, lab model)
    model: str = "lab"              # any registered model (pendulab.MODELS)
    params: dict[str, float] = field(default_factory=dict)  # overrides of the paper's table
    seeds: tuple[int, ...] = (0,)   # one agent per seed, trained one after the other
    horizon: int = 2000             # steps per episode at most (20 s of h = 0.01 s)
    voltage_limit: float = 10.0     # env action space [-10, 10] V; PPO acts in [-1, 1]
    randomize: dict[str, float] = field(default_factory=dict)  # swingup: relative box
    # -- when a seed is done --------------------------------------------------------
    threshold: float = 1950.0       # mean undiscounted return of the last `window` ...
    window: int = 100               # ... finished training episodes that completes it
    total_timesteps: int = 3_000_000  # give up (not converged) after this many steps
    # -- the networks ---------------------------------------------------------------
    net_arch: tuple[int, ...] = (36, 10)   # actor: ReLU layers, then the mean (Fig. 2)
    vf_arch: tuple[int, ...] = (64, 64)    # critic: ReLU layers, then the value
    log_std_init: float = -1.0      # initial log std of the Gaussian (action units)
    ortho_init: bool = True         # SB3's orthogonal initialisation
    # -- normalisation --------------------------------------------------------------
    normalize_obs: bool = True      # running mean/var of the states (folded into layer 1)
    normalize_reward: bool = True   # returns scaled by a running std (critic only)
    # -- PPO (Stable-Baselines3 names) -------------------------------------------------
    n_envs: int = 8                 # parallel envs (DummyVecEnv: one process)
    n_steps: int = 256              # steps per env per rollout
    batch_size: int = 256           # minibatch size
    n_epochs: int = 10              # passes over each rollout
    learning_rate: float = 1e-3     # Adam, constant
    gamma: float = 0.99             # discount
    gae_lambda: float = 0.95        # GAE lambda
    clip_range: float = 0.2         # policy ratio clip
    ent_coef: float = 0.0           # entropy bonus
    vf_coef: float = 0.5            # value loss weight
    max_grad_norm: float = 0.5      # gradient clipping
    # -- execution -------------------------------------------------------------------
    torch_threads: int = 1          # torch.set_num_threads (small nets: 1 is fastest)

    @property
    def rollout_size(self) -> int:
        """Transitions per PPO update (``n_envs * n_steps``)."""
        return self.n_envs * self.n_steps

    def replace(self, **changes: Any) -> PPOConfig:
        """A copy with ``changes`` (not validated: see :meth:`resolved`)."""
        return dataclasses.replace(self, **changes)

    def resolved(self) -> PPOConfig:
        """Validated, with plain Python numbers and tuples."""
        validate(self)
        kinds = {"float": float, "int": int, "bool": bool}
        plain = {f.name: kinds[f.type](getattr(self, f.name))
                 for f in dataclasses.fields(self) if f.type in kinds}
        plain.update(seeds=tuple(int(s) for s in self.seeds),
                     net_arch=tuple(int(n) for n in self.net_arch),
                     vf_arch=tuple(int(n) for n in self.vf_arch),
                     params={k: float(v) for k, v in self.params.items()},
                     randomize={k: float(v) for k, v in self.randomize.items()})
        return self.replace(**plain)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/TOML values (lists for the tuples)."""
        body = dataclasses.asdict(self)
        for key in ("seeds", "net_arch", "vf_arch"):
            body[key] = list(body[key])
        return body

    def to_toml(self) -> str:
        """The ``config.toml`` of a run folder: ``[pendulab]`` version and ``[ppo]``."""
        import tomli_w

        return tomli_w.dumps({"pendulab": {"version": VERSION}, "ppo": self.to_dict()})

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = _WHERE) -> PPOConfig:
        """From a ``[ppo]`` table (lists for the tuples), validated."""
        check_keys(source, data, [f.name for f in dataclasses.fields(cls)])
        values = dict(data)
        for key in ("seeds", "net_arch", "vf_arch"):
            if isinstance(values.get(key), list):
                values[key] = tuple(values[key])
        cfg = cls(**values)
        validate(cfg, source)
        return cfg


# -- validation --------------------------------------------------------------------------
def _integers(where: str, name: str, values: Any, low: int, high: int, *,
              distinct: bool, most: int) -> None:
    """A non-empty list of at most ``most`` (distinct) integers in ``[low, high]``."""
    allowed = (f"a non-empty list of at most {most} {'distinct ' if distinct else ''}"
               f"integers in [{low}, {high}]")
    if not isinstance(values, tuple | list) or not values or len(values) > most:
        raise out_of_range(where, name, list(values) if isinstance(values, tuple) else values,
                           allowed)
    for i, v in enumerate(values):
        check_integer(where, f"{name}[{i}]", v, low=low, high=high)
    if distinct and len(set(values)) != len(values):
        raise out_of_range(where, name, list(values), allowed)


def validate(cfg: PPOConfig, where: str = _WHERE) -> None:
    """Raise a one-line :class:`~pendulab.errors.PendulabError` naming the first bad field.

    Parameters
    ----------
    cfg : PPOConfig
        The configuration to check.
    where : str
        Where it was given, the head of the message.
    """
    check_choice(where, "task", cfg.task, TASKS)
    check_choice(where, "model", cfg.model, MODELS)
    check_box(where, cfg.randomize)
    if cfg.randomize and cfg.task != "swingup":
        raise out_of_range(where, "randomize", cfg.randomize, "{} for the balance task "
                           "(the swing-up's environment draws a plant per episode)")
    if not isinstance(cfg.params, dict):
        raise out_of_range(where, "params", cfg.params, "a table of parameter overrides")
    Params.from_mapping(cfg.params, source=f"{where} params")
    _integers(where, "seeds", cfg.seeds, 0, _SEED_LIMIT - 1, distinct=True, most=MAX_SEEDS)
    check_integer(where, "horizon", cfg.horizon, low=1, high=10**6)
    check_number(where, "voltage_limit", cfg.voltage_limit, low=0, high=_BIG, low_open=True,
                 unit="V")
    check_number(where, "threshold", cfg.threshold, low=-_BIG, high=_BIG)
    check_integer(where, "window", cfg.window, low=1, high=100_000)
    check_integer(where, "total_timesteps", cfg.total_timesteps, low=1, high=MAX_TIMESTEPS)
    for name in ("net_arch", "vf_arch"):
        _integers(where, name, getattr(cfg, name), 1, 4096, distinct=False, most=16)
    check_number(where, "log_std_init", cfg.log_std_init, low=-20, high=5)
    for name in ("ortho_init", "normalize_obs", "normalize_reward"):
        check_bool(where, name, getattr(cfg, name))
    _check_ppo(cfg, where)


def _check_ppo(cfg: PPOConfig, where: str) -> None:
    check_integer(where, "n_envs", cfg.n_envs, low=1, high=1024)
    check_integer(where, "n_steps", cfg.n_steps, low=2, high=10**6)
    # SB3 takes minibatches of the rollout: one larger than it cannot be drawn
    check_integer(where, "batch_size", cfg.batch_size, low=2, high=max(2, cfg.rollout_size)
                  if isinstance(cfg.n_envs, int) and isinstance(cfg.n_steps, int) else 2)
    check_integer(where, "n_epochs", cfg.n_epochs, low=1, high=1000)
    check_number(where, "learning_rate", cfg.learning_rate, low=0, high=1.0, low_open=True)
    check_number(where, "gamma", cfg.gamma, low=0, high=1.0)
    check_number(where, "gae_lambda", cfg.gae_lambda, low=0, high=1.0)
    check_number(where, "clip_range", cfg.clip_range, low=0, high=_BIG, low_open=True)
    check_number(where, "ent_coef", cfg.ent_coef, low=0, high=_BIG)
    check_number(where, "vf_coef", cfg.vf_coef, low=0, high=_BIG)
    check_number(where, "max_grad_norm", cfg.max_grad_norm, low=0, high=_BIG, low_open=True)
    check_integer(where, "torch_threads", cfg.torch_threads, low=1, high=1024)
