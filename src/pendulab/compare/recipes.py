r"""The controllers of every recipe: trained (REINFORCE, PPO) or designed (LQR), with
their training wall time, into the comparison's ``train/`` folder.

Every recipe's output resumes: a REINFORCE run folder (``train/RECIPE-MODEL/``, all
seeds side by side, :func:`pendulab.train.train`) that holds a checkpoint continues
with :func:`pendulab.train.resume` (to the same policies as an uninterrupted run); a
complete one is read back from its ``summary.json``. PPO trains one folder per seed
(``train/ppo-MODEL/seedN/``): :func:`pendulab.baselines.train_ppo` cannot resume, so a
seed's folder without a complete ``summary.json`` is trained again from the start.

A seed that does not reach the threshold within the episode limit is still judged:
its controller is the mean network of its last checkpoint
(``policy-seedN-final.json``), so the aggregate counts it instead of leaving it out
(survivors only would flatter a recipe). A REINFORCE run that diverges (no policy)
counts as a failure on every judgement.

``wall_time_s`` is the time a seed took to finish: REINFORCE's time at the seed's last
episode in its run (the seeds train side by side, as ``pendulab train`` does, so the
seeds share the machine), PPO's time to the threshold (or to its limit), LQR's design
time.

Every recipe trains, or is designed, on the comparison's nominal plant (``params``: the
parameters that differ from the paper's table, :attr:`CompareConfig.params
<pendulab.compare.config.CompareConfig.params>`): REINFORCE's and PPO's ``params``, the
LQR's linearization, the tap-tuned LQR's virtual lab.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab._internal.jsonfile import read_json
from pendulab.compare.config import base_recipe
from pendulab.controllers import Policy
from pendulab.errors import PendulabError, warn
from pendulab.params import Params
from pendulab.train import (
    PRESETS,
    TrainingDiverged,
    export_policy,
    load_checkpoint,
    load_config,
    resume,
    train,
)

__all__ = ["TAP_LQR_MODULE", "Trained", "check_training", "mpc_for", "ppo_available",
           "ppo_seed_files", "recipe_models", "tap_lqr_policy", "train_recipe"]

#: The module of the LQR tuned for the tap protocol (written beside this comparison).
TAP_LQR_MODULE = "pendulab.robustness.tap_lqr"
_MAX_SUMMARY = 64 * 2**20


@dataclass(frozen=True)
class Trained:
    """One unit's controller and how it was obtained.

    ``policy``: the controller's file (None: no controller, e.g. a diverged run);
    ``reached_threshold``: the training criterion was met (always True for a design);
    ``wall_time_s``: see the module docstring; ``episodes``: training episodes (None
    for a design); ``note``: why something is missing.
    """

    unit: str
    recipe: str
    model: str
    seed: int | None
    kind: str
    policy: Path | None
    reached_threshold: bool
    wall_time_s: float | None
    episodes: int | None
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["policy"] = None if self.policy is None else str(self.policy)
        return out


def _name(recipe: str, model: str, seed: int | None) -> str:
    return f"{recipe}/{model}" if seed is None else f"{recipe}/{model}/seed{seed}"


def _summary(folder: Path) -> dict[str, Any] | None:
    path = folder / "summary.json"
    if not path.exists():
        return None
    data = read_json(path, f"summary {path}", _MAX_SUMMARY)
    return data if isinstance(data, dict) else None


# -- REINFORCE -------------------------------------------------------------------------
def _reinforce_config(recipe: str, model: str, seeds: tuple[int, ...],
                      episode_limit: int | None, params: dict[str, float]):
    cfg = PRESETS[recipe].replace(model=model, seeds=tuple(seeds))
    if params:         # the plant on the table; a preset's own overrides would be kept
        cfg = cfg.replace(params={**cfg.params, **params})
    if episode_limit is not None:
        cfg = cfg.replace(max_episodes=episode_limit,
                          window=min(cfg.window, episode_limit))
    return cfg.resolved()


def check_training(recipes: tuple[str, ...], models: tuple[str, ...], seeds: tuple[int, ...],
                   train_dir: Path, episode_limit: int | None,
                   params: dict[str, float]) -> None:
    """Refuse, before anything runs, a REINFORCE training this machine cannot hold (memory,
    disk), in one line naming the command's options (``--episodes``, ``--seeds``)."""
    from pendulab.train.chunks import choose_devices
    from pendulab.train.resources import check_resources

    names = {"max_episodes": "--episodes", "seeds": "--seeds"}
    for recipe in dict.fromkeys(base_recipe(r) for r in recipes):
        if recipe not in PRESETS:
            continue
        for model in recipe_models(recipe, models):
            cfg = _reinforce_config(recipe, model, seeds, episode_limit, params)
            check_resources(cfg, choose_devices(len(seeds), None, "compare"),
                            train_dir / f"{recipe}-{model}", "compare", names)


