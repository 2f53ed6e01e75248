"""``pendulab compare``: training recipes compared on the rig's protocol
(``docs/compare.md``).

:func:`compare_cmd` parses the options into a
:class:`~pendulab.compare.config.CompareConfig` (every bad option is one line, before
anything runs) and calls :func:`pendulab.compare.compare`, which trains, judges and
reports into ``--out``; rerun the same command to resume an interrupted comparison.
``--params FILE`` is the nominal plant (the values that differ from the paper's table):
every recipe trains on it and every controller is judged on it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ExecutorOption, ParamsOption, load_params

__all__ = ["compare_cmd"]

_RECIPE_HELP = ("Recipe, repeatable: a REINFORCE preset (paper, robust, symmetric, ...), "
                "ppo (the sb3 extra), lqr, lqr-taps, or any of them +filter (its "
                "controllers behind the safety filter, docs/mpc.md). Default: paper, ppo, "
                "lqr.")
_MODEL_HELP = ("Model the recipes are trained (or the LQRs designed) on, repeatable; "
               "default lab. Every controller is evaluated on lab, lti and these.")


def compare_cmd(
    recipe: Annotated[list[str] | None, typer.Option("--recipe", help=_RECIPE_HELP)] = None,
    model: Annotated[list[str] | None, typer.Option("--model", help=_MODEL_HELP)] = None,
    seeds: Annotated[str | None, typer.Option(
        help="Seeds of the seeded recipes: 0-7, 0,3,5 or 0-3,8; default 0-7 (--quick: "
             "0-1).")] = None,
    out: Annotated[Path, typer.Option(help="Run folder (new, or one to resume).")
                   ] = Path("compare"),
    quick: Annotated[bool, typer.Option(
        "--quick", help="Cheap settings: a smoke run whose numbers are coarse "
                        "(docs/compare.md).")] = False,
    episodes: Annotated[int | None, typer.Option(
        help="REINFORCE's episode limit per seed (default: the preset's; --quick 8000).")
                        ] = None,
    ppo_timesteps: Annotated[int | None, typer.Option(
        help="PPO's timestep limit per seed (default: the baseline's; --quick 50000).")
                             ] = None,
    progress: Annotated[bool, typer.Option(help="Training progress bars on stderr.")
                        ] = False,
    params: ParamsOption = None,
    executor: ExecutorOption = "local",
    policy: Annotated[list[str] | None, typer.Option(
        "--policy", help="NAME=FILE, repeatable: a policy file judged as it is, beside "
                         "the recipes (none trained for it). With --policy and no "
                         "--recipe, the recipes are lqr alone (the reference).")] = None,
) -> None:
    """Train every recipe on every model for every seed, judge each controller on the
    virtual lab's +/-14 deg tap protocol (both calibrations), the cross-evaluation,
    margins and the atlas, and aggregate over seeds (IQM, stratified bootstrap,
    probability of improvement).

    Writes report.md, results.json, results.csv and figures into --out. With --params,
    the recipes train and the controllers are judged on that plant. With --executor,
    the REINFORCE seeds and the judgements run on its workers (the same results).
    """
    from pendulab.compare import CompareConfig, compare
    from pendulab.compare.config import changed_params, parse_seeds
    from pendulab.errors import PendulabError

    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    chosen = parse_seeds(seeds) if seeds is not None else (
        (0, 1) if quick else tuple(range(8)))
    # only the differences: a file of the paper's values is the paper's comparison
    plant = {} if params is None else changed_params(load_params(params).as_dict())
    files = _policy_files(policy or [], params)
    default = ("lqr",) if files else ("paper", "ppo", "lqr")
    cfg = CompareConfig(recipes=tuple(recipe or default),
                        models=tuple(model or ("lab",)), seeds=chosen, quick=quick,
                        max_episodes=episodes, ppo_timesteps=ppo_timesteps,
                        params=plant, policies=files).resolved()
    from pendulab._internal.executor import open_executor, parse_executor

    spec = parse_executor(executor)
    with open_executor(spec, log_dir=out / "submitit") as ex:
        result = compare(cfg, out, progress=progress, executor=ex, log=lambda line: print(
            f"compare: {line}", file=sys.stderr, flush=True))
    agg = result.aggregate
    for r in agg["recipes"]:
        e = agg["table"][r]["energy_survived"]["all"]
        c = agg["table"][r]["closed_survived"]["all"]
        typer.echo(f"{r}: +/-14 deg protocol survived (IQM over seeds) energy "
                   f"{e['iqm']:.2f}, closed-loop {c['iqm']:.2f}")
    typer.echo(f"wrote {len(result.files)} files into {out} (report.md, results.csv, ...) "
               f"in {result.wall_time_s:.0f} s")


def _policy_files(specs: list[str], params: Path | None) -> tuple[tuple[str, str], ...]:
    """``--policy NAME=FILE`` specs as (name, file) pairs (the names and files are checked
    by :class:`~pendulab.compare.config.CompareConfig`), each file's recorded plant
    compared with ``--params`` (a warning where they differ)."""
    from pendulab.cli.common import check_recorded_plant
    from pendulab.controllers import Policy
    from pendulab.errors import PendulabError

    out = []
    p = None if params is None else load_params(params)
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not (sep and name and path):
            raise PendulabError(f"--policy {spec!r}: expected NAME=FILE, e.g. "
                                "mine=train/policy-seed0.json")
        if Path(path).is_file():
            check_recorded_plant(f"--policy {name}", Policy.load(path), p)
        out.append((name, path))
    return tuple(out)

