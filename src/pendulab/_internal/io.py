"""File writes that lose nothing: a reader never sees a half-written file, a crash never
leaves one, and an error names the file the user asked for.

* A regular file (or a new one) is written to a temporary file in the same folder and
  renamed over the target (atomic on POSIX), with the usual permissions (0666 minus the
  umask, not ``mkstemp``'s 0600).
* A symbolic link is followed: its target is replaced, the link stays.
* A device or a FIFO (``/dev/null``, ``/dev/stdout``, a named pipe) is written straight
  through: renaming over it would replace the device with a regular file.
* A folder is refused in one line (``--out .``).
* Any ``OSError`` (a full disk, a read-only folder) is raised again with the *output*
  path as its filename, never the temporary file's, and the temporary file is removed.
"""

from __future__ import annotations

import io
import os
import stat
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from pendulab.errors import PendulabError

__all__ = ["MAX_TOML_BYTES", "atomic_write_bytes", "atomic_write_text", "npz_bytes",
           "read_bounded", "read_npz", "read_toml"]

#: The largest TOML file pendulab reads (parameters, rig files, lab configurations,
#: uncertainty tables: a few kB each).
MAX_TOML_BYTES = 2**20


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _target(path: Path) -> tuple[Path, int | None]:
    """The file to write (symlinks followed) and its mode, or None if it does not exist."""
    real = Path(os.path.realpath(path))
    try:
        return real, os.stat(real).st_mode
    except FileNotFoundError:
        return real, None


def _write_through(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)


def _write_replacing(path: Path, data: bytes) -> None:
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


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see the module docstring for special files).

    Raises
    ------
    PendulabError
        ``path`` is a folder.
    OSError
        The write failed (``filename`` is ``path``); the old content is intact.
    """
    given = Path(path)
    target, mode = _target(given)
    if mode is not None and stat.S_ISDIR(mode):
        raise PendulabError(f"{given}: is a folder; give a file name to write")
    try:
        if mode is not None and not stat.S_ISREG(mode):
            _write_through(target, data)      # a device or a FIFO: never replace it
        else:
            _write_replacing(target, data)
    except OSError as err:
        raise OSError(err.errno, err.strerror or str(err), str(given)) from None


def atomic_write_text(path: str | Path, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


def read_bounded(path: str | Path, source: str, max_bytes: int, what: str = "",
                 missing_hint: str = "") -> bytes:
    """The bytes of ``path``, at most ``max_bytes``: a regular file larger than that is
    refused from its size, and a pipe or a device (which may never end: ``/dev/zero``,
    a FIFO fed by ``yes``) is read only up to one byte past the cap. One-line
    PendulabErrors starting with ``source``; ``what`` says what the file should be."""
    from pendulab._internal.budget import human_bytes

    try:
        with open(path, "rb") as f:
            info = os.fstat(f.fileno())
            if stat.S_ISDIR(info.st_mode):
                raise PendulabError(f"{source}: is a folder, not a file")
            if stat.S_ISREG(info.st_mode) and info.st_size > max_bytes:
                raw, size = None, human_bytes(info.st_size)
            else:
                raw = f.read(max_bytes + 1)
                size = f"more than {human_bytes(max_bytes)}"
    except FileNotFoundError:
        raise PendulabError(f"{source}: not found{missing_hint}") from None
    except IsADirectoryError:
        raise PendulabError(f"{source}: is a folder, not a file") from None
    except OSError as err:
        raise PendulabError(f"{source}: cannot read ({err.strerror or err})") from None
    if raw is None or len(raw) > max_bytes:
        raise PendulabError(f"{source}: size = {size} is out of range: allowed at most "
                            f"{human_bytes(max_bytes)}" + (f" ({what})" if what else ""))
    return raw


def read_toml(path: str | Path, label: str, *, missing_hint: str = "") -> dict[str, Any]:
    """Parse a TOML file (at most :data:`MAX_TOML_BYTES`); a missing, oversized, endless
    or malformed file is a one-line PendulabError that starts with ``label`` (e.g.
    "parameter file rig.toml"). A UTF-8 byte-order mark is accepted."""
    raw = read_bounded(path, label, MAX_TOML_BYTES, "a TOML file", missing_hint)
    try:
        return tomllib.loads(raw.decode("utf-8").removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as err:
        raise PendulabError(f"{label}: invalid TOML ({err})") from None
    except UnicodeDecodeError:
        raise PendulabError(f"{label}: not a text file (not UTF-8)") from None


def npz_bytes(**arrays: Any) -> bytes:
    """``arrays`` as the bytes of an (uncompressed) ``.npz`` file, for
    :func:`atomic_write_bytes`."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def read_npz(source: str | os.PathLike[str] | bytes) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file (a path, or its bytes), read in full so that every
    member's CRC-32 is checked; no pickles. A damaged file raises what zipfile, zlib or
    NumPy raise (``BadZipFile``, ``EOFError``, ``zlib.error``, ``ValueError``, ...)."""
    with np.load(io.BytesIO(source) if isinstance(source, bytes) else source,
                 allow_pickle=False) as f:
        return {name: np.asarray(f[name]) for name in f.files}
