r"""The comparison's run folder: :func:`compare` trains every recipe on every model,
judges every controller, aggregates over seeds and writes the report.

The folder (``--out``), written as the run goes, so that a rerun with the same settings
resumes where it stopped (an interrupted training continues from its checkpoint, a
judged unit is not judged again):

* ``compare.json``: the settings (:meth:`CompareConfig.to_dict`, the plant among them
  when it is not the paper's table); a rerun with other settings, another plant
  included, is refused in one line, so that no training, judgement or bound of one plant
  is reused for another;
* ``train/``: the recipes' run folders (:mod:`pendulab.compare.recipes`);
* ``judge/<unit>.json``: one per unit, its controller's origin, the SHA-256 of its
  policy file (a retrained controller is judged again) and its judgement
  (:func:`pendulab.compare.judge.judge`);
* ``bound.json``: the tap bound (once; every controller shares it);
* ``results.json``, ``results.csv``, ``report.md`` and the figures
  (:mod:`pendulab.compare.report`), written last.

Every file is written atomically; one comparison per folder at a time (a
:class:`~pendulab._internal.lock.RunLock`).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pendulab._internal.executor import map_units
from pendulab._internal.io import atomic_write_text
from pendulab._internal.jsonfile import read_json
from pendulab._internal.lock import RunLock
from pendulab.compare.config import CompareConfig, base_recipe
from pendulab.compare.judge import failed_judgement, judge, metric_names, tap_bound_summary
from pendulab.compare.recipes import (
    Trained,
    check_training,
    mpc_for,
    recipe_models,
    train_recipe,
)
from pendulab.compare.report import write_report
from pendulab.compare.result import CompareResult, plain
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.stats import interval_estimate, probability_of_improvement
from pendulab.train.config import PRESETS
from pendulab.virtual_lab.config import load_config, parse_taps
from pendulab.virtual_lab.taps import loop_safety_filter

if TYPE_CHECKING:
    from pendulab._internal.executor import UnitExecutor

__all__ = ["aggregate_units", "compare", "judge_unit", "unit_metrics"]

_MAX_JSON = 64 * 2**20
Log = Callable[[str], None]


def _write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(plain(data), indent=1, allow_nan=False) + "\n")


def _read(path: Path) -> Any:
    return read_json(path, str(path), _MAX_JSON)


def _check_settings(out: Path, cfg: CompareConfig) -> None:
    path, want = out / "compare.json", plain(cfg.to_dict())
    if path.exists():
        have = _read(path)
        if have != want:
            diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
            raise PendulabError(f"compare: {out} holds a comparison with other settings "
                                f"({', '.join(diff)} differ); rerun with them or use "
                                "another --out")
        return
    _write_json(path, want)


def _digest(path: Path | None) -> str | None:
    return None if path is None else hashlib.sha256(Path(path).read_bytes()).hexdigest()


def unit_metrics(t: Trained, judgement: dict[str, Any]) -> dict[str, Any]:
    """A unit's numbers: its training's and its judgement's (None read back as NaN)."""
    out = {"reached_threshold": float(t.reached_threshold),
           "train_wall_s": math.nan if t.wall_time_s is None else float(t.wall_time_s)}
    for k, v in judgement.items():
        out[k] = math.nan if v is None else v
    return out


def _judge_path(out: Path, t: Trained) -> Path:
    return out / "judge" / (t.unit.replace("/", "-") + ".json")


def _stored(out: Path, t: Trained) -> dict[str, Any] | None:
    """The unit's row from ``judge/<unit>.json`` when its policy is unchanged."""
    path = _judge_path(out, t)
    if path.exists():
        stored = _read(path)
        if stored.get("policy_sha256") == _digest(t.policy):
            return {**t.to_dict(), "metrics": unit_metrics(t, stored["judgement"]),
                    "judge_wall_s": stored.get("judge_wall_s")}
    return None


def judge_unit(policy: Policy | None, unit: str, note: str, cfg: CompareConfig
               ) -> tuple[dict[str, Any], float]:
    """One controller's judgement and its time [s] (a unit of an executor; ``policy``
    None: training failed, ``note`` says why)."""
    t0 = time.perf_counter()
    if policy is None:
        judgement = failed_judgement(cfg.eval_models)
        judgement["notes"] = [note]
    else:
        judgement = judge(policy, unit, cfg.settings, cfg.eval_models, params=cfg.plant)
    return judgement, time.perf_counter() - t0


