"""``pendulab rig``: run a controller on a Quanser IP02, or on the virtual lab's plant
standing in for it (``docs/rig.md``).

:func:`rig_cmd` parses the options, loads the rig file and the controller, and calls
:func:`pendulab.rig.loop.run_rig` with the backend ``--board`` names
(:func:`pendulab.rig.backend.open_backend`), so the API and the command run the same loop.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ParamsOption, load_params, resolve_controller

__all__ = ["rig_cmd"]

_BOARD_HELP = ("virtual:PRESET (virtual:quanser-ip02, virtual:ideal or virtual:lab.toml: "
               "the virtual lab's true plant) or BOARD:ID of a Quanser board (q2_usb:0, "
               "q8_usb:0, ...; needs quanser.hardware from the Quanser SDK / QUARC).")


def rig_cmd(
    board: Annotated[str, typer.Option("--board", help=_BOARD_HELP)],
    out: Annotated[Path, typer.Option("--out", help="Folder for rig.csv (pendulab.log/1) "
                                                    "and rig.json.")],
    policy: Annotated[str, typer.Option("--policy", help="A policy file (pendulab.policy/1), "
                                        "lqr (designed on the lab model with --params), "
                                        "zero or constant:VOLTS.")] = "lqr",
    duration: Annotated[float, typer.Option("--duration", help="Seconds of balancing "
                                            "after engagement.")] = 40.0,
    rig: Annotated[Path | None, typer.Option("--rig", help="Rig file (TOML: channels, "
                                             "encoders, amplifier, limits; docs/rig.md). "
                                             "Default: the IP02 of docs/rig.md.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Read the sensors and compute, "
                                          "but write 0 V.")] = False,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Virtual board: the lab "
                                      "protocol's seed (its run 1's draws).")] = 0,
    params: ParamsOption = None,
    taps: Annotated[str | None, typer.Option(
        "--taps", help="Taps TIME:ANGLE<deg|rad> after engagement, comma-separated (e.g. "
                       "10:+14deg,20:-14deg): on a virtual board they land on the plant as "
                       "in pendulab lab (energy-sized); on a real board they are announced "
                       "for the operator to tap. Both mark the log's mark column.")] = None,
    keys: Annotated[bool, typer.Option(
        "--keys/--no-keys", help="Mark the log (mark = 2) when Enter is pressed, on a "
                                 "terminal.")] = True,
) -> None:
    """Run a controller on the rig, 0 V on every way out; logs rig.csv as it runs."""
    from pendulab.rig.backend import open_backend
    from pendulab.rig.config import load_rig
    from pendulab.rig.loop import run_rig
    from pendulab.virtual_lab.config import parse_taps

    rig_cfg = load_rig(rig)
    p = load_params(params)
    schedule = None if taps is None else parse_taps(taps)
    controller = resolve_controller(policy, "lab", p)
    backend = open_backend(board, rig_cfg, duration=duration, seed=seed, params=p,
                           taps=schedule)
    # the taps that happen: those given, else a virtual preset's own
    times = [t.time for t in (schedule if schedule is not None
                              else getattr(backend, "taps", ()))]
    result = run_rig(controller, backend, rig_cfg, out, duration=duration, dry_run=dry_run,
                     notes=f"controller {policy}", taps=times, keys=keys)
    engaged = ("never engaged" if result.engaged_at is None
               else f"engaged at {result.engaged_at:.3f} s")
    typer.echo(f"{backend.name}: {result.reason} after {result.duration:.3f} s ({engaged}); "
               f"{result.rows} rows in {result.log}; missed deadlines {result.missed}")
    if result.reason in ("interrupted", "terminated"):
        raise typer.Exit(130)
