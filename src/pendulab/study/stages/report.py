"""Stage ``report``: report.html / report.md / report.json beside the paper's numbers
(:mod:`pendulab.study.report.write`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pendulab.study.report.write import write_report
from pendulab.study.stage import Stage, StageContext
from pendulab.study.stages.common import plant_changes

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["STAGE", "run_report"]

def run_report(ctx: StageContext) -> dict[str, Any]:
    return write_report(ctx)


def _report_inputs(c: StudyConfig) -> dict[str, Any]:
    # the report names the plant's file: another file with the same values rewrites it
    changes = plant_changes(c)
    return {"format": 1} | ({"plant": {"params": changes, "source": c.params_source}}
                            if changes else {})


STAGE = Stage("report", "report", run_report, _report_inputs,
              ("train", "evaluate", "sensitivity", "dgsm", "roa", "lab", "robustness",
               "transfer", "swingup"))