def _keep(out: Path, t: Trained, judgement: dict[str, Any], wall: float, log: Log
          ) -> dict[str, Any]:
    _write_json(_judge_path(out, t), {"unit": t.to_dict(), "policy_sha256": _digest(t.policy),
                                      "judgement": judgement, "judge_wall_s": wall})
    log(f"judged {t.unit} in {wall:.1f} s")
    return {**t.to_dict(), "metrics": unit_metrics(t, plain(judgement)),
            "judge_wall_s": wall}


def _judge_args(t: Trained, cfg: CompareConfig) -> tuple:
    """``judge_unit``'s arguments: the unit's controller (behind the safety filter for a
    ``+filter`` recipe, designed on the nominal plant for the preset's loop)."""
    if t.policy is None:
        return None, t.unit, t.note, cfg
    policy = (mpc_for(t.model, cfg.settings.preset, cfg.plant)
              if base_recipe(t.recipe) == "mpc" else Policy.load(t.policy))
    if t.recipe != base_recipe(t.recipe):
        lab = load_config(cfg.settings.preset)
        policy = loop_safety_filter(policy, cfg.plant, lab.period, lab.safety.x_limit,
                                    lab.safety.alpha_limit)
    return policy, t.unit, t.note, cfg


def _policy_units(cfg: CompareConfig) -> list[Trained]:
    """A unit per ``--policy NAME=FILE``: judged as it is, its group its own name, its
    model and convergence the ones the file records (``lab`` and True where it records
    none)."""
    out = []
    for name, path in cfg.policies:
        meta = Policy.load(path).metadata
        out.append(Trained(name, name, str(meta.get("model") or "lab"), None, "file",
                           Path(path), bool(meta.get("converged", True)), None,
                           meta.get("episodes") if isinstance(meta.get("episodes"), int)
                           else None, "a policy file, judged as it is"))
    return out


def _judged(out: Path, t: Trained, cfg: CompareConfig, log: Log) -> dict[str, Any]:
    """The unit's judgement: from ``judge/<unit>.json`` when its policy is unchanged."""
    stored = _stored(out, t)
    if stored is not None:
        return stored
    return _keep(out, t, *judge_unit(*_judge_args(t, cfg)), log)


def _judged_on(executor: UnitExecutor, out: Path, trained: list[Trained],
               cfg: CompareConfig, log: Log) -> list[dict[str, Any]]:
    """Every unit's judgement, those not stored run on ``executor`` (each kept as it
    arrives), in unit order."""
    rows: dict[int, dict[str, Any]] = {}
    for i, t in enumerate(trained):
        if (stored := _stored(out, t)) is not None:
            rows[i] = stored
    todo = [i for i in range(len(trained)) if i not in rows]

    def keep(j: int, result: tuple[dict[str, Any], float]) -> None:
        rows[todo[j]] = _keep(out, trained[todo[j]], *result, log)

    map_units(executor, judge_unit, [_judge_args(trained[i], cfg) for i in todo],
              on_done=keep, name=lambda j: f"judging {trained[todo[j]].unit}")
    return [rows[i] for i in range(len(trained))]


def _bound(out: Path, cfg: CompareConfig, log: Log) -> dict[str, Any]:
    s = cfg.settings
    if not s.tap_bound:
        return {"available": False, "notes": ["not asked (tap_bound = false)"]}
    path = out / "bound.json"
    if path.exists():
        return _read(path)
    angle = max(abs(t.angle) for t in parse_taps(s.taps, "taps", "compare"))
    t0 = time.perf_counter()
    bound = tap_bound_summary(s.preset, s.bound_horizon, math.degrees(angle), cfg.plant)
    bound["wall_s"] = time.perf_counter() - t0
    _write_json(path, bound)
    log(f"tap bound in {bound['wall_s']:.1f} s"
        + ("" if bound["available"] else " (unavailable)"))
    return plain(bound)


