"""Writing an export: the formats asked for, generated and checked first, then written."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pendulab._internal.validate import out_of_range
from pendulab.controllers import FEATURES, Policy
from pendulab.export.c_code import c_source
from pendulab.export.c_filter import c_filter_source
from pendulab.export.c_loop import c_loop_source
from pendulab.export.common import (
    DEFAULT_NAME,
    WHERE,
    check_exportable,
    check_name,
    formula,
    layer_summary,
    prepare_out_dir,
    write_file,
)
from pendulab.export.matlab import matlab_source
from pendulab.export.numpy_files import npz_bytes, numpy_evaluator
from pendulab.export.onnx_graph import check_onnx_dtype, onnx_model
from pendulab.export.torch_io import torch_bytes, torch_note
from pendulab.params import Params
from pendulab.rig.config import RigConfig

__all__ = ["FORMATS", "SWINGUP_FORMATS", "ExportReport", "export_file", "export_policy",
           "export_swingup", "parse_formats"]

FORMATS = ("c", "c-loop", "c-filter", "matlab", "onnx", "numpy", "torch")

#: (files as (path, content), notes for the CLI) of one format.
_Files = tuple[list[tuple[Path, bytes | str]], list[str]]


@dataclass
class ExportReport:
    """What :func:`export_policy` did, for the CLI to print."""

    formula: str
    layers: str
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def parse_formats(formats: str | Iterable[str]) -> list[str]:
    """``"c,matlab"``, ``["c", "onnx"]`` or ``"all"`` -> a list of known formats.

    >>> parse_formats(["c,matlab", "C"])
    ['c', 'matlab']
    """
    allowed = f"one of {', '.join(FORMATS)}, all, or a comma-separated list of them"
    items = [formats] if isinstance(formats, str) else list(formats)
    out: list[str] = []
    for item in items:
        for fmt in str(item).replace(" ", "").lower().split(","):
            if not fmt:
                continue
            for f in (FORMATS if fmt == "all" else (fmt,)):
                if f not in FORMATS:
                    raise out_of_range(WHERE, "--format", fmt, allowed)
                if f not in out:
                    out.append(f)
    if not out:
        raise out_of_range(WHERE, "--format", ",".join(map(str, items)),
                           f"at least {allowed}")
    return out


def _files(policy: Policy, fmt: str, out_dir: Path, name: str, onnx_dtype: str,
           source: str, rig: RigConfig | None, params: Params | None = None) -> _Files:
    """The files of one format, in memory, and what the CLI should say about them."""
    if fmt == "c-filter":
        from pendulab.virtual_lab.taps import loop_safety_filter

        rig = RigConfig().validated() if rig is None else rig
        flt = loop_safety_filter(policy, params, 1.0 / rig.rate, rig.x_limit,
                                 rig.alpha_limit)
        loop = (f"{rig.rate:g} Hz inside the watchdog |x| <= {rig.x_limit:g} m, |alpha| <= "
                f"{math.degrees(rig.alpha_limit):.3g} deg ({rig.source}), on "
                + ("the paper's table" if params is None else "the --params plant"))
        files = c_filter_source(flt, name, source=source, loop=loop)
        return ([(out_dir / n, text) for n, text in files.items()],
                [f"c-filter: the policy behind the safety filter for {loop} "
                 f"({name}_filtered(z) in {name}_filter.h)"])
    if fmt == "c-loop":
        rig = RigConfig().validated() if rig is None else rig
        files = c_loop_source(policy, rig, name, source=source)
        return ([(out_dir / n, text) for n, text in files.items()],
                [f"c-loop: the rig loop at {rig.rate:g} Hz for {rig.source} (rate and "
                 f"limits in {name}_loop.h)"])
    if fmt == "c":
        header, src = c_source(policy, name, source=source)
        return [(out_dir / f"{name}.h", header), (out_dir / f"{name}.c", src)], []
    if fmt == "matlab":
        return [(out_dir / f"{name}.m", matlab_source(policy, name, source=source))], []
    if fmt == "onnx":
        model = onnx_model(policy, onnx_dtype, source=source)
        return ([(out_dir / f"{name}.onnx", model.SerializeToString())],
                [f"onnx: input 'z' [N, 4] {onnx_dtype} -> output 'V' [N, 1]"])
    if fmt == "numpy":
        return [(out_dir / f"{name}.npz", npz_bytes(policy)),
                (out_dir / f"{name}.py", numpy_evaluator(policy, name))], []
    return [(out_dir / f"{name}.pt", torch_bytes(policy))], [torch_note(policy)]


def export_policy(policy: Policy, formats: str | Iterable[str], out_dir: str | Path, *,
                  name: str = DEFAULT_NAME, onnx_dtype: str = "float64",
                  source: str = "", rig: RigConfig | None = None,
                  params: Params | None = None) -> ExportReport:
    """Write ``policy`` in each of ``formats`` into ``out_dir`` (atomic writes).

    Every format computes the whole deployed controller of the paper's eq.
    ``eq:control_implemented``, scale and clip included:

        h_0 = z,  h_k = a_k(b_k + W_k h_{k-1}),  V = clip(s * h_m, -V_lim, V_lim).

    Everything is generated and checked before the first file is written, so a bad
    option or a missing extra leaves no partial export behind.

    Parameters
    ----------
    policy : Policy
        One controller (see :func:`~pendulab.export.common.check_exportable`).
    formats : str or iterable of str
        Any of ``FORMATS``, ``"all"``, or comma-separated lists of them.
    out_dir : str or Path
        The folder (created with its parents).
    name : str
        Base name of the files and of the C/MATLAB function.
    onnx_dtype : {"float64", "float32"}
        The ONNX tensor type.
    source : str
        What the policy came from, named in the generated files.
    rig : RigConfig, optional
        For ``c-loop``: the rig file whose rate, filter, calibration and limits the
        exported loop holds (default: the rig file's defaults); for ``c-filter``, the
        rate and watchdog the safety filter is designed for.
    params : Params, optional
        For ``c-filter``: the nominal plant the filter predicts with (default: the
        paper's table).

    Returns
    -------
    ExportReport
        The formula, the layer summary, the files written and notes for the CLI.

    Examples
    --------
    >>> import tempfile
    >>> from pendulab.controllers import linear
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     report = export_policy(linear([-7.0, -9.0, -40.0, -5.0]), "c,matlab", tmp)
    ...     print(report.formula, [p.name for p in report.files])
    V = clip(b_m + W_m z, -10, 10) ['pendulab_policy.h', 'pendulab_policy.c', 'pendulab_policy.m']
    """
    fmts = parse_formats(formats)
    check_exportable(policy, features=tuple(FEATURES))  # each format checks its own
    name = check_name(name)
    check_onnx_dtype(onnx_dtype)
    out_dir = Path(out_dir)
    pending: list[tuple[Path, bytes | str]] = []
    notes: list[str] = []
    for fmt in fmts:
        files, said = _files(policy, fmt, out_dir, name, onnx_dtype, source, rig, params)
        pending += files
        notes += said
    prepare_out_dir(out_dir)
    report = ExportReport(formula(policy), layer_summary(policy), notes=notes)
    for path, data in pending:
        report.files.append(write_file(path, data))
    return report


def export_file(policy_path: str | Path, formats: str | Iterable[str],
                out_dir: str | Path | None = None, **kwargs: Any) -> ExportReport:
    """Load a policy file and export it with :func:`export_policy`.

    Parameters
    ----------
    policy_path : str or Path
        A ``pendulab.policy/1`` file; the generated files name it as their source.
    formats : str or iterable of str
        As for :func:`export_policy`.
    out_dir : str or Path, optional
        Default: the policy file's folder.
    **kwargs
        ``name``, ``onnx_dtype``, ``rig``, ``params``: as for :func:`export_policy`.

    Returns
    -------
    ExportReport
        The formula, the layer summary, the files written and notes for the CLI.
    """
    policy_path = Path(policy_path)
    policy = Policy.load(policy_path)
    target = policy_path.parent if out_dir is None else Path(out_dir)
    return export_policy(policy, formats, target, source=policy_path.name, **kwargs)


#: The formats of the swing-up law (:func:`export_swingup`).
SWINGUP_FORMATS = ("c", "matlab")


def export_swingup(formats: str | Iterable[str], out_dir: str | Path, *,
                   name: str = DEFAULT_NAME, rig: RigConfig | None = None,
                   params: Params | None = None) -> ExportReport:
    """Write the energy swing-up with its catch (:func:`pendulab.swingup.energy_swingup`
    on ``params``, its energy read with the velocity lag of ``rig``'s filter; what
    ``pendulab rig --policy swingup`` runs) as C and/or MATLAB
    (:mod:`pendulab.export.swingup_code`); generated before anything is written.

    Returns
    -------
    ExportReport
        The law in words, its settings, the files written.
    """
    from pendulab import lqr
    from pendulab.export.swingup_code import swingup_c, swingup_matlab
    from pendulab.swingup import energy_swingup

    fmts = parse_formats(formats)
    bad = [f for f in fmts if f not in SWINGUP_FORMATS]
    if bad:
        raise out_of_range(WHERE, "--format", bad[0], "c or matlab for the swing-up (a "
                           "function of the state with its switching logic)")
    name = check_name(name)
    rig = RigConfig().validated() if rig is None else rig
    p = Params() if params is None else params
    lag = rig.velocity_lag(p)
    law = energy_swingup(p, balance=lqr.design("lab", p), velocity_lag=lag)
    source = f"the energy swing-up on {'the paper table' if params is None else '--params'}"
    pending: list[tuple[Path, bytes | str]] = []
    if "c" in fmts:
        pending += [(Path(out_dir) / n, t) for n, t in swingup_c(law, name,
                                                                 source=source).items()]
    if "matlab" in fmts:
        pending.append((Path(out_dir) / f"{name}.m", swingup_matlab(law, name, source=source)))
    prepare_out_dir(out_dir)
    K = ", ".join(f"{k:.4g}" for k in law.metadata["K"])
    report = ExportReport("energy swing-up, catch by the LQR V = -K z (docs/swingup.md)",
                          f"K = ({K}); velocity lag {lag * 1e3:.3g} ms ({rig.source})",
                          notes=["c: link with -lm (cos, fmod)"] if "c" in fmts else [])
    for path, data in pending:
        report.files.append(write_file(path, data))
    return report