def _final_policy(folder: Path, cfg, index: int, seed: int) -> Path:
    """The mean network of the last checkpoint of a seed that did not converge."""
    path = folder / f"policy-seed{seed}-final.json"
    if not path.exists():
        state, _, _ = load_checkpoint(folder / "checkpoint.npz", cfg)
        params = jax.tree.map(lambda x: x[index], state.params)
        meta = {"trained_by": "pendulab.train.run (REINFORCE, NAdam)", "model": cfg.model,
                "seed": seed, "episodes": int(state.episode[index]), "converged": False,
                "note": "the last checkpoint of a seed that did not reach the threshold"}
        export_policy(cfg, params, meta).save(path)
    return path


def _train_reinforce(recipe: str, model: str, seeds: tuple[int, ...], folder: Path,
                     episode_limit: int | None, progress: bool, params: dict[str, float],
                     executor: Any = None) -> list[Trained]:
    cfg = _reinforce_config(recipe, model, seeds, episode_limit, params)
    summary = _summary(folder)
    status = None if summary is None else summary.get("status")
    if status == "diverged":
        return [Trained(_name(recipe, model, s), recipe, model, s, "reinforce", None, False,
                        None, None, str(summary.get("error", "diverged"))) for s in seeds]
    if status != "complete":
        try:
            if (folder / "config.toml").exists():
                if load_config(folder) != cfg:
                    raise PendulabError(f"compare: {folder} holds a training run of other "
                                        "settings (the recipe changed?); use another --out")
                resume(folder, progress=progress, executor=executor)
            else:
                train(cfg, folder, progress=progress, executor=executor)
        except TrainingDiverged as err:
            return [Trained(_name(recipe, model, s), recipe, model, s, "reinforce", None,
                            False, None, None, str(err)) for s in seeds]
        summary = _summary(folder) or {}
    by_seed = {int(e["seed"]): e for e in summary.get("seeds", [])}
    out = []
    for i, seed in enumerate(cfg.seeds):
        e = by_seed[seed]
        conv = bool(e["converged"])
        policy = folder / e["policy"] if conv else _final_policy(folder, cfg, i, seed)
        out.append(Trained(_name(recipe, model, seed), recipe, model, seed, "reinforce",
                           policy, conv, e.get("wall_time_s"), int(e["episodes"]),
                           "" if conv else "did not reach the threshold: last checkpoint"))
    return out


# -- PPO -------------------------------------------------------------------------------
def ppo_available() -> str | None:
    """None where the ``sb3`` extra is installed, else the one-line reason it is not."""
    from pendulab.baselines import require_sb3

    try:
        require_sb3("compare: recipe ppo")
    except PendulabError as err:
        return str(err)
    return None


def _ppo_config(model: str, seed: int, limit: int | None, params: dict[str, float]):
    """One PPO seed's configuration (``limit``: its timesteps; None: the baseline's)."""
    from pendulab.baselines import PPOConfig

    extra = {} if limit is None else {"total_timesteps": limit}
    return PPOConfig(model=model, params=dict(params), seeds=(seed,), **extra)


def ppo_seed_files(model: str, seed: int, limit: int | None, params: dict[str, float]
                   ) -> dict[str, bytes]:
    """A unit of an executor: one PPO seed trained in a temporary folder of the worker;
    its run folder's files, name -> bytes (the submitter writes them)."""
    import tempfile

    from pendulab.baselines import train_ppo

    with tempfile.TemporaryDirectory(prefix="pendulab-ppo-") as tmp:
        sub = Path(tmp) / "run"
        train_ppo(_ppo_config(model, seed, limit, params), sub)
        return {p.name: p.read_bytes() for p in sorted(sub.iterdir())
                if p.is_file() and not p.name.startswith(".")}


