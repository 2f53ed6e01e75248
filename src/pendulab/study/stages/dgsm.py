"""Stage ``dgsm``: DGSM bounds and rankings of the uncontrolled, LTI-trained and
lab-trained loops on the lab model, in the +/-10 % box around the study's nominal plant,
beside the paper's ranking table (which is of the paper's plant)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.stats

from pendulab import controllers
from pendulab.params import NAMES
from pendulab.sensitivity import dgsm
from pendulab.stats import over_seeds
from pendulab.study.stage import Stage, StageContext, finite_or_none
from pendulab.study.stages.common import (
    SENS_X0,
    TRAINED,
    need_pairs,
    plant,
    plant_changes,
    plant_inputs,
    policy,
)

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["PAPER_RANKS", "STAGE", "rank_position", "run_dgsm"]

#: The paper's Table tab:sensitivity_rankings ("a/b" = tie), in pendulab.params.NAMES order.
PAPER_RANKS = {
    "LTI-trained": {"m_c": "9", "m_p": "10/11", "l_p": "6", "g": "1", "r_mp": "7/8",
                    "R_m": "3/4", "B_p": "12", "B_c": "5", "K_g": "7/8", "K_m": "2",
                    "K_t": "3/4", "J_m": "10/11"},
    "lab-trained": {"m_c": "6", "m_p": "12", "l_p": "1", "g": "2", "r_mp": "7/8",
                    "R_m": "3/4", "B_p": "11", "B_c": "9", "K_g": "7/8", "K_m": "5",
                    "K_t": "3/4", "J_m": "10"},
}


def rank_position(label: str) -> float:
    """``"3/4"`` -> 3.5: the mean of the tied positions (for correlations)."""
    return float(np.mean([int(x) for x in label.split("/")]))


def _dgsm_inputs(c: StudyConfig) -> dict[str, Any]:
    return ({"samples": c.dgsm_samples, "sobol": c.sobol_samples, "horizon": c.dgsm_horizon}
            | plant_inputs(c))


def run_dgsm(ctx: StageContext) -> dict[str, Any]:
    c = ctx.config
    seeds = need_pairs(ctx)
    box = dgsm.ParameterBox.around(plant(c))

    def measure(label: str, ctrl) -> tuple[Any, Any]:
        sys = dgsm.closed_loop("lab", ctrl, SENS_X0, c.dgsm_horizon)
        r = dgsm.global_sensitivity(sys, box, samples=c.dgsm_samples, label=label,
                                    executor=ctx.executor)
        st = dgsm.sobol_total(sys, box, c.sobol_samples, executor=ctx.executor) \
            if c.sobol_samples else None
        return r, st

    base = measure("uncontrolled", controllers.zero())
    per_seed: dict[str, dict[str, dict[str, str]]] = {}
    first = None
    for seed in seeds:
        runs = [base] + [measure(lab, policy(ctx, m, seed))
                         for lab, m in TRAINED.items()]
        d = ctx.dir / f"seed{seed}"
        rankings = dgsm.write_outputs(d, [r for r, _ in runs], [s for _, s in runs],
                                      settings={"seed": seed, "samples": c.dgsm_samples})
        per_seed[str(seed)] = {k: dict(v.labels) for k, v in rankings.items()}
        ctx.log(f"    seed {seed}: top 3 " + "; ".join(
            f"{k} {', '.join(v.order[:3])}" for k, v in rankings.items()))
        if first is None:
            first = {"seed": seed, "figure": ctx.rel(d / "dgsm.png"),
                     "ranking_md": ctx.rel(d / "ranking.md"),
                     "ties": [list(g) for g in runs[1][0].ties]}
    # ranks over seeds and their agreement with the paper's table
    summary: dict[str, Any] = {}
    for system in ("uncontrolled", "LTI-trained", "lab-trained"):
        pos = {n: over_seeds([rank_position(per_seed[str(s)][system][n]) for s in seeds])
               for n in NAMES}
        entry: dict[str, Any] = {"rank_over_seeds": pos}
        if system in PAPER_RANKS:
            rhos = []
            for s in seeds:
                ours = [rank_position(per_seed[str(s)][system][n]) for n in NAMES]
                paper = [rank_position(PAPER_RANKS[system][n]) for n in NAMES]
                rhos.append(finite_or_none(scipy.stats.spearmanr(ours, paper).statistic))
            entry["spearman_vs_paper"] = over_seeds(rhos)
        summary[system] = entry
    # the uncontrolled loop has no trained controller: every seed gives the same ranking
    unc = per_seed[str(seeds[0])]["uncontrolled"]
    top2 = sorted(NAMES, key=lambda n: rank_position(unc[n]))[:2]
    return {"seeds": seeds, "per_seed": per_seed, "summary": summary, "first": first,
            "uncontrolled_top2": top2, "paper": PAPER_RANKS, "params": plant_changes(c),
            "samples": c.dgsm_samples, "sobol_samples": c.sobol_samples}


STAGE = Stage("dgsm", "DGSM rankings", run_dgsm, _dgsm_inputs, ("train",))
