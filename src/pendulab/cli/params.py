"""``pendulab params show|write`` and ``pendulab models``: the rig's parameter table and
the registered models."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pendulab.cli.common import ParamsOption, load_params

__all__ = ["models_list", "params_app", "params_show", "params_write"]

params_app = typer.Typer(no_args_is_help=True, help="The rig's physical parameters.")


def params_show(file: Annotated[Path | None, typer.Option("--file", help="TOML parameter "
                                                          "file to show.")] = None) -> None:
    """Print the parameter table with units and allowed ranges (the paper's values unless
    --file; with --file, a column says which values the file gives and which are the
    paper's defaults)."""
    from rich.console import Console
    from rich.table import Table

    from pendulab.params import Params, read_toml_params, table_rows

    p, given = (Params(), None) if file is None else read_toml_params(file)
    table = Table(title=f"pendulab parameters ({file or 'paper defaults'})")
    columns = [("symbol", "left"), ("value", "right"), ("unit", "left"),
               ("allowed", "left"), ("description", "left")]
    if given is not None:
        columns.insert(2, ("from", "left"))
    for col, justify in columns:
        table.add_column(col, justify=justify)
    for row in table_rows(p):
        if given is not None:
            source = "file" if row[0] in given else ("derived" if row[0] == "J_p"
                                                      else "default")
            row = (*row[:2], source, *row[2:])
        table.add_row(*row)
    Console().print(table)
    if given is not None and len(given) < len(p.as_dict()):
        typer.echo(f"{len(p.as_dict()) - len(given)} of {len(p.as_dict())} parameters are "
                   f"not in {file} and take the paper's values (from = default)")


def params_write(out: Annotated[Path, typer.Argument(help="TOML file to write.")],
                 file: ParamsOption = None) -> None:
    """Write a parameter file (the paper's table, or --params) to edit and reuse."""
    load_params(file).to_toml(out)
    typer.echo(f"wrote {out}")


def models_list() -> None:
    """List the registered models."""
    from pendulab.models import MODELS

    for name, model in MODELS.items():
        typer.echo(f"{name:16s} {model.summary}")


params_app.command("show")(params_show)
params_app.command("write")(params_write)
