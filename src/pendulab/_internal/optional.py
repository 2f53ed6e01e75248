"""Optional packages: import one, or say in one line what needs it and how to install it
(the one home of that message; the extras are in pyproject.toml)."""

from __future__ import annotations

import importlib
from types import ModuleType

from pendulab.errors import PendulabError

__all__ = ["require_package"]


def require_package(module: str, needed_by: str, name: str, how: str) -> ModuleType:
    """``import module``, or a :class:`PendulabError` ``"{needed_by} needs {name}, which
    is not installed: {how}"``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise PendulabError(f"{needed_by} needs {name}, which is not installed: {how}"
                            ) from None
