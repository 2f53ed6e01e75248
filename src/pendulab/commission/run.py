"""``commission(board, out)``: the steps of :mod:`.steps` in order, each resumable.

Every step writes into its own folder ``out/N-name`` and finishes with ``step.json``: its
key, its JSON result and the digests of the files it wrote. A rerun reuses a step whose
key is the same and whose files are as it left them; it redoes a step that did not
finish, whose files were damaged, or whose key changed, and every step after it. A
step's key covers the board's name, the settings the step uses
(:meth:`~pendulab.commission.config.CommissionConfig.inputs`), the nominal parameters,
the plausible box, pendulab's version, the source its code can run (its import closure,
:func:`pendulab._internal.stagefiles.code_digest`) and the previous step's key: an
interrupted commissioning resumes to the same result, and a changed setting redoes what
depends on it.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pendulab._internal.io import atomic_write_text
from pendulab._internal.lock import RunLock
from pendulab._internal.progress import ProgressRows
from pendulab._internal.stagefiles import (
    check_finite,
    code_digest,
    damaged_files,
    file_digests,
    json_default,
    read_json,
    result_digest,
    result_intact,
)
from pendulab._internal.validate import check_choice
from pendulab._internal.version import VERSION
from pendulab.commission import steps as step_functions
from pendulab.commission.config import STEPS, CommissionConfig
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.telemetry import parse_sink

__all__ = ["STEP_FORMAT", "commission", "step_keys"]

#: The format of each step's ``step.json``.
STEP_FORMAT = "pendulab.commission-step/1"
_RUNNERS: dict[str, Callable[[step_functions.StepContext], dict[str, Any]]] = {
    "experiments": step_functions.experiments, "identify": step_functions.identify,
    "design": step_functions.design, "certify": step_functions.certify,
    "deploy": step_functions.deploy}


def _report(ctx: step_functions.StepContext) -> dict[str, Any]:
    from pendulab.commission.report import write_report

    return {"report": write_report(ctx.out, ctx.results, ctx.config, ctx.board).name}


def step_keys(board: str, config: CommissionConfig, nominal: Params,
              box: dict[str, tuple[float, float]], rig: Any = None) -> dict[str, str]:
    """Every step's key, in order (each covers the one before)."""
    code = code_digest(["pendulab.commission.steps", "pendulab.commission.report"])
    keys: dict[str, str] = {}
    previous = ""
    for name in STEPS:
        body = {"step": name, "board": board, "inputs": config.inputs(name),
                "nominal": {k: float(v) for k, v in nominal.as_dict().items()},
                "box": {k: list(v) for k, v in sorted(box.items())},
                "rig": None if rig is None else repr(rig), "version": VERSION,
                "code": code, "previous": previous}
        previous = keys[name] = hashlib.sha256(
            json.dumps(body, sort_keys=True, default=json_default).encode()).hexdigest()[:16]
    return keys


def _reusable(folder: Path, key: str) -> dict[str, Any] | None:
    rec = read_json(folder / "step.json")
    if not isinstance(rec, dict) or rec.get("format") != STEP_FORMAT or rec.get("key") != key:
        return None
    if damaged_files(folder, rec.get("digests", {})) or \
            not result_intact(rec.get("result"), rec.get("result_digest")):
        return None
    return rec.get("result")


def _finish(folder: Path, key: str, result: dict[str, Any], seconds: float) -> None:
    check_finite(result, folder.name)
    result = json.loads(json.dumps(result, default=json_default, allow_nan=False))
    rec = {"format": STEP_FORMAT, "key": key, "seconds": seconds, "result": result,
           "result_digest": result_digest(result), "digests": file_digests(folder)}
    atomic_write_text(folder / "step.json",
                      json.dumps(rec, indent=1, default=json_default, allow_nan=False))


def _clear(folder: Path) -> None:
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise PendulabError(f"commission: {folder} is not a folder (remove it, or give "
                            "another --out)")
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)


def commission(board: str, out: str | Path, config: CommissionConfig | None = None, *,
               nominal: Params | None = None, box: dict[str, tuple[float, float]] | None = None,
               rig: Any = None, redo: Sequence[str] = (), progress: bool = True,
               ask: Callable[[str], bool] | None = None,
               log: Callable[[str], None] = print,
               live: str | None = None) -> dict[str, dict[str, Any]]:
    """Commission ``board`` into ``out``: identify, design, certify, deploy, report.

    Parameters
    ----------
    board
        ``virtual:unknown:SEED``, ``virtual:PRESET`` or a Quanser board ``q2_usb:0``.
    out
        The commissioning's folder (a step's folder per step, ``commission.html``).
    config
        The settings (default :class:`CommissionConfig`).
    nominal
        The parameters before identification (default: the paper's table).
    box
        The plausible relative range of every parameter the fit does not identify
        (default: the shipped plausible-uncertainty table).
    rig
        The rig file (:func:`pendulab.rig.load_rig`; default: the IP02 of docs/rig.md).
    redo
        Steps to redo even where reusable (and every step after them).
    progress, ask, log
        The progress rows on stderr; the operator's go-ahead on a real board
        (``ask(question) -> bool``; default: refuse, so a real board needs one); a line per
        finished step.
    live
        Stream every run on the board (the experiments, the deployment's runs) to a live
        view (:func:`pendulab.telemetry.parse_sink`), one recording per run; it changes
        no step's result, so a reused step is not redone for it.

    Returns
    -------
    dict
        Step name -> its result.
    """
    from pendulab.rig.backend import parse_board
    from pendulab.rig.config import load_rig
    from pendulab.robustness.uncertainty import default_uncertainty

    config = CommissionConfig() if config is None else config
    parse_board(board)
    for name in redo:
        check_choice("commission", "redo", name, STEPS)
    nominal = Params() if nominal is None else nominal
    if box is None:
        box = {k: tuple(v) for k, v in default_uncertainty().parameters.items()}
    rig = load_rig(None) if rig is None else rig
    if live is not None:
        live = parse_sink(live, "live", "commission")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise PendulabError(f"commission: --out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    keys = step_keys(board, config, nominal, box, rig)
    with RunLock(out, "commissioning"), ProgressRows(progress, remaining=False) as rows:
        return _run(board, out, config, nominal, box, rig, keys, set(redo), rows,
                    ask or (lambda _q: False), log, live)


def _run(board, out, config, nominal, box, rig, keys, redo, rows, ask, log, live):
    results: dict[str, dict[str, Any]] = {}
    fresh = False
    for i, name in enumerate(STEPS, start=1):
        folder = out / f"{i}-{name}"
        title = f"[{i}/{len(STEPS)}] {name}"
        # the report is cheap and lies partly outside its folder: always written anew
        result = (None if (fresh or name in redo or name == "report")
                  else _reusable(folder, keys[name]))
        if result is not None:
            results[name] = {**result, "folder": folder.name}
            log(f"{title}: reused")
            continue
        fresh = True
        _clear(folder)
        ctx = step_functions.StepContext(folder, out, board, config, nominal, box, rig,
                                         results, ask, rows, log,
                                         extra={"live": live})
        t0 = time.perf_counter()
        result = (_report if name == "report" else _RUNNERS[name])(ctx)
        seconds = time.perf_counter() - t0
        _finish(folder, keys[name], result, seconds)
        results[name] = {**result, "folder": folder.name}
        log(f"{title}: done in {seconds:.1f} s")
    return results
