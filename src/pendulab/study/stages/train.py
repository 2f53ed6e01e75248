"""Stage ``train``: REINFORCE on the LTI and the lab model of the study's plant, one
controller per seed (resumes from the run folders' checkpoints)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pendulab import train as T
from pendulab.stats import over_seeds
from pendulab.study.stage import Stage, StageContext
from pendulab.study.stages.common import MODELS, plant_changes, plant_inputs

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["STAGE", "run_train"]

def _train_inputs(c: StudyConfig) -> dict[str, Any]:
    return {"seeds": list(c.seeds), "max_episodes": c.max_episodes} | plant_inputs(c)


def run_train(ctx: StageContext) -> dict[str, Any]:
    out: dict[str, Any] = {"models": {}, "params": plant_changes(ctx.config)}
    for model in MODELS:
        d = ctx.dir / model
        if (d / "config.toml").exists():
            # interrupted earlier: continue
            res = T.resume(d, progress=ctx.progress, executor=ctx.executor)
        else:
            cfg = T.preset("paper").replace(model=model, seeds=tuple(ctx.config.seeds),
                                            max_episodes=ctx.config.max_episodes,
                                            params=plant_changes(ctx.config))
            res = T.train(cfg, d, progress=ctx.progress, executor=ctx.executor)
        seeds = []
        for s in res.seeds:
            seeds.append({"seed": s.seed, "converged": s.converged, "episodes": s.episodes,
                          "converged_at": s.converged_at,
                          "wall_time_s": s.wall_time_s,
                          "balance_fraction": s.balance_fraction})
        out["models"][model] = {
            "seeds": seeds,
            "policies": {str(s.seed): ctx.rel(s.policy) for s in res.seeds if s.policy},
            "curves": ctx.rel(d / "curves.png"),
            "wall_time_s": res.wall_time_s,
            "converged": over_seeds([1.0 if s.converged else 0.0 for s in res.seeds]),
            "episodes_to_converge": over_seeds([s.converged_at for s in res.seeds]),
            "learning_rate": res.config.learning_rate,
            # the plant it trained on, as the run folder's config.toml records it
            "params": {k: float(v) for k, v in res.config.params.items()},
        }
        ctx.log(f"    {model}: {len(out['models'][model]['policies'])}/{len(res.seeds)} "
                f"seeds converged")
    return out


STAGE = Stage("train", "train (REINFORCE, LTI and lab models)", run_train, _train_inputs)