def _ppo_on(executor: Any, model: str, seeds: list[int], folder: Path, limit: int | None,
            params: dict[str, float]) -> None:
    """The PPO seeds ``seeds`` trained on ``executor``, each folder written as its unit
    arrives (``summary.json`` last: a folder without it is an interrupted seed)."""
    from pendulab._internal.executor import map_units
    from pendulab._internal.io import atomic_write_bytes

    def keep(i: int, files: dict[str, bytes]) -> None:
        sub = folder / f"seed{seeds[i]}"
        for name in sorted(files, key=lambda n: n == "summary.json"):
            atomic_write_bytes(sub / name, files[name])

    map_units(executor, ppo_seed_files, [(model, s, limit, dict(params)) for s in seeds],
              on_done=keep, name=lambda i: f"ppo on {model} seed {seeds[i]}")


def _train_ppo(model: str, seeds: tuple[int, ...], folder: Path, limit: int | None,
               progress: bool, params: dict[str, float], executor: Any = None
               ) -> list[Trained]:
    from pendulab.baselines import train_ppo

    todo = []
    for seed in seeds:
        sub = folder / f"seed{seed}"
        summary = _summary(sub)
        if summary is None or summary.get("status") != "complete":
            if sub.exists():     # a seed interrupted mid-way: PPO cannot resume it
                shutil.rmtree(sub)
            todo.append(seed)
    if executor is not None and todo:
        _ppo_on(executor, model, todo, folder, limit, params)
    for seed in todo if executor is None else ():
        train_ppo(_ppo_config(model, seed, limit, params), folder / f"seed{seed}",
                  progress=progress)
    out = []
    for seed in seeds:
        sub = folder / f"seed{seed}"
        e = (_summary(sub) or {})["seeds"][0]
        conv = bool(e["converged"])
        wall = e["wall_time_to_threshold_s"] if conv else e["wall_time_s"]
        out.append(Trained(_name("ppo", model, seed), "ppo", model, seed, "ppo",
                           sub / e["policy"], conv, wall, int(e["episodes"]),
                           "" if conv else "did not reach the threshold: final actor"))
    return out


# -- LQR -------------------------------------------------------------------------------
def tap_lqr_policy(preset: str = "quanser-ip02", quick: bool = False,
                   params: Params | None = None) -> Policy | None:
    """The LQR tuned for the tap protocol: :func:`pendulab.robustness.tap_lqr.tune_tap_lqr`
    on the virtual lab ``preset`` (whose plant, the lab model with the nominal parameters
    ``params``, None: the paper's table, it is designed on); with ``quick`` one compass
    round of 4 bisection steps instead of 6 rounds of 10.

    HOOK: None where :data:`TAP_LQR_MODULE` or its ``tune_tap_lqr`` does not exist (the
    recipe is then skipped with one warning line).
    """
    if importlib.util.find_spec(TAP_LQR_MODULE) is None:
        return None
    tune = getattr(importlib.import_module(TAP_LQR_MODULE), "tune_tap_lqr", None)
    if not callable(tune):
        return None
    options = {"rounds": 1, "iterations": 4} if quick else {}
    policy = getattr(tune(preset, params, **options), "policy", None)
    return policy if isinstance(policy, Policy) else None


def mpc_for(model: str, preset: str, params: Params | None):
    """The ``mpc`` recipe's controller: :func:`pendulab.mpc.design_for_loop` on ``model``
    with ``params`` for the loop of ``preset`` (its period, watchdog and voltage limit).
    Deterministic: the comparison designs it again where it judges it, from the unit's
    record."""
    from pendulab import mpc
    from pendulab.virtual_lab.config import load_config as load_lab

    lab = load_lab(preset)
    return mpc.design_for_loop(model, params, lab.period, lab.safety.x_limit,
                               lab.safety.alpha_limit, lab.actuator.voltage_limit)


def _mpc_record(model: str, preset: str, plant: Params | None) -> Policy:
    """The unit's file for the ``mpc`` recipe: its rig-rate LQR (the law where no limit
    is active, and the fallback of a failed solve) with the design in its metadata; the
    judgement designs the MPC itself again (:func:`mpc_for`)."""
    from pendulab.controllers import linear

    m = mpc_for(model, preset, plant)
    return linear(np.asarray(m.K, float), voltage_limit=m.voltage_limit,
                  metadata={"controller": "mpc", "model": model, "preset": preset,
                            **{k: v for k, v in m.metadata.items()
                               if isinstance(v, int | float | str)}})


