"""``pendulab lab``: the virtual lab from the command line (``docs/virtual-lab.md``).

:func:`lab_cmd` is registered on the main app in :mod:`pendulab.cli`. It parses options,
loads the preset and the controllers, and calls :func:`pendulab.virtual_lab.lab.run_protocol`
and :func:`pendulab.virtual_lab.report.write_report` (or, with ``--sweep``,
:func:`pendulab.virtual_lab.sweeps.sweep` and :func:`~pendulab.virtual_lab.report.write_sweep`;
with ``--excite``, :func:`pendulab.virtual_lab.excite.run_experiment` and
:func:`~pendulab.virtual_lab.report.write_experiment`), so the API and the command give
the same numbers. ``--executor`` runs a sweep's values on a process pool, a Dask cluster
or SLURM (:mod:`pendulab._internal.executor`, docs/scale-out.md) with the same files.
Every bad option raises one :class:`~pendulab.errors.PendulabError` line (exit code 2).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from pendulab._internal.validate import out_of_range, parse_floats
from pendulab.cli.common import (
    LiveOption,
    LiveToOption,
    LoopLimits,
    ParamsOption,
    SafetyFilterOption,
    live_sink,
    load_params,
    named_controllers,
    with_safety_filter,
)
from pendulab.errors import PendulabError

__all__ = ["lab_cmd", "parse_sweep", "parse_true_offset"]

_POLICY_HELP = ("Controller: a policy file (pendulab.policy/1), lqr (designed on the lab "
                "model with the nominal parameters), zero or constant:VOLTS; repeat for "
                "several. With --excite --mounting upright: the one balancing controller "
                "(default lqr).")
_PRESET_HELP = ("ideal | quanser-ip02 | unknown:SEED (a hidden rig: parameters and unmodelled "
                "effects drawn from a documented distribution, kept secret) | a TOML file "
                "with the same schema.")
_TAP_CALIBRATION_HELP = ("energy (the same push for every controller) | closed-loop (the push "
                         "that deflects this controller's pendulum by the angle in the "
                         "training simulation); preset: energy.")
_START_HELP = ("Where each run starts: hand-raise (preset: raised by hand, engaged at 0.05 "
               "rad) | near-upright | hanging (at rest, for a swing-up such as --policy "
               "swingup: the angle watchdog off, the track's on; docs/swingup.md).")
_SWEEP_HELP = ("KNOB=V1,V2,...: instead of the protocol report, survival against one "
               "imperfection (delay [samples], cutoff [Hz], friction [N], rate [Hz], "
               "x_noise [m], alpha_noise [rad], or a parameter name such as B_c: relative "
               "error of the true value); repeat for several sweeps.")


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``KNOB=V1,V2,...`` -> (knob, values); values finite numbers."""
    from pendulab.virtual_lab.sweeps import knob_label

    knob, sep, rest = text.partition("=")
    knob = knob.strip()
    if not sep or not knob:
        raise out_of_range("", "--sweep", text, "KNOB=V1,V2,... (e.g. delay=0,1,2,4)")
    knob_label(knob)
    values = parse_floats(rest, f"--sweep {knob}")
    if not values:
        raise out_of_range("", f"--sweep {knob}", rest, "one or more comma-separated "
                           "finite numbers")
    return knob, values


_EXECUTOR_HELP = ("With --sweep: where the values run, one unit each: local (here, in "
                  "order) | processes:N | dask:ADDRESS | dask:local[:N] | slurm:local | "
                  "slurm:partition=P,time=MIN,mem=GB,cpus=C. Same files on every one; "
                  "see docs/scale-out.md.")
_EXCITE_HELP = ("chirp | prbs | steps | free-swing: instead of the protocol, an "
                "identification experiment; writes pendulab.log/1 logs "
                "<signal>-<mounting>-<i>.csv, truth.toml and config.toml into --out.")
_AMPLITUDE_HELP = ("With --excite: the cart reference's amplitude [m] hanging (0.05), the "
                   "added voltage's [V] upright (1), the release angle [rad] of a hanging "
                   "free swing (0.349).")


_REVEAL_HELP = ("With a hidden rig (--preset unknown:SEED): write its truth too "
                "(config.toml in full, truth.toml, the logs' true-state columns).")


def parse_true_offset(text: str) -> dict[str, float]:
    """``B_c=0.3,B_p=-0.4`` -> ``{"B_c": 0.3, "B_p": -0.4}`` (relative offsets of the true
    parameters, ``[plant] param_offset``); names from the parameter table."""
    from pendulab.params import NAMES

    out: dict[str, float] = {}
    for item in (i for i in str(text).split(",") if i.strip()):
        name, sep, value = (part.strip() for part in item.partition("="))
        if not sep or name not in NAMES or name in out:
            raise out_of_range("", "--true-offset", text, "NAME=REL,... with each NAME once, "
                               f"one of {', '.join(NAMES)} (e.g. B_c=0.3,J_m=-0.2)")
        try:
            out[name] = float(value)
        except ValueError:
            out[name] = math.nan
        if not math.isfinite(out[name]):
            raise out_of_range("", f"--true-offset {name}", value, "a finite number "
                               "(relative: 0.3 is +30 %)")
    if not out:
        raise out_of_range("", "--true-offset", text, "NAME=REL,... (e.g. B_c=0.3)")
    return out


