"""The ``report`` stage's work: claims, the errata figure and the environment, written
as ``report.md``, ``report.html`` and ``report.json``."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from pendulab._internal.io import atomic_write_text
from pendulab._internal.version import VERSION
from pendulab.study.report.claims import claims
from pendulab.study.report.errata import errata_comparison
from pendulab.study.report.htmlpage import to_html
from pendulab.study.report.plant import plant_of
from pendulab.study.report.render import SECTIONS, markdown

__all__ = ["PACKAGES", "REPORT_FILES", "environment", "git_commit", "write_report"]

PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "optax", "diffrax", "gymnasium", "SALib",
            "matplotlib", "seaborn", "typer", "rich")
REPORT_FILES = ("report.md", "report.html", "report.json")


def git_commit() -> str | None:
    """The commit of pendulab's source checkout, ``None`` outside git."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10,
                              check=False).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def environment() -> dict[str, Any]:
    """What the run ran on: versions of pendulab, Python and :data:`PACKAGES` (``None``
    when not installed), the git commit, the machine and the time."""
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    return {"pendulab": VERSION, "git_commit": git_commit(),
            "python": platform.python_version(), "packages": versions,
            "machine": platform.machine(),
            "system": f"{platform.system()} {platform.release()}",
            "cpus": os.cpu_count(), "created": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def write_report(ctx: Any) -> dict[str, Any]:
    """The report stage: claims, errata figure, environment; report.md/.html/.json.

    Reads only the stage results of the run directory (``ctx.results``) and the figures
    the stages drew. ``report.json`` holds the claims, each with the paper's statement,
    the measured values and where in the stage results each value came from (``source``:
    ``stage:key.key...``), which is how the tests check that every number in the report
    came from this run.

    Parameters
    ----------
    ctx : pendulab.study.stage.StageContext
        The stage's context: the run directory, the results of the stages before, the
        study's settings, the stage's own folder.

    Returns
    -------
    dict
        The stage's result: the verdict of each claim, the environment, the errata
        numbers, the plant (``params`` that differ from the paper's table, ``source``)
        and the files written.
    """
    run = ctx.run_dir
    results = dict(ctx.results)
    results["study_config"] = ctx.config.as_dict()
    env = environment()
    png = ctx.dir / "errata.png"
    errata = {"cases": errata_comparison(run, png, results), "figure": ctx.rel(png)}
    cl = claims(results)
    md = markdown(results, cl, env, errata)
    atomic_write_text(run / "report.md", md)
    atomic_write_text(run / "report.html", to_html(md, run))
    changes, source = plant_of(results)
    plant = {"params": changes, "source": source if changes else ""}
    atomic_write_text(run / "report.json", json.dumps(
        {"claims": [vars(c) for c in cl], "environment": env, "errata": errata,
         "plant": plant, "sections": list(SECTIONS)}, indent=1, default=str) + "\n")
    return {"claims": {c.id: c.verdict for c in cl}, "environment": env,
            "errata": errata, "plant": plant, "files": list(REPORT_FILES)}
