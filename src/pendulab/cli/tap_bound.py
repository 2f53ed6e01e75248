"""``pendulab tap-bound``: what any controller could survive against a tap.

:func:`tap_bound_cmd` solves the four problems of :mod:`pendulab.robustness.tap_bound`
(trajectory optimisation over admissible voltages, nominal lab model, the preset's
watchdog and voltage limit) and writes the numbers (``bound.json``), a short table
(``bound.md``) and the extremal trajectories (``bound.png``,
:func:`pendulab.robustness.tap_lqr.plot_tap_trajectory`) into ``--out``, atomically.
The same numbers as the API (``docs/robustness.md``, "The tap bound"). Bad options are
one :class:`~pendulab.errors.PendulabError` line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab.errors import PendulabError

__all__ = ["tap_bound_cmd"]

#: ``--quick``: 20 ms periods and a 2.5 s horizon, about five times faster, the answers
#: within 1 % of the default discretisation's (tests, a first look).
QUICK = {"control_period": 0.02, "h": 0.002, "horizon": 2.5, "iterations": 60}


def _entry(r, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """One trajectory's numbers for bound.json."""
    import math

    t_peak = float(r.t[r.peak_index])
    return {"value": r.value, "linear_value": None if math.isnan(r.linear_value)
            else r.linear_value, "kick_rad_s": r.kick, "recovered": r.recovered,
            "peak_x_m": r.peak_x, "peak_alpha_deg": math.degrees(r.peak_alpha),
            "peak_time_s": t_peak, "total_variation_V": r.total_variation,
            "violation": r.violation, "defect": r.defect, "iterations": r.iterations,
            **(extra or {})}


def _markdown(doc: dict[str, Any]) -> str:
    s, e, c = doc["settings"], doc["energy"], doc["closed_loop"]
    kick, trav, dfl, cl = (e["largest_kick"], e["min_travel"], c["largest_deflection"],
                           c["min_travel"])
    theta = c["angle_deg"]
    yes = "yes" if c["survivable"] else "no"
    lines = [
        "# The tap bound: what any controller could survive", "",
        f"Any voltage sequence |V| <= {s['voltage_limit']:g} V held over "
        f"{1000 * s['control_period']:g} ms, nominal `{s['model']}` model, upright at rest "
        f"when the tap adds alpha_dot = kick; recovered: |x| <= {s['x_limit']:g} m, "
        f"|alpha| <= {s['alpha_limit_deg']:.3g} deg, at rest upright at {s['horizon']:g} s. "
        "Closed-loop deflections are the tap's own swing: alpha rises monotonically to "
        f"the peak within {s['window']:g} s.", "",
        "| problem | answer | kick (rad/s) | peak \\|x\\| (m) | recovered |",
        "|---|---|---|---|---|",
        f"| largest survivable kick (energy) | {kick['value']:.4g} rad/s = "
        f"{e['energy_deg']:.3g} deg energy-equivalent | {kick['kick_rad_s']:.4g} | "
        f"{kick['peak_x_m']:.4g} | {kick['recovered']} |",
        f"| least travel, energy {theta:g} deg tap | {trav['value']:.4g} m | "
        f"{trav['kick_rad_s']:.4g} | {trav['peak_x_m']:.4g} | {trav['recovered']} |",
        f"| largest recoverable deflection (closed loop) | {dfl['value_deg']:.4g} deg "
        f"(peak at {dfl['peak_time_s']:.3g} s) | {dfl['kick_rad_s']:.4g} | "
        f"{dfl['peak_x_m']:.4g} | {dfl['recovered']} |",
        f"| least travel, closed-loop {theta:g} deg tap | {cl['value']:.4g} m "
        f"(peak at {cl['peak_time_s']:.3g} s) | {cl['kick_rad_s']:.4g} | "
        f"{cl['peak_x_m']:.4g} | {cl['recovered']} |", "",
        f"Can any controller survive a closed-loop-calibrated {theta:g} deg tap inside the "
        f"{s['x_limit']:g} m watchdog at +/-{s['voltage_limit']:g} V? **{yes}** (least "
        f"travel {cl['value']:.4g} m, recovered: {cl['recovered']}). Energy calibration: "
        f"no controller survives a push above {kick['value']:.4g} rad/s "
        f"({e['energy_deg']:.3g} deg). No voltage recovers even the linearised plant from "
        f"a kick above {doc['null_controllable_kick_rad_s']:.4g} rad/s.", "",
    ]
    return "\n".join(lines)


