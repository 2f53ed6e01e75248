"""``pendulab atlas``: the mismatch atlas from the command line (``docs/robustness.md``).

:func:`atlas_cmd` parses the options, loads the controllers (``--controller``, as every
command: ``lqr``, ``zero``, ``constant:VOLTS`` or a policy file), and calls
:func:`pendulab.robustness.atlas.run_atlas` and
:func:`pendulab.robustness.atlas_report.write_atlas` inside a
:class:`~pendulab._internal.lock.RunLock` on ``--out``. ``--executor`` runs the atlas's
units (per controller: its parameter searches, its imperfection searches, its joint worst
case, its largest tap) on a process pool, a Dask cluster or SLURM
(:mod:`pendulab._internal.executor`, docs/scale-out.md) with the same files. Every bad
option is one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import (
    LoopLimits,
    ParamsOption,
    SafetyFilterOption,
    load_params,
    named_controllers,
    with_safety_filter,
)
from pendulab.errors import PendulabError

__all__ = ["atlas_cmd"]

_CONTROLLER_HELP = ("Controller: a policy file, lqr (designed on the lab model with the "
                    "nominal parameters), zero or constant:VOLTS; repeat for several.")
_KNOB_HELP = ("Only these knobs: a parameter name (both directions), NAME+ / NAME-, or "
              "delay, cutoff, encoder, noise, friction, dac, rate, tap; =LIMIT sets the "
              "search end (e.g. B_c+=4, delay=80). Repeatable; default all.")

_EXECUTOR_HELP = ("Where the atlas runs: local (here, every point of an iteration in one "
                  "batched call) | processes:N | dask:ADDRESS | dask:local[:N] | "
                  "slurm:local | slurm:partition=P,time=MIN,mem=GB,cpus=C (units: per "
                  "controller, its parameter and its imperfection searches, its joint "
                  "worst case and its largest tap). Same files on every one; see "
                  "docs/scale-out.md.")


def atlas_cmd(
    controller: Annotated[list[str] | None, typer.Option("--controller",
                                                         help=_CONTROLLER_HELP)] = None,
    preset: Annotated[str, typer.Option(
        help="Virtual-lab preset or TOML file the imperfections start from.")
    ] = "quanser-ip02",
    uncertainty: Annotated[Path | None, typer.Option(
        help="Plausible-uncertainty TOML (default: the shipped table).")] = None,
    level: Annotated[float, typer.Option(help="Broken: success below this, in (0, 1).")
                     ] = 0.5,
    runs: Annotated[int, typer.Option(help="Runs per bisection point.")] = 64,
    success: Annotated[str, typer.Option(
        help="criterion (the paper's, on the evaluation's starts) | protocol (survival "
             "of the virtual-lab protocol).")] = "criterion",
    iterations: Annotated[int, typer.Option(help="Bisection steps per knob.")] = 8,
    seed: Annotated[int, typer.Option(help="Seed of the starts and noise.")] = 0,
    knob: Annotated[list[str] | None, typer.Option("--knob", help=_KNOB_HELP)] = None,
    joint: Annotated[bool, typer.Option(help="Search the joint worst case.")] = True,
    tap: Annotated[bool, typer.Option(help="Find the largest survivable tap.")] = True,
    params: ParamsOption = None,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("atlas"),
    progress: Annotated[bool, typer.Option(help="Progress bars on stderr.")] = True,
    executor: Annotated[str, typer.Option(help=_EXECUTOR_HELP)] = "local",
    safety_filter: SafetyFilterOption = False,
) -> None:
    """The mismatch atlas: per controller and knob, the smallest change that breaks it.

    Writes atlas.csv, atlas.md, atlas.json and tornado charts into --out.
    """
    from pendulab._internal.executor import open_executor, parse_executor
    from pendulab._internal.lock import RunLock
    from pendulab.robustness.atlas import run_atlas
    from pendulab.robustness.atlas_report import write_atlas
    from pendulab.robustness.knobs import select_knobs
    from pendulab.robustness.uncertainty import load_uncertainty
    from pendulab.virtual_lab.config import load_config

    spec = parse_executor(executor)
    if not controller:
        raise PendulabError("--controller: give at least one controller (e.g. --controller "
                            "lqr --controller lab.json)")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    cfg = load_config(preset, "--preset", "")
    select_knobs(cfg, knob)                       # all input checked before any run
    unc = load_uncertainty(uncertainty)
    p = None if params is None else load_params(params)
    loop = LoopLimits.of_lab(cfg, p)
    ctrls = named_controllers(list(controller), "lab", p, "--controller", loop)
    if safety_filter:
        ctrls = with_safety_filter(ctrls, "lab", p, loop)
    with RunLock(out, "atlas"):  # before the workers: a refused run starts nothing
        with open_executor(spec, log_dir=out / "submitit") as ex:
            atlas = run_atlas(ctrls, cfg, p, level=level, runs=runs, success=success,
                              iterations=iterations, seed=seed, uncertainty=unc, knobs=knob,
                              joint=joint, tap=tap, progress=progress, executor=ex)
        written = write_atlas(atlas, out)
    _summary(atlas)
    typer.echo(f"wrote {len(written)} files into {out} (atlas.md, atlas.csv, ...)")


def _summary(atlas) -> None:
    """What breaks at plausible size and the largest taps, each with its criterion."""
    from pendulab.robustness.atlas_report import criterion_label, tap_bracket

    broken = [f"{r.controller} {r.knob.label}" for r in atlas.rows if r.breaks_at_plausible]
    typer.echo(f"breaks at plausible size ({criterion_label(atlas)}): "
               f"{', '.join(broken) or 'none'}")
    if atlas.taps:
        typer.echo("largest tap every protocol run survives (watchdog): " + "; ".join(
            f"{t.controller} {tap_bracket(t.angle_deg, t.broken_deg)} deg"
            for t in atlas.taps))
