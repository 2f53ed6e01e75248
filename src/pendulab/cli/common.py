"""What the commands share: reading ``--params``, ``--controller`` and number lists.

Every function raises :class:`~pendulab.errors.PendulabError` on bad input; the entry
point (:func:`pendulab.cli`) prints it as one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pendulab._internal.validate import parse_floats

__all__ = ["EXECUTOR_HELP", "ExecutorOption", "ParamsOption", "load_params",
           "named_controllers", "parse_floats", "resolve_controller"]

ParamsOption = Annotated[Path | None, typer.Option("--params", help="TOML parameter file "
                                                    "(default: the paper's table).")]
#: ``--executor``'s help: where a command's independent units run (docs/scale-out.md).
EXECUTOR_HELP = ("Where the independent units run: local (here, in order) | processes:N | "
                 "dask:ADDRESS | dask:local[:N] | slurm:local | "
                 "slurm:partition=P,time=MIN,mem=GB,cpus=C,file=F.toml. The same result on "
                 "every one. See docs/scale-out.md.")
ExecutorOption = Annotated[str, typer.Option("--executor", help=EXECUTOR_HELP)]


def load_params(path: Path | None):
    """The parameter file's values, or the paper's table when ``path`` is None."""
    from pendulab.params import Params

    return Params() if path is None else Params.from_toml(path)


def resolve_controller(spec: str, model: Any, p: Any):
    """``--controller``: ``lqr`` (designed on ``model`` with parameters ``p``), ``zero``,
    ``constant:VOLTS`` or a policy file."""
    from pendulab import lqr
    from pendulab.controllers import load_controller

    if spec == "lqr":
        return lqr.design(model, p)
    return load_controller(spec)


def named_controllers(specs: list[str], model: Any, p: Any, flag: str = "--controller"
                      ) -> dict[str, Any]:
    """Several ``--controller`` specs -> ``{name: Policy}``, in order. A name is the
    file's stem, ``folder-stem`` where stems collide, else the spec itself; a spec given
    twice is one line."""
    if len(set(specs)) != len(specs):
        dup = next(s for s in specs if specs.count(s) > 1)
        from pendulab.errors import PendulabError

        raise PendulabError(f"{flag} {dup}: given twice; give each controller once")
    stems = [Path(s).stem if s.endswith(".json") else s for s in specs]
    longer = [f"{Path(s).parent.name}-{Path(s).stem}" if s.endswith(".json") else s
              for s in specs]
    names = [stem if stems.count(stem) == 1 else (long if longer.count(long) == 1 else spec)
             for spec, stem, long in zip(specs, stems, longer, strict=True)]
    return {name: resolve_controller(spec, model, p)
            for spec, name in zip(specs, names, strict=True)}