def aggregate_units(units: list[dict[str, Any]], cfg: CompareConfig) -> dict[str, Any]:
    """IQM with its stratified-bootstrap interval per recipe and metric (strata: the
    models trained on; per model too), and the probability of improvement of every
    recipe over every other, per metric."""
    metrics = metric_names(cfg.eval_models)
    opts = {"resamples": cfg.bootstrap_resamples, "seed": cfg.bootstrap_seed}
    recipes = [r for r in cfg.groups if any(u["recipe"] == r for u in units)]
    models = {r: tuple(dict.fromkeys(u["model"] for u in units if u["recipe"] == r))
              for r in recipes}
    strata = {r: {m: {model: [u["metrics"].get(m, math.nan) for u in units
                              if u["recipe"] == r and u["model"] == model]
                      for model in models[r]} for m in metrics} for r in recipes}
    table = {r: {m: {"all": interval_estimate(list(strata[r][m].values()), **opts),
                     **{model: interval_estimate([v], **opts)
                        for model, v in strata[r][m].items()}}
                 for m in metrics} for r in recipes}
    poi = {m: {f"{x} > {y}": probability_of_improvement(
        strata[x][m], strata[y][m], higher_is_better=hib, **opts)
        for x in recipes for y in recipes if x != y} for m, hib in metrics.items()}
    return {"recipes": recipes, "metrics": metrics, "table": table, "poi": poi}


def compare(cfg: CompareConfig, out_dir: str | Path, *, progress: bool = False,
            log: Log | None = None, executor: UnitExecutor | None = None) -> CompareResult:
    """Train, judge, aggregate and report every recipe of ``cfg`` into ``out_dir``.

    Parameters
    ----------
    cfg : CompareConfig
        Recipes, models, seeds, the judgement's settings and the nominal plant
        (validated here).
    out_dir : str or Path
        The run folder: new, or one of a comparison with the same settings (resumed).
    progress : bool
        Training progress rows on stderr.
    log : callable, optional
        ``log(line)`` after each step (a judged unit, a recipe skipped).
    executor : UnitExecutor, optional
        Where the independent work runs (:mod:`pendulab._internal.executor`): other
        than ``local``, each REINFORCE recipe's seeds train as parts on it
        (:mod:`pendulab.train.distributed`), and, once every recipe is trained, every
        controller not yet judged is one unit. PPO seeds and the LQR designs run here.
        The results are those of the one-process run.

    Returns
    -------
    CompareResult
    """
    cfg = cfg.resolved()
    out = Path(out_dir)
    say: Log = log or (lambda _: None)
    t0 = time.perf_counter()
    skipped: list[str] = []

    def skip(message: str) -> None:
        skipped.append(message)
        say(message)

    with RunLock(out, "comparison"):
        _check_settings(out, cfg)
        # before the tap bound (a minute): a training that cannot fit is refused at once
        check_training(cfg.recipes, cfg.models, cfg.seeds, out / "train", cfg.episode_limit,
                       cfg.params)
        bound = _bound(out, cfg, say)
        if executor is not None and executor.spec.kind == "local":
            executor = None  # today's path: each recipe judged as soon as it is trained
        units, pending = [], []
        for recipe in cfg.recipes:
            for model in recipe_models(recipe, cfg.models):
                trained = train_recipe(recipe, model, cfg.seeds, out / "train",
                                       episode_limit=cfg.episode_limit,
                                       timestep_limit=cfg.timestep_limit,
                                       progress=progress, preset=cfg.settings.preset,
                                       quick=cfg.quick, skip=skip, params=cfg.params,
                                       executor=executor)
                say(f"{recipe} on {model}: {len(trained)} controller(s)")
                if executor is None:
                    units += [_judged(out, t, cfg, say) for t in trained]
                pending += trained
                if not trained and base_recipe(recipe) not in PRESETS:
                    break          # skipped (no sb3, no module): on every model alike
        for t in _policy_units(cfg):
            say(f"{t.unit}: policy file {t.policy}")
            if executor is None:
                units.append(_judged(out, t, cfg, say))
            pending.append(t)
        if executor is not None:
            units = _judged_on(executor, out, pending, cfg, say)
        result = CompareResult(out, cfg, units, aggregate_units(units, cfg), bound,
                               skipped)
        result.wall_time_s = time.perf_counter() - t0
        result.files = write_report(result)
    return result
