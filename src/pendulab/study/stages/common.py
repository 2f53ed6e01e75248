"""What the stages share: the paper's initial states, the trained policies by seed, and
the study's nominal plant (the paper's table, or ``StudyConfig.params`` on it)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import Params, changed_params
from pendulab.study.stage import StageContext

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["FIGURE_X0", "FILTERED", "MODELS", "SENS_X0", "TRAINED", "changed_params", "need_pairs",
           "paired_seeds", "plant", "plant_changes", "plant_inputs", "policy"]

#: The models the study trains on, and compares.
MODELS = ("lti", "lab")
#: The trained controllers' names in the later stages' results -> the model of each.
TRAINED = {"LTI-trained": "lti", "lab-trained": "lab"}
#: The lab stage's lab-trained controller behind the safety filter (docs/mpc.md).
FILTERED = "lab-trained+filter"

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


def plant_changes(c: StudyConfig) -> dict[str, float]:
    """Where the study's plant differs from the paper's table (empty: it is the table)."""
    return changed_params(c.params)


def plant(c: StudyConfig) -> Params | None:
    """The study's nominal plant: the paper's table with :func:`plant_changes` applied;
    None for the paper's table itself, every API's default, so that a study on it makes
    exactly the calls it made before the study had a plant."""
    changes = plant_changes(c)
    return Params(**changes) if changes else None


def plant_inputs(c: StudyConfig) -> dict[str, Any]:
    """The plant's part of a stage's inputs: nothing for the paper's table (a study on it
    has the inputs, hence the keys, of one that never heard of a plant), else
    ``{"params": changes}``, so that another plant redoes the stage."""
    changes = plant_changes(c)
    return {"params": changes} if changes else {}
