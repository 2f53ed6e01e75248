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
``x_resolution`` and ``alpha_resolution`` (per count) in the metadata. Further optional
columns, known by name (:data:`EXTRA_COLUMNS`, kept in :attr:`RunLog.extra`): ``V_cmd``
(the controller's output before the loop delay, DAC and saturation), ``V_policy`` (behind
a safety filter, the filtered controller's own output), the virtual lab's
true state ``true_x, true_x_dot, true_alpha, true_alpha_dot``, and a real-time loop's
``watchdog``, ``period`` and ``mark``. Every problem is
one :class:`~pendulab.errors.PendulabError` line naming the file, and the row (its line
number in the file, as an editor shows it) and column where there is one.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_text, read_bounded
from pendulab.errors import PendulabError

__all__ = ["COLUMNS", "EXTRA_COLUMNS", "FORMAT", "MAX_LOG_BYTES", "METADATA", "MOUNTINGS",
           "RunLog", "format_log", "read_log", "write_log"]

FORMAT = "pendulab.log/1"
#: The metadata keys a log may carry (``# key: value``), and what each must be.
METADATA = {"format": FORMAT, "rate_hz": "a number > 0 (Hz)",
            "mounting": "upright or hanging",
            "x_resolution": "a number > 0 (m per count)",
            "alpha_resolution": "a number > 0 (rad per count)",
            "voltage_delay": "a whole number >= 0 (samples after its row that a V reaches "
                             "the motor)",
            "notes": "free text"}
MOUNTINGS = ("upright", "hanging")
#: A log is read whole, at about 13 bytes of memory per byte of CSV while it is parsed
#: (issue 26 measured a 308 MB log at 4 GB and 300 s); 64 MiB is about 8 minutes at 500 Hz
#: of the eleven columns the virtual lab writes (an identification experiment is 30 s),
#: about 0.9 GB and a minute at most. Cut a longer recording into several logs.
MAX_LOG_BYTES = 64 * 2**20
_REQUIRED = ("t", "V")
_OPTIONAL = ("x_dot", "alpha_dot")
#: The optional columns kept in :attr:`RunLog.extra`, in the order :func:`write_log`
#: writes them: the controller's output before the loop delay, DAC and saturation (V),
#: behind a safety filter the filtered controller's own output (V),
#: the true state of a simulated run (SI units), and a real-time loop's record: the
#: watchdog's state (0 armed and quiet; 1 cart, 2 pendulum, 3 a non-finite controller
#: output, 4 a deadline: the motor cut at this sample), the measured period since the
#: sample before (s; 0 for the first) and marks (1 a scheduled tap, announced to the
#: operator, who taps soon after; 2 the operator's key press; 3 a simulated tap, applied
#: at exactly this sample).
EXTRA_COLUMNS = ("V_cmd", "V_policy", "true_x", "true_x_dot", "true_alpha", "true_alpha_dot",
                 "watchdog", "period", "mark")
#: Every column a log may have.
COLUMNS = ("t", "x", "alpha", "V", *_OPTIONAL, *EXTRA_COLUMNS, "x_counts", "alpha_counts")
#: A sample interval may differ from the median by this fraction (jitter of a real-time
#: loop) before the rate counts as inconsistent.
RATE_TOLERANCE = 0.05


@dataclass
class RunLog:
    """One recorded run in SI units (arrays of one length, time strictly increasing).

    ``x_dot`` and ``alpha_dot`` are None where the log has none; ``meta`` holds the
    metadata (``rate_hz``, ``mounting``, resolutions, ``notes``); ``extra`` the optional
    columns of :data:`EXTRA_COLUMNS` the log has (name -> array)."""

    t: np.ndarray
    x: np.ndarray
    alpha: np.ndarray
    V: np.ndarray
    x_dot: np.ndarray | None = None
    alpha_dot: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def mounting(self) -> str:
        """``upright`` (balanced under control) or ``hanging`` (the gantry experiment)."""
        return self.meta.get("mounting", "upright")

    @property
    def voltage_delay(self) -> int:
        """Samples after its row that a row's ``V`` reaches the motor (0: during the row's
        own interval, as the virtual lab's applied voltages; a rig that logs what it wrote
        through a one-sample loop delay says 1)."""
        return int(self.meta.get("voltage_delay", 0))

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
    if key == "voltage_delay":
        if not (text.isdigit() and int(text) < 2**31):
            raise PendulabError(f"{where}: voltage_delay = {text!r} is out of range: "
                                f"allowed {METADATA[key]}")
        return int(text)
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
    for n in names:
        if n not in COLUMNS:
            raise PendulabError(f"{where}: unknown column {n!r}: allowed "
                                + ", ".join(COLUMNS))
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


def _numbers(rows: list[list[str]], names: list[str], where: str, line: list[int]
             ) -> np.ndarray:
    """The table as numbers; ``line[r]``: row ``r``'s line number in the file (an
    editor's, counting comments and blank lines), which every error names."""
    out = np.empty((len(rows), len(names)))
    for r, row in enumerate(rows):
        if len(row) != len(names):
            raise PendulabError(f"{where}: row {line[r]}: {len(row)} values, the "
                                f"header has {len(names)}")
        for c, cell in enumerate(row):
            try:
                v = float(cell)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                raise PendulabError(f"{where}: row {line[r]}, column {names[c]}: "
                                    f"{cell.strip()!r} is out of range: allowed a finite "
                                    "number")
            out[r, c] = v
    return out


def _check_time(t: np.ndarray, meta: dict[str, Any], where: str, line: list[int]) -> None:
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise PendulabError(f"{where}: row {line[k]}, column t: {t[k]:g} s is not "
                            f"after the row before ({t[k - 1]:g} s): time must increase")
    step = 1.0 / meta["rate_hz"] if "rate_hz" in meta else float(np.median(dt))
    off = np.flatnonzero(np.abs(dt - step) > RATE_TOLERANCE * step)
    if off.size:
        k = int(off[0]) + 1
        raise PendulabError(
            f"{where}: row {line[k]}, column t: the interval {dt[k - 1]:g} s differs "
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
    if not isinstance(path, str | os.PathLike):
        raise PendulabError(f"read_log: path: expected a file name, got {type(path).__name__}")
    path = Path(path)
    where = f"log {path}"
    # a device or a FIFO is read up to the cap, never to its (possibly endless) end
    raw = read_bounded(path, where, MAX_LOG_BYTES, "a pendulab.log/1 CSV file")
    try:
        text = raw.decode("utf-8").removeprefix("\ufeff")   # a BOM from a spreadsheet
    except UnicodeDecodeError as err:
        raise PendulabError(f"{where}: not a text file (byte {err.start} is not UTF-8)"
                            ) from None
    meta, lines, header_line = _split(text, where)
    table = list(csv.reader(lines))
    names = [h.strip() for h in table[0]]
    _columns(table[0], where)
    kept = [(header_line + 1 + k, r) for k, r in enumerate(table[1:])
            if any(c.strip() for c in r)]
    line = [n for n, _ in kept]
    rows = [r for _, r in kept]
    if len(rows) < 2:
        raise PendulabError(f"{where}: at least 2 rows of samples are needed")
    data = _numbers(rows, names, where, line)
    col = {n: data[:, i] for i, n in enumerate(names)}
    _check_time(col["t"], meta, where, line)
    for base in ("x", "alpha"):
        if f"{base}_counts" in col:
            key = f"{base}_resolution"
            if key not in meta:
                raise PendulabError(f"{where}: column {base}_counts needs the metadata "
                                    f"'# {key}: ...' ({METADATA[key]})")
            col[base] = col[f"{base}_counts"] * meta[key]
    return RunLog(col["t"], col["x"], col["alpha"], col["V"], col.get("x_dot"),
                  col.get("alpha_dot"), meta, str(path),
                  {n: col[n] for n in EXTRA_COLUMNS if n in col})


def _write_columns(log: RunLog) -> tuple[list[str], list[np.ndarray]]:
    """(names, arrays) of the columns to write, checked: known, 1-D, one length, finite."""
    extra = dict(log.extra or {})
    unknown = [n for n in extra if n not in EXTRA_COLUMNS]
    if unknown:
        raise PendulabError(f"write_log: unknown extra column {unknown[0]!r}: allowed "
                            + ", ".join(EXTRA_COLUMNS))
    names = ["t", "x", "alpha", "V"] + [n for n in _OPTIONAL if getattr(log, n) is not None]
    cols = [np.asarray(getattr(log, n), float) for n in names]
    names += [n for n in EXTRA_COLUMNS if n in extra]
    cols += [np.asarray(extra[n], float) for n in EXTRA_COLUMNS if n in extra]
    if len({c.shape for c in cols}) != 1 or cols[0].ndim != 1:
        raise PendulabError("write_log: every column must be one array of the same length")
    if not all(np.isfinite(c).all() for c in cols):
        raise PendulabError("write_log: a column holds NaN or inf")
    return names, cols


def format_log(log: RunLog) -> str:
    """``log`` as the text of a ``pendulab.log/1`` file (what :func:`write_log` writes):
    the metadata in :data:`METADATA` order, then ``t, x, alpha, V``, the velocities and
    the :data:`EXTRA_COLUMNS` the log has, every number as the shortest text that reads
    back as the same double (Python's ``repr``)."""
    names, cols = _write_columns(log)
    buf = io.StringIO()
    buf.write(f"# format: {FORMAT}\n")
    for key in ("rate_hz", "mounting", "x_resolution", "alpha_resolution", "voltage_delay",
                "notes"):
        if key in log.meta:
            value = " ".join(str(log.meta[key]).split())
            buf.write(f"# {key}: {value}\n")
    buf.write(",".join(names) + "\n")
    for row in np.stack(cols, axis=1).tolist():
        buf.write(",".join(map(repr, row)) + "\n")
    return buf.getvalue()


def write_log(log: RunLog, path: str | Path) -> Path:
    """Write ``log`` as ``pendulab.log/1`` (positions in SI units), atomically, as
    :func:`format_log` formats it, so :func:`read_log` gives every array back exactly.
    Nothing is written when a column is unknown, ragged or not finite."""
    if not isinstance(log, RunLog):
        raise PendulabError(f"write_log: log: expected a RunLog (write_log(log, path)), got "
                            f"{type(log).__name__}")
    if not isinstance(path, str | os.PathLike):
        raise PendulabError(f"write_log: path: expected a file name, got "
                            f"{type(path).__name__}")
    atomic_write_text(path, format_log(log))
    return Path(path)
