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

from pendulab._internal.validate import check_choice
from pendulab.cli.common import (
    LiveOption,
    LiveToOption,
    LoopLimits,
    ParamsOption,
    SafetyFilterOption,
    live_sink,
    load_params,
    resolve_controller,
    with_safety_filter,
)
from pendulab.errors import PendulabError

__all__ = ["rig_cmd"]

_REVEAL_HELP = ("With a hidden virtual board (virtual:unknown:SEED): write its truth into "
                "--out (board.toml, the rig in full; truth.toml, its parameters).")
_MOUNTING_HELP = ("With --excite: hanging (the cart position-controlled, the pendulum "
                  "free) | upright (added to --policy's voltage).")
_EXCITE_HELP = ("chirp | prbs | steps | free-swing: instead of balancing, an identification "
                "experiment (as pendulab lab --excite: the same signal and, on a virtual "
                "board, the same log); hanging, the cart's watchdog and the clamp hold and "
                "the pendulum's is off.")

_BOARD_HELP = ("virtual:PRESET (virtual:quanser-ip02, virtual:ideal, virtual:unknown:SEED "
               "(a hidden rig) or virtual:lab.toml: the virtual lab's true plant, waiting "
               "for the loop), virtual-rt:PRESET (the same plant on the wall clock in a "
               "process of its own: the rehearsal of a real board's timing) or "
               "BOARD:ID of a Quanser board (q2_usb:0, q8_usb:0, ...; needs "
               "quanser.hardware from the Quanser SDK / QUARC).")


_REALTIME_HELP = ("Process hygiene that needs a permission: affinity (the loop on one core), "
                  "fifo (SCHED_FIFO), mlock (memory locked), comma-separated, or all (a "
                  "virtual-rt board's process takes them too: another core, one priority "
                  "above); each reported in rig.json, applied or refused. Read docs/rig.md's "
                  "hazard before fifo.")


def rig_cmd(
    board: Annotated[str, typer.Option("--board", help=_BOARD_HELP)],
    out: Annotated[Path, typer.Option("--out", help="Folder for rig.csv (pendulab.log/1) "
                                                    "and rig.json.")],
    policy: Annotated[str, typer.Option("--policy", help="A policy file (pendulab.policy/1), "
                                        "lqr (designed on the lab model with --params), "
                                        "mpc, swingup (with --start hanging), zero or "
                                        "constant:VOLTS.")] = "lqr",
    duration: Annotated[float | None, typer.Option(
        "--duration", help="Seconds of balancing after engagement (40; with --excite the "
                           "experiment's: 30 for chirp, 20 for the others).")] = None,
    rig: Annotated[Path | None, typer.Option("--rig", help="Rig file (TOML: channels, "
                                             "encoders, amplifier, limits; docs/rig.md). "
                                             "Default: the IP02 of docs/rig.md.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Read the sensors and compute, "
                                          "but write 0 V.")] = False,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Virtual board: the lab "
                                      "protocol's seed (its run 1's draws).")] = 0,
    params: ParamsOption = None,
    taps: Annotated[str | None, typer.Option("--taps", help=_TAPS_HELP)] = None,
    keys: Annotated[bool, typer.Option(
        "--keys/--no-keys", help="Mark the log (mark = 2) when Enter is pressed, on a "
                                 "terminal.")] = True,
    reveal: Annotated[bool, typer.Option("--reveal", help=_REVEAL_HELP)] = False,
    excite: Annotated[str | None, typer.Option("--excite", help=_EXCITE_HELP)] = None,
    mounting: Annotated[str, typer.Option("--mounting", help=_MOUNTING_HELP)] = "hanging",
    amplitude: Annotated[float | None, typer.Option(
        "--amplitude", help="With --excite: as for pendulab lab --excite.")] = None,
    realtime: Annotated[str | None, typer.Option("--realtime", help=_REALTIME_HELP)] = None,
    safety_filter: SafetyFilterOption = False,
    live: LiveOption = False,
    live_to: LiveToOption = "spawn",
    start: Annotated[str, typer.Option("--start", help=_START_HELP)] = "upright",
    reswing: Annotated[bool, typer.Option("--reswing", help=_RESWING_HELP)] = False,
) -> None:
    """Run a controller on the rig, 0 V on every way out; logs rig.csv as it runs. With
    --excite, an identification experiment (the log for pendulab identify)."""
    from pendulab.rig.config import load_rig
    from pendulab.rig.loop import run_rig
    from pendulab.virtual_lab.config import parse_taps

    sink = live_sink(live, live_to)
    rig_cfg = load_rig(rig)
    p = load_params(params)
    schedule = None if taps is None else parse_taps(taps)
    _check_start(start, reswing, excite)
    controller = _controller(policy, p, rig_cfg, safety_filter)
    backend, controller, duration, excitation = _open(
        board, rig_cfg, controller, duration, seed, p, schedule, excite, mounting, amplitude,
        realtime, start)
    times = _tap_times(backend, board, schedule, reveal)
    result = run_rig(controller, backend, rig_cfg, out, duration=duration, dry_run=dry_run,
                     notes="" if excite and mounting == "hanging" else f"controller {policy}",
                     taps=times, keys=keys, excitation=excitation, realtime=realtime,
                     live=sink, start=start, reswing=reswing)
    if reveal:
        _reveal(backend, out)
    typer.echo(_summary(backend, result))
    if result.reason in ("interrupted", "terminated"):
        raise typer.Exit(130)


