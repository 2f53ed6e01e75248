"""``pendulab roa``: region-of-attraction study from the command line (paper, section 4.3).

:func:`roa_cmd` is registered on the main app in :mod:`pendulab.cli`
(``app.command("roa")(roa_cmd)``). It builds a :class:`pendulab.roa.ROAConfig` from the
options, runs :func:`pendulab.roa.run_study` with a progress bar (samples/s, the running
fraction of every system with its interval) and prints the estimates. Rerunning the same
command on the same ``--out`` resumes from the finished chunks. Every bad option raises
one :class:`~pendulab.errors.PendulabError` line that names it
(``--samples = 0 is out of range: allowed an integer in [1, 1000000000]``); a study that
would not fit in this machine's memory or disk is refused before it starts, and a long
one prints its estimated time. ``--executor`` runs the chunks on a process pool, a Dask
cluster or SLURM (:mod:`pendulab._internal.executor`, docs/scale-out.md) with the same
result. What the study repairs on the way (a damaged chunk file
recomputed, float32 overflow recomputed in float64) is one ``pendulab: warning:`` line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab._internal.lock import RunLock
from pendulab._internal.progress import ProgressRows
from pendulab.cli.common import EXECUTOR_HELP
from pendulab.errors import PendulabError
from pendulab.stats import interval

__all__ = ["roa_cmd"]

_BOX_HELP = ("Sampling box: 4 half-widths (x, x_dot, alpha, alpha_dot: the box is +/- them), "
             "LOW,HIGH for all four states, or 8 numbers (the low corner, then the high "
             "corner). SI units; write --box=-0.2,0.2 when it starts with a minus. "
             "Default: the paper's D.")

#: Where a check names a value (its ``where: field``) -> the option that sets it.
_OPTIONS = {
    "ROAConfig": {"samples": "--samples", "method": "--method", "box": "--box",
                  "duration": "--duration", "final_window": "--final-window", "h": "--h",
                  "x_limit": "--x-limit", "alpha_limit": "--alpha-limit",
                  "dtype": "--dtype", "chunk_size": "--chunk-size", "segment": "--segment",
                  "interval": "--interval", "confidence": "--confidence",
                  "integrator": "--integrator", "systems": "--label"},
    "AdaptiveSettings": {"initial": "--adaptive-initial", "per_round": "--adaptive-round",
                         "radius0": "--adaptive-radius", "growth": "--adaptive-growth"},
    "System": {"label": "--label"},
    "parse_box": {"box": "--box"},
}


def _as_option(err: PendulabError) -> PendulabError:
    """Rephrase ``ROAConfig: samples = 0 ...`` as ``--samples = 0 ...``: the user gave
    an option, not a config field."""
    text = str(err)
    for where, fields in _OPTIONS.items():
        if not text.startswith(where + ": "):
            continue
        rest = text[len(where) + 2:]
        for name, option in fields.items():
            if rest.startswith(name + " = "):
                return PendulabError(option + rest[len(name):])
            if rest.startswith((name + " ", name + ": ")):
                return PendulabError(f"{option}: {rest[len(name):].lstrip(': ')}")
    return err


def _box(text: str | None) -> Any:
    from pendulab._internal.validate import parse_floats
    from pendulab.roa import PAPER_BOX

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
    from pendulab.roa import System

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
    """Progress rows: one for the samples (rate, time) and one per system with its
    running fraction and interval."""

    def __init__(self, config, enabled: bool) -> None:
        self.config, self.tasks = config, []
        self.rows = ProgressRows(enabled, label_width=18, bar_width=16)

    def __enter__(self):
        self.rows.__enter__()
        n = self.config.samples
        self.tasks = [self.rows.add(label[:18], n)
                      for label in ("samples", *(s.label for s in self.config.systems))]
        return self

    def __exit__(self, *exc):
        self.rows.__exit__(*exc)

    def update(self, p) -> None:
        c = self.config
        rate = p.new_samples / p.elapsed_s if p.elapsed_s > 0 and p.new_samples else 0.0
        self.rows.update(self.tasks[0], p.samples_done, f"{rate:,.0f} samples/s")
        for task, k in zip(self.tasks[1:], p.successes, strict=True):
            if c.method == "adaptive":
                info = f"{100 * k / p.samples_done:5.2f} % of samples (biased)"
            else:
                lo, hi = interval(k, p.samples_done, c.interval, c.confidence)
                info = (f"{100 * k / p.samples_done:5.2f} % "
                        f"[{100 * lo:.2f}, {100 * hi:.2f}]")
            self.rows.update(task, p.samples_done, info)


_Controllers = Annotated[list[str] | None, typer.Option(
    "--controller", help="zero | constant:VOLTS | lqr (designed on its --model) | a policy "
                         "JSON file; repeat for several systems.")]
_Models = Annotated[list[str] | None, typer.Option(
    "--model", help="Model of each system, zipped with --controller (one --model for all "
                    "is fine); default lab.")]
_Labels = Annotated[list[str] | None, typer.Option(
    "--label", help="Name of each system in the report and figure (default: "
                    "'CONTROLLER on MODEL').")]
_Samples = Annotated[int, typer.Option(
    help="Initial conditions (1 to 1e9; refused when the machine lacks the memory or disk).")]
_Method = Annotated[str, typer.Option(
    help="uniform (Monte Carlo) | sobol (scrambled QMC) | adaptive (the paper's "
         "neighbourhood scheme; biased fractions).")]
_Seed = Annotated[int, typer.Option(help="Seed of the samples (>= 0).")]
_Out = Annotated[Path, typer.Option(
    help="Folder for summary.json, samples.npz, roa.png and the chunk files; rerun on the "
         "same folder to resume.")]
_Box = Annotated[str | None, typer.Option(help=_BOX_HELP)]
_Duration = Annotated[float, typer.Option(
    help="Seconds per run (at most 1e6 plant steps: 10,000 s at --h 0.01).")]
_FinalWindow = Annotated[float, typer.Option(
    help="|alpha| < --alpha-limit throughout the last this many seconds.")]
_XLimit = Annotated[float, typer.Option(help="|x| <= this at every step [m].")]
_AlphaLimit = Annotated[float, typer.Option(help="Final-window angle bound [rad].")]
_H = Annotated[float, typer.Option(help="Plant step and control period [s].")]
_Integrator = Annotated[str, typer.Option(help="semi-implicit-euler | rk4.")]
_Dtype = Annotated[str, typer.Option(
    help="float32 (tested to give the float64 labels; a system that overflows it is run "
         "in float64) | float64.")]
_Interval = Annotated[str, typer.Option(help="clopper-pearson (exact) | wilson.")]
_Confidence = Annotated[float, typer.Option(help="Interval confidence level.")]
_ChunkSize = Annotated[int, typer.Option(
    help="Samples per chunk (the unit written to disk and resumed; at most 4,194,304, and "
         "at most 100,000 chunks).")]
_Segment = Annotated[float, typer.Option(
    help="Early exit: seconds between drops of trajectories whose cart has left; 0 turns "
         "it off (same labels, slower).")]
_AdaptiveInitial = Annotated[int, typer.Option(help="adaptive: uniform samples of round 0.")]
_AdaptiveRound = Annotated[int, typer.Option(help="adaptive: samples per later round.")]
_AdaptiveRadius = Annotated[float, typer.Option(
    help="adaptive: first neighbourhood half-width, as a fraction of the box's.")]
_AdaptiveGrowth = Annotated[float, typer.Option(
    help="adaptive: radius factor per round (>= 1).")]
_ParamsFile = Annotated[Path | None, typer.Option(
    "--params", help="TOML parameter file for every system (default: the paper's table).")]
_Progress = Annotated[bool, typer.Option(
    "--progress/--no-progress", help="Show a live progress bar.")]
_Plot = Annotated[bool, typer.Option("--plot/--no-plot", help="Draw roa.png.")]
_Executor = Annotated[str, typer.Option(
    help=EXECUTOR_HELP + " Here a unit is one chunk; not for --method adaptive.")]


def roa_cmd(
    controller: _Controllers = None, model: _Models = None, label: _Labels = None,
    samples: _Samples = 80_979, method: _Method = "uniform", seed: _Seed = 0,
    out: _Out = Path("roa"), box: _Box = None, duration: _Duration = 40.0,
    final_window: _FinalWindow = 1.0, x_limit: _XLimit = 0.2, alpha_limit: _AlphaLimit = 0.05,
    h: _H = 0.01, integrator: _Integrator = "semi-implicit-euler", dtype: _Dtype = "float32",
    interval: _Interval = "clopper-pearson", confidence: _Confidence = 0.95,
    chunk_size: _ChunkSize = 32_768, segment: _Segment = 1.0,
    adaptive_initial: _AdaptiveInitial = 5000, adaptive_round: _AdaptiveRound = 5000,
    adaptive_radius: _AdaptiveRadius = 0.05, adaptive_growth: _AdaptiveGrowth = 1.25,
    params: _ParamsFile = None, progress: _Progress = True, plot: _Plot = True,
    executor: _Executor = "local",
) -> None:
    """Estimate the region of attraction of each system: the stabilised fraction of the
    box with a confidence interval, paired differences, and the paper's pairplot."""
    from pendulab._internal.executor import parse_executor
    from pendulab.params import Params

    spec = parse_executor(executor)
    if spec.kind != "local" and method == "adaptive":
        raise PendulabError(f"--executor {spec.text}: --method adaptive runs its rounds in "
                            "order (each depends on the rounds before it); use --executor "
                            "local")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    p = None if params is None else Params.from_toml(params)
    settings = dict(samples=samples, method=method, box=box, duration=duration, h=h,
                    integrator=integrator, final_window=final_window, x_limit=x_limit,
                    alpha_limit=alpha_limit, dtype=dtype, chunk_size=chunk_size,
                    segment=segment, interval=interval, confidence=confidence)
    rounds = dict(initial=adaptive_initial, per_round=adaptive_round,
                  radius0=adaptive_radius, growth=adaptive_growth)
    try:
        config = _checked_config(settings, rounds, seed, lambda: _systems(
            list(controller or []), list(model or []), list(label or []), p))
    except PendulabError as err:
        raise _as_option(err) from None
    _check_size(config, out)
    result = _run(config, seed, out, spec, progress, plot)
    _report(result)


