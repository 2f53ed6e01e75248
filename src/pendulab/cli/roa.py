"""``pendulab roa``: region-of-attraction study from the command line (paper, section 4.3).

:func:`roa_cmd` is registered on the main app in :mod:`pendulab.cli`
(``app.command("roa")(roa_cmd)``). It builds a :class:`pendulab.roa.core.ROAConfig` from the
options, runs :func:`pendulab.roa.core.run_study` with a progress bar (samples/s, the running
fraction of every system with its interval) and prints the estimates. Rerunning the same
command on the same ``--out`` resumes from the finished chunks. Every bad option raises
one :class:`~pendulab.errors.PendulabError` line that names it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab.errors import PendulabError

_BOX_HELP = ("Sampling box: 4 half-widths (x, x_dot, alpha, alpha_dot: the box is +/- them), "
             "LOW,HIGH for all four states, or 8 numbers (the low corner, then the high "
             "corner). SI units; write --box=-0.2,0.2 when it starts with a minus. "
             "Default: the paper's D.")

#: ROAConfig field (as its error messages start) -> the option that sets it.
_OPTION_NAMES = {"samples": "--samples", "method": "--method", "box": "--box",
                 "duration": "--duration", "final_window": "--final-window",
                 "h": "--h", "x_limit": "--x-limit", "alpha_limit": "--alpha-limit",
                 "dtype": "--dtype", "chunk_size": "--chunk-size", "segment": "--segment",
                 "interval": "--interval", "confidence": "--confidence",
                 "integrator": "--integrator", "seed": "--seed",
                 "adaptive initial": "--adaptive-initial",
                 "adaptive per_round": "--adaptive-round",
                 "adaptive radius0": "--adaptive-radius",
                 "adaptive growth": "--adaptive-growth"}


def _as_option(err: PendulabError) -> PendulabError:
    """Rephrase 'samples must be ...' as '--samples must be ...'."""
    text = str(err)
    for name in sorted(_OPTION_NAMES, key=len, reverse=True):
        for sep in (" ", ": ", " ("):
            if text.startswith(name + sep):
                return PendulabError(_OPTION_NAMES[name] + text[len(name):])
    return err


def _box(text: str | None) -> Any:
    from pendulab.cli.common import parse_floats
    from pendulab.roa.core import PAPER_BOX

    if text is None:
        return PAPER_BOX
    v = parse_floats(text, "--box", (2, 4, 8))
    if len(v) == 2:
        return v
    if len(v) == 4:
        return [[0.0 - w for w in v], v]  # 0.0 - w: no "-0" in messages
    return [v[:4], v[4:]]


def _systems(controllers: list[str], models: list[str], labels: list[str], params: Any):
    from pendulab.cli.common import resolve_controller
    from pendulab.models import get_model
    from pendulab.roa.core import System

    if not controllers:
        raise PendulabError("--controller: give at least one (zero, constant:VOLTS, lqr or a "
                            "policy JSON file), e.g. --controller lqr --model lab")
    models = models or ["lab"]
    if len(models) == 1:
        models = models * len(controllers)
    elif len(controllers) == 1:
        controllers = controllers * len(models)
    elif len(models) != len(controllers):
        raise PendulabError(f"--model: give one --model per --controller ({len(controllers)} "
                            f"controllers, {len(models)} models) or a single --model for all")
    if labels and len(labels) != len(controllers):
        raise PendulabError(f"--label: give one --label per system ({len(controllers)} "
                            f"systems, {len(labels)} labels) or none")
    systems = []
    for i, (spec, name) in enumerate(zip(controllers, models, strict=True)):
        f = get_model(name)
        ctrl = resolve_controller(spec, f, params)
        stem = Path(spec).stem if spec.endswith(".json") else spec
        label = labels[i] if labels else f"{stem} on {f.name}"
        systems.append(System(label=label, model=f.name, controller=ctrl, params=params,
                              source=spec))
    return tuple(systems)


class _Bar:
    """Rich progress: one row for the samples (rate, time) and one per system with its
    running fraction and interval."""

    def __init__(self, config, enabled: bool) -> None:
        self.config, self.progress, self.tasks = config, None, []
        if enabled:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(
                TextColumn("{task.description:<18}"), BarColumn(bar_width=16),
                MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True))

    def __enter__(self):
        if self.progress is not None:
            self.progress.__enter__()
            n = self.config.samples
            self.tasks = [self.progress.add_task("samples", total=n, info="")]
            self.tasks += [self.progress.add_task(s.label[:18], total=n, info="")
                           for s in self.config.systems]
        return self

    def __exit__(self, *exc):
        if self.progress is not None:
            self.progress.__exit__(*exc)

    def update(self, p) -> None:
        if self.progress is None:
            return
        from pendulab.stats import interval

        c = self.config
        rate = p.new_samples / p.elapsed_s if p.elapsed_s > 0 and p.new_samples else 0.0
        self.progress.update(self.tasks[0], completed=p.samples_done,
                             info=f"{rate:,.0f} samples/s")
        for task, k in zip(self.tasks[1:], p.successes, strict=True):
            if c.method == "adaptive":
                info = f"{100 * k / p.samples_done:5.2f} % of samples (biased)"
            else:
                lo, hi = interval(k, p.samples_done, c.interval, c.confidence)
                info = (f"{100 * k / p.samples_done:5.2f} % "
                        f"[{100 * lo:.2f}, {100 * hi:.2f}]")
            self.progress.update(task, completed=p.samples_done, info=info)


def roa_cmd(
    controller: Annotated[list[str] | None, typer.Option(
        "--controller", help="zero | constant:VOLTS | lqr (designed on its --model) | a "
                             "policy JSON file; repeat for several systems.")] = None,
    model: Annotated[list[str] | None, typer.Option(
        "--model", help="Model of each system, zipped with --controller (one --model for "
                        "all is fine); default lab.")] = None,
    label: Annotated[list[str] | None, typer.Option(
        "--label", help="Name of each system in the report and figure (default: "
                        "'CONTROLLER on MODEL').")] = None,
    samples: Annotated[int, typer.Option(help="Initial conditions (>= 1).")] = 80_979,
    method: Annotated[str, typer.Option(
        help="uniform (Monte Carlo) | sobol (scrambled QMC) | adaptive (the paper's "
             "neighbourhood scheme; biased fractions).")] = "uniform",
    seed: Annotated[int, typer.Option(help="Seed of the samples (>= 0).")] = 0,
    out: Annotated[Path, typer.Option(
        help="Folder for summary.json, samples.npz, roa.png and the chunk files; rerun "
             "on the same folder to resume.")] = Path("roa"),
    box: Annotated[str | None, typer.Option(help=_BOX_HELP)] = None,
    duration: Annotated[float, typer.Option(help="Seconds per run.")] = 40.0,
    final_window: Annotated[float, typer.Option(
        help="|alpha| < --alpha-limit throughout the last this many seconds.")] = 1.0,
    x_limit: Annotated[float, typer.Option(help="|x| <= this at every step [m].")] = 0.2,
    alpha_limit: Annotated[float, typer.Option(help="Final-window angle bound [rad].")
                           ] = 0.05,
    h: Annotated[float, typer.Option(help="Plant step and control period [s].")] = 0.01,
    integrator: Annotated[str, typer.Option(help="semi-implicit-euler | rk4.")
                          ] = "semi-implicit-euler",
    dtype: Annotated[str, typer.Option(
        help="float32 (tested to give the float64 labels) | float64.")] = "float32",
    interval: Annotated[str, typer.Option(help="clopper-pearson (exact) | wilson.")
                        ] = "clopper-pearson",
    confidence: Annotated[float, typer.Option(help="Interval confidence level.")] = 0.95,
    chunk_size: Annotated[int, typer.Option(
        help="Samples per chunk (the unit written to disk and resumed).")] = 32_768,
    segment: Annotated[float, typer.Option(
        help="Early exit: seconds between drops of trajectories whose cart has left; 0 "
             "turns it off (same labels, slower).")] = 1.0,
    adaptive_initial: Annotated[int, typer.Option(
        help="adaptive: uniform samples of round 0.")] = 5000,
    adaptive_round: Annotated[int, typer.Option(help="adaptive: samples per later round.")
                              ] = 5000,
    adaptive_radius: Annotated[float, typer.Option(
        help="adaptive: first neighbourhood half-width, as a fraction of the box's.")
                               ] = 0.05,
    adaptive_growth: Annotated[float, typer.Option(
        help="adaptive: radius factor per round (>= 1).")] = 1.25,
    params: Annotated[Path | None, typer.Option(
        "--params", help="TOML parameter file for every system (default: the paper's "
                         "table).")] = None,
    progress: Annotated[bool, typer.Option(
        "--progress/--no-progress", help="Show a live progress bar.")] = True,
    plot: Annotated[bool, typer.Option("--plot/--no-plot", help="Draw roa.png.")] = True,
) -> None:
    """Estimate the region of attraction of each system: the stabilised fraction of the
    box with a confidence interval, paired differences, and the paper's pairplot."""
    from pendulab.params import Params
    from pendulab.roa.core import AdaptiveSettings, run_study

    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    p = None if params is None else Params.from_toml(params)
    try:
        adaptive = AdaptiveSettings(initial=adaptive_initial, per_round=adaptive_round,
                                    radius0=adaptive_radius, growth=adaptive_growth)
        # Validate the numbers before designing controllers (an LQR design takes time).
        _config(samples, method, box, duration, h, integrator, final_window, x_limit,
                alpha_limit, dtype, chunk_size, segment, interval, confidence, adaptive,
                systems=None)
        systems = _systems(list(controller or []), list(model or []), list(label or []), p)
        config = _config(samples, method, box, duration, h, integrator, final_window,
                         x_limit, alpha_limit, dtype, chunk_size, segment, interval,
                         confidence, adaptive, systems=systems)
        if seed < 0:
            raise PendulabError(f"seed must be an integer >= 0, got {seed}")
    except PendulabError as err:
        raise _as_option(err) from None
    bar = _Bar(config, progress)
    try:
        with bar:
            result = run_study(config, seed, out, callback=bar.update, plot=plot)
    except KeyboardInterrupt:
        typer.echo(f"interrupted; finished chunks are in {out / 'chunks'}: rerun the same "
                   "command to resume", err=True)
        raise typer.Exit(130) from None
    _report(result)


