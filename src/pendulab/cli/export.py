"""``pendulab export`` and ``pendulab import-torch``: command functions for the Typer app.

The export code (:mod:`pendulab.export`) is imported inside the commands, so it loads only
when they run; :mod:`pendulab.cli` registers them, e.g.
``app.command("export")(export_cmd)`` and ``app.command("import-torch")(import_torch_cmd)``.
Errors are :class:`~pendulab.errors.PendulabError`, which ``pendulab.cli.main`` prints as
one line with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ParamsOption, load_params
from pendulab.errors import PendulabError

__all__ = ["export_cmd", "import_torch_cmd"]


def export_cmd(
    policy: Annotated[Path, typer.Argument(
        metavar="POLICY.json", help="Policy file (pendulab.policy/1 JSON), or swingup: the "
                                    "energy swing-up with its switching logic (c, matlab; "
                                    "its velocity lag from --rig).")],
    format: Annotated[list[str], typer.Option(
        "--format", "-f", metavar="FORMAT",
        help="c | c-loop (the whole rig loop: calibration, filter, engage, watchdog, "
             "policy, clamp; with a Simulink S-function) | c-filter (the policy behind "
             "the safety filter, docs/mpc.md) | matlab | onnx | numpy | torch, or all; "
             "repeat or comma-separate for several.")],
    out: Annotated[Path | None, typer.Option(
        "--out", metavar="DIR",
        help="Folder to write into (default: the policy file's folder).")] = None,
    name: Annotated[str, typer.Option(
        metavar="NAME",
        help="Base name of the files and of the C/MATLAB function.")] = "pendulab_policy",
    onnx_dtype: Annotated[str, typer.Option(
        metavar="float64|float32",
        help="ONNX tensor type: float64 (as simulated) | float32.")] = "float64",
    rig: Annotated[Path | None, typer.Option(
        "--rig", help="For c-loop and c-filter: the rig file (rate, filter, encoders, "
                      "limits; docs/rig.md). Default: the IP02 of docs/rig.md.")] = None,
    params: ParamsOption = None,
) -> None:
    """Export a policy for the rig: C, MATLAB (Simulink/QUARC), ONNX, NumPy or PyTorch.

    Prints the controller as the paper's explicit formula, the layer sizes and the files
    written, so what goes onto the rig can be checked against what was simulated.
    """
    from pendulab.export.write import export_file, export_swingup
    from pendulab.rig.config import load_rig

    rig_cfg = None if rig is None else load_rig(rig)
    p = None if params is None else load_params(params)
    if str(policy) == "swingup" and not policy.exists():
        report = export_swingup(format, Path(".") if out is None else out, name=name,
                                rig=rig_cfg, params=p)
    else:
        report = export_file(policy, format, out, name=name, onnx_dtype=onnx_dtype,
                             rig=rig_cfg, params=p)
    typer.echo(report.formula)
    typer.echo(f"layers: {report.layers}")
    for note in report.notes:
        typer.echo(note)
    for path in report.files:
        typer.echo(f"wrote {path}")


def import_torch_cmd(
    state_dict: Annotated[Path, typer.Argument(
        metavar="STATE_DICT.pt",
        help="PyTorch state_dict file (torch.save(model.state_dict(), path)).")],
    out: Annotated[Path | None, typer.Option(
        "--out", metavar="POLICY.json",
        help="Policy file to write (default: STATE_DICT with suffix .json).")] = None,
    output_scale: Annotated[float, typer.Option(
        help="Volts per unit of network output (the paper: V_m / 10, so 10).")] = 10.0,
    voltage_limit: Annotated[float, typer.Option(
        help="Clip |V| to this many volts.")] = 10.0,
    mean_output: Annotated[int, typer.Option(
        help="Which output of the last layer is the mean action (the paper: 0; 1 is "
             "the standard deviation).")] = 0,
    hidden_activation: Annotated[str, typer.Option(
        metavar="relu|none",
        help="Activation between layers (a state_dict does not record it).")] = "relu",
) -> None:
    """Import a controller trained in PyTorch (e.g. the paper's 4-36-10-2 MLP).

    Keeps the mean output of the last layer (the lab controller is deterministic) and
    writes a pendulab.policy/1 file.
    """
    from pendulab.export.common import formula, layer_summary
    from pendulab.export.torch_io import import_torch

    policy = import_torch(state_dict, output_scale=output_scale, voltage_limit=voltage_limit,
                          mean_output=mean_output, hidden_activation=hidden_activation)
    target = state_dict.with_suffix(".json") if out is None else out
    if target.resolve() == state_dict.resolve():
        raise PendulabError(f"--out {target}: would overwrite the state_dict file")
    try:
        policy.save(target)
    except OSError as err:
        raise PendulabError(f"--out {target}: cannot write ({err.strerror or err})") from None
    typer.echo(formula(policy))
    typer.echo(f"layers: {layer_summary(policy)} (output {mean_output} of "
               f"{policy.metadata['network_outputs']} kept as the mean)")
    if policy.metadata.get("ignored_keys"):
        typer.echo(f"ignored (not Linear layers): {', '.join(policy.metadata['ignored_keys'])}")
    typer.echo(f"wrote {target}")
