"""``pendulab identify``: fit the model's parameters to recorded runs (docs/sysid.md).

Reads every ``--log`` (and ``--validate``) with :func:`pendulab.runlog.read_log`, runs
:func:`pendulab.sysid.run.identify` and writes
:func:`pendulab.sysid.report.write_fit`'s files. A fit that does not converge writes its
``fit.json`` and ``fit.md`` (no ``params.toml``), says so and exits with code 3.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ParamsOption, load_params
from pendulab.errors import PendulabError

__all__ = ["NOT_CONVERGED_EXIT", "identify_cmd", "parse_names"]

#: The exit code of a fit that did not converge (as ``pendulab train``'s).
NOT_CONVERGED_EXIT = 3

_FIT_HELP = ("Parameters to fit, comma-separated (paper notation, e.g. B_c,B_p,J_m; F_c "
             "adds the cart's Coulomb friction to the model), or all: every parameter of "
             "the table the logs identify, chosen by the identifiability analysis (the "
             "least certain first).")


def parse_names(text: str, flag: str) -> list[str]:
    """``B_c,B_p`` -> names (checked against the parameter table by the fit)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise PendulabError(f"{flag}: give one or more parameter names, comma-separated")
    return names


def identify_cmd(
    log: Annotated[list[Path] | None, typer.Option(
        "--log", help="A recorded run (pendulab.log/1 CSV); repeat for several.")] = None,
    fit: Annotated[str, typer.Option(help=_FIT_HELP)] = "all",
    fix: Annotated[str | None, typer.Option(
        help="Parameters kept at their --params values, comma-separated.")] = None,
    model: Annotated[str, typer.Option(help="Model to fit: lab | simplified | lti.")] = "lab",
    params: ParamsOption = None,
    segment: Annotated[float | None, typer.Option(
        help="Seconds per shooting segment (default 0.5 upright, 2 hanging).")] = None,
    validate: Annotated[list[Path] | None, typer.Option(
        "--validate", help="A log not fitted, for the prediction error; repeatable.")
    ] = None,
    bootstrap: Annotated[int, typer.Option(
        help="Refits on resampled segments to check the intervals (0: none).")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the bootstrap's resampling.")] = 0,
    max_iterations: Annotated[int, typer.Option(
        help="Iterations per least-squares solve.")] = 100,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("fit"),
    plots: Annotated[bool, typer.Option(help="Draw the figures.")] = True,
    progress: Annotated[bool, typer.Option(
        "--progress/--no-progress", help="Show the solver's progress.")] = True,
) -> None:
    """Fit the model's parameters to recorded runs, with identifiability and intervals.

    Writes params.toml (for --params of every command), fit.json, fit.md and figures into
    --out.
    """
    from pendulab._internal.progress import ProgressRows
    from pendulab.runlog import read_log
    from pendulab.sysid.report import write_fit
    from pendulab.sysid.run import identify

    if not log:
        raise PendulabError("--log: give at least one recorded run (pendulab.log/1 CSV)")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    logs = [read_log(p) for p in log]
    checks = [read_log(p) for p in validate or []]
    names = "all" if fit.strip() == "all" else parse_names(fit, "--fit")
    fixed = parse_names(fix, "--fix") if fix else []
    with ProgressRows(progress, remaining=False) as rows:
        tasks: dict[str, int] = {}

        def show(stage: str, k: int, cost: float) -> None:
            if stage not in tasks:
                tasks[stage] = rows.add(stage, total=max_iterations)
            rows.update(tasks[stage], k, f"cost {cost:.6g}")

        res = identify(logs, names, fixed, load_params(params), model=model,
                       segment=segment, bootstrap=bootstrap, seed=seed, validation=checks,
                       max_iterations=max_iterations, callback=show)
    written = write_fit(res, out, plots=plots)
    _print_estimates(res)
    typer.echo(f"wrote {', '.join(p.name for p in written)} into {out}")
    if not res.converged:
        typer.echo(f"pendulab: error: identify: the fit did not converge in "
                   f"{max_iterations} iterations per solve ({res.message}); no params.toml "
                   "written (raise --max-iterations, or fit fewer parameters)", err=True)
        raise typer.Exit(NOT_CONVERGED_EXIT)


def _print_estimates(res) -> None:
    """A line per fitted parameter: the estimate, its interval (and the widened one after
    an adequacy warning), what it identifies."""
    widened = res.adequacy is not None and not res.adequacy.adequate
    for name, text, _ in res.combinations():
        i = res.names.index(name)
        lo, hi = res.interval[i]
        note = "" if text == name else f"  (identifies {text})"
        if widened:
            wlo, whi = res.interval_widened[i]
            note = f"  widened [{wlo:.6g}, {whi:.6g}]" + note
        typer.echo(f"{name:5s} = {res.value[i]:.6g}  95% [{lo:.6g}, {hi:.6g}]{note}")
