"""The one exception type users see.

Every check on user input (parameter files, policy files, CLI arguments, API arguments)
raises :class:`PendulabError` with a single-line message that names the field and the
allowed range. The CLI prints that line and exits with code 2; the API lets it propagate.
It subclasses ``ValueError`` so generic ``except ValueError`` code keeps working.
"""

from __future__ import annotations

__all__ = ["PendulabError"]


class PendulabError(ValueError):
    """Invalid input to pendulab. ``str(err)`` is a one-line, user-facing message."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))
