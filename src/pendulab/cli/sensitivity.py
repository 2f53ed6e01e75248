"""``pendulab sensitivity ...``: parameter sensitivity of the closed loop (paper, section 4).

``local`` writes the scaled sensitivity trajectories ``S = p* dz/dp`` of one run
(:func:`pendulab.sensitivity.local.local_sensitivity`); with ``--method all`` it also compares
the methods (relative mean square errors and timings) and draws the grid of all 12
parameters. ``global`` ranks the parameters of one or more closed loops by their DGSM
bound on the total Sobol index (:mod:`pendulab.sensitivity.dgsm`), validated by SALib's
total indices. Its ``--executor`` runs the closed-loop runs on a process pool, a Dask
cluster or SLURM (:mod:`pendulab._internal.executor`, docs/scale-out.md), in units of
1024 points of the one sample, with the same files as in this process.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab.cli.common import EXECUTOR_HELP
from pendulab.errors import PendulabError

__all__ = ["global_cmd", "local_cmd", "sensitivity_app"]

sensitivity_app = typer.Typer(no_args_is_help=True,
                              help="Parameter sensitivity of the closed loop (section 4).")


@sensitivity_app.command("local")
def local_cmd(
    model: Annotated[str, typer.Option(help="Plant model (see `pendulab models`).")] = "lab",
    controller: Annotated[str, typer.Option(
        help="zero | constant:VOLTS | lqr (designed on --model) | a policy JSON file.")
    ] = "zero",
    x0: Annotated[str, typer.Option(help="Initial state x,x_dot,alpha,alpha_dot (SI).")
                  ] = "0,0,0.1,0",
    horizon: Annotated[float, typer.Option(help="Seconds (the paper: 1 uncontrolled).")
                       ] = 1.0,
    method: Annotated[str, typer.Option(
        help="forward | reverse | complex-step | complex-step-naive | all (the four, "
             "compared).")] = "all",
    h: Annotated[float, typer.Option(help="Integration step [s], as in simulate.")] = 0.01,
    param: Annotated[str, typer.Option(help="Parameter whose trajectories are plotted.")
                     ] = "K_t",
    params: Annotated[Path | None, typer.Option(help="TOML parameter file.")] = None,
    reverse_block: Annotated[int, typer.Option(
        help="Reverse mode: output rows pulled back per backward pass (0 = all at once, "
             "jax.jacrev: memory grows with the horizon squared; 256: the same numbers in "
             "far less memory).")] = 0,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("sensitivity"),
) -> None:
    """Scaled sensitivity trajectories S[t, state, parameter] = p*_k dz_j/dp_k."""
    from pendulab._internal.validate import check_choice
    from pendulab.cli.common import load_params, parse_floats, resolve_controller
    from pendulab.models import get_model
    from pendulab.params import NAMES
    from pendulab.sensitivity import local as sens

    f = get_model(model)
    p = load_params(params)
    ctrl = resolve_controller(controller, f, p)
    z0 = parse_floats(x0, "--x0", (4,))
    check_choice("", "--param", param, NAMES)
    check_choice("", "--method", method, (*sens.METHODS, "all"))
    _check_out(out)
    block = _plan_local(sens.METHODS if method == "all" else (method,), ctrl, horizon, h,
                        reverse_block)
    if method == "all":
        cmp = sens.compare_methods(f, ctrl, z0, horizon, p, h=h, methods=sens.METHODS,
                                   repeats=_REPEATS, reverse_block=block)
        results = [cmp.results[m] for m in sens.METHODS]
        _write_methods_table(cmp, out)
    else:
        results = [sens.local_sensitivity(f, ctrl, z0, horizon, p, method=method, h=h,
                                          reverse_block=block)]
    main = results[0]
    _write_npz(main, out / "sensitivity.npz")
    png = out / f"sensitivity-{param}.png"
    sens.plot_sensitivity(results, param, png)
    sens.plot_sensitivity_grid(results, out / "sensitivity-grid.png")
    typer.echo(f"wrote {out / 'sensitivity.npz'} (S: {main.S.shape[0]} x 4 x 12, method "
               f"{main.method}), {png} and {out / 'sensitivity-grid.png'}")


#: Timed repeats of each method with ``--method all``.
_REPEATS = 3


def _announce(seconds: float, what: str, remedy: str) -> None:
    """One line on stderr before a run estimated to take long (cost model of
    :mod:`pendulab.sensitivity.limits`)."""
    from pendulab._internal.budget import human_seconds
    from pendulab.sensitivity.limits import LONG_RUN_SECONDS

    if seconds >= LONG_RUN_SECONDS:
        typer.echo(f"pendulab: {what}: estimated time about {human_seconds(seconds)}; "
                   f"{remedy} to shorten it", err=True)


def _plan_local(methods: tuple[str, ...], ctrl: Any, horizon: float, h: float,
                reverse_block: int) -> int | None:
    """Bound ``--horizon`` and ``--reverse-block``, refuse a run that would not fit in
    memory and announce a long one, before anything is compiled; returns the API's
    ``reverse_block`` (None for 0)."""
    from pendulab._internal.validate import check_integer
    from pendulab.sensitivity import limits

    block = check_integer("", "--reverse-block", reverse_block, low=0,
                          high=limits.MAX_REVERSE_BLOCK) or None
    n, substeps = limits.check_horizon("", horizon, h, name="--horizon")
    steps = n * substeps
    for m in methods:
        limits.check_local_memory("sensitivity local", m, steps,
                                  limits.policy_widths(ctrl), block, horizon,
                                  flags=("--horizon", "--reverse-block"))
    runs = 1 + (_REPEATS if len(methods) > 1 else 0)
    seconds = runs * sum(limits.local_seconds(m, steps) for m in methods)
    _announce(seconds, f"sensitivity local ({', '.join(methods)}, {steps} steps)",
              "lower --horizon" + (" or leave out reverse mode" if "reverse" in methods
                                   else ""))
    return block


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")


def _write_methods_table(cmp: Any, out: Path) -> None:
    """``methods.md``: the relative MSE of every pair of methods and their run times."""
    from pendulab._internal.io import atomic_write_text

    rows = ["| method | vs | relative MSE |", "|---|---|---:|"]
    rows += [f"| {a} | {b} | {e:.3g} |" for (a, b), e in cmp.errors.items()]
    rows += ["", "| method | seconds (median, compiled) |", "|---|---:|"]
    rows += [f"| {m} | {s:.4g} |" for m, s in cmp.seconds.items()]
    atomic_write_text(out / "methods.md", "\n".join(rows) + "\n")
    typer.echo("\n".join(rows))


def _write_npz(result: Any, path: Path) -> None:

    import numpy as np

    from pendulab._internal.io import atomic_write_bytes, npz_bytes
    from pendulab.models import STATE_NAMES
    from pendulab.params import NAMES

    atomic_write_bytes(path, npz_bytes(t=result.t, z=result.z, S=result.S,
                                       param_names=np.array(NAMES),
                                       state_names=np.array(STATE_NAMES),
                                       method=np.array(result.method)))


_Executor = Annotated[str, typer.Option(
    help=EXECUTOR_HELP + " Here a unit is 1024 points of the one sample (every system's "
    "at once).")]


@sensitivity_app.command("global")
def global_cmd(
    controller: Annotated[list[str] | None, typer.Option(
        "--controller", help="zero | constant:VOLTS | lqr | a policy JSON file; repeat for "
                             "several closed loops. Default: zero.")] = None,
    model: Annotated[list[str] | None, typer.Option(
        "--model", help="Plant model; one for all controllers or one per --controller.")
    ] = None,
    label: Annotated[list[str] | None, typer.Option(
        "--label", help="Name of each closed loop (default CONTROLLER@MODEL).")] = None,
    samples: Annotated[int, typer.Option(
        help="Scrambled Sobol points for the DGSM (a power of 2 keeps it balanced).")
    ] = 1024,
    sobol_samples: Annotated[int, typer.Option(
        help="SALib base sample for the total Sobol indices (a power of 2; 0 = skip; "
             "costs 14x this many runs).")] = 256,
    relative: Annotated[float, typer.Option(
        help="Box half-width relative to each nominal value (0.1 = +/-10 %).")] = 0.1,
    box: Annotated[list[str] | None, typer.Option(
        "--box", help="Per-parameter box: NAME=R (relative half-width) or NAME=LOW:HIGH "
                      "(SI); repeat.")] = None,
    x0: Annotated[str, typer.Option(help="Initial state x,x_dot,alpha,alpha_dot (SI).")
                  ] = "0,0,0.1,0",
    horizon: Annotated[float, typer.Option(help="Seconds of each run.")] = 1.0,
    h: Annotated[float, typer.Option(help="Integration step [s], as in simulate.")] = 0.01,
    bootstrap: Annotated[int, typer.Option(help="Bootstrap resamples of the bound.")] = 1000,
    rank_by: Annotated[str, typer.Option(
        help="Rank by the bound of one state's l2 norm (x, x_dot, alpha, alpha_dot) or "
             "their mean.")] = "mean",
    seed: Annotated[int, typer.Option(help="Seed of the Sobol scrambling and bootstrap.")
                    ] = 0,
    params: Annotated[Path | None, typer.Option(help="TOML nominal parameters.")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress",
                                           help="Show a progress bar.")] = True,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("sensitivity-global"),
    executor: _Executor = "local",
) -> None:
    """DGSM ranking of the 12 parameters (paper section 4.2, Table tab:sensitivity_rankings)."""
    from pendulab.cli.common import load_params, parse_floats
    from pendulab.sensitivity import dgsm

    spec, controllers, models = _check_global(executor, controller, model, label, samples,
                                              sobol_samples, bootstrap, relative, rank_by, seed)
    _check_out(out)
    _plan_global(len(controllers), horizon, h, samples, sobol_samples, bootstrap)
    p = load_params(params)
    the_box = dgsm.ParameterBox.around(p, relative, dgsm.parse_box_overrides(box or []),
                                       where="--box")
    z0 = parse_floats(x0, "--x0", (4,))
    systems = _systems(controllers, models, label, p, z0, horizon, h)
    results, sobols = _run_systems(systems, the_box, spec, out, samples=samples,
                                   sobol_samples=sobol_samples, bootstrap=bootstrap,
                                   seed=seed, progress=progress)
    settings = {"x0": z0, "horizon": horizon, "h": h, "samples": samples,
                "sobol_samples": sobol_samples, "bootstrap": bootstrap, "seed": seed,
                "relative": relative, "box_overrides": box or [],
                "systems": [{"label": n, "controller": c, "model": m}
                            for (n, _), c, m in zip(systems, controllers, models, strict=True)]}
    rankings = dgsm.write_outputs(out, results, sobols, by=rank_by, settings=settings)
    typer.echo((out / "ranking.md").read_text())
    typer.echo(f"wrote {out}/measures.csv, ranking.csv, ranking.md, dgsm.png, summary.json "
               f"({len(rankings)} systems)")


def _check_global(executor: str, controller: list[str] | None, model: list[str] | None,
                  label: list[str] | None, samples: int, sobol_samples: int, bootstrap: int,
                  relative: float, rank_by: str, seed: int
                  ) -> tuple[Any, list[str], list[str]]:
    """Every option of ``global`` that can be checked before any run; returns the
    executor's spec, the controllers and one model per controller."""
    from pendulab._internal.executor import parse_executor
    from pendulab._internal.validate import check_choice, check_integer, check_number, check_seed
    from pendulab.models import STATE_NAMES
    from pendulab.sensitivity.limits import MAX_BOOTSTRAP, MAX_SAMPLES
    from pendulab.sensitivity.sobol import check_base_sample

    spec = parse_executor(executor)
    controllers = controller or ["zero"]
    models = model or ["lab"]
    if len(models) not in (1, len(controllers)):
        raise PendulabError(f"--model: give one model or one per --controller "
                            f"({len(controllers)}), got {len(models)}")
    if label and len(label) != len(controllers):
        raise PendulabError(f"--label: give one per --controller ({len(controllers)}), got "
                            f"{len(label)}")
    check_choice("", "--rank-by", rank_by, ("mean", *STATE_NAMES))
    check_base_sample("", "--sobol-samples", sobol_samples, allow_zero=True)
    check_integer("", "--samples", samples, low=2, high=MAX_SAMPLES)
    check_integer("", "--bootstrap", bootstrap, low=1, high=MAX_BOOTSTRAP)
    check_number("", "--relative", relative, low=0.0, high=1.0, high_open=True)
    check_seed("", seed, "--seed")
    return spec, controllers, models * len(controllers) if len(models) == 1 else models


