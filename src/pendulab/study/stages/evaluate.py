"""Stage ``evaluate``: every trained controller on both models of the study's plant
(cross-evaluation), and the paper's single-trajectory claim (the LTI-trained
controller's cart excursion)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab import evaluate as E
from pendulab.errors import PendulabError
from pendulab.simulation import simulate
from pendulab.stats import over_seeds
from pendulab.study.stage import Stage, StageContext, finite_or_none
from pendulab.study.stages.common import (
    FIGURE_X0,
    MODELS,
    need_pairs,
    plant,
    plant_changes,
    plant_inputs,
    policy,
)

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["STAGE", "run_evaluate"]

def _eval_inputs(c: StudyConfig) -> dict[str, Any]:
    return {"episodes": c.eval_episodes, "duration": c.eval_duration} | plant_inputs(c)


def run_evaluate(ctx: StageContext) -> dict[str, Any]:
    c = ctx.config
    p = plant(c)
    controllers = {}
    for model in MODELS:
        for seed in c.seeds:
            pol = policy(ctx, model, seed)
            if pol is not None:
                controllers[f"{model}-seed{seed}"] = pol
    if not controllers:
        raise PendulabError("no trained controller to evaluate (no seed converged)")
    results = E.evaluate(controllers, MODELS, episodes=c.eval_episodes,
                         duration=c.eval_duration, seed=0, params=p)
    E.write_report(results, ctx.dir, plots=False)
    first = need_pairs(ctx)[0]
    subset = [r for r in results if r.controller in (f"lti-seed{first}", f"lab-seed{first}")]
    figures = E.write_report(subset, ctx.dir / "figures", x0=FIGURE_X0, plot_duration=10.0)
    rows = {}
    for r in results:
        row = {k: (finite_or_none(v) if isinstance(v, float) else v)
               for k, v in r.as_row().items()}
        rows[f"{r.controller}@{r.model}"] = row
    # the paper's single-trajectory claim: max |x| of the LTI controller on the lab model,
    # and on the lab model as printed (with the errata), which the paper may have used
    x_excursion: dict[str, dict[str, float]] = {"lab": {}, "lab-as-printed": {}}
    for seed in c.seeds:
        pol = controllers.get(f"lti-seed{seed}")
        if pol is None:
            continue
        for model in x_excursion:
            traj = simulate(model, pol, FIGURE_X0, c.eval_duration, p, check_finite=False)
            x = np.abs(np.asarray(traj.z)[:, 0])
            # a diverged run counts as far away, not as NaN
            x_excursion[model][str(seed)] = float(np.max(np.where(np.isfinite(x), x, 1e9)))

    def stat(ctrl_model: str, field: str) -> dict[str, Any]:
        ctrl, model = ctrl_model.split("@")
        return over_seeds([rows.get(f"{ctrl}-seed{s}@{model}", {}).get(field)
                           for s in c.seeds])

    summary = {f"{cm}": {"success_rate": stat(cm, "success_rate"),
                         "max_abs_x": stat(cm, "max_abs_x"),
                         "voltage_tv_per_s": stat(cm, "voltage_tv_per_s")}
               for cm in ("lti@lti", "lti@lab", "lab@lab", "lab@lti")}
    return {"rows": rows, "summary": summary, "figure_seed": first, "params": plant_changes(c),
            "figure_x0": list(FIGURE_X0),
            "lti_on_lab_max_x_from_figure_x0": x_excursion["lab"],
            "lti_on_printed_lab_max_x_from_figure_x0": x_excursion["lab-as-printed"],
            "figures": [ctx.rel(p) for p in figures if str(p).endswith(".png")],
            "metrics_md": ctx.rel(ctx.dir / "metrics.md")}


STAGE = Stage("evaluate", "cross-evaluation", run_evaluate, _eval_inputs, ("train",))
