"""Recorded runs: the ``pendulab.log/1`` CSV format (docs/log-format.md), read strictly.

A log is a CSV file: comment lines ``# key: value`` first (the metadata), then a header
row, then one row per sample::

    # format: pendulab.log/1
    # rate_hz: 500
    # mounting: upright
    # x_resolution: 2.27485e-05
    # alpha_resolution: 0.0015339807878856412
    # notes: balancing, two taps
    t,x,alpha,V,x_dot,alpha_dot
    0.000,0.0012,-0.0031,0.25,0.01,-0.02
    ...

Columns: ``t`` (s), ``x`` (m), ``alpha`` (rad, 0 upright, counter-clockwise positive),
``V`` (the applied volts), optionally ``x_dot`` and ``alpha_dot`` (the rig's filtered
estimates). Raw encoders instead of positions: ``x_counts`` and ``alpha_counts`` with
``x_resolution`` and ``alpha_resolution`` (per count) in the metadata. Every problem is
one :class:`~pendulab.errors.PendulabError` line naming the file, and the row (its line
number in the file, as an editor shows it) and column where there is one.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab.errors import PendulabError

__all__ = ["FORMAT", "MAX_LOG_BYTES", "METADATA", "MOUNTINGS", "RunLog", "read_log",
           "write_log"]

FORMAT = "pendulab.log/1"
#: The metadata keys a log may carry (``# key: value``), and what each must be.
METADATA = {"format": FORMAT, "rate_hz": "a number > 0 (Hz)",
            "mounting": "upright or hanging",
            "x_resolution": "a number > 0 (m per count)",
            "alpha_resolution": "a number > 0 (rad per count)", "notes": "free text"}
MOUNTINGS = ("upright", "hanging")
#: A log is read whole; 500 Hz for an hour of six columns is about 200 MB.
MAX_LOG_BYTES = 512 * 2**20
_REQUIRED = ("t", "V")
_OPTIONAL = ("x_dot", "alpha_dot")
#: A sample interval may differ from the median by this fraction (jitter of a real-time
#: loop) before the rate counts as inconsistent.
RATE_TOLERANCE = 0.05


@dataclass
class RunLog:
    """One recorded run in SI units (arrays of one length, time strictly increasing).

    ``x_dot`` and ``alpha_dot`` are None where the log has none; ``meta`` holds the
    metadata (``rate_hz``, ``mounting``, resolutions, ``notes``)."""

    t: np.ndarray
    x: np.ndarray
    alpha: np.ndarray
    V: np.ndarray
    x_dot: np.ndarray | None = None
    alpha_dot: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    @property
    def mounting(self) -> str:
        """``upright`` (balanced under control) or ``hanging`` (the gantry experiment)."""
        return self.meta.get("mounting", "upright")

    @property
    def rate_hz(self) -> float:
        """The sample rate: the metadata's, else from the median sample interval."""
        if "rate_hz" in self.meta:
            return float(self.meta["rate_hz"])
        return float(1.0 / np.median(np.diff(self.t)))


def _meta_value(where: str, key: str, text: str) -> Any:
    if key not in METADATA:
        raise PendulabError(f"{where}: unknown metadata key {key!r}: allowed "
                            + ", ".join(METADATA))
    if key == "notes":
        return text
    if key == "format":
        if text != FORMAT:
            raise PendulabError(f"{where}: format = {text!r} is out of range: allowed "
                                f"{FORMAT}")
        return text
    if key == "mounting":
        if text not in MOUNTINGS:
            raise PendulabError(f"{where}: mounting = {text!r} is out of range: allowed "
                                "upright or hanging")
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise PendulabError(f"{where}: {key} = {text!r} is out of range: allowed "
                            f"{METADATA[key]}")
    return value


def _split(text: str, where: str) -> tuple[dict[str, Any], list[str], int]:
    """(metadata, the data lines from the header on, the header's line number)."""
    lines = text.splitlines()
    meta: dict[str, Any] = {}
    i = 0
    while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
        line = lines[i].lstrip("#").strip()
        if line:
            key, sep, value = line.partition(":")
            if not sep:
                raise PendulabError(f"{where}: line {i + 1}: a comment line must be "
                                    "'# key: value'")
            key = key.strip()
            if key in meta:
                raise PendulabError(f"{where}: line {i + 1}: metadata {key!r} given twice")
            meta[key] = _meta_value(f"{where}: line {i + 1}", key, value.strip())
        i += 1
    if i == len(lines):
        raise PendulabError(f"{where}: no header row (t,x,alpha,V,...)")
    return meta, lines[i:], i + 1


