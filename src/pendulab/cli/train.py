"""``pendulab train``: REINFORCE controllers from the command line.

:func:`train_cmd` is a Typer command function; ``pendulab.cli`` registers it as
``train``. Options left out take the preset's values (``--preset paper``: the paper's
algorithm, see :class:`pendulab.train.config.TrainConfig`). Every bad option ends in one
:class:`~pendulab.errors.PendulabError` line naming it
(``--lr = -1 is out of range: allowed (0, 1e+12]``), and so does a run this machine
cannot hold in memory or on disk (checked before anything is allocated).

Exit codes: 0 done (converged or not), 2 bad input, 3 a seed did not converge and
``--require-converged`` was given (everything is written first), 130 interrupted.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["NOT_CONVERGED_EXIT", "OPTION_NAMES", "RESUME_OPTIONS", "train_cmd"]

#: Options that --resume accepts besides the folder (all others come from config.toml).
RESUME_OPTIONS = ("--episodes", "--progress/--no-progress", "--devices",
                  "--require-converged")
#: Exit code of ``--require-converged`` when a seed did not converge.
NOT_CONVERGED_EXIT = 3


def train_cmd(
    model: Annotated[str | None, typer.Option(
        help="Plant model to train on (see `pendulab models`); preset: lab.")] = None,
    seeds: Annotated[str | None, typer.Option(
        help="Seeds, one controller each: 0-7, 0,3,5 or 0-3,8 (at most 4096); preset: 0.")
                     ] = None,
    episodes: Annotated[int | None, typer.Option(
        help="Episode limit per seed (not converged after it; at most 10^9); "
             "preset: 20000.")] = None,
    lr: Annotated[float | None, typer.Option(
        help="NAdam learning rate; preset: per model (lab 5e-4, lti 5e-4).")] = None,
    gamma: Annotated[float | None, typer.Option(help="Discount in [0, 1]; preset: 0.99.")
                     ] = None,
    threshold: Annotated[float | None, typer.Option(
        help="Mean return of the last --window episodes that completes a seed; "
             "preset: 1950.")] = None,
    window: Annotated[int | None, typer.Option(
        help="Episodes in that running mean (at most 100000); preset: 100.")] = None,
    preset: Annotated[str, typer.Option(help="Base configuration: paper.")] = "paper",
    params: Annotated[Path | None, typer.Option(
        "--params", help="TOML parameter file of the rig (default: the paper's table).")
                      ] = None,
    episodes_per_update: Annotated[int | None, typer.Option(
        help="Beyond the paper: episodes averaged per NAdam step (at most 1024); "
             "preset: 1.")] = None,
    normalize_returns: Annotated[bool | None, typer.Option(
        "--normalize-returns/--no-normalize-returns",
        help="Beyond the paper: standardise G_t per update; preset: off.")] = None,
    entropy_coef: Annotated[float | None, typer.Option(
        help="Beyond the paper: entropy bonus weight; preset: 0.")] = None,
    out: Annotated[Path | None, typer.Option(
        help="New run folder (default: runs/train-MODEL-DATE-TIME).")] = None,
    resume: Annotated[Path | None, typer.Option(
        help="Continue the run in this folder from its last checkpoint.")] = None,
    checkpoint_every: Annotated[int | None, typer.Option(
        help="Episodes between checkpoints; preset: 500.")] = None,
    devices: Annotated[int | None, typer.Option(
        help="CPU devices to split the seeds over (default: all, one per seed at most).")
                       ] = None,
    progress: Annotated[bool, typer.Option(
        "--progress/--no-progress", help="Show a live progress bar per seed.")] = True,
    require_converged: Annotated[bool, typer.Option(
        "--require-converged",
        help="For scripts: exit with code 3 (after writing every output) if a seed did "
             "not converge. Without it, not converging exits 0.")] = False,
) -> None:
    """Train controllers with REINFORCE (paper Algorithm 1) and export them as policy files.

    Exit codes: 0 done (converged or not), 2 bad input or a run this machine cannot
    hold, 3 a seed did not converge and --require-converged was given, 130 interrupted.
    """
    settings = {"model": model, "seeds": seeds, "max_episodes": episodes, "lr": lr,
                "gamma": gamma, "threshold": threshold, "window": window, "params": params,
                "episodes_per_update": episodes_per_update,
                "normalize_returns": normalize_returns, "entropy_coef": entropy_coef,
                "checkpoint_every": checkpoint_every}
    if resume is not None:
        folder, run = resume, _resumed(resume, preset, settings, out, devices)
    else:
        folder, run = _new_run(preset, settings, out, devices)
    _run(folder, partial(run, progress=progress, devices=devices), require_converged)


def _run(folder: Path, run, require_converged: bool) -> None:
    """Run, report, and exit 3 if a seed did not converge with --require-converged."""
    try:
        result = run()
    except KeyboardInterrupt:
        typer.echo(f"interrupted; the last checkpoint is in {folder}: continue with "
                   f"pendulab train --resume {folder}", err=True)
        raise typer.Exit(130) from None
    _report(result)
    if require_converged and result.not_converged:
        typer.echo(f"pendulab: error: {_not_converged(result)} (--require-converged)",
                   err=True)
        raise typer.Exit(NOT_CONVERGED_EXIT)


#: TrainConfig field -> the CLI option that sets it (named in error messages).
OPTION_NAMES = {"model": "--model", "seeds": "--seeds", "params": "--params",
                "max_episodes": "--episodes", "lr": "--lr", "gamma": "--gamma",
                "threshold": "--threshold", "window": "--window",
                "episodes_per_update": "--episodes-per-update",
                "normalize_returns": "--normalize-returns",
                "entropy_coef": "--entropy-coef", "checkpoint_every": "--checkpoint-every"}


def _resumed(folder: Path, preset: str, settings: dict[str, Any], out: Path | None,
             devices: int | None):
    """``T.resume`` of ``folder``, after checking that only RESUME_OPTIONS were given."""
    import pendulab.train as T
    from pendulab._internal.validate import check_integer
    from pendulab.errors import PendulabError
    from pendulab.train.chunks import choose_devices

    episodes = settings["max_episodes"]
    given = {OPTION_NAMES[k]: v for k, v in settings.items() if k != "max_episodes"}
    clash = [name for name, value in {**given, "--out": out}.items() if value is not None]
    if preset != "paper":
        clash.insert(0, "--preset")
    if clash:
        raise PendulabError(f"{clash[0]}: --resume continues the run as configured in "
                            f"{folder / 'config.toml'}; with --resume only "
                            f"{', '.join(RESUME_OPTIONS)} are allowed")
    cfg = T.load_config(folder)
    if episodes is not None:  # a resumed run can only raise its episode limit
        check_integer("", "--episodes", episodes, low=cfg.max_episodes)
        cfg = cfg.replace(max_episodes=episodes)
        T.validate(cfg, "", OPTION_NAMES)
    T.check_resources(cfg, choose_devices(len(cfg.seeds), devices, ""), folder, "train",
                      OPTION_NAMES)
    return partial(T.resume, folder, max_episodes=episodes)


def _new_run(preset: str, settings: dict[str, Any], out: Path | None, devices: int | None):
    """(run folder, ``T.train`` of the preset with the options given), validated."""
    import pendulab.train as T
    from pendulab._internal.validate import check_choice
    from pendulab.params import Params
    from pendulab.train.chunks import choose_devices

    changes = {k: v for k, v in settings.items() if v is not None}
    if "seeds" in changes:
        changes["seeds"] = T.parse_seeds(changes["seeds"])
    if "params" in changes:
        changes["params"] = Params.from_toml(changes["params"]).as_dict()
    cfg = T.PRESETS[check_choice("", "--preset", preset, T.PRESETS)].replace(**changes)
    T.validate(cfg, "", OPTION_NAMES)
    if out is None:
        out = Path("runs") / f"train-{cfg.model}-{time.strftime('%Y%m%d-%H%M%S')}"
    T.check_resources(cfg.resolved(), choose_devices(len(cfg.seeds), devices, ""), out,
                      "train", OPTION_NAMES)
    return out, partial(T.train, cfg, out)


def _not_converged(result) -> str:
    seeds = ", ".join(str(s.seed) for s in result.not_converged)
    return (f"{len(result.not_converged)}/{len(result.seeds)} seeds did not converge "
            f"within {result.config.max_episodes} episodes: seed{'s' if ',' in seeds else ''} "
            f"{seeds}")


def _report(result) -> None:
    cfg = result.config
    for s in result.seeds:
        if s.converged:
            when = "" if s.wall_time_s is None else f" ({s.wall_time_s:.1f} s)"
            line = f"seed {s.seed}: converged after {s.converged_at} episodes{when}; {s.policy}"
            if s.balance_fraction is not None:
                line += (f" balances {cfg.model} for {cfg.horizon * cfg.h:g} s from "
                         f"{100 * s.balance_fraction:.1f} % of 200 random starts")
        else:
            mean = "n/a" if s.running_mean is None else f"{s.running_mean:.0f}"
            line = (f"seed {s.seed}: not converged after {s.episodes} episodes (mean return "
                    f"of the last {cfg.window}: {mean})")
        typer.echo(line)
    state = "" if result.status == "complete" else f" ({result.status}; --resume to continue)"
    missing = ", ".join(str(s.seed) for s in result.not_converged)
    which = "all converged" if not missing else f"not converged: {missing}"
    typer.echo(f"{len(result.converged)}/{len(result.seeds)} seeds converged ({which}) in "
               f"{result.wall_time_s:.1f} s{state}; run folder {result.out_dir}")
