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

from pendulab.cli.common import EXECUTOR_HELP

__all__ = ["NOT_CONVERGED_EXIT", "OPTION_NAMES", "RESUME_OPTIONS", "parse_angle",
           "parse_randomize", "train_cmd"]

#: Options that --resume accepts besides the folder (all others come from config.toml).
RESUME_OPTIONS = ("--episodes", "--progress/--no-progress", "--devices",
                  "--require-converged", "--executor")
#: Exit code of ``--require-converged`` when a seed did not converge.
NOT_CONVERGED_EXIT = 3

# The options as types, so that the command's signature stays one line per option.
_Model = Annotated[str | None, typer.Option(
    help="Plant model to train on (see `pendulab models`); preset: lab.")]
_Seeds = Annotated[str | None, typer.Option(
    help="Seeds, one controller each: 0-7, 0,3,5 or 0-3,8 (at most 4096); preset: 0.")
                 ]
_Episodes = Annotated[int | None, typer.Option(
    help="Episode limit per seed (not converged after it; at most 10^9); "
         "preset: 20000.")]
_Lr = Annotated[float | None, typer.Option(
    help="NAdam learning rate; preset: per model (lab 5e-4, lti 5e-4).")]
_Gamma = Annotated[float | None, typer.Option(help="Discount in [0, 1]; preset: 0.99.")
                 ]
_Threshold = Annotated[float | None, typer.Option(
    help="Mean return of the last --window episodes that completes a seed; "
         "preset: 1950.")]
_Window = Annotated[int | None, typer.Option(
    help="Episodes in that running mean (at most 100000); preset: 100.")]
_Preset = Annotated[str, typer.Option(
    "--preset", "--recipe",
    help="Recipe: paper (the paper's algorithm) | symmetric (paper with an odd policy) | "
         "robust (trained to survive the rig) | any other name of "
         "pendulab.train.PRESETS; docs/training.md.")]
_Params = Annotated[Path | None, typer.Option(
    "--params", help="TOML parameter file of the rig (default: the paper's table).")
                  ]
_EpisodesPerUpdate = Annotated[int | None, typer.Option(
    help="Beyond the paper: episodes averaged per NAdam step (at most 1024); "
         "preset: 1.")]
_NormalizeReturns = Annotated[bool | None, typer.Option(
    "--normalize-returns/--no-normalize-returns",
    help="Beyond the paper: standardise G_t per update; preset: off.")]
_EntropyCoef = Annotated[float | None, typer.Option(
    help="Beyond the paper: entropy bonus weight; preset: 0.")]
_Out = Annotated[Path | None, typer.Option(
    help="New run folder (default: runs/train-MODEL-DATE-TIME).")]
_Resume = Annotated[Path | None, typer.Option(
    help="Continue the run in this folder from its last checkpoint.")]
_CheckpointEvery = Annotated[int | None, typer.Option(
    help="Episodes between checkpoints; preset: 500.")]
_Devices = Annotated[int | None, typer.Option(
    help="CPU devices to split the seeds over (default: all, one per seed at most).")
                   ]
_Progress = Annotated[bool, typer.Option(
    "--progress/--no-progress", help="Show a live progress bar per seed.")]
_Executor = Annotated[str, typer.Option(
    help=EXECUTOR_HELP + " Here a unit is a part of the seeds (about seeds / workers of "
    "them); an interrupted run continues with --resume FOLDER --executor ...")]
_RequireConverged = Annotated[bool, typer.Option(
    "--require-converged",
    help="For scripts: exit with code 3 (after writing every output) if a seed did "
         "not converge. Without it, not converging exits 0.")]
_XThreshold = Annotated[float | None, typer.Option(
    help="Episode bound on |x| [m]; preset: 0.2.")]
_Randomize = Annotated[str | None, typer.Option(
    help="Randomized plants: per-episode true parameters, NAME=W,... relative half-widths "
         "(B_c=0.5,K_m=0.1), or atlas (the plausible-uncertainty table, "
         "docs/robustness.md); preset: none.")]
