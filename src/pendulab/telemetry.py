r"""Live telemetry: a run's samples streamed to the Rerun viewer while the run goes on
(``--live`` on ``pendulab rig`` and ``pendulab lab``, and ``pendulab replay LOG``;
docs/telemetry.md).

Why Rerun: it is the robotics community's logging viewer (time series, 2D/3D scenes, a
timeline to scrub, recordings saved as ``.rrd``, a native and a web viewer), kept by a
company with weekly releases, with a Python SDK on PyPI (the ``live`` extra). A plotter of
our own (matplotlib in a thread) would share the loop's interpreter.

The loop's deadline must never wait for the viewer, so nothing of Rerun runs in the
loop's process: :class:`LiveSink` starts a child process (``python -m
pendulab.telemetry``) and hands it each sample as one packed record of
:data:`FIELDS` (80 bytes: the row the loop logs, ``pendulab.log/1``'s columns) with one
non-blocking ``write`` on a pipe, about 2 us. A pipe the viewer has not drained (it is
slow, or gone) refuses the write at once: the sample is dropped for the viewer and
counted (:attr:`LiveSink.dropped`), never waited for; the log on disk keeps every row.
The child runs below everything else (``SCHED_IDLE``, :func:`demote`: a busy core serves
the loop and the board first, the viewer last; a viewer it spawns inherits that), batches
the samples (every 40 ms), logs them with ``send_columns`` and draws the cart and
pendulum at the batch's last sample.

Streamed per sample (entity paths): ``state/x`` [m], ``state/alpha`` [rad],
``velocity/x_dot``, ``velocity/alpha_dot`` (the loop's estimates), ``voltage/V`` (written),
``voltage/V_policy`` (the controller's own), ``watchdog/x_margin`` and
``watchdog/alpha_margin`` (distance to the trip, m and rad), ``timing/period`` [s] (since
the last period began), ``marks`` (taps), and ``scene`` (the cart-pole, 2D).

Sinks (:func:`parse_sink`): ``spawn`` (start the native viewer and stream to it), a
viewer's URL (``rerun+http://HOST:PORT/proxy``), or ``FILE.rrd`` (a recording, for a
machine without a display; open it later with ``rerun FILE.rrd``).
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pendulab._internal.optional import check_package
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.runlog import RunLog

__all__ = ["FIELDS", "ROW", "LiveSink", "TeeLog", "demote", "live_stats", "log_rows", "open_live",
           "parse_sink", "require_rerun", "rerun_available", "sink_for", "stream_rows",
           "view_limits"]

#: One sample, in the order of the rig log's row (``pendulab.log/1``).
FIELDS: tuple[str, ...] = ("t", "x", "alpha", "V", "x_dot", "alpha_dot", "V_policy",
                           "watchdog", "period", "mark")
#: Its record on the pipe: little-endian doubles (80 bytes, under the pipe's atomic size).
ROW = struct.Struct("<" + "d" * len(FIELDS))
#: Seconds between the viewer process's batches (25 per second: a smooth plot).
BATCH_S = 0.04


def rerun_available() -> bool:
    """Whether the ``rerun-sdk`` package (the ``live`` extra) is importable."""
    import importlib.util

    return importlib.util.find_spec("rerun") is not None


def require_rerun(flag: str) -> None:
    """The one-line error where the ``live`` extra is missing (``flag``: what asked)."""
    check_package("rerun", flag, "the rerun-sdk package", "pip install 'pendulab[live]'")


def view_limits(x_limit: float, alpha_limit: float | None, hanging: bool = False
                ) -> dict[str, float | None]:
    """What the view marks and measures margins to: the watchdog's track limit [m], its
    pendulum limit [rad] (None hanging: the pendulum swings freely) and the pendulum's
    ``l_p`` [m] (the paper's table: the scene's rod is ``2 l_p``)."""
    return {"x_limit": float(x_limit), "l_p": float(Params().l_p),
            "alpha_limit": None if hanging or alpha_limit is None else float(alpha_limit)}


def parse_sink(spec: Any, field: str = "--live-to", where: str = "") -> str:
    """The sink of ``--live-to`` checked: ``spawn``, ``rerun+http://...`` or a ``.rrd``
    path whose folder exists (a one-line error otherwise)."""
    s = str(spec).strip()
    pre = f"{where}: " if where else ""
    if s == "spawn" or s.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return s
    if s.endswith(".rrd"):
        p = Path(s)
        if p.exists() and not p.is_file():
            raise PendulabError(f"{pre}{field} = {s!r} is out of range: allowed a .rrd "
                                "file path (this is a folder or a special file)")
        if not p.parent.is_dir():
            raise PendulabError(f"{pre}{field} = {s!r} is out of range: allowed a .rrd "
                                f"file in an existing folder ({p.parent} does not exist)")
        return str(p.resolve())
    raise PendulabError(f"{pre}{field} = {s!r} is out of range: allowed spawn (the "
                        "native viewer), a viewer URL rerun+http://HOST:PORT/proxy, or "
                        "FILE.rrd (a recording)")


def sink_for(sink: str, tag: str) -> str:
    """The sink of one run among several: a recording file gets the run's ``tag`` in its
    name (``live.rrd`` -> ``live-run-2.rrd``: each run its own file, none overwritten); a
    viewer takes them all, one recording each."""
    if not sink.endswith(".rrd"):
        return sink
    p = Path(sink)
    return str(p.with_name(f"{p.stem}-{tag}.rrd"))


def log_rows(log: RunLog) -> Any:
    """A ``pendulab.log/1`` log as ``(n, len(FIELDS))`` rows for the viewer: a column the
    log lacks is NaN (velocity estimates: not plotted), ``V`` (``V_policy``: no filter),
    0 (``watchdog``, ``mark``) or the sample interval (``period``)."""
    import numpy as np

    n = len(log.t)
    nan = np.full(n, np.nan)
    period = np.concatenate([[0.0], np.diff(log.t)]) if n else nan
    cols = {"t": log.t, "x": log.x, "alpha": log.alpha, "V": log.V,
            "x_dot": nan if log.x_dot is None else log.x_dot,
            "alpha_dot": nan if log.alpha_dot is None else log.alpha_dot,
            "V_policy": log.extra.get("V_policy", log.V),
            "watchdog": log.extra.get("watchdog", np.zeros(n)),
            "period": log.extra.get("period", period),
            "mark": log.extra.get("mark", np.zeros(n))}
    return np.stack([np.asarray(cols[f], dtype=float) for f in FIELDS], axis=1)


class LiveSink:
    """The loop's end of the telemetry: a child process running the viewer's side, fed
    by one non-blocking pipe write per sample (module docstring).

    Parameters
    ----------
    sink
        :func:`parse_sink`'s value.
    name
        The recording's name (the run).
    limits
        :func:`view_limits`: ``x_limit`` [m], ``alpha_limit`` [rad] (the watchdog, for the
        margins; None: none) and ``l_p`` [m] (the scene's pendulum: half its length).
    """

    def __init__(self, sink: str, name: str, limits: dict[str, float]) -> None:
        require_rerun("live view")
        self.sink, self.dropped, self.sent = sink, 0, 0
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "pendulab.telemetry", sink, name,
             json.dumps({k: (None if v is None or not math.isfinite(v) else v)
                         for k, v in limits.items()})],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._fd = self._proc.stdin.fileno()
        try:    # Linux: room for ~13,000 samples (26 s at 500 Hz) while the viewer lags
            import fcntl

            fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except (ImportError, OSError):
            pass
        os.set_blocking(self._fd, False)
        self._open = True
        # the run starts once the viewer's side is connected (imported, sink opened)
        import select

        up = select.select([self._proc.stdout], [], [], 60.0)[0]
        ready = self._proc.stdout.read(1) if up else b""
        if ready != b"R":
            self._proc.kill()
            err = self.close(timeout=5.0) or "it exited"
            raise PendulabError(f"live view: the viewer process did not start ({err})")

    def send(self, *row: float) -> None:
        """Hand one sample (:data:`FIELDS`) to the viewer, or drop it: never waits."""
        if not self._open:
            return
        try:
            os.write(self._fd, ROW.pack(*row))
            self.sent += 1
        except BlockingIOError:          # the viewer is behind: this sample is not shown
            self.dropped += 1
        except (BrokenPipeError, OSError):   # the viewer is gone: the run goes on
            self.dropped += 1
            self._open = False

    def close(self, timeout: float = 30.0) -> str:
        """End the stream and wait (up to ``timeout`` s) for the viewer process to flush;
        its last line of error output, if it failed ('' otherwise)."""
        if self._proc.stdin is not None and not self._proc.stdin.closed:
            try:
                self._proc.stdin.close()
            except OSError:
                pass
        self._proc.stdin = None          # communicate() must not flush a closed pipe
        self._open = False
        try:
            _, err = self._proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            _, err = self._proc.communicate()
        lines = (err or b"").decode(errors="replace").strip().splitlines()
        if self._proc.returncode:
            return lines[-1] if lines else f"exit status {self._proc.returncode}"
        return ""

    def __enter__(self) -> LiveSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextmanager
def open_live(sink: str | None, name: str, limits: dict[str, float]
              ) -> Iterator[LiveSink | None]:
    """The live view's process for one run (None: no live view), closed after it."""
    if sink is None:
        yield None
        return
    live = LiveSink(sink, name, limits)
    try:
        yield live
    finally:
        live.close()


def live_stats(sink: LiveSink | None) -> dict:
    """A run's record of its live view: the sink, the samples sent and dropped ({}:
    none)."""
    return {} if sink is None else {"sink": sink.sink, "sent": sink.sent,
                                    "dropped": sink.dropped}


class TeeLog:
    """A log writer that also hands each row to a :class:`LiveSink` (the rig loop's
    ``log.append`` gets both; the file's row first)."""

    def __init__(self, log: Any, sink: LiveSink) -> None:
        self._log, self._sink = log, sink

    def append(self, *row: float) -> None:
        self._log.append(*row)
        self._sink.send(*row)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._log, name)


