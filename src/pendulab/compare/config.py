r"""The comparison's configuration: :class:`CompareConfig` (what to train and judge) and
:class:`JudgeSettings` (how each controller is judged), with their checks.

A *unit* is one controller: a recipe trained (or designed) on one model with one seed,
named ``RECIPE/MODEL/seedN`` (``RECIPE/MODEL`` for the deterministic recipes, which have
one "seed"). The recipes:

* every name of :data:`pendulab.train.PRESETS` (``paper``, ``robust``, ``symmetric``,
  ...): REINFORCE with that preset, one run folder per model with all seeds side by side;
* ``ppo``: the Stable-Baselines3 baseline (:func:`pendulab.baselines.train_ppo`, the
  ``sb3`` extra; skipped with one warning line where it is not installed);
* ``lqr``: the LQR with the paper's weights on the model's linearization
  (:func:`pendulab.lqr.design`);
* ``lqr-taps``: the LQR tuned for the tap protocol (``pendulab.robustness.tap_lqr``,
  where it exists);
* ``mpc``: the track-aware linear MPC (:func:`pendulab.mpc.design`) for the preset's
  loop (its rate, soft limits inside its watchdog); its QP is solved on the host each
  sample, so the mismatch atlas is not run for it (said in its notes);
* ``NAME+filter`` for any of them: the same controllers (trained once) judged behind the
  safety filter of ``--safety-filter`` designed on the nominal plant (docs/mpc.md).

``policies`` are controllers that exist already (``--policy NAME=FILE``: a trained
policy, a fit's LQR, anyone's export), each judged as a unit named ``NAME`` of its own
group ``NAME``, beside the recipes and the same way; nothing is trained for them. Their
paths are part of the settings; their contents are checked per judgement (a changed
file is judged again).

``models`` are the models every recipe is trained or designed on (a recipe x model
grid); the cross-evaluation runs every controller on :attr:`CompareConfig.eval_models`,
``lab`` and ``lti`` and any other model given.

``params`` is the nominal plant: the parameters of :mod:`pendulab.params` that differ
from the paper's table (``pendulab compare --params FILE``, e.g. a fit of ``pendulab
identify``). Every recipe trains or is designed on it and every judgement runs on it (the
virtual lab draws its true plants around it). Empty, the default, is the paper's table:
such a comparison records, and so resumes, exactly as one from before the plant existed.

>>> cfg = CompareConfig(recipes=("paper", "lqr"), seeds=(0, 1)).resolved()
>>> [u for u in cfg.unit_names("lab")]
['paper/lab/seed0', 'paper/lab/seed1', 'lqr/lab']
>>> CompareConfig(recipes=("nope",)).resolved()
Traceback (most recent call last):
...
pendulab.errors.PendulabError: compare: --recipe = 'nope' is out of range: allowed one of paper, ...
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pendulab._internal.validate import (
    check_bool,
    check_choice,
    check_integer,
    check_keys,
    check_number,
    out_of_range,
)
from pendulab.errors import PendulabError
from pendulab.models import MODELS
from pendulab.params import NAMES, Params, changed_params
from pendulab.train.config import PRESETS, parse_seeds
from pendulab.virtual_lab.config import load_config, parse_taps

__all__ = ["BASELINES", "CALIBRATIONS", "DETERMINISTIC", "EVAL_MODELS", "FILTER_SUFFIX",
           "CompareConfig", "JudgeSettings", "base_recipe", "changed_params", "parse_seeds",
           "quick_settings", "recipe_names", "unit_name"]

#: Recipes that are not REINFORCE presets.
BASELINES = ("ppo", "lqr", "lqr-taps", "mpc")
#: Recipes without randomness: one controller per model, no seeds.
DETERMINISTIC = ("lqr", "lqr-taps", "mpc")
#: The models every controller is cross-evaluated on (besides those trained on).
EVAL_MODELS = ("lab", "lti")
#: The virtual lab's tap calibrations, both judged.
CALIBRATIONS = ("energy", "closed-loop")
_WHERE = "compare"


#: A recipe named ``BASE+filter``: the controllers of recipe ``BASE``, judged behind the
#: safety filter (:func:`pendulab.virtual_lab.taps.loop_safety_filter`, docs/mpc.md).
FILTER_SUFFIX = "+filter"


def base_recipe(recipe: str) -> str:
    """``BASE`` of ``BASE+filter``; any other recipe itself."""
    return recipe[:-len(FILTER_SUFFIX)] if recipe.endswith(FILTER_SUFFIX) else recipe


def recipe_names() -> tuple[str, ...]:
    """Every recipe name: the REINFORCE presets (at call time), then the baselines, then
    each of them behind the safety filter (``NAME+filter``)."""
    base = (*PRESETS, *BASELINES)
    return (*base, *(f"{r}{FILTER_SUFFIX}" for r in base))


def unit_name(recipe: str, model: str, seed: int | None) -> str:
    """``RECIPE/MODEL/seedN``, or ``RECIPE/MODEL`` for a deterministic recipe."""
    return f"{recipe}/{model}" if seed is None else f"{recipe}/{model}/seed{seed}"


@dataclass(frozen=True)
class JudgeSettings:
    """How every controller is judged (the defaults are a full comparison).

    ``eval_episodes`` starts per model of the cross-evaluation (20 s each, the training
    box); ``preset`` the virtual lab the protocol runs on, with ``taps`` (both
    :data:`CALIBRATIONS`); ``tap_iterations`` bisection steps of the largest survivable
    tap (the protocol with its taps scaled to the angle), searched up to
    ``tap_end_deg``; the atlas with ``atlas_runs`` runs per point, ``atlas_iterations``
    bisection steps, ``atlas_knobs`` (None: all) and the joint worst case
    ``atlas_joint``; ``tap_bound`` the trajectory-optimisation bound (once per run),
    ``bound_horizon`` its horizon (s).
    """

    eval_episodes: int = 200
    preset: str = "quanser-ip02"
    taps: str = "10:+14deg,25:-14deg"
    tap_iterations: int = 7
    tap_end_deg: float = 60.0
    atlas_runs: int = 32
    atlas_iterations: int = 5
    atlas_knobs: tuple[str, ...] | None = None
    atlas_joint: bool = True
    tap_bound: bool = True
    bound_horizon: float = 3.0

    def check(self) -> JudgeSettings:
        """Validated (one-line errors naming the field)."""
        w = f"{_WHERE} judge"
        check_integer(w, "eval_episodes", self.eval_episodes, low=1, high=100_000)
        load_config(self.preset, "preset", w)
        if not parse_taps(self.taps, "taps", w):
            raise out_of_range(w, "taps", self.taps, "at least one tap, e.g. 10:+14deg")
        check_integer(w, "tap_iterations", self.tap_iterations, low=1, high=30)
        check_number(w, "tap_end_deg", self.tap_end_deg, low=0.0, high=179.0,
                     low_open=True, unit="deg")
        check_integer(w, "atlas_runs", self.atlas_runs, low=0, high=100_000)
        check_integer(w, "atlas_iterations", self.atlas_iterations, low=1, high=30)
        check_bool(w, "atlas_joint", self.atlas_joint)
        check_bool(w, "tap_bound", self.tap_bound)
        check_number(w, "bound_horizon", self.bound_horizon, low=0.5, high=50.0, unit="s")
        return self

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["atlas_knobs"] = None if self.atlas_knobs is None else list(self.atlas_knobs)
        return out


def quick_settings() -> JudgeSettings:
    """The cheap judgement of ``--quick`` (a smoke run: the numbers are coarse): 50
    evaluation starts, 4 bisection steps of the tap, no atlas (compiling its batched
    runs alone takes ~20 s per network shape), the tap bound over a 2 s horizon."""
    return JudgeSettings(eval_episodes=50, tap_iterations=4, atlas_runs=0,
                         atlas_iterations=3, atlas_joint=False, bound_horizon=2.0)


@dataclass(frozen=True)
class CompareConfig:
    """What :func:`pendulab.compare.compare` trains and judges.

    ``recipes`` (:func:`recipe_names`), ``models`` (registered models the recipes are
    trained or designed on), ``seeds`` (of the seeded recipes), ``quick`` (cheap
    training limits and :func:`quick_settings`), ``max_episodes`` (REINFORCE's episode
    limit per seed, default the preset's; ``--quick``: 8000), ``ppo_timesteps`` (PPO's
    limit per seed, default the baseline's; ``--quick``: 50000), ``judge``
    (:class:`JudgeSettings`; ``--quick`` replaces the defaults by :func:`quick_settings`),
    ``params`` (the nominal plant: name -> value where it differs from the paper's table,
    as ``TrainConfig.params``; empty: the table; module docstring).
    """

    recipes: tuple[str, ...] = ("paper", "ppo", "lqr")
    models: tuple[str, ...] = ("lab",)
    seeds: tuple[int, ...] = tuple(range(8))
    quick: bool = False
    max_episodes: int | None = None
    ppo_timesteps: int | None = None
    judge: JudgeSettings | None = None
    bootstrap_resamples: int = 2000
    bootstrap_seed: int = 0
    params: dict[str, float] = field(default_factory=dict)  # the plant: table + these
    policies: tuple[tuple[str, str], ...] = ()   # (name, policy file) judged as they are

    @property
    def plant(self) -> Params | None:
        """The nominal plant as :class:`~pendulab.params.Params`; None for the paper's
        table, every API's default (so a comparison on it makes the calls it always
        made)."""
        changes = changed_params(self.params)
        return Params(**changes) if changes else None

    @property
    def eval_models(self) -> tuple[str, ...]:
        """``lab``, ``lti`` and every other model of :attr:`models`, in that order."""
        return (*EVAL_MODELS, *(m for m in self.models if m not in EVAL_MODELS))

    @property
    def settings(self) -> JudgeSettings:
        """The judgement's settings (the quick ones with ``quick`` and no ``judge``)."""
        if self.judge is not None:
            return self.judge
        return quick_settings() if self.quick else JudgeSettings()

    @property
    def episode_limit(self) -> int | None:
        return self.max_episodes if self.max_episodes is not None else (
            8000 if self.quick else None)

    @property
    def timestep_limit(self) -> int | None:
        return self.ppo_timesteps if self.ppo_timesteps is not None else (
            50_000 if self.quick else None)

    def seeds_of(self, recipe: str) -> tuple[int | None, ...]:
        """The seeds of ``recipe``: ``(None,)`` for a deterministic one."""
        return (None,) if base_recipe(recipe) in DETERMINISTIC else self.seeds

    def unit_names(self, model: str) -> list[str]:
        """The units of every recipe on ``model``, in order."""
        return [unit_name(r, model, s) for r in self.recipes for s in self.seeds_of(r)]

    @property
    def groups(self) -> tuple[str, ...]:
        """What the aggregate compares: every recipe, then every policy file's name."""
        return (*self.recipes, *(name for name, _ in self.policies))

    def resolved(self) -> CompareConfig:
        """Validated: one-line errors for a bad recipe, model, seed or setting."""
        policies = _checked_policies(self.policies)
        recipes = (_distinct("--recipe", self.recipes, recipe_names())
                   if self.recipes or not policies else ())
        models = _distinct("--model", self.models, MODELS)
        seeds = self.seeds
        if isinstance(seeds, str):
            seeds = parse_seeds(seeds)
        if not isinstance(seeds, tuple | list) or not seeds:
            raise out_of_range(_WHERE, "--seeds", seeds, "a non-empty list of seeds, "
                               "e.g. 0-7")
        for s in seeds:
            check_integer(_WHERE, "--seeds", s, low=0, high=2**31 - 1)
        if len(set(seeds)) != len(seeds):
            raise out_of_range(_WHERE, "--seeds", list(seeds), "distinct seeds")
        check_bool(_WHERE, "--quick", self.quick)
        if self.max_episodes is not None:
            check_integer(_WHERE, "--episodes", self.max_episodes, low=100, high=10**9)
        if self.ppo_timesteps is not None:
            check_integer(_WHERE, "--ppo-timesteps", self.ppo_timesteps, low=1000,
                          high=10**10)
        check_integer(_WHERE, "bootstrap_resamples", self.bootstrap_resamples, low=100,
                      high=10**6)
        check_integer(_WHERE, "bootstrap_seed", self.bootstrap_seed, low=0)
        judge = None if self.judge is None else self.judge.check()
        if judge is None:
            self.settings.check()
        return dataclasses.replace(self, recipes=recipes, models=models,
                                   seeds=tuple(int(s) for s in seeds), judge=judge,
                                   params=_checked_params(self.params), policies=policies)

    def to_dict(self) -> dict[str, Any]:
        """The settings a run folder records (``compare.json``); a rerun must match.
        ``params`` is there only for a plant other than the paper's table, so the
        record of a comparison on the table is the one it had before plants existed
        (its folder resumes), and one on another plant never matches it."""
        out = {"recipes": list(self.recipes), "models": list(self.models),
               "seeds": list(self.seeds), "quick": self.quick,
               "max_episodes": self.episode_limit, "ppo_timesteps": self.timestep_limit,
               "eval_models": list(self.eval_models), "judge": self.settings.to_dict(),
               "bootstrap_resamples": self.bootstrap_resamples,
               "bootstrap_seed": self.bootstrap_seed}
        changes = changed_params(self.params)
        out = (out | {"params": changes}) if changes else out
        return (out | {"policies": {n: p for n, p in self.policies}}) if self.policies else out


