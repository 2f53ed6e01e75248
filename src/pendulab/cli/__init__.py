"""The ``pendulab`` command line.

Every user error ends in one line on stderr (``pendulab: error: ...``) and exit code 2,
never a traceback: :func:`main` runs the Typer app in non-standalone mode and turns
:class:`~pendulab.errors.PendulabError` and Typer's usage errors into that line.
"""

from __future__ import annotations

import functools
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Annotated, Any

import typer
from typer.exceptions import TyperException

from pendulab._internal.version import VERSION
from pendulab.cli.atlas import atlas_cmd
from pendulab.cli.commission import commission_cmd
from pendulab.cli.compare import compare_cmd
from pendulab.cli.evaluate import evaluate_cmd
from pendulab.cli.export import export_cmd, import_torch_cmd
from pendulab.cli.identify import identify_cmd
from pendulab.cli.lab import lab_cmd
from pendulab.cli.margins import margins_cmd
from pendulab.cli.params import models_list, params_app
from pendulab.cli.replay import replay_cmd
from pendulab.cli.reproduce import reproduce_cmd
from pendulab.cli.rig import rig_cmd
from pendulab.cli.roa import roa_cmd
from pendulab.cli.sensitivity import sensitivity_app
from pendulab.cli.simulate import linearize_cmd, lqr_cmd, simulate_cmd
from pendulab.cli.tap_bound import tap_bound_cmd
from pendulab.cli.train import train_cmd
from pendulab.cli.train_swingup import train_swingup_cmd
from pendulab.errors import PendulabError, PendulabWarning

__all__ = ["app", "main", "one_line_warnings"]

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  rich_markup_mode=None,
                  help="Inverted pendulum on a cart (Quanser IP02): models, simulation, "
                       "controllers.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pendulab {VERSION}")
        raise typer.Exit()


@app.callback()
def _root(version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True,
        help="Print the version and exit.")] = False) -> None:
    """Inverted pendulum on a cart (Quanser IP02): models, simulation, controllers."""


#: What a rerun keeps, for the commands that resume (the line Ctrl-C prints).
RESUMES = {
    "reproduce": "the finished stages are reused",
    "compare": "the units already judged are kept",
    "commission": "the finished steps are reused",
    "train-swingup": "finished seeds are kept, the one training continues from its "
                     "checkpoint",
}


def interruptible(name: str, command: Callable[..., Any]) -> Callable[..., Any]:
    """``command`` with Ctrl-C said in one line (and exit 130): Typer turns a
    KeyboardInterrupt into a silent exit 130, so a command that does not say what was
    kept itself (``train``, ``roa`` do) says it here."""
    @functools.wraps(command)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except KeyboardInterrupt:
            hint = RESUMES.get(name)
            typer.echo(f"pendulab {name}: interrupted" + (
                f"; rerun the same command to resume ({hint})" if hint else ""), err=True)
            raise typer.Exit(130) from None
    return run


# One module per command (heavy imports wait inside the command functions).
app.add_typer(params_app, name="params")
for _name, _command in [
        ("models", models_list), ("simulate", simulate_cmd), ("lqr", lqr_cmd),
        ("linearize", linearize_cmd), ("train", train_cmd),
        ("train-swingup", train_swingup_cmd), ("evaluate", evaluate_cmd),
        ("lab", lab_cmd), ("atlas", atlas_cmd), ("margins", margins_cmd),
        ("compare", compare_cmd), ("tap-bound", tap_bound_cmd), ("identify", identify_cmd),
        ("rig", rig_cmd), ("replay", replay_cmd), ("commission", commission_cmd),
        ("roa", roa_cmd),
        ("reproduce", reproduce_cmd), ("export", export_cmd),
        ("import-torch", import_torch_cmd)]:
    app.command(_name)(interruptible(_name, _command))
app.add_typer(sensitivity_app, name="sensitivity")


@contextmanager
def one_line_warnings() -> Iterator[None]:
    """Show every :class:`~pendulab.errors.PendulabWarning` as one line on stderr,
    ``pendulab: warning: ...``, each message once; a NumPy floating-point
    ``RuntimeWarning`` (an overflow, a division by zero) as one line too, naming where
    (never the two-line source echo); other warnings as Python shows them."""
    shown: set[str] = set()
    with warnings.catch_warnings():
        original = warnings.showwarning

        def show(message, category, filename="", lineno=0, *args, **kwargs):
            if issubclass(category, PendulabWarning):
                line = f"pendulab: warning: {message}"
            elif issubclass(category, RuntimeWarning):
                where = "/".join(str(filename).split("/")[-2:])
                line = f"pendulab: warning: {message} (in {where}:{lineno})"
            else:
                return original(message, category, filename, lineno, *args, **kwargs)
            if line not in shown:
                shown.add(line)
                print(line, file=sys.stderr, flush=True)
            return None

        warnings.simplefilter("always", PendulabWarning)
        warnings.showwarning = show
        yield


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning user errors into one line and exit code 2."""
    from pendulab._internal.devices import configure_cpu_devices

    configure_cpu_devices(quiet=True)  # one CPU device per core, before JAX starts
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        argv = ["--help"]
    try:
        with one_line_warnings():
            result = app(args=argv, standalone_mode=False, prog_name="pendulab")
    except PendulabError as err:
        print(f"pendulab: error: {err}", file=sys.stderr)
        return 2
    except TyperException as err:  # usage errors: unknown option, bad type, missing value
        message = " ".join(err.format_message().split())
        if "unexpected extra argument" in message:
            # a shell glob after a one-value option (--log rec/*.csv) gives the rest loose
            message += (" (an option takes one value: repeat it for each, e.g. --log a.csv "
                        "--log b.csv)")
        print(f"pendulab: error: {message}", file=sys.stderr)
        return 2
    except OSError as err:  # unwritable output folder, disk full, ...
        where = f"{err.filename}: " if err.filename else ""
        print(f"pendulab: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except typer.Abort:
        print("pendulab: aborted", file=sys.stderr)
        return 130
    except typer.Exit as ex:
        return ex.exit_code
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
