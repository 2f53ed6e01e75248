"""``pendulab train-swingup``: the trained swing-up (issue 29), compiled PPO in JAX.

One policy per seed on ``pendulab/LabCartPoleSwingUp-v0`` (the lab model from hanging,
a plant of the plausible box per episode), each judged on the protocol from hanging;
files and resuming as :mod:`pendulab.swingup.trained` says. Exit codes: 0 done, 2 bad
input, 130 interrupted (rerun the same command to resume).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["train_swingup_cmd"]

_Seeds = Annotated[str, typer.Option(help="Seeds, one policy each: 0-7, 0,3,5 or 0-3,8.")]
_Steps = Annotated[int, typer.Option(
    help="Environment steps per seed (10 ms each); 12000000 swings up (docs/swingup.md).")]
_Envs = Annotated[int, typer.Option(help="Environments stepped together.")]
_Judge = Annotated[int, typer.Option(
    help="Starts hanging per seed in the protocol's judgement (0: none).")]
_Out = Annotated[Path, typer.Option(help="Run folder; a rerun on it resumes.")]
_Sensors = Annotated[str, typer.Option(
    help="What the policy sees in training: none (exact state) or rig (the encoders, the "
         "10 Hz velocity filter and one sample of delay, as the virtual lab's quanser-ip02).")]
_Progress = Annotated[bool, typer.Option("--progress/--no-progress",
                                         help="A progress row per seed.")]


def train_swingup_cmd(seeds: _Seeds = "0", steps: _Steps = 12_000_000, envs: _Envs = 64,
                      judge_runs: _Judge = 50, out: _Out = Path("runs/train-swingup"),
                      sensors: _Sensors = "none", progress: _Progress = True) -> None:
    """Train the swing-up with the compiled PPO and judge each seed from hanging."""
    from pendulab._internal.validate import check_choice, check_integer
    from pendulab.swingup.trained import train_run
    from pendulab.train.config import parse_seeds
    from pendulab.train.ppo import PPOHyper

    check_integer("train-swingup", "--judge-runs", judge_runs, low=0, high=10_000)
    check_integer("train-swingup", "--steps", steps, low=1, high=10**10)
    from pendulab.train.config import SENSORS

    check_choice("train-swingup", "--sensors", sensors, tuple(SENSORS))
    hp = PPOHyper(total_steps=steps, n_envs=envs, sensors=sensors).validated()
    body = train_run(hp, parse_seeds(seeds), out, judge_runs=judge_runs, progress=progress)
    for res in body["seeds"]:
        j = res.get("judged")
        said = (f"; from hanging {j['succeeded']}/{j['runs']}, up in "
                f"{j['t_up_median']:.2f} s (median)" if j and j["t_up_median"] is not None
                else f"; from hanging {j['succeeded']}/{j['runs']}" if j else "")
        typer.echo(f"seed {res['seed']}: {res['steps']} steps in {res['wall_time_s']:.0f} s"
                   f"{said}")
    typer.echo(f"wrote policies and summary.json into {out}")