_TRUE_OFFSET_HELP = ("NAME=REL,...: the true parameters' relative offsets ([plant] "
                     "param_offset), e.g. B_c=0.3,B_p=-0.4,J_m=0.2 (0.3: +30 %).")


def lab_cmd(
    policy: Annotated[list[str] | None, typer.Option("--policy", help=_POLICY_HELP)] = None,
    preset: Annotated[str, typer.Option(help=_PRESET_HELP)] = "quanser-ip02",
    runs: Annotated[int | None, typer.Option(help="Runs per controller (preset: 5).")] = None,
    duration: Annotated[float | None, typer.Option(
        help="Seconds per run after engagement (preset: 40; with --excite: 30 for chirp, "
             "20 for the others).")] = None,
    seed: Annotated[int | None, typer.Option(
        help="Seed of the runs' initial states, parameters and noise (preset: 0).")] = None,
    taps: Annotated[str | None, typer.Option(
        help="Taps TIME:ANGLE<deg|rad>, comma-separated, e.g. 10:+14deg,20:-14deg "
             "(+: counter-clockwise).")] = None,
    tap_calibration: Annotated[str | None, typer.Option(help=_TAP_CALIBRATION_HELP)] = None,
    start: Annotated[str | None, typer.Option(help=_START_HELP)] = None,
    rate: Annotated[float | None, typer.Option(
        help="Controller rate [Hz] (preset: 500; 100 as in training).")] = None,
    delay: Annotated[int | None, typer.Option(
        help="Loop delay in controller samples (preset: 1).")] = None,
    params: ParamsOption = None,
    sweep: Annotated[list[str] | None, typer.Option("--sweep", help=_SWEEP_HELP)] = None,
    excite: Annotated[str | None, typer.Option(help=_EXCITE_HELP)] = None,
    mounting: Annotated[str | None, typer.Option(
        help="With --excite: hanging (position loop, default) | upright (balancing).")] = None,
    amplitude: Annotated[float | None, typer.Option(help=_AMPLITUDE_HELP)] = None,
    true_offset: Annotated[str | None, typer.Option(help=_TRUE_OFFSET_HELP)] = None,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("lab"),
    plots: Annotated[bool, typer.Option(help="Draw the figures.")] = True,
    executor: Annotated[str, typer.Option(help=_EXECUTOR_HELP)] = "local",
    reveal: Annotated[bool, typer.Option("--reveal", help=_REVEAL_HELP)] = False,
    safety_filter: SafetyFilterOption = False,
    live: LiveOption = False,
    live_to: LiveToOption = "spawn",
) -> None:
    """Run controllers through the virtual lab: the paper's protocol on a realistic rig.

    Writes a CSV per run, summary.csv, summary.md and figures (x and alpha per run, as in
    the paper's appendix) into --out; with --sweep, survival against one imperfection;
    with --excite, the logs of an identification experiment. With --live, each run goes
    to the viewer as it is written (the lab computes its runs together, in one batch).
    """
    from pendulab.virtual_lab.config import parse_taps

    sink = live_sink(live, live_to)
    if sink is not None and sweep:
        raise PendulabError("--live: not with --sweep (a sweep writes no run logs)")
    spec = _executor(executor, bool(sweep) and excite is None)
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    given = {"--sweep": sweep, "--taps": taps, "--tap-calibration": tap_calibration,
             "--mounting": mounting, "--amplitude": amplitude}
    cfg = _config(preset, reveal, {
        "protocol": _given(runs=runs, duration=duration, seed=seed, start=start,
                           tap_calibration=tap_calibration,
                           taps=None if taps is None else parse_taps(taps)),
        "loop": _given(rate=rate, delay=delay),
        "plant": {} if true_offset is None else {
            "param_offset": parse_true_offset(true_offset)}})
    p = None if params is None else load_params(params)
    if excite is not None:
        _run_excite(excite, mounting, amplitude, policy, cfg, p, out, given,
                    _given(duration=duration, seed=seed, runs=runs), reveal, sink)
        return
    for flag in ("--mounting", "--amplitude"):
        if given[flag] is not None:
            raise PendulabError(f"{flag}: only with --excite (an identification experiment)")
    _run_protocol_cmd(policy, cfg, sweep, p, out, plots, spec, reveal, safety_filter, sink)