def _settings(cfg, quick: bool, horizon: float | None, theta: float, angle: str):
    """The bound's settings: the preset's watchdog and voltage, ``--quick``'s grid."""
    import math

    from pendulab.robustness.tap_bound import BoundSettings

    changes: dict[str, Any] = dict(QUICK) if quick else {}
    if horizon is not None:
        changes["horizon"] = horizon
    try:
        s = BoundSettings(x_limit=cfg.safety.x_limit, alpha_limit=cfg.safety.alpha_limit,
                          voltage_limit=cfg.actuator.voltage_limit, **changes)
    except PendulabError as err:
        raise PendulabError(str(err).replace("tap bound: horizon", "--horizon")) from None
    if not 0.0 < theta < s.alpha_limit:
        raise PendulabError(f"--angle = {angle} is out of range: allowed (0, "
                            f"{math.degrees(s.alpha_limit):.3g}) deg (the watchdog)")
    return s


def _document(s, preset: str, quick: bool, theta: float, kick, trav, dfl, cl
              ) -> dict[str, Any]:
    """bound.json's content."""
    import math

    from pendulab.robustness import tap_bound as tb

    return {
        "format": "pendulab.tap-bound/1",
        "settings": {"model": s.model, "preset": preset, "x_limit": s.x_limit,
                     "alpha_limit_deg": math.degrees(s.alpha_limit),
                     "voltage_limit": s.voltage_limit, "control_period": s.control_period,
                     "h": s.h, "horizon": s.horizon, "window": s.window,
                     "terminal_tol": s.terminal_tol, "tv_weight": s.tv_weight,
                     "quick": quick},
        "null_controllable_kick_rad_s": tb.null_controllable_kick(s),
        "energy": {"largest_kick": _entry(kick),
                   "energy_deg": math.degrees(tb.energy_angle(kick.value, s.params)),
                   "min_travel": _entry(trav, {"angle_deg": math.degrees(theta)})},
        "closed_loop": {"angle_deg": math.degrees(theta),
                        "largest_deflection": _entry(dfl, {"value_deg":
                                                           math.degrees(dfl.value)}),
                        "min_travel": _entry(cl),
                        "survivable": bool(cl.recovered and cl.value <= s.x_limit)},
    }


def tap_bound_cmd(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("tap-bound"),
    angle: Annotated[str, typer.Option(
        help="The tap's angle: 14deg, 0.24rad or 0.24 (rad).")] = "14deg",
    preset: Annotated[str, typer.Option(
        help="ideal | quanser-ip02 | a TOML file: the watchdog (x and alpha limits) and "
             "the voltage limit.")] = "quanser-ip02",
    horizon: Annotated[float | None, typer.Option(
        help="Seconds after the tap by which the pendulum is at rest upright (default 3, "
             "--quick 2.5).")] = None,
    quick: Annotated[bool, typer.Option(
        "--quick", help="Coarse discretisation (20 ms periods, 2.5 s): ~5x faster, the "
                        "answers within 1 %.")] = False,
) -> None:
    """The largest tap any controller could survive, both calibrations
    (docs/robustness.md, "The tap bound").

    Writes bound.json, bound.md and bound.png into --out and prints the answers.
    """
    import json
    import math

    from pendulab._internal.io import atomic_write_text
    from pendulab.cli.train import parse_angle
    from pendulab.robustness import tap_bound as tb
    from pendulab.robustness.tap_lqr import plot_tap_trajectory
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.sensors import tap_velocity

    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    theta = parse_angle(angle, "--angle")
    cfg = load_config(preset, "--preset", "")
    s = _settings(cfg, quick, horizon, theta, angle)
    kick = tb.largest_survivable_kick(s)
    trav = tb.min_peak_travel(tap_velocity(theta, s.params), s)
    dfl = tb.largest_recoverable_deflection(s)
    cl = tb.min_travel_for_deflection(theta, settings=s)
    doc = _document(s, cfg.name, quick, theta, kick, trav, dfl, cl)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bound.json", json.dumps(doc, indent=1) + "\n")
    atomic_write_text(out / "bound.md", _markdown(doc))
    deg = math.degrees(theta)
    plot_tap_trajectory(
        [kick, dfl, cl], out / "bound.png",
        [f"largest kick {kick.value:.3g} rad/s (energy {doc['energy']['energy_deg']:.3g} deg)",
         f"largest closed-loop deflection {math.degrees(dfl.value):.3g} deg",
         f"closed-loop {deg:g} deg: least travel {cl.value:.3g} m"])
    for line in _markdown(doc).splitlines()[6:12]:
        typer.echo(line)
    typer.echo(f"wrote bound.json, bound.md and bound.png into {out}")