def _checked_params(values: Any) -> dict[str, float]:
    """``params`` validated (one line naming the parameter) and reduced to its changes."""
    where = f"{_WHERE} params"
    if not isinstance(values, Mapping):
        raise out_of_range(_WHERE, "params", values, "a table of parameter values, e.g. "
                           "{'B_c': 4.2}")
    check_keys(where, values, NAMES)     # a nested [params] table is a mistake here
    Params.from_mapping(values, source=where)
    return changed_params(values)


#: A policy file's name in the comparison: letters, digits, ``_ . -``.
_POLICY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def _checked_policies(values: Any) -> tuple[tuple[str, str], ...]:
    """``(name, path)`` pairs: each name well formed, distinct and not a recipe's, each
    file a policy that loads (one line naming the ``--policy`` otherwise); the paths
    absolute, so that a resumed comparison finds them from anywhere."""
    from pendulab.controllers import Policy

    out: list[tuple[str, str]] = []
    for item in values or ():
        if not (isinstance(item, tuple | list) and len(item) == 2):
            raise out_of_range(_WHERE, "--policy", item, "NAME=FILE")
        name, path = str(item[0]), Path(item[1])
        if not _POLICY_NAME.fullmatch(name):
            raise out_of_range(_WHERE, "--policy", name, "a name of letters, digits, "
                               "'_', '.' and '-' (at most 64), e.g. mine=fit/lqr.json")
        if name in recipe_names() or name in (n for n, _ in out):
            raise PendulabError(f"{_WHERE}: --policy {name}: the name is "
                                f"{'a recipe' if name in recipe_names() else 'given twice'}"
                                "; give each policy its own name")
        Policy.load(path)        # a missing or damaged file: its own one-line error
        out.append((name, str(path.resolve())))
    return tuple(out)


def _distinct(flag: str, values: Any, allowed: Any) -> tuple[str, ...]:
    """A non-empty tuple of distinct names, each one of ``allowed``."""
    allowed = tuple(allowed)
    if isinstance(values, str):
        values = (values,)
    if not values:
        raise PendulabError(f"{_WHERE}: {flag}: give at least one (one of "
                            f"{', '.join(allowed)})")
    for v in values:
        check_choice(_WHERE, flag, v, allowed)
    dup = next((v for v in values if list(values).count(v) > 1), None)
    if dup is not None:
        raise PendulabError(f"{_WHERE}: {flag} {dup}: given twice; give each once")
    return tuple(values)