def _design(recipe: str, model: str, folder: Path, preset: str, quick: bool,
            params: dict[str, float]) -> list[Trained]:
    from pendulab import lqr

    plant = Params(**params) if params else None

    path, timing = folder / f"{recipe}-{model}.json", folder / "design.json"
    if not (path.exists() and timing.exists()):
        t0 = time.perf_counter()
        policy = (lqr.design(model, plant) if recipe == "lqr"
                  else _mpc_record(model, preset, plant) if recipe == "mpc"
                  else tap_lqr_policy(preset, quick, plant))
        wall = time.perf_counter() - t0
        if policy is None:
            return []
        policy.save(path)
        # the design's time, kept: a resumed comparison reports the same numbers
        atomic_write_text(timing, json.dumps({"wall_time_s": wall}) + "\n")
    wall = float(read_json(timing, f"design time {timing}", 4096)["wall_time_s"])
    return [Trained(_name(recipe, model, None), recipe, model, None, recipe, path, True,
                    wall, None)]


# -- every recipe ----------------------------------------------------------------------
def train_recipe(recipe: str, model: str, seeds: tuple[int, ...], train_dir: Path, *,
                 episode_limit: int | None = None, timestep_limit: int | None = None,
                 progress: bool = False, preset: str = "quanser-ip02", quick: bool = False,
                 skip: Callable[[str], None] | None = None,
                 params: dict[str, float] | None = None, executor: Any = None
                 ) -> list[Trained]:
    """The controllers of ``recipe`` on ``model`` (every seed; one for a design).

    Parameters
    ----------
    recipe
        A :data:`pendulab.train.PRESETS` name, ``ppo``, ``lqr`` or ``lqr-taps``, or any of
        them ``+filter`` (the same controllers, named as this recipe's units).
    model
        The model trained or designed on.
    seeds
        The seeds of a seeded recipe.
    train_dir
        The comparison's ``train/`` folder (each recipe in its own subfolder).
    episode_limit, timestep_limit
        REINFORCE's ``max_episodes`` and PPO's ``total_timesteps`` (None: their defaults).
    progress
        Training progress rows on stderr.
    preset, quick
        The virtual lab ``lqr-taps`` is tuned in (its ``model`` must be the preset's
        plant model, ``lab``), and its cheap search.
    skip
        Called with a one-line reason when the recipe cannot run here (PPO without the
        ``sb3`` extra, ``lqr-taps`` without its module); default: a warning.
    params
        The nominal plant: name -> value where it differs from the paper's table (None
        or empty: the table), for every recipe.
    executor
        A :class:`~pendulab._internal.executor.UnitExecutor` the seeds train on: the
        REINFORCE seeds as parts (:mod:`pendulab.train.distributed`), each PPO seed as
        one unit (:func:`ppo_seed_files`); None: in this process.

    Returns
    -------
    list of Trained
        Empty for a skipped recipe.
    """
    skip = skip or (lambda m: warn(m, stacklevel=4))
    if recipe != base_recipe(recipe):      # the base's controllers, trained (or read) once
        base = train_recipe(base_recipe(recipe), model, seeds, train_dir,
                            episode_limit=episode_limit, timestep_limit=timestep_limit,
                            progress=progress, preset=preset, quick=quick, skip=skip,
                            params=params, executor=executor)
        return [replace(t, unit=_name(recipe, model, t.seed), recipe=recipe) for t in base]
    folder = train_dir / f"{recipe}-{model}"
    params = dict(params or {})
    if recipe in PRESETS:
        return _train_reinforce(recipe, model, tuple(seeds), folder, episode_limit,
                                progress, params, executor)
    if recipe == "ppo":
        reason = ppo_available()
        if reason is not None:
            skip(f"compare: recipe ppo skipped: {reason}")
            return []
        return _train_ppo(model, tuple(seeds), folder, timestep_limit, progress, params,
                          executor)
    folder.mkdir(parents=True, exist_ok=True)
    out = _design(recipe, model, folder, preset, quick, params)
    if not out:
        skip(f"compare: recipe {recipe} skipped: {TAP_LQR_MODULE}.tune_tap_lqr is not "
             "available (hook: pendulab.compare.recipes.tap_lqr_policy)")
    return out


def recipe_models(recipe: str, models: tuple[str, ...]) -> tuple[str, ...]:
    """The models ``recipe`` runs on: ``models``, except ``lqr-taps``, which is tuned in
    the virtual lab and so designed on its plant, the lab model, whatever ``models``."""
    return ("lab",) if base_recipe(recipe) == "lqr-taps" else models

