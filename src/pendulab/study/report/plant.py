"""The plant the study ran on, in the report: the ``Plant`` section, and what another
plant than the paper's table means for the claims.

The paper's numbers are of the paper's plant (its Table ``TableOfParam``). A study on
another plant (``pendulab reproduce --params FILE``, e.g. a rig's fit by ``pendulab
identify``) judges each claim on that plant, and says so in the claim's reason; a claim
that rests on a number printed for the paper's plant (:data:`PAPER_PLANT_ONLY`) is then
``not comparable``: measured and shown, not judged. A stage whose result was not computed
on the study's plant (its result's ``params`` differ from the study's: every stage runs
on it today, so this is a result of an older pendulab, e.g. a ``transfer`` stage from
before :func:`pendulab.compare.compare` took a plant, read back by the report) is named,
and so is every claim that reads it.

The study's plant is read from ``results["study_config"]`` (missing: the paper's table),
each stage's from its result's ``params`` (missing: the paper's table).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from pendulab.params import DEFAULTS, NAMES, SPECS, Params
from pendulab.study.report.values import NOT_COMPARABLE, Claim
from pendulab.study.stages.common import changed_params

__all__ = ["OTHER_PLANT", "PAPER_PLANT_ONLY", "describe_plant", "off_plant_note",
           "off_plant_stages", "on_paper_plant", "plant_of", "plant_params", "plant_rows",
           "qualify", "stage_plant_note"]

#: Claims that compare with numbers printed for the paper's plant -> why, on another plant,
#: they are not judged.
PAPER_PLANT_ONLY = {
    "dgsm_ranking": "the paper's ranking table (and its ranks of B_c and K_m) is of the "
                    "paper's plant; on this plant the ranks are measured and shown beside "
                    "it, not judged against it",
}

Results = Mapping[str, Any]


def plant_of(results: Results) -> tuple[dict[str, float], str]:
    """``(changes, source)``: where the study's plant differs from the paper's table
    (empty: it is the table) and the parameter file it came from (``""``: none)."""
    cfg = results.get("study_config") or {}
    return changed_params(cfg.get("params") or {}), str(cfg.get("params_source") or "")


def on_paper_plant(results: Results) -> bool:
    """Whether the study ran on the paper's table."""
    return not plant_of(results)[0]


def plant_params(results: Results) -> Params | None:
    """The study's nominal plant; None for the paper's table (the APIs' default)."""
    changes = plant_of(results)[0]
    return Params(**changes) if changes else None


def _value(name: str, v: float) -> str:
    return f"{name} = {v:.6g} {SPECS[name].unit}".rstrip()


def describe_plant(results: Results) -> str:
    """The plant in words: ``the paper's table``, or its file and the values that differ.

    >>> print(describe_plant({"study_config": {"params": {"B_c": 4.2, "g": 9.8},
    ...                                         "params_source": "fit/params.toml"}}))
    `fit/params.toml`, which differs from the paper's table in B_c = 4.2 N s/m (paper 5.4)
    """
    changes, source = plant_of(results)
    if not changes:
        return "the paper's table (Table TableOfParam)"
    where = f"`{source}`, which differs from" if source else "the paper's table changed"
    values = ", ".join(f"{_value(n, v)} (paper {DEFAULTS[n]:g})" for n, v in changes.items())
    return f"{where} the paper's table in {values}" if source else f"{where}: {values}"


def off_plant_stages(results: Results) -> list[str]:
    """The stages whose results were not computed on the study's plant."""
    study = plant_of(results)[0]
    return [name for name, r in results.items()
            if isinstance(r, Mapping) and "params" in r and name != "study_config"
            and changed_params(r["params"]) != study]


def _ran_on(results: Results, stage: str) -> str:
    """The plant a stage's result records, in words."""
    return ("the paper's table" if not changed_params(results[stage]["params"])
            else "another plant")


#: Why a stage can be off the study's plant: every stage runs on it since the transfer
#: stage does, so only a result computed by an older pendulab is.
_WHY_OFF = ("its result was computed by an older pendulab; `pendulab reproduce` on this "
            "run folder redoes it on this plant")


def off_plant_note(results: Results) -> str:
    """The ``Plant`` section's sentence on the stages whose results are not of the
    study's plant, ``""`` when there are none."""
    off = off_plant_stages(results)
    if not off:
        return ""
    return "".join(f"The {name} stage ran on {_ran_on(results, name)} instead "
                   f"({_WHY_OFF}): see its section.\n" for name in off)


def stage_plant_note(results: Results, stage: str) -> str:
    """A sentence for a section whose stage ran on another plant than the study's, else
    ``""``."""
    if stage not in off_plant_stages(results):
        return ""
    return (f"**Plant:** this stage ran on {_ran_on(results, stage)}, not on this study's "
            f"plant ({_WHY_OFF}).\n")


def qualify(results: Results, claims: Sequence[Claim]) -> list[Claim]:
    """The claims, each told the plant it was judged on (no change on the paper's table):
    see the module docstring."""
    changes, _ = plant_of(results)
    if not changes:
        return list(claims)
    off = set(off_plant_stages(results))
    for c in claims:
        stages = {v["source"].partition(":")[0] for v in c.values.values()}
        if stages & off:
            c.reason += ("; measured on the paper's table, not on this study's plant "
                         f"({', '.join(sorted(stages & off))} stage: see Plant)")
        elif c.id in PAPER_PLANT_ONLY:
            c.verdict, c.reason = NOT_COMPARABLE, (
                f"{PAPER_PLANT_ONLY[c.id]}; compared with it regardless: {c.verdict} "
                f"({c.reason})")
        else:
            c.reason += "; judged on this study's plant, not the paper's (see Plant)"
    return list(claims)


def plant_rows(results: Results) -> list[list[str]]:
    """The ``Plant`` section's table: every parameter of the study's plant beside the
    paper's, with the ratio where they differ (empty on the paper's table)."""
    changes, _ = plant_of(results)
    if not changes:
        return []
    p = Params(**changes)
    return [[n, f"{getattr(p, n):.6g}", f"{DEFAULTS[n]:g}", SPECS[n].unit,
             f"x {getattr(p, n) / DEFAULTS[n]:.3g}" if n in changes else ""]
            for n in NAMES]


#: What a plant other than the paper's table means for the stages and the claims.
OTHER_PLANT = (
    "The models are trained and evaluated on this plant; the local sensitivities are "
    "taken at it and the DGSM box is +/-10 % around it; the virtual lab draws its true "
    "plants around it; the margins are of its linearisation and the mismatch atlas "
    "changes its parameters. The numbers labelled *paper* are of the paper's plant: each "
    "claim is judged on this plant (its reason says so), and a claim resting on a number "
    "printed for the paper's plant is *not comparable*.\n")
