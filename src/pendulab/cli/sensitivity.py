"""``pendulab sensitivity ...``: parameter sensitivity of the closed loop (paper, section 4).

``local`` writes the scaled sensitivity trajectories ``S = p* dz/dp`` of one run
(:func:`pendulab.sensitivity.local.local_sensitivity`); with ``--method all`` it also compares
the methods (relative mean square errors and timings) and draws the grid of all 12
parameters. ``global`` ranks the parameters of one or more closed loops by their DGSM
bound on the total Sobol index (:mod:`pendulab.sensitivity.dgsm`), validated by SALib's
total indices.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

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
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("sensitivity"),
) -> None:
    """Scaled sensitivity trajectories S[t, state, parameter] = p*_k dz_j/dp_k."""
    import io

    import numpy as np

    from pendulab._internal.io import atomic_write_bytes, atomic_write_text
    from pendulab.cli.common import load_params, parse_floats, resolve_controller
    from pendulab.errors import PendulabError
    from pendulab.models import STATE_NAMES, get_model
    from pendulab.params import NAMES
    from pendulab.sensitivity import local as sens

    f = get_model(model)
    p = load_params(params)
    ctrl = resolve_controller(controller, f, p)
    z0 = parse_floats(x0, "--x0", (4,))
    if param not in NAMES:
        raise PendulabError(f"--param: unknown parameter {param!r}; allowed {', '.join(NAMES)}")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    if method == "all":
        cmp = sens.compare_methods(f, ctrl, z0, horizon, p, h=h, methods=sens.METHODS)
        results = [cmp.results[m] for m in sens.METHODS]
        rows = ["| method | vs | relative MSE |", "|---|---|---:|"]
        rows += [f"| {a} | {b} | {e:.3g} |" for (a, b), e in cmp.errors.items()]
        rows += ["", "| method | seconds (median, compiled) |", "|---|---:|"]
        rows += [f"| {m} | {s:.4g} |" for m, s in cmp.seconds.items()]
        atomic_write_text(out / "methods.md", "\n".join(rows) + "\n")
        typer.echo("\n".join(rows))
    else:
        if method not in sens.METHODS:
            raise PendulabError(f"--method: unknown method {method!r}; allowed "
                                f"{', '.join((*sens.METHODS, 'all'))}")
        results = [sens.local_sensitivity(f, ctrl, z0, horizon, p, method=method, h=h)]
    main = results[0]
    buf = io.BytesIO()
    np.savez(buf, t=main.t, z=main.z, S=main.S, param_names=np.array(NAMES),
             state_names=np.array(STATE_NAMES), method=np.array(main.method))
    atomic_write_bytes(out / "sensitivity.npz", buf.getvalue())
    png = out / f"sensitivity-{param}.png"
    sens.plot_sensitivity(results, param, png)
    sens.plot_sensitivity_grid(results, out / "sensitivity-grid.png")
    typer.echo(f"wrote {out / 'sensitivity.npz'} (S: {main.S.shape[0]} x 4 x 12, method "
               f"{main.method}), {png} and {out / 'sensitivity-grid.png'}")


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
) -> None:
    """DGSM ranking of the 12 parameters (paper section 4.2, Table tab:sensitivity_rankings)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from pendulab._internal.validate import count
    from pendulab.cli.common import load_params, parse_floats, resolve_controller
    from pendulab.errors import PendulabError
    from pendulab.models import STATE_NAMES, get_model
    from pendulab.sensitivity import dgsm

    controllers = controller or ["zero"]
    models = model or ["lab"]
    if len(models) not in (1, len(controllers)):
        raise PendulabError(f"--model: give one model or one per --controller "
                            f"({len(controllers)}), got {len(models)}")
    models = models * len(controllers) if len(models) == 1 else models
    if label and len(label) != len(controllers):
        raise PendulabError(f"--label: give one per --controller ({len(controllers)}), got "
                            f"{len(label)}")
    if rank_by not in ("mean", *STATE_NAMES):
        raise PendulabError(f"--rank-by: allowed mean, {', '.join(STATE_NAMES)}; got "
                            f"{rank_by!r}")
    if isinstance(sobol_samples, bool) or sobol_samples < 0 or (
            sobol_samples & (sobol_samples - 1)):
        raise PendulabError(f"--sobol-samples must be 0 (skip) or a power of 2, got "
                            f"{sobol_samples}")
    count("--samples", samples, minimum=2)
    count("--bootstrap", bootstrap)
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    p = load_params(params)
    the_box = dgsm.ParameterBox.around(p, relative, dgsm.parse_box_overrides(box or []))
    z0 = parse_floats(x0, "--x0", (4,))
    systems = []
    for i, (c, m) in enumerate(zip(controllers, models, strict=True)):
        f = get_model(m)
        name = label[i] if label else f"{Path(c).stem if c.endswith('.json') else c}@{f.name}"
        systems.append((name, dgsm.closed_loop(f, resolve_controller(c, f, p), z0, horizon, h=h)))

    per_system = samples + sobol_samples * (len(dgsm.NAMES) + 2)
    results, sobols = [], []
    with Progress("[progress.description]{task.description}", BarColumn(),
                  MofNCompleteColumn(), "runs", TimeRemainingColumn(),
                  disable=not progress, transient=True) as bar:
        for name, sys in systems:
            task = bar.add_task(name, total=per_system)
            step = lambda k, task=task: bar.advance(task, k)  # noqa: E731
            results.append(dgsm.global_sensitivity(sys, the_box, samples=samples, seed=seed,
                                                   n_bootstrap=bootstrap, label=name,
                                                   progress=step))
            sobols.append(dgsm.sobol_total(sys, the_box, sobol_samples, seed=seed,
                                           progress=step) if sobol_samples else None)
    settings = {"x0": z0, "horizon": horizon, "h": h, "samples": samples,
                "sobol_samples": sobol_samples, "bootstrap": bootstrap, "seed": seed,
                "relative": relative, "box_overrides": box or [],
                "systems": [{"label": n, "controller": c, "model": m}
                            for (n, _), c, m in zip(systems, controllers, models, strict=True)]}
    rankings = dgsm.write_outputs(out, results, sobols, by=rank_by, settings=settings)
    typer.echo((out / "ranking.md").read_text())
    typer.echo(f"wrote {out}/measures.csv, ranking.csv, ranking.md, dgsm.png, summary.json "
               f"({len(rankings)} systems)")