_Sensors = Annotated[str | None, typer.Option(
    help="The policy's sensing: none (exact state) | rig (the Quanser IP02's encoders and "
         "10 Hz velocity filter, as the virtual lab's quanser-ip02).")]
_Delay = Annotated[int | None, typer.Option(
    help="Controller samples from observation to voltage; preset: 0.")]
_TapRate = Annotated[float | None, typer.Option(
    help="Taps per second during episodes; preset: 0.")]
_TapAngle = Annotated[str | None, typer.Option(
    help="Largest tap, as the deflection of an energy-calibrated tap: 14deg or 0.24rad; "
         "preset: 0.")]
_RewardX = Annotated[float | None, typer.Option(
    help="Shaped reward: weight of (x / x_threshold)^2; preset: 0 (the paper's).")]
_RewardAlpha = Annotated[float | None, typer.Option(
    help="Shaped reward: weight of (alpha / 0.2 rad)^2; preset: 0.")]
_RewardVoltage = Annotated[float | None, typer.Option(
    help="Shaped reward: weight of (V / 10 V)^2; preset: 0.")]
_Symmetry = Annotated[str | None, typer.Option(
    help="none | odd (the policy's mean is odd, V(-s) = -V(s), by construction); "
         "preset: none.")]


def train_cmd(
    model: _Model = None,
    seeds: _Seeds = None,
    episodes: _Episodes = None,
    lr: _Lr = None,
    gamma: _Gamma = None,
    threshold: _Threshold = None,
    window: _Window = None,
    preset: _Preset = "paper",
    params: _Params = None,
    episodes_per_update: _EpisodesPerUpdate = None,
    normalize_returns: _NormalizeReturns = None,
    entropy_coef: _EntropyCoef = None,
    x_threshold: _XThreshold = None,
    randomize: _Randomize = None,
    sensors: _Sensors = None,
    delay: _Delay = None,
    tap_rate: _TapRate = None,
    tap_angle: _TapAngle = None,
    reward_x: _RewardX = None,
    reward_alpha: _RewardAlpha = None,
    reward_voltage: _RewardVoltage = None,
    symmetry: _Symmetry = None,
    out: _Out = None,
    resume: _Resume = None,
    checkpoint_every: _CheckpointEvery = None,
    devices: _Devices = None,
    progress: _Progress = True,
    require_converged: _RequireConverged = False,
    executor: _Executor = "local",
) -> None:
    """Train controllers with REINFORCE (paper Algorithm 1) and export them as policy files.

    Exit codes: 0 done (converged or not), 2 bad input or a run this machine cannot
    hold, 3 a seed did not converge and --require-converged was given, 130 interrupted.
    """
    settings = {"model": model, "seeds": seeds, "max_episodes": episodes, "lr": lr,
                "gamma": gamma, "threshold": threshold, "window": window, "params": params,
                "episodes_per_update": episodes_per_update,
                "normalize_returns": normalize_returns, "entropy_coef": entropy_coef,
                "checkpoint_every": checkpoint_every, "x_threshold": x_threshold,
                "randomize": randomize, "sensors": sensors, "delay": delay,
                "tap_rate": tap_rate, "tap_angle": tap_angle, "reward_x": reward_x,
                "reward_alpha": reward_alpha,
                "reward_voltage": reward_voltage, "symmetry": symmetry}
    from pendulab._internal.executor import parse_executor
    from pendulab.errors import PendulabError

    spec = parse_executor(executor)
    if spec.kind != "local" and devices is not None:
        raise PendulabError(f"--devices = {devices} is out of range with --executor "
                            f"{spec.text}: allowed none (each worker trains its part on "
                            "one CPU device)")
    if resume is not None:
        folder, run = resume, _resumed(resume, preset, settings, out, devices)
    else:
        folder, run = _new_run(preset, settings, out, devices)
    _run(folder, partial(run, progress=progress, devices=devices), require_converged, spec)


