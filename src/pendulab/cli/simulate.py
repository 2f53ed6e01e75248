"""``pendulab simulate``, ``pendulab lqr`` and ``pendulab linearize``: one closed-loop
run, an LQR design, a model's linearization."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ParamsOption, load_params, parse_floats, resolve_controller

__all__ = ["CSV_ROWS_PER_S", "CSV_ROW_BYTES", "linearize_cmd", "lqr_cmd", "simulate_cmd"]


def simulate_cmd(
    model: Annotated[str, typer.Option(help="Plant model (see `pendulab models`).")] = "lab",
    controller: Annotated[str, typer.Option(
        help="zero | constant:VOLTS | lqr (designed on --model) | swingup (the energy "
             "swing-up, e.g. from --x0 0,0,3.1416,0; docs/swingup.md) | a policy JSON file."
    )] = "lqr",
    x0: Annotated[str, typer.Option(help="Initial state x,x_dot,alpha,alpha_dot (SI).")
                  ] = "0,0,0.1,0",
    duration: Annotated[float, typer.Option(help="Seconds to simulate.")] = 10.0,
    h: Annotated[float, typer.Option(help="Plant integration step [s].")] = 0.01,
    control_period: Annotated[float | None, typer.Option(
        help="Controller sampling period [s], a multiple of h (default h).")] = None,
    integrator: Annotated[str, typer.Option(help="semi-implicit-euler | rk4.")
                          ] = "semi-implicit-euler",
    params: ParamsOption = None,
    out: Annotated[Path, typer.Option(help="CSV to write (t,x,x_dot,alpha,alpha_dot,V).")
                   ] = Path("trajectory.csv"),
    plot: Annotated[Path | None, typer.Option(help="Also draw x, alpha and V to this PNG.")
                    ] = None,
) -> None:
    """Simulate one closed-loop run and write its trajectory (at most 1e6 s and 1e8 plant
    steps; refused before it starts when the trajectory or its CSV would not fit in
    memory or on the disk)."""
    import numpy as np

    from pendulab.models import check_state_bounds, get_model
    from pendulab.plotting import plot_trajectories
    from pendulab.simulation import simulate

    f = get_model(model)
    p = load_params(params)
    z0 = parse_floats(x0, "--x0", (4,))
    # a typed state, not a search's bracket (the API takes any finite state)
    check_state_bounds("simulate", "--x0", z0)
    _check_size(duration, h, control_period, out)
    ctrl = resolve_controller(controller, f, p)
    traj = simulate(f, ctrl, z0, duration, p, h=h, control_period=control_period,
                    integrator=integrator)
    traj.to_csv(str(out))
    typer.echo(f"wrote {out} ({len(traj.t)} rows; final x = {traj.z[-1, 0]:+.4f} m, "
               f"alpha = {traj.z[-1, 2]:+.4f} rad)")
    if plot is not None:
        # a swing-up passes every angle: drawn wrapped on a full turn
        plot_trajectories([traj], [f"{controller} on {f.name}"], plot,
                          title=f"{f.name} model, controller {controller}, x0 = ({x0})",
                          wrap_angle=controller == "swingup"
                          or bool(np.any(np.abs(traj.z[:, 2]) > np.pi / 2)))
        typer.echo(f"wrote {plot}")


#: Bytes of one CSV row (``t`` and 5 values at 10 significant digits) on disk; building
#: the text takes about 4x that in memory (the lines, the joined text, its UTF-8 bytes).
CSV_ROW_BYTES = 100
#: Rows per second that :meth:`~pendulab.simulation.Trajectory.to_csv` formats (2-core
#: machine); the simulation itself is ~50x faster.
CSV_ROWS_PER_S = 2e5


def _check_size(duration: float, h: float, control_period: float | None, out: Path) -> None:
    """``--duration``, ``--h``: bounded, and the run's memory and its CSV's disk estimated
    before anything is computed; a long run says how long it will take."""
    from pendulab._internal.budget import check_disk, check_memory, human_bytes, human_seconds
    from pendulab.simulation import (
        MAX_DURATION,
        MAX_PLANT_STEPS,
        TRAJECTORY_BYTES,
        check_timing,
    )

    n, substeps = check_timing(duration, h, control_period, name="--duration",
                               max_duration=MAX_DURATION, max_steps=MAX_PLANT_STEPS)
    rows = n * substeps + 1
    remedy = "lower --duration or raise --h"
    check_memory("simulate", "--duration", duration,
                 rows * (TRAJECTORY_BYTES + 4 * CSV_ROW_BYTES), remedy)
    check_disk("simulate", "--duration", duration, rows * CSV_ROW_BYTES, out.parent, remedy)
    if rows > 10**6:
        typer.echo(f"simulating {rows - 1:.3g} plant steps and writing about "
                   f"{human_bytes(rows * CSV_ROW_BYTES)} of CSV: about "
                   f"{human_seconds(rows / CSV_ROWS_PER_S)}", err=True)


def lqr_cmd(
    model: Annotated[str, typer.Option(help="Model to linearize at upright.")] = "lab",
    Q: Annotated[str, typer.Option("--Q", help="State weights x,x_dot,alpha,alpha_dot.")
                 ] = "35,0.1,350,0.1",
    R: Annotated[float, typer.Option("--R", help="Voltage weight (> 0).")] = 0.02,
    params: ParamsOption = None,
    out: Annotated[Path, typer.Option(help="Policy file to write (pendulab.policy/1).")
                   ] = Path("lqr.json"),
) -> None:
    """Design an LQR gain on a model's linearization and write it as a policy file."""
    import numpy as np

    from pendulab import lqr

    policy = lqr.design(model, load_params(params), parse_floats(Q, "--Q", (4,)), R)
    policy.save(out)
    K = np.asarray(policy.metadata["K"])
    typer.echo(f"K = [{', '.join(f'{k:.5g}' for k in K)}]  (V = -K z); wrote {out}")


def linearize_cmd(
    model: Annotated[str, typer.Option(help="Model to linearize.")] = "lab",
    x0: Annotated[str, typer.Option(help="Equilibrium state.")] = "0,0,0,0",
    V: Annotated[float, typer.Option("--V", help="Equilibrium voltage.")] = 0.0,
    params: ParamsOption = None,
) -> None:
    """Print A, B and the open-loop eigenvalues of a model's linearization."""
    import numpy as np

    from pendulab.models import linearize

    A, B = linearize(model, parse_floats(x0, "--x0", (4,)), V, load_params(params))
    np.set_printoptions(precision=5, suppress=False, linewidth=120)
    typer.echo(f"A =\n{np.asarray(A)}\nB =\n{np.asarray(B)}")
    typer.echo(f"eigenvalues: {np.linalg.eigvals(np.asarray(A))}")