def _plan_global(systems: int, horizon: float, h: float, samples: int, sobol_samples: int,
                 bootstrap: int) -> None:
    """Bound ``--horizon``, refuse a run that would not fit in memory and announce a
    long one, before any policy is loaded or any run compiled."""
    from pendulab._internal.budget import check_memory
    from pendulab.sensitivity import limits

    n, substeps = limits.check_horizon("", horizon, h, name="--horizon")
    # the count as given: check_memory shows numbers as %g (4.1943e+06)
    check_memory("sensitivity global", "--samples", str(samples),
                 limits.global_bytes(samples, sobol_samples, bootstrap, systems),
                 "lower --samples, --sobol-samples or --bootstrap")
    seconds = limits.global_seconds(samples, sobol_samples, bootstrap, n * substeps, systems)
    _announce(seconds, f"sensitivity global ({systems} x ({samples} + 14 x {sobol_samples}) "
                       f"runs of {n * substeps} steps)",
              "lower --samples, --sobol-samples or --horizon")


def _systems(controllers: list[str], models: list[str], label: list[str] | None, p: Any,
             z0: list[float], horizon: float, h: float) -> list[tuple[str, Any]]:
    """(label, closed loop) per ``--controller``; labels default to CONTROLLER@MODEL."""
    from pendulab.cli.common import resolve_controller
    from pendulab.models import get_model
    from pendulab.sensitivity import dgsm

    systems = []
    for i, (c, m) in enumerate(zip(controllers, models, strict=True)):
        f = get_model(m)
        name = label[i] if label else f"{Path(c).stem if c.endswith('.json') else c}@{f.name}"
        systems.append((name, dgsm.closed_loop(f, resolve_controller(c, f, p), z0, horizon, h=h)))
    return systems


