"""The files of a resumable step, shared by the study's stages
(:mod:`pendulab.study.stage`) and commissioning's steps (:mod:`pendulab.commission`):
the hash of the source a step's code can run, the digests of the files it wrote (damage
found before a reuse), and its JSON result's rules (NaN never enters silently).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.imports import closure, import_graph
from pendulab.errors import PendulabError

__all__ = ["BOOKKEEPING", "PACKAGE_ROOT", "check_finite", "code_digest", "damaged_files",
           "file_digests", "finite_or_none", "json_default", "read_json", "result_digest",
           "result_intact"]

#: The source folder of the installed pendulab package (what the keys hash).
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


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


def result_digest(result: Any) -> str:
    """The sha256 of a stage's result as canonical JSON (sorted keys, no NaN): stored
    beside the result when the stage finishes, checked before the result is reused."""
    text = json.dumps(result, sort_keys=True, allow_nan=False, default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()


def result_intact(result: Any, digest: Any) -> bool:
    """Whether ``result`` (read back from disk) is the one the stage finished with: its
    digest matches and every float in it is finite (a damaged or edited value, NaN
    included, is not)."""
    if not isinstance(digest, str):
        return False
    try:
        check_finite(result, "result")
        return result_digest(result) == digest
    except (PendulabError, ValueError, TypeError):
        return False


def finite_or_none(x: Any) -> float | None:
    """``float(x)``, or None where it is NaN or infinite."""
    x = float(x)
    return x if math.isfinite(x) else None
