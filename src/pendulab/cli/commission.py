"""``pendulab commission``: from a rig nobody has seen to a controller that works on it
the first time, or the reason why not (``docs/commission.md``).

:func:`commission_cmd` parses the options and calls
:func:`pendulab.commission.run.commission`, so the API and the command run the same steps.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import LiveOption, LiveToOption, ParamsOption, live_sink, load_params

__all__ = ["REFUSED_EXIT", "commission_cmd"]

#: The exit code when the certification refuses to deploy (not an error: a verdict).
REFUSED_EXIT = 3

_BOARD_HELP = ("virtual:unknown:SEED (a hidden rig), virtual:PRESET or virtual:lab.toml, "
               "or a Quanser board BOARD:ID (q2_usb:0; needs the Quanser SDK).")


_FILTER_HELP = ("Each LQR candidate also behind the safety filter designed on the fit "
                "(docs/mpc.md; it doubles the design step and changed no outcome on the "
                "benchmark).")


def _ask(question: str) -> bool:
    """The operator's go-ahead on a terminal (no terminal: no)."""
    if not sys.stdin.isatty():
        return False
    return input(question).strip().lower() in ("y", "yes")


def commission_cmd(
    board: Annotated[str, typer.Option("--board", help=_BOARD_HELP)],
    out: Annotated[Path, typer.Option("--out", help="Folder of the commissioning (a "
                                                    "folder per step, commission.html).")],
    params: ParamsOption = None,
    rig: Annotated[Path | None, typer.Option("--rig", help="Rig file (docs/rig.md); "
                                             "default: the IP02 of docs/rig.md.")] = None,
    threshold: Annotated[float, typer.Option(
        "--threshold", help="The least predicted probability of surviving the protocol "
                            "5/5 that deploys, in (0, 1].")] = 0.9,
    scenarios: Annotated[int, typer.Option(
        "--scenarios", help="Plants drawn from the fit for the certification (each runs "
                            "the 5-run protocol; at least 20).")] = 24,
    seed: Annotated[int, typer.Option("--seed", help="Seed of every draw.")] = 0,
    train: Annotated[str, typer.Option(
        "--train", help="Training recipes whose controllers, trained on the fitted plant, "
                        "join the LQR candidates (comma-separated: robust), or none.")] = "none",
    deploy: Annotated[bool, typer.Option(
        "--deploy/--no-deploy", help="Run the certified controller on the board.")] = True,
    safety_filter: Annotated[bool, typer.Option(
        "--safety-filter/--no-safety-filter", help=_FILTER_HELP)] = False,
    cutoff_hz: Annotated[float, typer.Option(
        "--cutoff-hz", help="The velocity filter's cut-off (Hz) the controller is designed, "
                            "certified and deployed with, 1 to 100 (it replaces the rig "
                            "file's [filter] cutoff_hz).")] = 60.0,
    tune: Annotated[int, typer.Option(
        "--tune", help="Evaluations of a search of the LQR's gains in the rig's loop on "
                       "design scenarios, whose result joins the candidates: 0 (off) or "
                       "10 to 10000.")] = 0,
    compensation: Annotated[float, typer.Option(
        "--compensation", help="The fraction of the fitted Coulomb friction each LQR "
                               "candidate compensates in its voltage, 0 (off) to 2 "
                               "(docs/commission.md).")] = 0.0,
    yes: Annotated[bool, typer.Option(
        "--yes", help="A real board: answer yes to every go-ahead (the operator stands by "
                      "the rig).")] = False,
    redo: Annotated[list[str] | None, typer.Option(
        "--redo", help="Redo a step even where reusable (and those after it): "
                       "experiments | identify | design | certify | deploy | report.")] = None,
    progress: Annotated[bool, typer.Option(
        "--progress/--no-progress", help="Show the steps' progress.")] = True,
    live: LiveOption = False,
    live_to: LiveToOption = "spawn",
) -> None:
    """Commission a rig: identify it, design and certify a controller on what the fit
    says, deploy it if the prediction clears the threshold, report (commission.html)."""
    from pendulab.commission.config import CommissionConfig, parse_threshold
    from pendulab.commission.run import commission
    from pendulab.rig.config import load_rig

    recipes = () if train.strip().lower() == "none" else \
        tuple(r.strip() for r in train.split(","))
    cfg = CommissionConfig(threshold=parse_threshold(threshold), scenarios=scenarios,
                           seed=seed, deploy=deploy, recipes=recipes,
                           safety_filter=safety_filter, cutoff_hz=cutoff_hz, tune=tune,
                           compensation=compensation)
    results = commission(board, out, cfg, nominal=load_params(params), rig=load_rig(rig),
                         redo=tuple(redo or ()), progress=progress,
                         ask=(lambda _q: True) if yes else _ask,
                         log=lambda line: typer.echo(line, err=True),
                         live=live_sink(live, live_to))
    _summary(results, board, out)


def _summary(results: dict, board: str, out: Path) -> None:
    """The prediction, the outcome and the report's path; the refusal's exit code."""
    cert, dep = results["certify"], results["deploy"]
    if cert["p_hat"] is not None:
        typer.echo(f"predicted P(5/5) = {cert['p_hat']:.2f} [{cert['ci95'][0]:.2f}, "
                   f"{cert['ci95'][1]:.2f}] on {cert['scenarios']} scenarios "
                   f"({cert['runs']} runs); threshold {cert['threshold']:.2f}")
    if dep["deployed"]:
        typer.echo(f"deployed on {board}: survived {dep['survived']}/{dep['runs']}"
                   + (" (first time right)" if dep["first_time_right"] else ""))
    else:
        typer.echo(f"not deployed: {dep['why']}")
    typer.echo(f"report: {out / results['report']['report']}")
    if not dep["deployed"] and cert["reasons"]:
        raise typer.Exit(REFUSED_EXIT)
