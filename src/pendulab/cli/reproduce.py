"""``pendulab reproduce``: the whole study in one command (:mod:`pendulab.study.pipeline`).

Rerunning with the same ``--out`` reuses the finished stages and resumes an interrupted
one; changing a size, or the plant (``--params FILE``), redoes the stages that depend on
it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab._internal.validate import check_choice
from pendulab.cli.common import ExecutorOption, ParamsOption, load_params
from pendulab.errors import PendulabError

__all__ = ["reproduce_cmd", "study_settings"]


def study_settings(params: Path | None, sets: list[str]) -> dict[str, Any]:
    """``--params FILE`` and every ``--set KEY=VALUE`` as study settings: ``params`` (the
    file's values that differ from the paper's table, so that a file of its values is the
    paper's study; ``--set params.NAME=VALUE`` changes one more) and ``params_source``
    (the file, then each ``--set params.NAME=VALUE``, joined by ``+``), then the other
    settings of ``--set``."""
    from pendulab.study.config import parse_setting
    from pendulab.study.stages.common import changed_params

    changes: dict[str, Any] = {} if params is None else {
        "params": changed_params(load_params(params).as_dict()), "params_source": str(params)}
    sources = [str(params)] if params is not None else []
    for item in sets:
        key, value = parse_setting(item)
        if key == "params":
            changes[key] = {**changes.get("params", {}), **value}
            sources.append(f"--set {item.strip()}")   # the report names where each came from
        else:
            changes[key] = value
    if sources:
        changes["params_source"] = " + ".join(sources)
    return changes


def reproduce_cmd(
    out: Annotated[Path, typer.Option(help="Run directory (created; rerun to resume).")
                   ] = Path("pendulab-study"),
    preset: Annotated[str, typer.Option(
        help="quick (few seeds and samples, minutes) | full (the paper's sizes, 8 seeds) | "
             "smoke (CI's end-to-end check).")] = "quick",
    full: Annotated[bool, typer.Option("--full", help="Same as --preset full.")] = False,
    quick: Annotated[bool, typer.Option("--quick", help="Same as --preset quick.")] = False,
    seeds: Annotated[str | None, typer.Option(
        help="Training seeds per model, e.g. 0-7 or 0,2,5.")] = None,
    max_episodes: Annotated[int | None, typer.Option(
        help="Training episodes per seed at most.")] = None,
    eval_episodes: Annotated[int | None, typer.Option(
        help="Cross-evaluation starts per controller and model.")] = None,
    dgsm_samples: Annotated[int | None, typer.Option(help="DGSM Sobol points.")] = None,
    sobol_samples: Annotated[int | None, typer.Option(
        help="SALib base sample for the total indices (power of 2; 0 = skip).")] = None,
    roa_samples: Annotated[int | None, typer.Option(
        help="Uniform region-of-attraction samples per seed.")] = None,
    roa_adaptive_samples: Annotated[int | None, typer.Option(
        help="Adaptive (the paper's scheme) samples per seed; 0 = skip.")] = None,
    lab_runs: Annotated[int | None, typer.Option(help="Virtual lab runs per controller.")
                        ] = None,
    params: ParamsOption = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Any study setting as KEY=VALUE (e.g. roa_duration=20, "
                      "lab_taps=10:+10deg, gif=false, params.B_c=4.2); see "
                      "docs/reproduce.md.")] = None,
    only: Annotated[list[str] | None, typer.Option(
        "--only", help="Run up to this stage (train, evaluate, sensitivity, dgsm, roa, "
                       "lab, robustness, transfer, report).")] = None,
    redo: Annotated[list[str] | None, typer.Option(
        "--redo", help="Redo this stage from scratch (its folder removed first), e.g. after "
                       "a file in it was damaged; repeatable.")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress",
                                           help="Progress bars while training.")] = True,
    executor: ExecutorOption = "local",
) -> None:
    """Reproduce the paper's study: train, cross-evaluate, sensitivity, DGSM, region of
    attraction, virtual lab, and a report (report.html, report.md) beside the paper's
    numbers; on the paper's table, or on your rig's plant with --params FILE."""
    from pendulab.study.config import PRESETS
    from pendulab.train.config import parse_seeds

    if full and quick:
        raise PendulabError("--full and --quick: choose one")
    chosen = "full" if full else "quick" if quick else preset
    name = check_choice("reproduce", "--preset", chosen, PRESETS)
    changes = {k: v for k, v in dict(
        max_episodes=max_episodes, eval_episodes=eval_episodes, dgsm_samples=dgsm_samples,
        sobol_samples=sobol_samples, roa_samples=roa_samples,
        roa_adaptive_samples=roa_adaptive_samples, lab_runs=lab_runs).items()
        if v is not None}
    if seeds is not None:
        changes["seeds"] = parse_seeds(seeds)
    changes.update(study_settings(params, set_ or []))
    cfg = PRESETS[name].replace(**changes)
    results = _run(out, cfg, executor, only=only, redo=redo or (), progress=progress)
    if "report" in results:
        verdicts = results["report"]["claims"]
        typer.echo("\n".join(f"  {k}: {v}" for k, v in verdicts.items()))
        typer.echo(f"wrote {out / 'report.html'} and {out / 'report.md'}")


def _run(out: Path, cfg: Any, executor: str, **options: Any) -> dict[str, Any]:
    """:func:`pendulab.study.pipeline.run_study` with its units on ``executor``."""
    from pendulab._internal.executor import open_executor, parse_executor
    from pendulab.study.pipeline import run_study

    spec = parse_executor(executor)
    with open_executor(spec, log_dir=out / "submitit") as ex:
        return run_study(out, cfg, log=typer.echo,
                         executor=None if spec.kind == "local" else ex, **options)
