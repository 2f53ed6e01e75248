"""``pendulab evaluate``: every policy on every model, a metrics table and figures.

The command function :func:`evaluate_cmd` is registered on the main app in
:mod:`pendulab.cli` (``app.command("evaluate")(evaluate_cmd)``). It only parses and
validates options and calls :func:`pendulab.evaluate.core.evaluate` and
:func:`pendulab.evaluate.report.write_report`, so the API and the command give the same
numbers.
Every bad argument raises :class:`~pendulab.errors.PendulabError` (one line; the main
entry point prints it and exits with code 2).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab.cli.common import parse_floats
from pendulab.errors import PendulabError

__all__ = ["evaluate_cmd", "policy_names"]

_BOX_HELP = ("Initial-state box: LOW,HIGH for all four states, or 8 numbers: the low "
             "corner (x, x_dot, alpha, alpha_dot) then the high corner. Write "
             "--box=-0.1,0.1 or --box -0.1,0.1.")


def policy_names(paths: list[Path]) -> dict[str, Path]:
    """name -> path: the file's stem, or the path as given where two stems coincide.

    The same file given twice is an error (it would only duplicate rows).
    """
    seen: dict[Path, Path] = {}
    for p in paths:
        key = p.resolve()
        if key in seen:
            raise PendulabError(f"--policy {p}: given twice (as {seen[key]}); give each "
                                "policy once")
        seen[key] = p
    stems = [p.stem for p in paths]
    return {(p.stem if stems.count(p.stem) == 1 else str(p)): p for p in paths}


def evaluate_cmd(
    policy: Annotated[list[Path] | None, typer.Option(
        "--policy", help="Policy file (pendulab.policy/1); repeat for several.")] = None,
    model: Annotated[list[str] | None, typer.Option(
        "--model", help="Model to simulate on (see `pendulab models`); repeat for several. "
                        "Default: lab and lti.")] = None,
    episodes: Annotated[int, typer.Option(help="Random initial states per pair (>= 1).")
                        ] = 200,
    duration: Annotated[float, typer.Option(
        help="Seconds per run, a multiple of h = 0.01 s.")] = 20.0,
    seed: Annotated[int, typer.Option(help="Seed of the initial states (>= 0).")] = 0,
    box: Annotated[str, typer.Option(help=_BOX_HELP)] = "-0.08,0.08",
    x0: Annotated[str, typer.Option(
        help="Initial state x,x_dot,alpha,alpha_dot of the trajectory figures.")
                  ] = "0,0,0.05,0",
    plot_duration: Annotated[float | None, typer.Option(
        help="Seconds shown in the figures (default: --duration).")] = None,
    settle_threshold: Annotated[float, typer.Option(
        help="Settling band of alpha (rad).")] = 0.01,
    settle_hold: Annotated[float, typer.Option(
        help="Seconds the band must hold at the end for a run to count as settled.")
                           ] = 1.0,
    params: Annotated[Path | None, typer.Option(
        "--params", help="TOML parameter file (default: the paper's table).")] = None,
    out: Annotated[Path, typer.Option(help="Folder for metrics.csv, metrics.md and the "
                                           "figures.")] = Path("eval"),
    plots: Annotated[bool, typer.Option(help="Draw the trajectory figures.")] = True,
) -> None:
    """Evaluate every policy on every model from the same random initial states.

    Writes metrics.csv and metrics.md (success rate with a 95 % Clopper-Pearson interval,
    steps survived, max |x|, RMS voltage, voltage total variation, alpha settling time)
    and trajectory figures into --out.
    """
    from pendulab.controllers import Policy
    from pendulab.evaluate import eval_settings, evaluate, write_report
    from pendulab.params import Params

    names = _check_paths(policy, out)
    models = list(model) if model else ["lab", "lti"]
    box_values = parse_floats(box, "--box", (2, 8))
    box_arg = box_values if len(box_values) == 2 else [box_values[:4], box_values[4:]]
    z0 = parse_floats(x0, "--x0", (4,))
    # the settings are checked, and the run's size planned, before any policy is loaded
    _plan(eval_settings(episodes=episodes, duration=duration, seed=seed, box=box_arg,
                        settle_alpha=settle_threshold, settle_hold=settle_hold),
          plot_duration, plots, len(names) * len(models))
    controllers = {name: Policy.load(path) for name, path in names.items()}
    p = None if params is None else Params.from_toml(params)
    results = evaluate(controllers, models,
                       episodes=episodes, duration=duration, seed=seed, box=box_arg,
                       params=p, sources={n: str(path) for n, path in names.items()},
                       settle_alpha=settle_threshold, settle_hold=settle_hold)
    written = write_report(results, out, x0=z0, plot_duration=plot_duration, plots=plots)
    _print_summary(results)
    typer.echo(f"wrote {', '.join(str(w) for w in written)}")


def _plan(s: Any, plot_duration: float | None, plots: bool, pairs: int) -> None:
    """Bound ``--plot-duration``, refuse an evaluation whose metrics or figures would not
    fit in memory, and announce a long one on stderr (:mod:`pendulab.evaluate.limits`)."""
    from pendulab._internal.budget import check_memory, human_seconds
    from pendulab.evaluate import limits

    # the count as given: check_memory shows numbers as %g (4.1943e+06)
    check_memory("evaluate", "--episodes", str(s.episodes),
                 limits.evaluate_bytes(s.episodes, pairs), "lower --episodes")
    plot_steps = s.n_steps if plot_duration is None else limits.check_duration(
        "", "--plot-duration", plot_duration, s.h)
    if plots:
        check_memory("evaluate", "--plot-duration", plot_steps * s.h,
                     limits.figure_bytes(plot_steps, pairs),
                     "lower --plot-duration or --no-plots")
    seconds = limits.evaluate_seconds(s.episodes, s.n_steps, pairs)
    if seconds >= limits.LONG_RUN_SECONDS:
        typer.echo(f"pendulab: evaluate ({pairs} pairs x {s.episodes} runs of {s.n_steps} "
                   f"steps): estimated time about {human_seconds(seconds)}; lower "
                   f"--episodes or --duration to shorten it", err=True)


def _check_paths(policy: list[Path] | None, out: Path) -> dict[str, Path]:
    if not policy:
        raise PendulabError("--policy: give at least one policy file "
                            "(e.g. --policy lab.json --policy lti.json)")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    return policy_names(list(policy))


def _print_summary(results: list[Any]) -> None:
    width = max(len(r.controller) for r in results)
    for r in results:
        settle = ("not settled" if math.isnan(r.settling_time)
                  else f"settles in {r.settling_time:.2f} s")
        typer.echo(f"{r.controller:{width}s} on {r.model:14s} success {r.successes:4d}/{r.n} "
                   f"[{100 * r.ci_low:5.1f}, {100 * r.ci_high:5.1f}] %  "
                   f"steps {r.mean_steps:7.1f}  max|x| {r.max_abs_x:.3g} m  {settle}")
