"""Optional packages: import one, or say in one line what needs it and how to install it
(the one home of that message; the extras are in pyproject.toml)."""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from pendulab.errors import PendulabError

__all__ = ["check_package", "require_package"]


def require_package(module: str, needed_by: str, name: str, how: str) -> ModuleType:
    """``import module``, or a :class:`PendulabError` ``"{needed_by} needs {name}, which
    is not installed: {how}"``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise PendulabError(f"{needed_by} needs {name}, which is not installed: {how}"
                            ) from None


def check_package(module: str, needed_by: str, name: str, how: str) -> None:
    """:func:`require_package`'s check and message without the import (for a process
    that must not load the package itself: the rig loop hands Rerun to a child)."""
    if importlib.util.find_spec(module) is None:
        raise PendulabError(f"{needed_by} needs {name}, which is not installed: {how}")
