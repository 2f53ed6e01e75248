"""What the stages share: the paper's initial states, the trained policies by seed."""

from __future__ import annotations

from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.study.stage import StageContext

__all__ = ["FIGURE_X0", "MODELS", "SENS_X0", "need_pairs", "paired_seeds", "policy"]

#: The models the study trains on, and compares.
MODELS = ("lti", "lab")

#: The initial state of the paper's single-trajectory figures and of the local sensitivity.
FIGURE_X0 = (0.0, 0.0, 0.05, 0.0)
SENS_X0 = (0.0, 0.0, 0.1, 0.0)


def policy(ctx: StageContext, model: str, seed: int) -> Policy | None:
    """The policy trained on ``model`` with ``seed`` (None: that seed did not converge)."""
    rel = ctx.results["train"]["models"][model]["policies"].get(str(seed))
    return None if rel is None else Policy.load(ctx.run_dir / rel)


def paired_seeds(ctx: StageContext) -> list[int]:
    """Seeds for which both the LTI- and the lab-trained controller converged."""
    pol = {m: ctx.results["train"]["models"][m]["policies"] for m in MODELS}
    return [s for s in ctx.config.seeds if all(str(s) in pol[m] for m in MODELS)]


def need_pairs(ctx: StageContext) -> list[int]:
    """:func:`paired_seeds`, or an error when there are none."""
    seeds = paired_seeds(ctx)
    if not seeds:
        raise PendulabError("no seed converged on both models: nothing to compare; raise "
                            "--max-episodes or add seeds")
    return seeds


