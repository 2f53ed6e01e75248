"""Stage ``transfer``: training that transfers. The study's recipes (the paper's, the
robust one, the LQR, ...) trained on the lab model and judged on the rig's protocol by
:func:`pendulab.compare.compare` (its quick settings unless ``transfer_quick`` is off):
the +/-14 deg tap protocol in both calibrations, the largest survivable tap beside the
tap bound, cross-evaluation and margins, aggregated over seeds (IQM, bootstrap
intervals, probability of improvement).

On the study's nominal plant, as every other stage: the comparison is given its
changes from the paper's table (:attr:`pendulab.compare.CompareConfig.params`), so its
recipes train, its rig is drawn and its bound is computed around it. The plant is part
of the stage's inputs (another plant redoes it; on the paper's table the key is the one
it always had) and its result records it (``params``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pendulab.compare import CompareConfig, compare
from pendulab.study.stage import Stage, StageContext, finite_or_none
from pendulab.study.stages.common import plant_changes, plant_inputs
from pendulab.virtual_lab import config as VC

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["METRICS", "STAGE", "recipes_of", "run_transfer", "seeds_of"]

#: The aggregated metrics the report shows, per recipe (IQM over seeds, interval).
METRICS = ("reached_threshold", "train_wall_s", "eval_lab", "eval_lti", "energy_survived",
           "energy_recovery_ccw_s", "energy_recovery_cw_s", "energy_largest_tap_deg",
           "closed_survived", "closed_largest_tap_deg", "margin_disk", "interventions_free",
           "interventions_energy")


def recipes_of(c: StudyConfig) -> tuple[str, ...]:
    """``transfer_recipes`` (comma-separated) as a tuple."""
    return tuple(r.strip() for r in c.transfer_recipes.split(",") if r.strip())


def seeds_of(c: StudyConfig) -> tuple[int, ...]:
    """The study's seeds the comparison trains: the first ``transfer_seeds`` (0: all)."""
    return tuple(c.seeds[:c.transfer_seeds] if c.transfer_seeds else c.seeds)


def _inputs(c: StudyConfig) -> dict[str, Any]:
    return {"recipes": list(recipes_of(c)), "seeds": list(seeds_of(c)),
            "quick": c.transfer_quick, "preset": VC.load_config("quanser-ip02").to_dict()
            } | plant_inputs(c)


def _num(x: Any) -> float | None:
    return None if x is None else finite_or_none(x)


def _cell(entry: dict[str, Any] | None) -> dict[str, Any]:
    """One aggregate cell (over every model), finite numbers or None."""
    entry = (entry or {}).get("all") or {}
    return {k: _num(entry.get(k)) for k in ("iqm", "low", "high")} | {"n": entry.get("n", 0)}


def run_transfer(ctx: StageContext) -> dict[str, Any]:
    c = ctx.config
    cfg = CompareConfig(recipes=recipes_of(c), models=("lab",), seeds=seeds_of(c),
                        quick=c.transfer_quick, params=plant_changes(c))
    res = compare(cfg, ctx.dir / "compare", log=lambda line: ctx.log("    " + line),
                  executor=ctx.executor)
    table = res.aggregate["table"]
    per_recipe: dict[str, Any] = {}
    for recipe in res.aggregate["recipes"]:
        units = [u for u in res.units if u["recipe"] == recipe]
        full = sum(1 for u in units if (u["metrics"].get("energy_survived") or 0) >= 1.0)
        per_recipe[recipe] = {
            "units": len(units), "survived_all_energy": full,
            # per unit (a goal holds per controller, not for an average of them)
            "interventions_free_units": [_num(u["metrics"].get("interventions_free"))
                                         for u in units],
            **{m: _cell(table[recipe].get(m)) for m in METRICS}}
    poi = res.aggregate["poi"].get("energy_survived", {}).get("robust > paper")
    bound = res.bound
    return {
        "recipes": list(res.aggregate["recipes"]), "quick": c.transfer_quick,
        "seeds": list(seeds_of(c)), "per_recipe": per_recipe, "skipped": res.skipped,
        "poi_robust_over_paper": None if poi is None else {
            k: _num(poi.get(k)) for k in ("p", "low", "high")},
        "bound": {"available": bool(bound.get("available")),
                  **{k: _num(bound.get(k)) for k in ("bound_energy_deg", "bound_closed_deg",
                                                      "bound_travel_m")}},
        "figures": {name: ctx.rel(ctx.dir / "compare" / f"{name}.png")
                    for name in ("taps", "aggregate", "recovery")
                    if (ctx.dir / "compare" / f"{name}.png").exists()},
        "report_md": ctx.rel(ctx.dir / "compare" / "report.md"),
        "params": plant_changes(c),     # the plant it ran on (the report checks it)
    }


STAGE = Stage("transfer", "training that transfers (recipes on the rig's protocol)",
              run_transfer, _inputs, ())