def _stream_runs(sink: str | None, runs: list[tuple[str, object]], cfg) -> None:
    """``--live``: each written run (a name and its ``RunLog``) to the viewer, one
    recording each, as fast as it goes (the runs are computed: scrub them on the viewer's
    timeline; ``pendulab replay --speed 1`` plays one at the rig's pace)."""
    if sink is None:
        return
    from pendulab.telemetry import log_rows, sink_for, stream_rows, view_limits

    for name, log in runs:
        limits = view_limits(cfg.safety.x_limit, cfg.safety.alpha_limit,
                             log.mounting == "hanging")
        stream_rows(log_rows(log), sink_for(sink, name), f"pendulab lab {name}", limits)
    typer.echo(f"streamed {len(runs)} run(s) to {sink}", err=True)


def _config(preset: str, reveal: bool, changes: dict):
    """``--preset`` with the options' changes; ``--reveal`` only for a hidden rig."""
    from pendulab.virtual_lab.config import load_config

    base = load_config(preset, "--preset", "")
    if base.hidden and changes.get("plant"):
        raise PendulabError(f"--true-offset: not with a hidden rig ({base.name} has true "
                            "parameters of its own); use quanser-ip02 or a TOML file")
    cfg = _with_option_names(base, changes)
    if reveal and not cfg.hidden:
        raise PendulabError(f"--reveal: only with a hidden rig (--preset unknown:SEED); "
                            f"{cfg.name} shows its values in config.toml anyway")
    return cfg


def _executor(text: str, sweeps: bool):
    """``--executor``: its spec; anything but ``local`` only for sweeps."""
    from pendulab._internal.executor import parse_executor

    spec = parse_executor(text)
    if spec.kind != "local" and not sweeps:
        raise PendulabError(f"--executor {spec.text}: only with --sweep (each value is one "
                            "unit); the protocol report and --excite run here, with "
                            "--executor local")
    return spec


def _run_protocol_cmd(policy, cfg, sweep, p, out: Path, plots: bool, spec,
                      reveal: bool, safety_filter: bool = False,
                      sink: str | None = None) -> None:
    """The command without --excite: the protocol report, or --sweep."""
    from pendulab.virtual_lab.config import check_resources

    if not policy:
        raise PendulabError("--policy: give at least one controller (e.g. --policy lqr "
                            "--policy lab.json)")
    sweeps = [parse_sweep(s) for s in sweep or []]  # all checked before any run
    # a sweep keeps one value's records at a time and writes no run CSV
    check_resources(cfg, len(policy), None if sweeps else out)
    loop = LoopLimits.of_lab(cfg, p)
    controllers = named_controllers(list(policy), "lab", p, "--policy", loop)
    if safety_filter:
        controllers = with_safety_filter(controllers, "lab", p, loop)
    if sweeps:
        _run_sweeps(controllers, cfg, sweeps, p, out, plots, spec, reveal)
    else:
        _run_report(controllers, cfg, p, out, plots, reveal, sink)


def _run_excite(signal: str, mounting: str | None, amplitude: float | None, policy, cfg, p,
                out: Path, given: dict, options: dict, reveal: bool,
                sink: str | None = None) -> None:
    """``--excite``: one experiment's logs, truth and config, and a line per log."""
    from pendulab._internal.validate import check_choice
    from pendulab.virtual_lab.config import check_resources
    from pendulab.virtual_lab.excite import MOUNTINGS, SIGNALS, run_experiment
    from pendulab.virtual_lab.report import write_experiment

    check_choice("", "--excite", signal, SIGNALS)
    mounting = check_choice("", "--mounting", "hanging" if mounting is None else mounting,
                            MOUNTINGS)
    for flag in ("--sweep", "--taps", "--tap-calibration"):
        if given[flag]:
            raise PendulabError(f"{flag}: not with --excite (an experiment runs one "
                                "signal, without taps)")
    controller, name = None, None
    if mounting == "hanging" and policy:
        raise PendulabError("--policy: not with --mounting hanging (the cart is "
                            "position-controlled); give it with --mounting upright")
    if mounting == "upright":
        if policy and len(policy) > 1:
            raise PendulabError("--policy: give one balancing controller with --excite")
        ((name, controller),) = named_controllers(policy or ["lqr"], "lab", p,
                                                  "--policy").items()
    try:
        res, logs = run_experiment(signal, cfg, p, mounting=mounting, controller=controller,
                                   amplitude=amplitude, name=name, **options)
    except PendulabError as err:
        text = str(err)
        if text.startswith("run_experiment: amplitude"):
            raise PendulabError("--" + text.removeprefix("run_experiment: ")) from None
        raise
    check_resources(res.config, 1, out)  # the logs' disk, before anything is written
    written = write_experiment(res, out, f"{signal}-{mounting}", reveal=reveal)
    for path, log, m in zip(written, logs, res.metrics, strict=False):
        end = "ran to the end" if m.survived else f"stopped at {m.fail_time:.2f} s ({m.reason})"
        typer.echo(f"{path}: {len(log.t)} samples at {log.rate_hz:g} Hz, {end}")
    rest = [p.name for p in written[len(logs):]]
    typer.echo(f"wrote {len(logs)} log(s) and {', '.join(rest)} into {out}")
    _stream_runs(sink, [(path.stem, log) for path, log in zip(written, logs, strict=False)],
                 res.config)