def _run(config, seed: int, out: Path, spec, progress: bool, plot: bool):
    from pendulab._internal.executor import open_executor
    from pendulab.roa import run_study

    bar = _Bar(config, progress)
    try:
        # the folder's lock before the workers and the progress rows: a refused run
        # starts and draws nothing
        with (RunLock(out, "region-of-attraction study"),
              open_executor(spec, log_dir=out / "submitit") as ex, bar):
            return run_study(config, seed, out, callback=bar.update, plot=plot, executor=ex)
    except KeyboardInterrupt:
        typer.echo(f"interrupted; finished chunks are in {out / 'chunks'}: rerun the same "
                   "command to resume", err=True)
        raise typer.Exit(130) from None


def _check_size(config, out: Path) -> None:
    """Refuse a study this machine cannot hold (naming the flags); announce a long one."""
    from pendulab._internal.budget import human_seconds
    from pendulab.roa import check_resources, estimated_seconds

    check_resources(config, out, where="roa", samples_flag="--samples",
                    chunk_flag="--chunk-size")
    seconds = estimated_seconds(config)
    if seconds > 600:
        typer.echo(f"roa: estimated time up to about {human_seconds(seconds)} on one core "
                   "(the early exit usually cuts it several-fold)", err=True)


def _checked_config(settings: dict[str, Any], rounds: dict[str, Any], seed: int,
                    systems: Any):
    """The study's ROAConfig; every number is checked before ``systems()`` designs the
    controllers (an LQR design takes time)."""
    from pendulab._internal.validate import check_seed
    from pendulab.controllers import zero
    from pendulab.roa import AdaptiveSettings, System

    adaptive = AdaptiveSettings(**rounds)
    probe = (System("probe", "lab", zero()),)  # validates everything but the controllers
    _config(settings, adaptive, probe)
    config = _config(settings, adaptive, systems())
    check_seed("", seed, "--seed")
    return config


def _config(settings: dict[str, Any], adaptive: Any, systems: Any):
    from pendulab.roa import ROAConfig

    s = dict(settings)
    segment = s.pop("segment")
    return ROAConfig(systems=systems, **{**s, "box": _box(s["box"])},
                     segment=segment if segment > 0 else None, adaptive=adaptive)


def _report(result) -> None:
    from pendulab.roa import PAPER_ADAPTIVE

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
    if c.method == "adaptive" and c.adaptive.rounds(c.samples) > 1:  # else it warned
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
