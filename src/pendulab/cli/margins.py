"""``pendulab margins``: linear stability margins of controllers at upright.

:func:`margins_cmd` parses the options, loads the controllers and the virtual-lab preset
and calls :func:`pendulab.robustness.margins_study.controller_margins` and
:func:`pendulab.robustness.margins_report.write_margins`, so the API and the command give
the same numbers. Bad options are one :class:`~pendulab.errors.PendulabError` line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ParamsOption, load_params, named_controllers
from pendulab.errors import PendulabError

__all__ = ["margins_cmd"]

_CONTROLLER_HELP = ("Controller: a policy file (pendulab.policy/1), lqr (designed on --model "
                    "with --params), zero or constant:VOLTS; repeat for several.")


def margins_cmd(
    controller: Annotated[list[str] | None, typer.Option("--controller",
                                                         help=_CONTROLLER_HELP)] = None,
    model: Annotated[str, typer.Option(help="Plant model linearized at upright "
                                            "(see `pendulab models`).")] = "lab",
    params: ParamsOption = None,
    discrete: Annotated[bool, typer.Option(
        "--discrete", help="Also the sampled loop at the control period (ZOH).")] = False,
    rate: Annotated[float | None, typer.Option(
        help="Control rate [Hz] of the discrete loops (default: the preset's).")] = None,
    delay: Annotated[int | None, typer.Option(
        help="Extra delay samples at the plant input: adds a discrete loop with them.")
                     ] = None,
    velocity_filter: Annotated[bool, typer.Option(
        "--filter", help="Adds (or puts into the --delay loop) the rig's velocity filter "
                         "with the preset's cut-off, damping and method.")] = False,
    preset: Annotated[str, typer.Option(
        help="ideal | quanser-ip02 | a TOML file: the rate and filter settings.")
                      ] = "quanser-ip02",
    plant: Annotated[str, typer.Option(
        help="Discrete plant: zoh (exact ZOH of the linearization) | lab (the preset's "
             "integrator over one period).")] = "zoh",
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("margins"),
    plots: Annotated[bool, typer.Option(help="Draw the Bode/Nyquist figures.")] = True,
) -> None:
    """Gain (lower and upper), phase, delay and disk margins of each controller's loop
    broken at the plant input, continuous and sampled (docs/robustness.md).

    Writes margins.json, margins.csv (one row per controller and loop variant),
    margins.md and a Bode/Nyquist PNG per row into --out, and prints a short table.
    """
    from pendulab.models import get_model
    from pendulab.robustness.margins_report import table_lines, write_margins
    from pendulab.robustness.margins_study import controller_margins
    from pendulab.virtual_lab.config import load_config

    if not controller:
        raise PendulabError("--controller: give at least one controller (e.g. --controller "
                            "lqr --controller lab.json)")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    f = get_model(model)
    cfg = load_config(preset, "--preset", "")
    p = None if params is None else load_params(params)
    ctrls = named_controllers(list(controller), f.name, p)
    results = controller_margins(ctrls, f.name, p, cfg, discrete=discrete, rate=rate,
                                 delay=delay, velocity_filter=velocity_filter, plant=plant)
    meta = {"model": f.name, "params": str(params) if params else "the paper's table",
            "preset": cfg.name, "rate_hz": rate if rate is not None else cfg.loop.rate,
            "plant": plant, "filter": velocity_filter, "delay": delay}
    written = write_margins(results, out, meta, plots=plots)
    for line in table_lines(results):
        typer.echo(line)
    typer.echo(f"wrote {len(written)} files into {out} (margins.md, margins.csv, ...)")