def _run_systems(systems: list[tuple[str, Any]], box: Any, spec: Any, out: Path, *,
                 samples: int, sobol_samples: int, bootstrap: int, seed: int, progress: bool
                 ) -> tuple[list[Any], list[Any]]:
    """The DGSM (and SALib's indices, unless ``sobol_samples`` is 0) of every system,
    under one progress bar per system; here, one system after the other, unless the
    executor ``spec`` is not ``local`` (:func:`_run_on`)."""
    from pendulab._internal.progress import ProgressRows
    from pendulab.params import NAMES
    from pendulab.sensitivity import dgsm

    if spec.kind != "local":
        return _run_on(spec, out, systems, box, samples=samples, sobol_samples=sobol_samples,
                       bootstrap=bootstrap, seed=seed, progress=progress)
    per_system = samples + sobol_samples * (len(NAMES) + 2)
    results, sobols = [], []
    with ProgressRows(progress, label_width=24, transient=True) as bar:
        for name, sys in systems:
            task = bar.add(name[:24], per_system, "runs")
            step = lambda k, task=task: bar.advance(task, k)  # noqa: E731
            results.append(dgsm.global_sensitivity(sys, box, samples=samples, seed=seed,
                                                   n_bootstrap=bootstrap, label=name,
                                                   progress=step))
            sobols.append(dgsm.sobol_total(sys, box, sobol_samples, seed=seed,
                                           progress=step) if sobol_samples else None)
    return results, sobols


