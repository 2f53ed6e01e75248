r"""The clocked virtual board, ``--board virtual-rt:PRESET``: the virtual lab's true plant
advancing with the wall clock in a process of its own, whatever the loop does.

The lockstep board (:mod:`pendulab.rig.virtual`) waits for the loop: the plant moves one
period when the loop asks, so a slow loop is never late. This board does not wait. Its
process (:func:`board_main`) keeps a hardware-timed reader's schedule, tick ``m`` at
``t_0 + m T`` on the monotonic clock:

1. **publish** sample ``m`` (its encoder counts, computed ahead) into a buffer the loop
   reads in order, as a Quanser encoder-reader task buffers its samples; a late loop
   reads the backlog, stale samples, and :meth:`ClockedBackend.behind` says by how many
   samples the clock is ahead of the one it read;
2. **latch** the last voltage the loop wrote *before* the tick (each write carries its
   time, so a board process woken late still latches what a DAC updated at the tick
   would): on time, the loop's output for sample ``m - 1``. With the preset's loop delay
   ``d`` (at least 1: a clocked board cannot apply a voltage in the period of the sample
   it was computed from) the latched value drives the plant ``d - 1`` ticks later, so
   a loop that is never late gives the lockstep board's run, hence the lab's, bit for
   bit: the same plant period (:func:`pendulab.virtual_lab.kernel.plant_period`), noise,
   taps and effects (the preset's timing jitter too: it models the sub-period write
   latency a DAC latched at the tick does not have);
3. **watchdog**: a tick at which the loop has written nothing new for more than
   ``max_hold`` ticks (the rig file's ``[safety] max_hold``) latches 0 V, as a board's
   hardware watchdog does for a loop that hangs;
4. **advance** the plant one period with the held voltage (a tap lands as on the
   lockstep board) and measure sample ``m + 1``; sleep until tick ``m + 1``.

A tick of the board's own process over half a period late (the machine too busy even
for it, which a hardware board never is) pauses the board's clock by that much: the
plant's time stands still with it, the loop is judged against the samples as they were
published. :meth:`ClockedBackend.timing` reports the pauses (``board_stalled``,
``board_late_ticks``, ``board_late_max``), so a reader can tell a late simulator from a
late loop; a rehearsal whose board stalled often says little about the loop's timing.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import pickle
import select
import struct
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pendulab.errors import PendulabError
from pendulab.rig.config import RigConfig
from pendulab.rig.hygiene import FIFO_PRIORITY, hygiene, parse_steps

__all__ = ["BUFFER_SECONDS", "ClockedBackend", "board_main", "latch"]

#: Seconds of samples the reader buffers (as the Quanser backend's task): a loop a whole
#: second behind overflows it and the run ends with an error.
BUFFER_SECONDS = 1.0
#: Writes remembered with their times (the board latches the last one before a tick).
_WRITES = 64
#: Header slots (int64): published sample, stop, writes so far, watchdog ticks, the
#: board's worst lateness (ns), its ticks published over T / 2 late, t_0 (ns), the time
#: its clock paused for them (ns), ticks in a row it has held a voltage the loop was late
#: to replace (as of its last tick), ticks that held one in all, the first such tick.
_PUB, _STOP, _NW, _DOG, _LATE, _NLATE, _T0, _STALL, _HELD, _MISS, _FIRST = range(11)
_HEADER = 12
#: Seconds to wait for the board's process to build and compile its plant.
_START_TIMEOUT = 300.0


def latch(values: np.ndarray, times: np.ndarray, count: int, tick_ns: int) -> tuple[
        float | None, int]:
    """The last of ``count`` writes (a ring of ``len(values)``: ``values[i % n]`` written
    at ``times[i % n]`` ns) made before ``tick_ns``: ``(volts, index)``; ``(None, -1)``
    when none was."""
    n = len(values)
    for i in range(count - 1, max(count - n, 0) - 1, -1):
        if times[i % n] < tick_ns:
            return float(values[i % n]), i
    return None, -1


class _Shared:
    """The memory both processes map (a file in ``/dev/shm`` where there is one): header,
    sample ring (counts, and the pause of the board's clock before each), write ring, as
    NumPy views."""

    def __init__(self, ring: int, path: str | None = None) -> None:
        size = 8 * (_HEADER + 3 * ring + 2 * _WRITES)
        if path is None:
            where = "/dev/shm" if os.path.isdir("/dev/shm") else None
            fd, path = tempfile.mkstemp(prefix="pendulab-virtual-rt-", dir=where)
            os.ftruncate(fd, size)
        else:
            fd = os.open(path, os.O_RDWR)
        try:
            self.map = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.path = path
        buf = self.map
        self.header = np.ndarray((_HEADER,), np.int64, buf, 0)
        self.counts = np.ndarray((ring, 2), np.float64, buf, 8 * _HEADER)
        self.pause = np.ndarray((ring,), np.int64, buf, 8 * (_HEADER + 2 * ring))
        off = 8 * (_HEADER + 3 * ring)
        self.wv = np.ndarray((_WRITES,), np.float64, buf, off)
        self.wt = np.ndarray((_WRITES,), np.int64, buf, off + 8 * _WRITES)
        self.ring = ring

    def unlink(self) -> None:
        """Remove the file (both processes keep their mapping)."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def close(self) -> None:
        del self.header, self.counts, self.pause, self.wv, self.wt
        self.map.close()


def _send(fd: int, message: Any) -> None:
    data = pickle.dumps(message)
    os.write(fd, struct.pack("<Q", len(data)) + data)


def _receive_exactly(fd: int, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = os.read(fd, n - len(data))
        if not chunk:
            raise EOFError
        data += chunk
    return data


def _receive(fd: int) -> Any:
    (n,) = struct.unpack("<Q", _receive_exactly(fd, 8))
    return pickle.loads(_receive_exactly(fd, n))


def board_main(fds: str) -> None:
    """The board's process (``python -c``): read the board's ``spec`` on standard input,
    build its lockstep board, report ready on the message pipe, then run the ticks
    (module docstring) from the ``t_0`` the loop sends until told to stop; one byte on
    the sample pipe per published sample. ``fds``: ``"SAMPLES,MESSAGES,PARENT"``."""
    from pendulab._internal.executor import die_with_parent

    samples, messages, parent = (int(v) for v in fds.split(","))
    die_with_parent(parent)
    shared = None
    try:
        spec = _receive(0)
        from pendulab.rig.virtual import VirtualBackend

        board = VirtualBackend(**spec["board"])
        board.open()
        board.wait()
        counts = board.read()
        shared = _Shared(spec["ring"], spec["path"])
        # the board stands in for hardware: its process takes the first core and a
        # priority above the loop's where --realtime is allowed to
        with hygiene(spec["realtime"], core="first", priority=FIFO_PRIORITY + 1) as report:
            _send(messages, ("ready", report))
            t0 = _receive(0)
            if t0 is None:
                return
            _ticks(board, counts, shared, spec["max_hold"], samples, t0)
        _send(messages, ("done", None))
    except BaseException as err:     # reported to the loop, then the end
        with contextlib.suppress(OSError):
            _send(messages, ("error", f"{type(err).__name__}: {err}"))
    finally:
        if shared is not None:
            shared.close()


def _ticks(board: Any, counts: np.ndarray, sh: _Shared, max_hold: int, samples: int,
           t0: int) -> None:
    """Publish, latch, watchdog, advance, sleep: one tick a period (module docstring)."""
    T_ns = round(1e9 / board.rate)
    line = deque([0.0] * (board.voltage_delay - 1))
    last_index, quiet = -1, 0
    m = 0
    while not sh.header[_STOP]:
        tick = t0 + m * T_ns
        _sleep_until(tick)
        late = time.monotonic_ns() - tick
        sh.header[_LATE] = max(int(sh.header[_LATE]), late)
        sh.pause[m % sh.ring] = late if late > T_ns // 2 else 0
        if late > T_ns // 2:
            # the board itself was held up (the machine, not the loop): its clock pauses
            # with it, so the loop is judged against the samples as they were published,
            # never starved by the board's stall nor squeezed by a catch-up
            t0 += late
            tick += late
            sh.header[_NLATE] += 1
            sh.header[_STALL] += late
        sh.counts[m % sh.ring] = counts
        sh.header[_PUB] = m
        os.write(samples, b"s")
        volts, index = latch(sh.wv, sh.wt, int(sh.header[_NW]), tick)
        # from tick 1 on the loop owes a voltage each tick (the sample before's)
        quiet = 0 if index != last_index or m == 0 else quiet + 1
        last_index = index
        if quiet > 0:
            sh.header[_MISS] += 1
            if sh.header[_FIRST] < 0:
                sh.header[_FIRST] = m
        sh.header[_HELD] = quiet
        if volts is None or (m > 0 and quiet > max_hold):
            sh.header[_DOG] += volts is not None
            volts = 0.0
        line.append(volts)
        board.hold(line.popleft())
        # the next sample is computed half a period on, not at once: the loop computes
        # right after the tick, and on a machine with few cores the two would contend
        _sleep_until(tick + T_ns // 2)
        board.wait()
        counts = board.read()
        m += 1


def _sleep_until(t_ns: int) -> None:
    while (wait := t_ns - time.monotonic_ns()) > 0:
        time.sleep(wait * 1e-9)


class ClockedBackend:
    """A virtual-lab preset's true plant on the wall clock (see the module docstring).

    Takes :class:`~pendulab.rig.virtual.VirtualBackend`'s arguments; the board's process
    starts at :meth:`open` (it builds and compiles its plant: seconds, before the first
    sample) and ends at :meth:`close`. ``realtime``: the steps of
    :func:`pendulab.rig.hygiene.hygiene` its process takes where allowed (``affinity``:
    the first core; ``fifo``: one priority above the loop's); its garbage collector is
    paused in any case.
    """

    realtime = True

    def __init__(self, preset: Any, rig: RigConfig, *,
                 realtime: str | Sequence[str] | None = (), **kwargs: Any) -> None:
        from pendulab.rig.virtual import VirtualBackend

        # built here too: the loop needs the board's facts (rate, resolutions, the
        # approach, the taps; --reveal its truth) before the process has started
        self._lockstep = VirtualBackend(preset, rig, **kwargs)
        if self._lockstep.voltage_delay < 1:
            raise PendulabError(
                f"rig --board virtual-rt:{preset if isinstance(preset, str) else 'PRESET'}"
                f": [loop] delay = {self._lockstep.voltage_delay} is out of range: allowed "
                ">= 1 samples (a board that keeps the clock cannot apply a voltage in the "
                "period of the sample it was computed from)")
        for name in ("config", "run", "rate", "voltage_delay", "resolutions", "approach",
                     "taps", "true_params"):
            setattr(self, name, getattr(self._lockstep, name))
        self.name = self._lockstep.name.replace("virtual lab preset", "clocked virtual "
                                                "lab preset", 1)
        self._spec = {"preset": self._lockstep.config, "rig": rig, **kwargs}
        self._max_hold = rig.max_hold
        self._realtime = parse_steps(realtime)
        self._ring = max(2, math.ceil(BUFFER_SECONDS * self.rate))
        self._shared: _Shared | None = None
        self._proc: Any = None
        self._samples: int | None = None
        self._messages: int | None = None
        self._stderr: Any = None
        self._k = -1
        self._hygiene: dict[str, str] = {}
        self._stats: dict[str, Any] = {}

    def open(self) -> None:
        """Start the board's process, wait until its plant is built, start its clock."""
        self._shared = sh = _Shared(self._ring)
        sh.header[:] = 0
        sh.header[_PUB] = sh.header[_FIRST] = -1
        self._samples, samples_w = os.pipe()
        self._messages, messages_w = os.pipe()
        # a fresh interpreter (never a fork of one that runs JAX threads), started with
        # -c rather than multiprocessing's spawn, which would import the caller's script
        package = str(Path(__file__).resolve().parents[2])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [package, *filter(None, [os.environ.get("PYTHONPATH")])])}
        code = ("from pendulab.rig.clocked import board_main; "
                f"board_main('{samples_w},{messages_w},{os.getpid()}')")
        self._stderr = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                          stdout=subprocess.DEVNULL, stderr=self._stderr,
                                          pass_fds=(samples_w, messages_w), env=env)
        finally:
            os.close(samples_w)
            os.close(messages_w)
        self._tell({"board": self._spec, "ring": self._ring, "path": sh.path,
                    "max_hold": self._max_hold, "realtime": self._realtime})
        kind, message = self._message(_START_TIMEOUT, "to build its plant")
        sh.unlink()                      # both have it mapped: nothing left behind
        if kind != "ready":
            raise PendulabError(f"rig --board virtual-rt: the board's process failed: "
                                f"{message}")
        self._hygiene = message
        t0 = time.monotonic_ns() + 20_000_000     # 20 ms: the first tick is on time
        sh.header[_T0] = t0
        self._tell(t0)
        self._k = -1

    def _tell(self, message: Any) -> None:
        data = pickle.dumps(message)
        try:
            self._proc.stdin.write(struct.pack("<Q", len(data)) + data)
            self._proc.stdin.flush()
        except OSError:
            raise PendulabError("rig --board virtual-rt: the board's process ended "
                                f"before it started{self._last_words()}") from None

    def _last_words(self) -> str:
        """The last line the board's process wrote on its standard error, if any."""
        self._stderr.seek(0)
        lines = self._stderr.read()[-4000:].decode(errors="replace").strip().splitlines()
        return f" ({lines[-1].strip()})" if lines else ""

    def _message(self, timeout: float, what: str) -> tuple[str, Any]:
        if not select.select([self._messages], [], [], timeout)[0]:
            raise PendulabError(f"rig --board virtual-rt: the board's process took over "
                                f"{timeout:g} s {what}")
        try:
            return _receive(self._messages)
        except EOFError:
            raise PendulabError(f"rig --board virtual-rt: the board's process ended "
                                f"(exit code {self._proc.poll()}) {what}"
                                f"{self._last_words()}") from None

    def wait(self) -> None:
        """Block until the next sample is published (at once where the loop is behind)."""
        while not select.select([self._samples], [], [], 1.0)[0]:
            if self._proc.poll() is not None:
                break
        if not os.read(self._samples, 1):
            _, message = self._message(0.1, "while running")
            raise PendulabError(f"rig --board virtual-rt: the board's process stopped: "
                                f"{message}")
        self._k += 1
        if int(self._shared.header[_PUB]) - self._k >= self._ring:
            raise PendulabError(f"rig --board virtual-rt: the loop fell {BUFFER_SECONDS:g} "
                                "s behind the board's clock: its sample buffer overflowed")

    def behind(self) -> int:
        """Periods the loop is behind the board's clock: the samples published past the
        one :meth:`wait` returned, or the ticks the board has held a voltage the loop was
        late to replace, whichever is more (0: on time)."""
        sh = self._shared
        return max(int(sh.header[_PUB]) - self._k, int(sh.header[_HELD]), 0)

    def paused(self) -> float:
        """Seconds the board's clock paused before the sample :meth:`wait` returned (its
        own process held up by the machine): the loop's period on this board's clock is
        the wall-clock interval less this."""
        return float(self._shared.pause[self._k % self._ring]) * 1e-9

    def read(self) -> np.ndarray:
        """The encoder counts of the sample :meth:`wait` returned."""
        return self._shared.counts[self._k % self._ring].copy()

    def write(self, volts: float) -> None:
        """Record ``volts`` with its time; the board latches it at its next tick."""
        sh = self._shared
        i = int(sh.header[_NW])
        sh.wv[i % _WRITES] = volts
        sh.wt[i % _WRITES] = time.monotonic_ns()
        sh.header[_NW] = i + 1           # last: the board never sees a half-made write

    def timing(self) -> dict[str, Any]:
        """The board's own timing: its worst lateness at a tick (s), its ticks over half a
        period late and the seconds its clock paused for them, the ticks its watchdog
        latched 0 V for a loop that wrote nothing new for over ``max_hold`` ticks, the
        ticks that held a voltage the loop was late to replace and the first of them
        (None: none; the run equals the lockstep board's up to it), and the ticks run."""
        return dict(self._stats)

    def close(self) -> None:
        """Stop the board's clock and process; free the shared memory."""
        sh, proc = self._shared, self._proc
        self._shared = self._proc = None
        if sh is None:
            return
        try:
            sh.header[_STOP] = 1
            if proc is not None:
                if proc.poll() is None and int(sh.header[_T0]) == 0:
                    with contextlib.suppress(OSError, PendulabError):
                        self._proc = proc
                        self._tell(None)             # it never started its clock
                        self._proc = None
                try:
                    proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5.0)
                with contextlib.suppress(OSError):
                    proc.stdin.close()
            self._stats = {"board_late_max": int(sh.header[_LATE]) * 1e-9,
                           "board_late_ticks": int(sh.header[_NLATE]),
                           "board_stalled": int(sh.header[_STALL]) * 1e-9,
                           "board_watchdog_ticks": int(sh.header[_DOG]),
                           "held_ticks": int(sh.header[_MISS]),
                           "first_held": None if sh.header[_FIRST] < 0
                           else int(sh.header[_FIRST]),
                           "board_ticks": int(sh.header[_PUB]) + 1,
                           "board_hygiene": self._hygiene}
        finally:
            for fd in (self._samples, self._messages):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._samples = self._messages = None
            if self._stderr is not None:
                self._stderr.close()
                self._stderr = None
            sh.unlink()
            sh.close()
