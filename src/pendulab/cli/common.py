"""What the commands share: reading ``--params``, ``--controller`` and number lists.

Every function raises :class:`~pendulab.errors.PendulabError` on bad input; the entry
point (:func:`pendulab.cli`) prints it as one line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab._internal.validate import parse_floats
from pendulab.errors import PendulabError

__all__ = [
    "EXECUTOR_HELP",
    "ExecutorOption",
    "LiveOption",
    "LiveToOption",
    "LoopLimits",
    "ParamsOption",
    "SafetyFilterOption",
    "check_recorded_plant",
    "live_sink",
    "load_params",
    "named_controllers",
    "parse_floats",
    "resolve_controller",
    "with_safety_filter",
]

ParamsOption = Annotated[Path | None, typer.Option("--params", help="TOML parameter file "
                                                    "(default: the paper's table).")]
#: ``--executor``'s help: where a command's independent units run (docs/scale-out.md).
EXECUTOR_HELP = ("Where the independent units run: local (here, in order) | processes:N | "
                 "dask:ADDRESS | dask:local[:N] | slurm:local | "
                 "slurm:partition=P,time=MIN,mem=GB,cpus=C,file=F.toml. The same result on "
                 "every one. See docs/scale-out.md.")
ExecutorOption = Annotated[str, typer.Option("--executor", help=EXECUTOR_HELP)]
#: ``--safety-filter`` of the commands that run a controller in a loop.
SafetyFilterOption = Annotated[bool, typer.Option("--safety-filter", help=(
    "The controller(s) behind the predictive safety filter that keeps the cart inside the "
    "track (docs/mpc.md), at the loop's rate and inside its watchdog, named NAME+filter; "
    "its interventions are logged (V_policy) and counted."))]

LiveOption = Annotated[bool, typer.Option("--live", help=(
    "Stream x, alpha, V, the velocity estimates, the watchdog margins and the loop's timing "
    "to the Rerun viewer while the run goes on (the live extra; docs/telemetry.md); the "
    "loop never waits for it."))]
LiveToOption = Annotated[str, typer.Option("--live-to", help=(
    "Where --live streams: spawn (start the native viewer), a viewer's URL "
    "(rerun+http://HOST:PORT/proxy) or FILE.rrd (a recording to open later with rerun "
    "FILE.rrd)."))]


def live_sink(live: bool, live_to: str) -> str | None:
    """``--live``/``--live-to`` as the sink to stream to (None: no live view), checked."""
    from pendulab.telemetry import parse_sink, require_rerun

    if not live:
        if live_to != "spawn":
            raise PendulabError("--live-to: only with --live")
        return None
    sink = parse_sink(live_to)
    require_rerun("--live")
    return sink


def load_params(path: Path | None):
    """The parameter file's values, or the paper's table when ``path`` is None."""
    from pendulab.params import Params

    return Params() if path is None else Params.from_toml(path)


def resolve_controller(spec: str, model: Any, p: Any, loop: LoopLimits | None = None):
    """``--controller``: ``lqr`` or ``mpc`` (designed on ``model`` with parameters ``p``;
    the MPC at ``loop``'s period inside its watchdog, default the IP02's 500 Hz and
    0.3 m, 20 deg), ``swingup`` (the energy swing-up, its catch the LQR of ``model``, its
    energy read ``loop.velocity_lag`` late; docs/swingup.md), ``zero``,
    ``constant:VOLTS`` or a policy file."""
    from pendulab import lqr
    from pendulab.controllers import load_controller

    if spec == "lqr":
        return lqr.design(model, p)
    if spec == "mpc":
        from pendulab import mpc

        loop = loop or LoopLimits()
        return mpc.design_for_loop(model, p, loop.period, loop.x_limit, loop.alpha_limit)
    if spec == "swingup":
        from pendulab.swingup import energy_swingup

        lag = 0.0 if loop is None else loop.velocity_lag
        return energy_swingup(p, balance=lqr.design(model, p), velocity_lag=lag)
    controller = load_controller(spec)
    check_recorded_plant(spec, controller, p)
    return controller


@dataclass(frozen=True)
class LoopLimits:
    """The loop a constrained controller (``mpc``, ``--safety-filter``) is designed for:
    its period (s) and the watchdog's limits (m, rad); the soft limits sit inside them
    (:func:`pendulab.mpc.soft_limits`)."""

    period: float = 0.002
    x_limit: float = 0.3
    alpha_limit: float = math.radians(20.0)
    #: How late the loop's velocity estimates are (s; the swing-up reads energy from them)
    velocity_lag: float = 0.0

    @classmethod
    def of_lab(cls, cfg: Any, p: Any = None) -> LoopLimits:
        """A virtual-lab configuration's loop: its period, its watchdog and its velocity
        estimates' lag."""
        return cls(cfg.period, cfg.safety.x_limit, cfg.safety.alpha_limit,
                   cfg.velocity_lag(p))


def with_safety_filter(controllers: dict[str, Any], model: Any, p: Any, loop: LoopLimits
                       ) -> dict[str, Any]:
    """``--safety-filter``: every controller behind the predictive safety filter
    (:func:`pendulab.virtual_lab.taps.loop_safety_filter`), named ``NAME+filter``."""
    from pendulab.virtual_lab.taps import loop_safety_filter

    return {f"{name}+filter": loop_safety_filter(c, p, loop.period, loop.x_limit,
                                                 loop.alpha_limit, model)
            for name, c in controllers.items()}


def check_recorded_plant(spec: str, controller: Any, p: Any) -> None:
    """Warn, in one line, where a policy file records a plant (its training's parameters,
    ``metadata.params``: the changes from the paper's table) other than the one this
    command runs on (``--params``; none: the table)."""
    from pendulab.errors import warn
    from pendulab.params import NAMES, changed_params

    recorded = (getattr(controller, "metadata", None) or {}).get("params")
    if not isinstance(recorded, dict):
        return
    try:
        theirs = changed_params(recorded)
    except (TypeError, ValueError):
        return
    ours = {} if p is None else changed_params({n: getattr(p, n) for n in NAMES})
    if theirs != ours:
        shown = ", ".join(f"{k}={v:g}" for k, v in theirs.items()) or "the paper's table"
        here = "the paper's table" if not ours else "--params"
        warn(f"{spec}: trained on another plant ({shown}) than this command's ({here}); "
             f"give --params with the file it was trained on to judge it there")


def named_controllers(specs: list[str], model: Any, p: Any, flag: str = "--controller",
                      loop: LoopLimits | None = None) -> dict[str, Any]:
    """Several ``--controller`` specs -> ``{name: Policy}``, in order. A name is the
    file's stem, ``folder-stem`` where stems collide, else the spec itself; a spec given
    twice is one line."""
    if len(set(specs)) != len(specs):
        dup = next(s for s in specs if specs.count(s) > 1)
        from pendulab.errors import PendulabError

        raise PendulabError(f"{flag} {dup}: given twice; give each controller once")
    stems = [Path(s).stem if s.endswith(".json") else s for s in specs]
    longer = [f"{Path(s).parent.name}-{Path(s).stem}" if s.endswith(".json") else s
              for s in specs]
    names = [stem if stems.count(stem) == 1 else (long if longer.count(long) == 1 else spec)
             for spec, stem, long in zip(specs, stems, longer, strict=True)]
    return {name: resolve_controller(spec, model, p, loop)
            for spec, name in zip(specs, names, strict=True)}
