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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pendulab._internal.imports import import_graph
from pendulab._internal.stagefiles import (
    BOOKKEEPING,
    PACKAGE_ROOT,
    check_finite,
    code_digest,
    damaged_files,
    file_digests,
    finite_or_none,
    json_default,
    read_json,
)
from pendulab._internal.version import VERSION

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["BOOKKEEPING", "PACKAGE_ROOT", "Stage", "StageContext", "check_finite",
           "code_digest", "damaged_files", "file_digests", "finite_or_none", "json_default",
           "read_json", "stage_keys"]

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


