"""Stage ``sensitivity``: local sensitivity (complex step vs forward/reverse AD) around
the study's nominal plant, the paper's K_t figure, and the speed comparison on a long
horizon."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab import controllers
from pendulab.params import NAMES
from pendulab.sensitivity import local as S
from pendulab.sensitivity.limits import LIGHT_REVERSE_BLOCK
from pendulab.study.stage import Stage, StageContext, finite_or_none
from pendulab.study.stages.common import (
    SENS_X0,
    need_pairs,
    plant,
    plant_changes,
    plant_inputs,
    policy,
)

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["STAGE", "run_sensitivity"]

def _sens_inputs(c: StudyConfig) -> dict[str, Any]:
    return {"horizon": c.sens_horizon, "timing_horizon": c.timing_horizon} | plant_inputs(c)


def run_sensitivity(ctx: StageContext) -> dict[str, Any]:
    c = ctx.config
    seed = need_pairs(ctx)[0]
    lti_pol = policy(ctx, "lti", seed)
    p = plant(c)                        # the derivatives are taken at the nominal plant
    out: dict[str, Any] = {"x0": list(SENS_X0), "horizon": c.sens_horizon, "seed": seed,
                           "params": plant_changes(c)}
    cases = {"uncontrolled": ("lab", controllers.zero(), "uncontrolled lab model"),
             "controlled_linear": ("lti", lti_pol,
                                   f"LTI-trained controller (seed {seed}) on the LTI model")}
    for name, (model, ctrl, title) in cases.items():
        cmp = S.compare_methods(model, ctrl, SENS_X0, c.sens_horizon, p,
                                methods=S.METHODS, repeats=3)
        res = [cmp.results[m] for m in S.METHODS]
        S.plot_sensitivity(res, "K_t", ctx.dir / f"{name}-K_t.png", title=title)
        S.plot_sensitivity_grid(res[:3], ctx.dir / f"{name}-grid.png")
        fwd = cmp.results["forward"].S
        peak = np.max(np.abs(fwd), axis=0)               # (4, 12): max over time
        order = [NAMES[k] for k in np.argsort(-peak.sum(axis=0))]
        out[name] = {
            "model": model,
            "errors": {f"{a} vs {b}": finite_or_none(e) for (a, b), e in cmp.errors.items()},
            "seconds": cmp.seconds,
            "order_by_peak": order,
            "figures": [ctx.rel(ctx.dir / f"{name}-K_t.png"),
                        ctx.rel(ctx.dir / f"{name}-grid.png")],
        }
    # speed on the long horizon, the paper's claim (complex step vs JAX). Reverse mode
    # pulls back blocks of output rows: jax.jacrev's whole identity at once took 4.4 GB
    # over 40 s, the blocks 0.5 GB, and are faster too (docs/sensitivity.md)
    timing = {}
    for m in ("forward", "complex-step", "reverse"):
        cmp = S.compare_methods("lti", lti_pol, SENS_X0, c.timing_horizon, p, methods=(m,),
                                repeats=1 if m == "reverse" else 3,
                                reverse_block=LIGHT_REVERSE_BLOCK)
        timing[m] = cmp.seconds[m]
    out["timing"] = {"horizon": c.timing_horizon, "seconds": timing,
                     "reverse_block": LIGHT_REVERSE_BLOCK}
    return out


STAGE = Stage("sensitivity", "local sensitivity", run_sensitivity, _sens_inputs, ("train",))