# ------------------------------------------------------------------------ viewer side
#: Seconds of history the time series show, ending at the time cursor (live: the latest).
WINDOW_S = 6.0


def _blueprint(rrb: Any, limits: dict[str, Any]) -> Any:
    """The layout: the scene, the margins and the period left; the states, estimates and
    voltages right; each plot the last :data:`WINDOW_S` seconds (scroll back on the
    timeline for the rest)."""
    window = rrb.VisibleTimeRange("t", start=rrb.TimeRangeBoundary.cursor_relative(
        seconds=-WINDOW_S), end=rrb.TimeRangeBoundary.cursor_relative())

    def plot(origin: str, name: str) -> Any:
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=window)

    xl, L = limits["x_limit"], 2.0 * limits["l_p"]
    scene = rrb.Spatial2DView(origin="scene", name="cart-pole", visual_bounds=rrb.VisualBounds2D(
        x_range=[-xl - 0.15, xl + 0.15], y_range=[-1.1 * L, 0.15]))
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(scene, plot("watchdog", "watchdog margins"),
                     plot("timing", "loop period")),
        rrb.Vertical(plot("state", "x, alpha"), plot("velocity", "velocity estimates"),
                     plot("voltage", "voltage")),
        column_shares=[2, 3]), collapse_panels=True)


