"""The result of a comparison (:class:`CompareResult`) and plain-JSON values."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pendulab.compare.config import CompareConfig

__all__ = ["CompareResult", "plain"]


@dataclass
class CompareResult:
    """What :func:`compare` returns (and ``results.json`` records)."""

    out_dir: Path
    config: CompareConfig
    units: list[dict[str, Any]]
    aggregate: dict[str, Any]
    bound: dict[str, Any]
    skipped: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    wall_time_s: float = 0.0


def plain(value: Any) -> Any:
    """``value`` with every non-finite float as None (plain JSON), recursively."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
