"""The stage machinery of the study: what a stage is, what it sees, and its key.

A stage's key is a hash of

* the part of the :class:`~pendulab.study.config.StudyConfig` it depends on
  (``stage.inputs(cfg)``; with the plant's parameters where they differ from the
  paper's table, :func:`pendulab.study.stages.common.plant_inputs`),
* the keys of the stages whose results it reads (``stage.needs``),
* pendulab's version, and
* the source of every pendulab module its code can run: the import closure of the
  stage's own module, read from the source with :mod:`pendulab._internal.imports`
  (function-level imports included, and each package's ``__init__`` on the way).
  The closure is computed, never listed by hand, so an edit anywhere the stage's code
  reaches redoes the stage, and an edit elsewhere does not.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab._internal.imports import closure, import_graph
from pendulab._internal.version import VERSION
from pendulab.errors import PendulabError

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["BOOKKEEPING", "PACKAGE_ROOT", "Stage", "StageContext", "check_finite",
           "code_digest", "damaged_files", "file_digests", "finite_or_none", "json_default",
           "read_json", "stage_keys"]

#: The source folder of the installed pendulab package (what the keys hash).
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Stage:
    """A step of the study: ``run(ctx)`` writes into ``ctx.dir`` and returns the JSON
    result; ``inputs(cfg)`` is the configuration its key covers; ``needs``: earlier
    stages whose results it reads. The code its key covers is the import closure of
    ``run``'s module (:attr:`module`)."""

    name: str
    title: str
    run: Callable[[StageContext], dict[str, Any]]
    inputs: Callable[[StudyConfig], dict[str, Any]]
    needs: tuple[str, ...] = ()

    @property
    def module(self) -> str:
        """The dotted name of the module that defines the stage's code."""
        return self.run.__module__


@dataclass
class StageContext:
    """What a stage sees: its folder, the study's, the configuration, earlier results."""

    dir: Path
    run_dir: Path
    config: StudyConfig
    results: dict[str, dict[str, Any]]
    progress: bool
    log: Callable[[str], None]
    #: Where the stages' independent units run (:mod:`pendulab._internal.executor`);
    #: None: in this process. Not in any key: the results are the same on every one.
    executor: Any = None

    def rel(self, path: Path) -> str:
        """A path relative to the run directory, as results store them."""
        return str(Path(path).resolve().relative_to(self.run_dir.resolve()))


def code_digest(modules: Iterable[str], root: str | Path = PACKAGE_ROOT,
                graph: Mapping[str, Any] | None = None) -> str:
    """A hash of the source of every pendulab module that importing ``modules`` runs
    (their import closure under ``root``, the package's source folder)."""
    graph = import_graph(root) if graph is None else graph
    mods = closure(graph, modules)
    missing = sorted(set(modules) - mods)
    if missing:
        raise PendulabError(f"stage module(s) {', '.join(missing)} not found under {root}")
    root = Path(root)
    h = hashlib.sha256()
    for name in sorted(mods):
        rel = Path(*name.split(".")[1:])
        path = root / rel / "__init__.py" if (root / rel).is_dir() else root / f"{rel}.py"
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def stage_keys(cfg: StudyConfig, stages: Sequence[Stage], root: str | Path = PACKAGE_ROOT,
               graph: Mapping[str, Any] | None = None) -> dict[str, str]:
    """Every stage's key, in order (a stage's key covers the keys of its ``needs``);
    ``graph``: the import graph of ``root`` when already read (it is the slow part)."""
    graph = import_graph(root) if graph is None else graph
    keys: dict[str, str] = {}
    for stage in stages:
        body = {"stage": stage.name, "inputs": stage.inputs(cfg), "version": VERSION,
                "code": code_digest([stage.module], root, graph),
                "needs": {n: keys[n] for n in stage.needs}}
        keys[stage.name] = hashlib.sha256(
            json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]
    return keys


#: A stage folder's own records, which are not among the outputs its digests cover.
BOOKKEEPING = frozenset({"stage.json", "result.json", ".pendulab.lock"})


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digests(folder: Path) -> dict[str, str]:
    """The sha256 of every regular file a stage wrote into ``folder`` (relative paths,
    sorted), so a reuse can tell a file that changed since the stage finished."""
    return {str(p.relative_to(folder)): _sha256(p)
            for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.is_symlink() and p.name not in BOOKKEEPING}


def damaged_files(folder: Path, digests: Mapping[str, str]) -> list[str]:
    """The files of ``digests`` that are missing from ``folder`` or no longer match
    (truncated, bit-flipped, overwritten); empty when all are as the stage wrote them."""
    bad = []
    for rel, digest in digests.items():
        path = folder / rel
        try:
            ok = path.is_file() and _sha256(path) == digest
        except OSError:
            ok = False
        if not ok:
            bad.append(rel)
    return bad


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON file's content, or None if it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def json_default(value: Any) -> Any:
    """``json.dumps(default=...)`` for NumPy scalars and arrays and paths."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def check_finite(value: Any, where: str) -> None:
    """NaN never enters a result silently: every float in a result must be finite or
    explicitly None (``null``: "does not apply")."""
    if isinstance(value, float) and not math.isfinite(value):
        raise PendulabError(f"{where}: non-finite value {value!r} in a stage result "
                            "(store None for 'does not apply')")
    if isinstance(value, Mapping):
        for k, v in value.items():
            check_finite(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            check_finite(v, f"{where}[{i}]")


def finite_or_none(x: Any) -> float | None:
    """``float(x)``, or None where it is NaN or infinite."""
    x = float(x)
    return x if math.isfinite(x) else None