def _scene(rr: Any, rec: Any, x: float, alpha: float, limits: dict[str, Any]) -> None:
    """The cart and the pendulum at one sample, in metres, y up (drawn flipped: the 2D
    view's y points down)."""
    xl, L = limits["x_limit"], 2.0 * limits["l_p"]
    tip = (x - L * math.sin(alpha), -L * math.cos(alpha))
    rec.log("scene/track", rr.LineStrips2D([[(-xl - 0.1, 0.03), (xl + 0.1, 0.03)]],
                                           colors=[(120, 120, 120)]), static=True)
    rec.log("scene/limits", rr.LineStrips2D([[(-xl, 0.06), (-xl, -0.02)],
                                             [(xl, 0.06), (xl, -0.02)]],
                                            colors=[(200, 60, 60)]), static=True)
    rec.log("scene/cart", rr.Boxes2D(centers=[(x, 0.0)], half_sizes=[(0.06, 0.025)],
                                     colors=[(60, 90, 160)]))
    rec.log("scene/pendulum", rr.LineStrips2D([[(x, 0.0), tip]], radii=0.008,
                                              colors=[(230, 140, 30)]))


def _send(rr: Any, rec: Any, rows: list[tuple[float, ...]], limits: dict[str, Any]) -> None:
    """One batch of samples as columns, and the scene at its last sample."""
    import numpy as np

    a = np.asarray(rows, dtype=float)
    col = dict(zip(FIELDS, a.T, strict=True))
    times = [rr.TimeColumn("t", duration=col["t"])]
    xl = limits.get("x_limit")
    al = limits.get("alpha_limit")
    series = {"state/x": col["x"], "state/alpha": col["alpha"],
              "velocity/x_dot": col["x_dot"], "velocity/alpha_dot": col["alpha_dot"],
              "voltage/V": col["V"], "voltage/V_policy": col["V_policy"],
              "timing/period": col["period"]}
    if xl is not None:
        series["watchdog/x_margin"] = xl - np.abs(col["x"])
    if al is not None:
        series["watchdog/alpha_margin"] = al - np.abs(col["alpha"])
    for path, values in series.items():
        rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=values))
    marked = col["mark"] != 0
    if marked.any():
        rec.send_columns("marks", indexes=[rr.TimeColumn("t", duration=col["t"][marked])],
                         columns=rr.Scalars.columns(scalars=col["mark"][marked]))
    rec.set_time("t", duration=float(col["t"][-1]))
    _scene(rr, rec, float(col["x"][-1]), float(col["alpha"][-1]), limits)