def _given(**values) -> dict:
    """The options the user gave (typer passes None for the others)."""
    return {k: v for k, v in values.items() if v is not None}


def _run_sweeps(controllers, cfg, sweeps, p, out: Path, plots: bool, spec,
                reveal: bool) -> None:
    """``--sweep``: survival per knob value, printed and written with the config."""
    from pendulab._internal.executor import open_executor
    from pendulab.virtual_lab.report import write_sweep
    from pendulab.virtual_lab.sweeps import sweep as run_sweep

    written = []
    # one pool or cluster for every sweep: its workers compile the lab's loop once
    with open_executor(spec, log_dir=out / "submitit") as ex:
        for knob, values in sweeps:
            res = run_sweep(controllers, cfg, knob, values, p, executor=ex)
            for name in res.survived:
                pairs = ", ".join(f"{v:g}: {k}/{res.runs}" for v, k in
                                  zip(res.values, res.survived[name], strict=True))
                typer.echo(f"{name:16s} {knob} -> survived {pairs}")
            written += write_sweep(res, out, plots=plots)
    cfg.to_toml(out / "config.toml", reveal)
    typer.echo(f"wrote {', '.join(str(w) for w in [*written, out / 'config.toml'])}")


def _run_report(controllers, cfg, p, out: Path, plots: bool, reveal: bool,
                sink: str | None = None) -> None:
    """The protocol report: every run of every controller, and a line per controller."""
    from pendulab.virtual_lab.lab import run_protocol
    from pendulab.virtual_lab.report import slug, write_report

    results = run_protocol(controllers, cfg, p)
    written = write_report(results, out, plots=plots, reveal=reveal)
    for name, res in results.items():
        fails = ", ".join(f"#{m.run} {m.reason}" + (f" at {m.fail_time:.2f} s" if
                                                   math.isfinite(m.fail_time) else "")
                          for m in res.metrics if not m.survived) or "no failures"
        tv = sorted(m.voltage_tv_per_s for m in res.metrics)[len(res.metrics) // 2]
        share = res.intervention_share
        filt = "" if share is None else f"; the filter intervened in {100 * share:.2f} %"
        typer.echo(f"{name:16s} survived {res.survived}/{len(res.metrics)} ({fails}); "
                   f"median V TV {tv:.1f} V/s{filt}")
        if cfg.protocol.start == "hanging":
            typer.echo(f"{'':16s} {_swing_line(res)}")
    typer.echo(f"wrote {len(written)} files into {out} (summary.md, summary.csv, ...)")
    _stream_runs(sink, [(f"{slug(name)}-run-{i + 1}", res.log(i, reveal)) for name, res in
                        results.items() for i in range(len(res.metrics))], cfg)


def _swing_line(res) -> str:
    """From hanging: how many got up, how fast, how far the cart went, falls."""
    import numpy as np

    up = [m.t_upright for m in res.metrics if math.isfinite(m.t_upright)]
    fast = (f", time to upright median {np.median(up):.2f} s, max {max(up):.2f} s"
            if up else "")
    return (f"from hanging: up {len(up)}/{len(res.metrics)}{fast}; largest |x| "
            f"{max(m.max_abs_x for m in res.metrics):.3f} m; falls "
            f"{sum(m.falls for m in res.metrics)}, recovered "
            f"{sum(m.recoveries for m in res.metrics)}")


#: The prefix of a LabConfig error about a field -> the option that sets it.
_OPTIONS = {"[protocol]: runs": "--runs", "[protocol]: duration": "--duration",
            "[protocol]: seed": "--seed", "[protocol]: tap_calibration": "--tap-calibration",
            "[protocol]: taps": "--taps", "[protocol]: start": "--start",
            "[loop]: rate": "--rate", "[loop]: delay": "--delay",
            "[plant]: param_offset.": "--true-offset "}


def _with_option_names(cfg, changes):
    """Apply the option overrides, naming the option (not the TOML key) in any error:
    ``options [loop]: delay = -1 ...`` becomes ``--delay = -1 ...``."""
    try:
        return cfg.replace("options", **changes)
    except PendulabError as err:
        text = str(err)
        for key, option in _OPTIONS.items():
            prefix = f"options {key}"
            if text.startswith(prefix):
                raise PendulabError(option + text[len(prefix):]) from None
        raise