def _run(folder: Path, run, require_converged: bool, spec) -> None:
    """Run, report, and exit 3 if a seed did not converge with --require-converged."""
    from pendulab._internal.executor import open_executor

    try:
        if spec.kind == "local":
            result = run()
        else:
            with open_executor(spec, log_dir=folder / "submitit") as ex:
                result = run(executor=ex)
    except KeyboardInterrupt:
        kept = "the last checkpoint is in" if spec.kind == "local" else \
            "the finished parts are in"
        typer.echo(f"interrupted; {kept} {folder}: continue with pendulab train --resume "
                   f"{folder}" + ("" if spec.kind == "local" else f" --executor {spec.text}"),
                   err=True)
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
                "entropy_coef": "--entropy-coef", "checkpoint_every": "--checkpoint-every",
                "x_threshold": "--x-threshold", "randomize": "--randomize",
                "sensors": "--sensors", "delay": "--delay", "tap_rate": "--tap-rate",
                "tap_angle": "--tap-angle", "reward_x": "--reward-x",
                "reward_alpha": "--reward-alpha",
                "reward_voltage": "--reward-voltage", "symmetry": "--symmetry",
                # set by --sensors rig
                "velocity": "--sensors", "x_resolution": "--sensors",
                "alpha_resolution": "--sensors", "filter_cutoff_hz": "--sensors",
                "filter_damping": "--sensors", "x_noise": "--sensors",
                "alpha_noise": "--sensors"}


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
    if "randomize" in changes:
        changes["randomize"] = parse_randomize(changes["randomize"])
    if "tap_angle" in changes:
        changes["tap_angle"] = parse_angle(changes["tap_angle"], "--tap-angle")
    if "sensors" in changes:
        changes.update(T.SENSORS[check_choice("", "--sensors", changes.pop("sensors"),
                                              T.SENSORS)])
    cfg = T.PRESETS[check_choice("", "--preset", preset, T.PRESETS)].replace(**changes)
    T.validate(cfg, "", OPTION_NAMES)
    if out is None:
        out = Path("runs") / f"train-{cfg.model}-{time.strftime('%Y%m%d-%H%M%S')}"
    T.check_resources(cfg.resolved(), choose_devices(len(cfg.seeds), devices, ""), out,
                      "train", OPTION_NAMES)
    return out, partial(T.train, cfg, out)


def parse_randomize(text: str) -> dict[str, Any]:
    """``--randomize``: ``NAME=W,...`` (relative half-widths) or ``atlas`` (the plausible
    box of :func:`pendulab.robustness.uncertainty.default_uncertainty`, ``[low, high]``)."""
    from pendulab._internal.validate import out_of_range
    from pendulab.params import NAMES

    text = str(text).strip()
    if text == "atlas":
        from pendulab.robustness.uncertainty import default_uncertainty

        return {n: [lo, hi] for n, (lo, hi) in default_uncertainty().box().items()}
    table: dict[str, Any] = {}
    for item in (t for t in text.split(",") if t.strip()):
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq or name not in NAMES:
            raise out_of_range("", "--randomize", text,
                               "atlas or NAME=W,... with NAME one of " + ", ".join(NAMES))
        try:
            table[name] = float(value)
        except ValueError:
            raise out_of_range("", f"--randomize {name}", value.strip(),
                               "a relative half-width in [0, 1)") from None
    if not table:
        raise out_of_range("", "--randomize", text, "atlas or NAME=W,...")
    return table


def parse_angle(text: str, field: str) -> float:
    """``14deg``, ``0.24rad`` or ``0.24`` (rad) -> radians."""
    import math

    from pendulab._internal.validate import out_of_range

    t = str(text).strip()
    scale = math.pi / 180 if t.endswith("deg") else 1.0
    try:
        return float(t.removesuffix("deg").removesuffix("rad")) * scale
    except ValueError:
        raise out_of_range("", field, text, "an angle such as 14deg or 0.24rad") from None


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
