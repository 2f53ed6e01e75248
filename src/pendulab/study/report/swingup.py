"""The report's *Swing-up* section: the energy swing-up from hanging on issue 29's
protocol (the ``swingup`` stage) and the trained swing-up's seeds, each sentence computed
from its numbers."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pendulab.study.report.plant import stage_plant_note
from pendulab.study.report.values import count, num, table
from pendulab.swingup.protocol import BY_S, HOLD_DEG, HOLD_S, UP_DEG, X_TRACK

__all__ = ["TARGET", "section_swingup"]

Results = Mapping[str, Any]

#: Issue 29's target for the energy swing-up: the share of runs that succeed.
TARGET = 0.99


def _row(name: str, s: Mapping[str, Any]) -> list[str]:
    return [name, count(s["succeeded"], s["runs"]),
            f"{num(s['t_up_median'], '.2f')} / {num(s['t_up_max'], '.2f')} s",
            f"{num(s['x_max'], '.3f')} m"]


def section_swingup(results: Results) -> list[str]:
    """The swing-up from hanging: exact state on the nominal plant and the plausible
    box's corners, through the virtual lab's loop, and a knock-over swung up again."""
    md = ["## Swing-up\n"]
    su = results.get("swingup")
    if not su:
        return [*md, "The swing-up stage did not run.\n"]
    nom, cor, lab, knock = su["nominal"], su["corners"], su["lab"], su["knock"]
    md.append(
        "The energy swing-up with its LQR catch (docs/swingup.md), designed on this "
        "study's plant, from hanging at rest with small perturbations. A run succeeds when "
        f"the pendulum is within {UP_DEG:g} deg of upright within {BY_S:g} s, stays within "
        f"{HOLD_DEG:g} deg from then on (at least {HOLD_S:g} s) and the cart stays within "
        f"{X_TRACK:g} m throughout; in the virtual lab also when the lab did not stop the "
        "run (its cart watchdog, the track). Cells: runs succeeded (95 % Clopper-Pearson "
        "interval).\n" + stage_plant_note(results, "swingup"))
    md.append(table(["case", "succeeded", "time to upright, median / max", "largest |x|"], [
        _row("exact state, nominal plant", nom),
        _row(f"exact state, {cor['corners']} corners of the plausible box x {cor['per']}",
             cor),
        _row(f"virtual lab ({lab['preset']}), from hanging", lab)]))
    verdict = ("reaches" if nom["rate"] >= TARGET and cor["rate"] >= TARGET
               else "falls short of")
    md.append(
        f"Issue 29's target is at least {100 * TARGET:g} % of the runs on the nominal plant "
        f"and over the corners; the energy law {verdict} it in this run: "
        f"{100 * nom['rate']:.1f} % nominal (95 % CI from {100 * nom['low']:.1f} %), "
        f"{100 * cor['rate']:.1f} % over the corners (from {100 * cor['low']:.1f} %; "
        f"{cor['corners_failing']} of {cor['corners']} corners with a failure). Through "
        f"the loop (the velocity filter's {1e3 * lab['velocity_lag_s']:.1f} ms lag read "
        f"into the energy) {100 * lab['rate']:.1f} %.\n")
    md.append(
        f"A {knock['tap']} tap (energy-sized) after the swing-up knocks the balanced "
        f"pendulum over in the virtual lab: {knock['falls']} falls, {knock['recoveries']} "
        f"swung up again, {knock['balanced']} of {knock['runs']} runs balanced at the end.\n")
    if knock.get("figure"):
        cap = (f"From hanging in the virtual lab, a {knock['tap']} tap at 12 s and the "
               "re-swing (angle wrapped to (-180, 180] deg).")
        md.append(f"![{cap}]({knock['figure']})\n\n*{cap}*\n")
    return md + _trained(su.get("trained"))


def _seconds(t: float | None) -> str:
    return "never up" if t is None else f"{num(t, '.2f')} s"


def _trained(tr: Mapping[str, Any] | None) -> list[str]:
    """The trained swing-up's seeds, each on the same cases."""
    md = ["### Trained swing-up\n"]
    if not tr or not tr.get("seeds"):
        return [*md, "Not trained in this configuration (`swingup_train_seeds = 0`).\n"]
    rows = [[f"seed {r['seed']}", count(r["nominal"]["succeeded"], r["nominal"]["runs"]),
             count(r["corners"]["succeeded"], r["corners"]["runs"]),
             count(r["lab"]["succeeded"], r["lab"]["runs"]),
             _seconds(r["nominal"]["t_up_median"]), f"{r['wall_time_s']:.0f} s"]
            for r in tr["rows"]]
    md.append(
        f"One policy per seed for swing-up and balance, trained by the compiled PPO "
        f"(`pendulab train-swingup`, {tr['steps']:,} steps of 10 ms per seed) on the "
        "paper's table with a plant of the plausible box drawn per episode, exact state; "
        "judged on the cases above.\n")
    md.append(table(["seed", "nominal plant", "corners", "virtual lab", "time to upright "
                     "(median)", "training time"], rows))
    md.append(
        f"Issue 29's bar for the trained swing-up is at least {100 * tr['pass_rate']:g} % "
        f"on the nominal plant for 6 of 8 seeds: here {tr['passing']} of {len(rows)} "
        f"seeds reach {100 * tr['pass_rate']:g} %.\n")
    return md