def _run_on(spec: Any, out: Path, systems: list[tuple[str, Any]], box: Any, *, samples: int,
            sobol_samples: int, bootstrap: int, seed: int, progress: bool
            ) -> tuple[list[Any], list[Any]]:
    """:func:`_run_systems` on the executor ``spec``: the DGSM blocks of every system are
    its units at once, then SALib's runs system by system (their samples are large:
    one at a time in memory, as in process)."""
    from pendulab._internal.executor import open_executor
    from pendulab._internal.progress import ProgressRows
    from pendulab.params import NAMES
    from pendulab.sensitivity import dgsm

    per_system = samples + sobol_samples * (len(NAMES) + 2)
    with (open_executor(spec, log_dir=out / "submitit") as ex,
          ProgressRows(progress, label_width=24, transient=True) as bar):
        tasks = [bar.add(name[:24], per_system, "runs") for name, _ in systems]
        # every finished block kept in --out/blocks: a rerun computes only the missing
        results = dgsm.global_sensitivities(
            systems, box, samples=samples, seed=seed, n_bootstrap=bootstrap, executor=ex,
            progress=lambda i, k: bar.advance(tasks[i], k), store=out / "blocks")
        sobols = [dgsm.sobol_total(sys, box, sobol_samples, seed=seed, executor=ex,
                                   progress=lambda k, t=t: bar.advance(t, k),
                                   store=out / "blocks")
                  if sobol_samples else None for (_, sys), t in zip(systems, tasks, strict=True)]
    return results, sobols