_TAPS_HELP = ("Taps TIME:ANGLE<deg|rad> after engagement, comma-separated (e.g. "
              "10:+14deg,20:-14deg): on a virtual board they land on the plant as in "
              "pendulab lab (energy-sized); on a real board they are announced for the "
              "operator to tap. Both mark the log's mark column.")
_START_HELP = ("upright (engaged once the pendulum is raised to within engage_angle) | "
               "hanging (a swing-up, e.g. --policy swingup: engaged at once, the cart's "
               "watchdog only while it swings, the balance watchdog once it has been "
               "within alpha_limit for 1 s; docs/swingup.md).")
_RESWING_HELP = ("With --start hanging: never arm the balance watchdog, so that a "
                 "pendulum that falls is swung up again (the cart's watchdog stays).")
#: What the operator does before a swing-up on a real board.
HANGING_HINT = ("let the pendulum hang at rest and keep clear of the track: the swing-up "
                "drives the cart at up to the voltage limit from the first sample")


def _check_start(start: str, reswing: bool, excite: str | None) -> None:
    """``--start`` and ``--reswing``, and what they do not go with."""
    check_choice("", "--start", start, ("upright", "hanging"))
    if start == "hanging" and excite is not None:
        raise PendulabError("--start hanging: not with --excite (an experiment has its own "
                            "--mounting)")
    if reswing and start != "hanging":
        raise PendulabError("--reswing: only with --start hanging (a swing-up)")


def _controller(policy: str, p, rig_cfg, safety_filter: bool):
    """``--policy`` (an ``mpc`` at the rig's rate inside its watchdog), behind the safety
    filter with ``--safety-filter``."""
    loop = LoopLimits(rig_cfg.period, rig_cfg.x_limit, rig_cfg.alpha_limit,
                      rig_cfg.velocity_lag(p))
    controller = resolve_controller(policy, "lab", p, loop)
    if safety_filter:
        (controller,) = with_safety_filter({policy: controller}, "lab", p, loop).values()
    return controller


def _tap_times(backend, board: str, schedule, reveal: bool) -> list[float]:
    """The taps that happen (those given, else a virtual preset's own), once ``--reveal``
    is known to have a hidden board to reveal."""
    if reveal and not getattr(getattr(backend, "config", None), "hidden", False):
        raise PendulabError(f"--reveal: only with a hidden virtual board "
                            f"(--board virtual:unknown:SEED), not {board}")
    return [t.time for t in (schedule if schedule is not None
                             else getattr(backend, "taps", ()))]


def _summary(backend, result) -> str:
    """The run in one line: how it ended, the log, and the timing that matters on this
    board (a clocked one: the samples read late, against ``max_hold``)."""
    engaged = ("never engaged" if result.engaged_at is None
               else f"engaged at {result.engaged_at:.3f} s")
    if result.caught_at is not None:
        engaged += f", caught (balance watchdog armed) at {result.caught_at:.2f} s"
    timing = (f"late samples {result.late} (at worst {result.behind_max} periods behind; "
              f"max_hold {result.max_hold})" if backend.realtime
              else f"missed deadlines {result.missed}")
    return (f"{backend.name}: {result.reason} after {result.duration:.3f} s ({engaged}); "
            f"{result.rows} rows in {result.log}; {timing}")


def _open(board, rig_cfg, controller, duration, seed, p, schedule, excite, mounting,
          amplitude, realtime=None, start="upright"):
    """``(backend, controller, duration, excitation)``: the board, and with ``--excite``
    the experiment planned as ``pendulab lab --excite`` plans it
    (:func:`pendulab.virtual_lab.excite.plan_experiment`; on a virtual board its start is
    the plant's, so the log equals the lab's)."""
    from pendulab.rig.backend import VIRTUAL, open_backend, parse_board

    if excite is None:
        duration = 40.0 if duration is None else duration
        kind, rest = parse_board(board)
        preset = None
        if start == "hanging" and kind in VIRTUAL:
            from pendulab.virtual_lab.config import load_config

            # the virtual plant starts hanging, as pendulab lab --start hanging draws it
            preset = load_config(rest, "--board virtual:PRESET", "rig").replace(
                "--start", protocol={"start": "hanging"})
        elif start == "hanging":
            typer.echo(f"pendulab rig: {HANGING_HINT}", err=True)
        return (open_backend(board, rig_cfg, duration=duration, seed=seed, params=p,
                             taps=schedule, realtime=realtime, preset=preset), controller,
                duration, None)
    from pendulab.rig.experiment import RELEASE_HINT, open_experiment

    if schedule is not None:
        raise PendulabError("--taps: not with --excite (an experiment runs one signal, "
                            "without taps)")
    opened = open_experiment(board, rig_cfg, excite, mounting=mounting, amplitude=amplitude,
                             duration=duration, seed=seed, params=p, controller=controller,
                             realtime=realtime)
    if parse_board(board)[0] not in VIRTUAL and excite == "free-swing" and mounting == "hanging":
        typer.echo(f"pendulab rig: {RELEASE_HINT}", err=True)
    return opened


def _reveal(backend, out: Path) -> None:
    """A hidden virtual board's truth: ``board.toml`` (the rig in full) and
    ``truth.toml`` (its parameters, as ``--params`` reads them)."""
    from pendulab.params import Params

    backend.config.to_toml(out / "board.toml", reveal=True)
    Params(**{k: float(v) for k, v in backend.true_params.as_dict().items()}).to_toml(
        out / "truth.toml")
    typer.echo(f"revealed: {out / 'board.toml'}, {out / 'truth.toml'}")
