"""Stage ``roa``: the region of attraction of the paper's three systems and an LQR
reference (designed on the study's plant), uniform and adaptive, per seed."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab import lqr, roa
from pendulab.stats import over_seeds
from pendulab.study.stage import Stage, StageContext
from pendulab.study.stages.common import need_pairs, plant, plant_changes, plant_inputs, policy

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["PAPER_ROA", "ROA_SYSTEMS", "STAGE", "run_roa"]

PAPER_ROA = {"a": 0.33, "b": 0.20, "c": 0.57}
ROA_SYSTEMS = (("a", "LTI-trained on LTI", "lti", "lti"),
               ("b", "LTI-trained on lab", "lti", "lab"),
               ("c", "lab-trained on lab", "lab", "lab"))


def _roa_inputs(c: StudyConfig) -> dict[str, Any]:
    return {"samples": c.roa_samples, "adaptive": c.roa_adaptive_samples,
            "duration": c.roa_duration} | plant_inputs(c)


def run_roa(ctx: StageContext) -> dict[str, Any]:
    c = ctx.config
    seeds = need_pairs(ctx)
    p = plant(c)
    ref = roa.System(label="LQR on lab", model="lab", controller=lqr.design("lab", p),
                     params=p, source="lqr")
    out: dict[str, Any] = {"seeds": seeds, "paper": PAPER_ROA, "per_seed": {},
                           "params": plant_changes(c)}
    methods = [("uniform", c.roa_samples)]
    if c.roa_adaptive_samples:
        methods.append(("adaptive", c.roa_adaptive_samples))
    for seed in seeds:
        systems = (*(roa.System(label=label, model=model,
                                controller=policy(ctx, trained, seed),
                                params=p, source=f"{trained}-seed{seed}")
                     for _, label, trained, model in ROA_SYSTEMS), ref)
        entry = {}
        for method, n in methods:
            # the paper's rounds of 5000 at its 80,979 samples; smaller studies scale
            # them so that the adaptive scheme still runs several rounds
            rounds = roa.AdaptiveSettings(initial=min(5000, max(1, n // 4)),
                                          per_round=min(5000, max(1, n // 8)))
            cfg = roa.ROAConfig(systems=systems, samples=n, method=method,
                                duration=c.roa_duration, adaptive=rounds)
            d = ctx.dir / f"seed{seed}-{method}"
            # the adaptive rounds depend on each other: they run here
            res = roa.run_study(cfg, seed=seed, out_dir=d, plot=(seed == seeds[0]),
                                executor=ctx.executor if method == "uniform" else None)
            entry[method] = {
                "systems": {e.label: {"n": e.n, "successes": e.successes,
                                      "fraction": e.fraction, "ci_low": e.ci_low,
                                      "ci_high": e.ci_high} for e in res.estimates},
                "paired": [{"first": p.first, "second": p.second,
                            "difference": p.difference, "ci_low": p.ci_low,
                            "ci_high": p.ci_high, "larger": p.larger} for p in res.paired],
                "summary": ctx.rel(d / "summary.json"),
            }
            if seed == seeds[0]:
                entry[method]["figure"] = ctx.rel(d / "roa.png")
            ctx.log(f"    seed {seed}, {method}: " + ", ".join(
                f"{e.label} {100 * e.fraction:.1f} %" for e in res.estimates))
        out["per_seed"][str(seed)] = entry
    out["summary"] = {
        method: {label: over_seeds([out["per_seed"][str(s)][method]["systems"][label]
                                    ["fraction"] for s in seeds])
                 for label in [lab for _, lab, _, _ in ROA_SYSTEMS] + [ref.label]}
        for method, _ in methods}
    order = []
    for s in seeds:
        f = out["per_seed"][str(s)]["uniform"]["systems"]
        a, b, cc = (f[lab]["fraction"] for _, lab, _, _ in ROA_SYSTEMS)
        order.append(1.0 if (cc > a > b) else 0.0)
    out["paper_order_fraction"] = float(np.mean(order))
    return out


STAGE = Stage("roa", "region of attraction", run_roa, _roa_inputs, ("train",))
