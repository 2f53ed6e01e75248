"""Atomic file writes: a reader never sees a half-written file, a crash never leaves one."""

from __future__ import annotations

import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "atomic_write_text", "read_toml"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    The file gets the usual permissions (0666 minus the umask), not mkstemp's 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def read_toml(path: str | Path, label: str, *, missing_hint: str = "") -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a one-line PendulabError that
    starts with ``label`` (e.g. "parameter file rig.toml")."""
    from pendulab.errors import PendulabError

    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise PendulabError(f"{label}: not found{missing_hint}") from None
    except tomllib.TOMLDecodeError as err:
        raise PendulabError(f"{label}: invalid TOML ({err})") from None