def _connect(rr: Any, rrb: Any, rec: Any, sink: str, limits: dict[str, Any]) -> None:
    bp = _blueprint(rrb, limits)
    if sink == "spawn":
        rec.spawn(default_blueprint=bp)
    elif sink.endswith(".rrd"):
        rec.save(sink, default_blueprint=bp)
    else:
        rec.connect_grpc(sink, default_blueprint=bp)


def stream_rows(rows: Sequence[Sequence[float]], sink: str, name: str,
                limits: dict[str, Any], *, speed: float = 0.0) -> int:
    """Stream ``rows`` (:data:`FIELDS` each) to ``sink`` from this process (replays, the
    lab's finished runs): at ``speed`` times real time, ``0`` as fast as it goes. The
    number of rows sent."""
    import rerun as rr
    import rerun.blueprint as rrb

    rec = rr.RecordingStream("pendulab", recording_id=name)
    _connect(rr, rrb, rec, sink, limits)
    rec.log("description", rr.TextDocument(name), static=True)
    batch: list[tuple[float, ...]] = []
    t0, w0 = (float(rows[0][0]) if len(rows) else 0.0), time.monotonic()
    for r in rows:
        batch.append(tuple(float(v) for v in r))
        if batch[-1][0] - batch[0][0] >= BATCH_S:
            if speed > 0:
                ahead = (batch[-1][0] - t0) / speed - (time.monotonic() - w0)
                if ahead > 0:
                    time.sleep(ahead)
            _send(rr, rec, batch, limits)
            batch = []
    if batch:
        _send(rr, rec, batch, limits)
    rec.flush()
    rec.disconnect()
    return len(rows)


def demote() -> str:
    """Put this process (and every thread and process it starts after: Rerun's encoder,
    a spawned viewer) below everything else on the machine, so the loop and the clocked
    board come first on a busy core: ``SCHED_IDLE`` where the OS has it, else nice 19.
    What it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        pass
    try:
        os.nice(19)
        return "nice 19"
    except (AttributeError, OSError):
        return "normal"


def _viewer_main(argv: list[str]) -> int:
    """The child process of :class:`LiveSink`: read records from stdin until it closes,
    log them in batches, at the machine's lowest priority (:func:`demote`)."""
    # imported first, at normal priority: the run waits for this process's ready byte, so
    # nothing competes yet, while at SCHED_IDLE on a busy machine the import of Rerun could
    # take longer than the start's timeout; the recording stream's threads and a spawned
    # viewer are created after the demotion and inherit it
    import rerun as rr
    import rerun.blueprint as rrb

    demote()

    sink, name, limits = argv[0], argv[1], json.loads(argv[2])
    rec = rr.RecordingStream("pendulab", recording_id=name)
    _connect(rr, rrb, rec, sink, limits)
    rec.log("description", rr.TextDocument(name), static=True)
    sys.stdout.buffer.write(b"R")
    sys.stdout.buffer.flush()
    fd = sys.stdin.buffer.fileno()
    pending = b""
    batch: list[tuple[float, ...]] = []
    last = time.monotonic()
    while True:
        chunk = os.read(fd, 64 * ROW.size)
        if not chunk:
            break
        pending += chunk
        n = len(pending) // ROW.size
        batch += [ROW.unpack_from(pending, i * ROW.size) for i in range(n)]
        pending = pending[n * ROW.size:]
        if batch and time.monotonic() - last >= BATCH_S:
            _send(rr, rec, batch, limits)
            batch, last = [], time.monotonic()
    if batch:
        _send(rr, rec, batch, limits)
    rec.flush()
    rec.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(_viewer_main(sys.argv[1:]))
