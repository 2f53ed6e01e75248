"""Stage ``swingup``: from hanging to balancing (issue 29, docs/swingup.md). The energy
swing-up with its LQR catch, designed on the study's plant, on issue 29's protocol
(:mod:`pendulab.swingup.protocol`): from hanging with exact state on the nominal plant
and on random corners of the plausible box (``robustness/uncertainty.toml``), then
through the virtual lab's loop from hanging (``[protocol] start = "hanging"``: the
encoders, the velocity filter, the delay, the cart's watchdog), and a knock-over tap in
the lab that the same law swings up again. Seeds fixed here (2, 3, 4), as in
``benchmarks/bench_swingup.py``. Then the trained swing-up: ``swingup_train_seeds``
seeds of the compiled PPO (:mod:`pendulab.swingup.trained`, into ``trained/``, which a
rerun of an interrupted stage resumes), trained on the paper's table with the plausible
box randomized, each judged on the same cases."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab import lqr
from pendulab.controllers import Policy
from pendulab.robustness.uncertainty import load_uncertainty
from pendulab.study.stage import Stage, StageContext
from pendulab.study.stages.common import plant, plant_changes, plant_inputs
from pendulab.swingup import energy_swingup
from pendulab.swingup.protocol import PER_CORNER, exact_cases, judge, summary
from pendulab.swingup.trained import train_run
from pendulab.train.ppo import PPOHyper
from pendulab.virtual_lab import config as VC
from pendulab.virtual_lab.lab import run_lab
from pendulab.virtual_lab.report import write_report

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["KNOCK", "STAGE", "TRAINED_PASS", "run_swingup"]

#: The lab's knock-over: a +60 deg (energy-sized) tap at 12 s of a 30 s run.
KNOCK = "12:+60deg"
#: Issue 29's bar for a trained seed: this share of the nominal starts.
TRAINED_PASS = 0.9


def _inputs(c: StudyConfig) -> dict[str, Any]:
    return {"runs": c.swingup_runs, "corners": c.swingup_corners,
            "lab_runs": c.swingup_lab_runs, "preset": c.lab_preset,
            "train_seeds": c.swingup_train_seeds, "train_steps": c.swingup_train_steps,
            "uncertainty": load_uncertainty().parameters} | plant_inputs(c)


def _exact_cases(c: StudyConfig, controller: Any, p: Any) -> dict[str, Any]:
    """The protocol's exact-state cases (:func:`pendulab.swingup.protocol.exact_cases`)."""
    j = exact_cases(controller, load_uncertainty().box(), c.swingup_runs,
                    c.swingup_corners, p)
    corners = j["corners"]
    return {"nominal": summary(j["nominal"]),
            "corners": summary(corners) | {
                "corners": c.swingup_corners, "per": PER_CORNER,
                "corners_failing": len(set((np.nonzero(~corners["ok"])[0]
                                            // PER_CORNER).tolist()))}}


def _trained(ctx: StageContext, cfg: Any, p: Any) -> dict[str, Any]:
    """The trained swing-up's seeds, each on the stage's cases (the module docstring)."""
    c = ctx.config
    hp = PPOHyper(total_steps=c.swingup_train_steps).validated()
    # the steps run: a whole number of compiled calls (PPOHyper.iterations)
    out: dict[str, Any] = {"seeds": c.swingup_train_seeds,
                           "steps": hp.iterations * hp.n_envs * hp.n_steps,
                           "pass_rate": TRAINED_PASS, "rows": []}
    if not c.swingup_train_seeds:
        return out
    body = train_run(hp, range(c.swingup_train_seeds), ctx.dir / "trained", judge_runs=0)
    for res in body["seeds"]:
        policy = Policy.load(ctx.dir / "trained" / f"policy-seed{res['seed']}.json")
        lab = run_lab(policy, cfg, p, name=f"ppo-seed{res['seed']}")
        out["rows"].append({"seed": res["seed"], "wall_time_s": res["wall_time_s"],
                            **_exact_cases(c, policy, p),
                            "lab": summary(judge(lab.t, lab.z, lab.status))})
    out["passing"] = sum(r["nominal"]["rate"] >= TRAINED_PASS for r in out["rows"])
    ctx.log(f"    trained: {out['passing']} of {len(out['rows'])} seeds at >= "
            f"{100 * TRAINED_PASS:g} % from hanging")
    return out


def run_swingup(ctx: StageContext) -> dict[str, Any]:
    c = ctx.config
    p = plant(c)
    K = lqr.design("lab", p)
    law = energy_swingup(p, balance=K)
    out: dict[str, Any] = {"params": plant_changes(c), "settings": {
        k: law.metadata[k] for k in ("alpha_c", "phi_w", "x_stage", "k_p", "k_d", "k_E",
                                     "E_catch", "E_short")}}
    out |= _exact_cases(c, law, p)
    base = VC.load_config(c.lab_preset, field="lab_preset", where="StudyConfig")
    cfg = base.replace("swingup stage", protocol={
        "start": "hanging", "runs": c.swingup_lab_runs, "duration": 45.0, "seed": 4,
        "taps": ()})
    lag = cfg.velocity_lag(p)
    in_loop = energy_swingup(p, balance=K, velocity_lag=lag)
    res = run_lab(in_loop, cfg, p, name="swingup")
    out["lab"] = summary(judge(res.t, res.z, res.status)) | {
        "preset": cfg.name, "velocity_lag_s": lag}
    knock = cfg.replace("swingup stage", protocol={
        "runs": min(c.swingup_lab_runs, 5), "duration": 30.0,
        "taps": VC.parse_taps(KNOCK)})
    res = run_lab(in_loop, knock, p, name="swingup")
    write_report({"swingup": res}, ctx.dir / "knock", plots=True)
    out["knock"] = {"tap": KNOCK, "runs": len(res.metrics), "balanced": res.survived,
                    "falls": sum(m.falls for m in res.metrics),
                    "recoveries": sum(m.recoveries for m in res.metrics),
                    "figure": ctx.rel(ctx.dir / "knock" / "swingup" / "overlay.png")}
    out["trained"] = _trained(ctx, cfg, p)
    ctx.log(f"    nominal {out['nominal']['succeeded']}/{out['nominal']['runs']}, corners "
            f"{out['corners']['succeeded']}/{out['corners']['runs']}, lab "
            f"{out['lab']['succeeded']}/{out['lab']['runs']}, knock-over recovered "
            f"{out['knock']['recoveries']} of {out['knock']['falls']}")
    return out


STAGE = Stage("swingup", "swing-up from hanging (energy law, catch, re-swing)", run_swingup,
              _inputs, ())
