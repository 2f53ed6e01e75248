"""Stage ``robustness``: the linear margins of every trained controller on the rig's loop,
and the mismatch atlas of the first seed pair over the 12 parameters (the test of the
paper's guess that ``B_c`` and ``K_m`` explain the LTI-trained controller's failure),
both around the study's nominal plant."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab.params import NAMES
from pendulab.robustness.atlas import run_atlas
from pendulab.robustness.atlas_report import margin_factor, write_atlas
from pendulab.robustness.margins_study import controller_margins
from pendulab.stats import over_seeds
from pendulab.study.stage import Stage, StageContext, finite_or_none
from pendulab.study.stages.common import (
    TRAINED,
    need_pairs,
    plant,
    plant_changes,
    plant_inputs,
    policy,
)
from pendulab.virtual_lab import config as VC

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["STAGE", "fragility_ranks", "run_robustness"]

#: The margins the report compares, from :class:`pendulab.robustness.margins.Margins`.
MARGIN_FIELDS = ("k_low", "k_high", "pm_deg", "delay_s", "disk_alpha")


def _rob_inputs(c: StudyConfig) -> dict[str, Any]:
    return {"preset": VC.load_config(c.lab_preset).to_dict(), "runs": c.atlas_runs,
            "iterations": c.atlas_iterations} | plant_inputs(c)


def fragility_ranks(factors: dict[str, float]) -> dict[str, float]:
    """Rank of each parameter by its margin factor (1 = breaks at the smallest multiple
    of its plausible uncertainty); ties share the mean of their positions, so the
    parameters no direction of which breaks share the last places."""
    names = list(factors)
    values = np.array([factors[n] for n in names])
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(names))
    ranks[order] = np.arange(1, len(names) + 1)
    for v in set(values.tolist()):           # ties: mean position
        tie = values == v
        ranks[tie] = ranks[tie].mean()
    return {n: float(r) for n, r in zip(names, ranks, strict=True)}


def _margins(ctx: StageContext, seeds: list[int], cfg: VC.LabConfig) -> dict[str, Any]:
    """Every seed's two controllers on the rig's sampled loop (the preset's rate, delay
    and velocity filter): each margin over seeds."""
    per_seed: dict[str, Any] = {}
    for seed in seeds:
        ctrls = {name: policy(ctx, model, seed) for name, model in TRAINED.items()}
        rows = controller_margins(ctrls, "lab", plant(ctx.config), cfg, discrete=True,
                                  delay=cfg.loop.delay,
                                  velocity_filter=cfg.sensors.velocity == "filter")
        rig = [r for r in rows if r.margins.variant not in ("continuous", "discrete")]
        # "stable" tells a missing margin (none exists: inf) from an unstable loop (nan)
        per_seed[str(seed)] = {r.name: {f: finite_or_none(getattr(r.margins, f))
                                        for f in MARGIN_FIELDS} | {"stable": r.margins.stable}
                               for r in rig}
        per_seed[str(seed)]["variant"] = rig[0].margins.variant
    summary = {name: {f: over_seeds([per_seed[str(s)][name][f] for s in seeds])
                      for f in MARGIN_FIELDS} for name in TRAINED}
    return {"per_seed": per_seed, "summary": summary}


def _atlas(ctx: StageContext, seed: int, cfg: VC.LabConfig) -> dict[str, Any]:
    """The first seed pair over the 24 parameter directions (criterion success)."""
    c = ctx.config
    ctrls = {name: policy(ctx, model, seed) for name, model in TRAINED.items()}
    atlas = run_atlas(ctrls, cfg, plant(c), runs=c.atlas_runs, iterations=c.atlas_iterations,
                      knobs=list(NAMES), joint=False, tap=False, progress=ctx.progress,
                      executor=ctx.executor)
    write_atlas(atlas, ctx.dir / "atlas")
    factors: dict[str, dict[str, float]] = {n: {} for n in TRAINED}
    broken: dict[str, list[str]] = {n: [] for n in TRAINED}
    for r in atlas.rows:
        # a row not broken in its range has only a lower bound: it ranks last, not by
        # the search end's factor
        f = {"broken": margin_factor(r), "broken at nominal": 0.0}.get(r.status, math.inf)
        factors[r.controller][r.knob.name] = min(f, factors[r.controller].get(r.knob.name,
                                                                              math.inf))
        if r.breaks_at_plausible:
            broken[r.controller].append(r.knob.label)
    ranks = {n: fragility_ranks(factors[n]) for n in TRAINED}
    top = {n: [p for p in sorted(NAMES, key=lambda p, n=n: (ranks[n][p], p))
               if math.isfinite(factors[n][p])][:3] for n in TRAINED}   # broken ones only
    return {"seed": seed, "runs": c.atlas_runs, "rank": ranks,
            "factor": {n: {p: finite_or_none(v) for p, v in factors[n].items()}
                       for n in TRAINED},
            "top3": top, "breaks_at_plausible": broken,
            "figure": ctx.rel(ctx.dir / "atlas" / "tornado.png"),
            "table_md": ctx.rel(ctx.dir / "atlas" / "atlas.md")}


def run_robustness(ctx: StageContext) -> dict[str, Any]:
    cfg = VC.load_config(ctx.config.lab_preset)
    seeds = need_pairs(ctx)
    margins = _margins(ctx, seeds, cfg)
    atlas = _atlas(ctx, seeds[0], cfg)
    ctx.log("    atlas, most fragile parameters: " + "; ".join(
        f"{n} {', '.join(atlas['top3'][n])}" for n in TRAINED))
    return {"preset": ctx.config.lab_preset, "margins": margins, "atlas": atlas,
            "params": plant_changes(ctx.config)}


STAGE = Stage("robustness", "robustness (margins, mismatch atlas)", run_robustness,
              _rob_inputs, ("train",))
