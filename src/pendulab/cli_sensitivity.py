"""``pendulab sensitivity ...``: parameter sensitivity of the closed loop (paper, section 4).

``local`` writes the scaled sensitivity trajectories ``S = p* dz/dp`` of one run
(:func:`pendulab.sensitivity.local_sensitivity`); with ``--method all`` it also compares
the methods (relative mean square errors and timings). The global (DGSM) command is still
to come (issue 4).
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
        help="forward | reverse | complex-step | complex-step-naive | all.")] = "all",
    h: Annotated[float, typer.Option(help="Integration step [s], as in simulate.")] = 0.01,
    param: Annotated[str, typer.Option(help="Parameter whose trajectories are plotted.")
                     ] = "K_t",
    params: Annotated[Path | None, typer.Option(help="TOML parameter file.")] = None,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("sensitivity"),
) -> None:
    """Scaled sensitivity trajectories S[t, state, parameter] = p*_k dz_j/dp_k."""
    import io

    import numpy as np

    from pendulab import sensitivity as sens
    from pendulab.cli import _controller, _floats, _load_params
    from pendulab.errors import PendulabError
    from pendulab.io import atomic_write_bytes, atomic_write_text
    from pendulab.models import STATE_NAMES, get_model
    from pendulab.params import NAMES

    f = get_model(model)
    p = _load_params(params)
    ctrl = _controller(controller, f, p)
    z0 = _floats(x0, "x0", 4)
    if param not in NAMES:
        raise PendulabError(f"--param: unknown parameter {param!r}; allowed {', '.join(NAMES)}")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    if method == "all":
        cmp = sens.compare_methods(f, ctrl, z0, horizon, p, h=h,
                                   methods=("forward", "reverse", "complex-step"))
        results = [cmp.results[m] for m in ("forward", "reverse", "complex-step")]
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
    typer.echo(f"wrote {out / 'sensitivity.npz'} (S: {main.S.shape[0]} x 4 x 12, method "
               f"{main.method}) and {png}")