def _columns(header: list[str], where: str) -> dict[str, str]:
    """Column name -> the quantity it gives (positions or counts)."""
    names = [h.strip() for h in header]
    allowed = {"t", "x", "alpha", "V", "x_dot", "alpha_dot", "x_counts", "alpha_counts"}
    for n in names:
        if n not in allowed:
            raise PendulabError(f"{where}: unknown column {n!r}: allowed "
                                + ", ".join(sorted(allowed)))
    if len(set(names)) != len(names):
        raise PendulabError(f"{where}: a column is given twice: {', '.join(names)}")
    for base in ("x", "alpha"):
        if (base in names) == (f"{base}_counts" in names):
            raise PendulabError(f"{where}: give exactly one of the columns {base} or "
                                f"{base}_counts")
    for n in _REQUIRED:
        if n not in names:
            raise PendulabError(f"{where}: missing column {n}: required t, x (or "
                                "x_counts), alpha (or alpha_counts), V")
    return {n: n for n in names}


def _numbers(rows: list[list[str]], names: list[str], where: str, first_row: int
             ) -> np.ndarray:
    out = np.empty((len(rows), len(names)))
    for r, row in enumerate(rows):
        if len(row) != len(names):
            raise PendulabError(f"{where}: row {first_row + r}: {len(row)} values, the "
                                f"header has {len(names)}")
        for c, cell in enumerate(row):
            try:
                v = float(cell)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                raise PendulabError(f"{where}: row {first_row + r}, column {names[c]}: "
                                    f"{cell.strip()!r} is out of range: allowed a finite "
                                    "number")
            out[r, c] = v
    return out


def _check_time(t: np.ndarray, meta: dict[str, Any], where: str, first_row: int) -> None:
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise PendulabError(f"{where}: row {first_row + k}, column t: {t[k]:g} s is not "
                            f"after the row before ({t[k - 1]:g} s): time must increase")
    step = 1.0 / meta["rate_hz"] if "rate_hz" in meta else float(np.median(dt))
    off = np.flatnonzero(np.abs(dt - step) > RATE_TOLERANCE * step)
    if off.size:
        k = int(off[0]) + 1
        raise PendulabError(
            f"{where}: row {first_row + k}, column t: the interval {dt[k - 1]:g} s differs "
            f"from the sample period {step:g} s by more than {RATE_TOLERANCE:.0%}: an "
            "inconsistent rate (a gap or a wrong rate_hz)")


def read_log(path: str | Path) -> RunLog:
    """Read a ``pendulab.log/1`` CSV (module docstring), checked row by row.

    Parameters
    ----------
    path
        The CSV file.

    Returns
    -------
    RunLog
        Positions in SI units (counts times their resolution).
    """
    path = Path(path)
    where = f"log {path}"
    try:
        if path.stat().st_size > MAX_LOG_BYTES:
            raise PendulabError(f"{where}: larger than {MAX_LOG_BYTES // 2**20} MB")
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise PendulabError(f"{where}: not found") from None
    except UnicodeDecodeError as err:
        raise PendulabError(f"{where}: not a text file (byte {err.start} is not UTF-8)"
                            ) from None
    except OSError as err:
        raise PendulabError(f"{where}: unreadable ({err.strerror or err})") from None
    meta, lines, header_line = _split(text, where)
    table = list(csv.reader(lines))
    names = [h.strip() for h in table[0]]
    _columns(table[0], where)
    rows = [r for r in table[1:] if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise PendulabError(f"{where}: at least 2 rows of samples are needed")
    data = _numbers(rows, names, where, header_line + 1)
    col = {n: data[:, i] for i, n in enumerate(names)}
    _check_time(col["t"], meta, where, header_line + 1)
    for base in ("x", "alpha"):
        if f"{base}_counts" in col:
            key = f"{base}_resolution"
            if key not in meta:
                raise PendulabError(f"{where}: column {base}_counts needs the metadata "
                                    f"'# {key}: ...' ({METADATA[key]})")
            col[base] = col[f"{base}_counts"] * meta[key]
    return RunLog(col["t"], col["x"], col["alpha"], col["V"], col.get("x_dot"),
                  col.get("alpha_dot"), meta, str(path))


def write_log(log: RunLog, path: str | Path) -> Path:
    """Write ``log`` as ``pendulab.log/1`` (positions in SI units), atomically; every
    number with 17 significant digits, so :func:`read_log` gives it back exactly."""
    names = ["t", "x", "alpha", "V"] + [n for n in _OPTIONAL if getattr(log, n) is not None]
    cols = [np.asarray(getattr(log, n), float) for n in names]
    if len({c.shape for c in cols}) != 1 or cols[0].ndim != 1:
        raise PendulabError("write_log: every column must be one array of the same length")
    if not all(np.isfinite(c).all() for c in cols):
        raise PendulabError("write_log: a column holds NaN or inf")
    buf = io.StringIO()
    buf.write(f"# format: {FORMAT}\n")
    for key in ("rate_hz", "mounting", "x_resolution", "alpha_resolution", "notes"):
        if key in log.meta:
            value = " ".join(str(log.meta[key]).split())
            buf.write(f"# {key}: {value}\n")
    buf.write(",".join(names) + "\n")
    for row in np.stack(cols, axis=1):
        buf.write(",".join(repr(float(v)) for v in row) + "\n")
    atomic_write_text(path, buf.getvalue())
    return Path(path)