def _config(samples, method, box, duration, h, integrator, final_window, x_limit,
            alpha_limit, dtype, chunk_size, segment, interval, confidence, adaptive, *,
            systems):
    from pendulab.models import get_model
    from pendulab.roa.core import ROAConfig, System

    if systems is None:  # a placeholder system: validates everything but the controllers
        from pendulab.controllers import zero

        systems = (System("probe", get_model("lab").name, zero()),)
    return ROAConfig(systems=systems, samples=samples, method=method, box=_box(box),
                     duration=duration, h=h, integrator=integrator,
                     final_window=final_window, x_limit=x_limit, alpha_limit=alpha_limit,
                     dtype=dtype, chunk_size=chunk_size,
                     segment=segment if segment > 0 else None, interval=interval,
                     confidence=confidence, adaptive=adaptive)


def _report(result) -> None:
    from pendulab.roa.core import PAPER_ADAPTIVE

    c = result.config
    if result.chunks_loaded:
        typer.echo(f"resumed: {result.chunks_loaded} of {result.chunks_total} chunks loaded "
                   f"from {result.out_dir / 'chunks'}")
    width = max(len(e.label) for e in result.estimates)
    name = {"clopper-pearson": "Clopper-Pearson", "wilson": "Wilson"}.get(c.interval)
    for e in result.estimates:
        line = (f"{e.label:{width}s}  {e.successes:7,d}/{e.n:,} stable = "
                f"{100 * e.fraction:6.2f} %")
        if e.biased:
            line += "  (fraction of the adaptive samples: biased, not a volume fraction)"
        else:
            line += (f"  [{100 * e.ci_low:.2f}, {100 * e.ci_high:.2f}] % "
                     f"({100 * c.confidence:g} % {name})")
        typer.echo(line)
    if c.method == "adaptive":
        paper = ", ".join(f"({s['system']}) {100 * s['successes'] / PAPER_ADAPTIVE['n']:.0f} %"
                          for s in PAPER_ADAPTIVE["systems"])
        typer.echo(f"paper (adaptive, {PAPER_ADAPTIVE['n']:,} samples; also biased): {paper}")
    for d in result.paired:
        text = f"{d.first} - {d.second}: {100 * d.difference:+.2f} %"
        if d.ci_low is not None:
            verdict = (f"{d.larger} is larger" if d.larger is not None
                       else "no difference at this confidence")
            text += (f" [{100 * d.ci_low:+.2f}, {100 * d.ci_high:+.2f}] (paired, Newcombe): "
                     f"{verdict}")
        typer.echo(text)
    typer.echo(f"wrote {', '.join(str(w) for w in result.written)}")
