"""The one exception type users see.

Every check on user input (parameter files, policy files, CLI arguments, API arguments)
raises :class:`PendulabError` with a single-line message that names the field and the
allowed range. The CLI prints that line and exits with code 2; the API lets it propagate.
It subclasses ``ValueError`` so generic ``except ValueError`` code keeps working.

What pendulab repaired or a result to read with care (a damaged chunk recomputed, a
checkpoint fallback, float32 overflow rerun in float64) is a :class:`PendulabWarning`,
issued by :func:`warn`; the CLI prints each as one line, ``pendulab: warning: ...``.
"""

from __future__ import annotations

import warnings

__all__ = ["PendulabError", "PendulabWarning", "warn"]


class PendulabError(ValueError):
    """Invalid input to pendulab. ``str(err)`` is a one-line, user-facing message."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class PendulabWarning(UserWarning):
    """Something pendulab repaired, or a result to read with care (one line)."""


def warn(message: str, category: type[PendulabWarning] = PendulabWarning,
         stacklevel: int = 3) -> None:
    """Issue ``message`` (whitespace folded to one line) as a :class:`PendulabWarning`."""
    warnings.warn(" ".join(str(message).split()), category, stacklevel=stacklevel)
