"""The Quanser backend: a Q2-USB, Q8-USB or other HIL board through Quanser's Python API,
``quanser.hardware`` (shipped with the Quanser SDK and QUARC, not on PyPI), imported only
when this backend is opened.

Timing is the board's: a hardware-timed encoder reader task on ``Clock.HARDWARE_CLOCK_0``
at the rig file's rate, whose ``task_read_encoder`` blocks until the clock's next sample
(Quanser's ``hil_task_read_encoder`` example shows the pattern), so the loop never sleeps.
The motor voltage goes out on the rig file's analog channel as ``V / gain`` (the
amplifier's gain).

The board's own **watchdog** holds the deadline rule where the loop cannot: armed at
:meth:`QuanserBackend.open` with 0 V as the analog output's expiration state and a
timeout of ``max_hold + 1`` periods, reloaded at every write (``watchdog_reload``), so a
loop that hangs (or a computer that does) gets 0 V from the board itself. An expired
watchdog is reported to the loop as a sample too late (:meth:`QuanserBackend.behind`),
which ends the run with reason ``deadline``. Nothing here has been run on a board yet
(``docs/rig.md``); the calls are those of Quanser's Python API as public code uses it.
"""

from __future__ import annotations

import array
import math
import time
from typing import Any

import numpy as np

from pendulab.errors import PendulabError
from pendulab.rig.config import RigConfig

__all__ = ["QuanserBackend", "behind_clock", "import_hil"]

#: Samples the reader task buffers: a second of samples at most, so a loop that falls
#: behind reads the backlog instead of losing it (and the missed deadlines show).
_BUFFER_SECONDS = 1.0


#: A read that blocked this fraction of a period or longer waited for its sample.
_FRESH = 0.25


def behind_clock(anchor: tuple[float, int] | None, now: float, k: int, T: float) -> int:
    """Whole periods that sample ``k``, read at ``now``, is behind a clock whose sample
    ``anchor[1]`` was fresh at ``anchor[0]`` (0 without an anchor, or ahead of it)."""
    if anchor is None:
        return 0
    t_a, k_a = anchor
    return max(math.floor((now - t_a) / T + 1e-6) - (k - k_a), 0)


def import_hil() -> Any:
    """``quanser.hardware``, or the one-line error that says where Quanser ships it."""
    try:
        import quanser.hardware as hil
    except ImportError:
        raise PendulabError("rig: the Python module quanser.hardware is not installed: "
                            "Quanser ships it with the Quanser SDK and QUARC (it is not on "
                            "PyPI); install the SDK's Python packages, or use --board "
                            "virtual:quanser-ip02") from None
    return hil


class QuanserBackend:
    """A Quanser HIL board as a rig.

    Parameters
    ----------
    board_type, identifier
        As ``HIL.open`` takes them (``"q2_usb"``, ``"0"``).
    rig
        The rig file: channels, resolutions, amplifier gain, rate.
    """

    approach = None
    realtime = True

    def __init__(self, board_type: str, identifier: str, rig: RigConfig) -> None:
        self.board_type, self.identifier, self.rig = board_type, identifier, rig
        self.name = f"Quanser {board_type}:{identifier}"
        self.rate = rig.rate
        # written within its own period, a computation after the sample: a fraction of T
        self.voltage_delay = 0
        self.resolutions = (rig.x_resolution, rig.alpha_resolution)
        self._card: Any = None
        self._task: Any = None
        self._hil: Any = None
        self._enc = array.array("I", [rig.cart_encoder, rig.pendulum_encoder])
        self._ao = array.array("I", [rig.analog_out])
        self._counts = array.array("i", [0, 0])
        self._k = -1
        self._anchor: tuple[float, int] | None = None
        self._behind = 0
        self._watchdog = False
        self.expired = False

    def _error(self, what: str, err: Exception) -> PendulabError:
        msg = err.get_error_message() if hasattr(err, "get_error_message") else str(err)
        return PendulabError(f"rig {self.board_type}:{self.identifier}: {what}: "
                             f"{' '.join(str(msg).split())}")

    def open(self) -> None:
        """Open the board, zero both encoders (calibration: cart centred, pendulum
        hanging), write 0 V and start the hardware-timed reader."""
        hil = import_hil()
        self._hil = hil
        try:
            self._card = hil.HIL()
            self._card.open(self.board_type, self.identifier)
            self._card.set_encoder_counts(self._enc, len(self._enc),
                                          array.array("i", [0, 0]))
            self.write(0.0)
            self._card.watchdog_set_analog_expiration_state(self._ao, len(self._ao),
                                                            array.array("d", [0.0]))
            self._card.watchdog_start((self.rig.max_hold + 1) / self.rate)
            self._watchdog = True
            buffered = max(1, round(_BUFFER_SECONDS * self.rate))
            self._task = self._card.task_create_encoder_reader(buffered, self._enc,
                                                               len(self._enc))
            # samples = infinite: the loop decides when the run ends
            self._card.task_start(self._task, hil.Clock.HARDWARE_CLOCK_0, self.rate,
                                  2**31 - 1)
        except hil.HILError as err:
            raise self._error("cannot open the board and start its clock", err) from None

    def wait(self) -> None:
        """Block on the reader task until the board's clock gives the next sample."""
        start = time.perf_counter()
        try:
            self._card.task_read_encoder(self._task, 1, self._counts)
        except self._hil.HILError as err:
            raise self._error("reading the encoders", err) from None
        now = time.perf_counter()
        self._k += 1
        self._behind = behind_clock(self._anchor, now, self._k, 1.0 / self.rate)
        # a read that blocked for its sample is fresh: the clock's phase, measured anew
        # at every such read (so the board's and the computer's clocks may drift apart)
        if self._anchor is None or now - start >= _FRESH / self.rate:
            self._anchor, self._behind = (now, self._k), 0

    def behind(self) -> int:
        """Samples the board's clock is estimated to be past the one just read: the
        computer's clock since the last read that had to wait for its sample (the
        reader task buffers samples, so a read that returns at once may be stale); past
        ``max_hold`` once the board's watchdog has expired."""
        return self.rig.max_hold + 1 if self.expired else self._behind

    def read(self) -> np.ndarray:
        """The counts of the sample :meth:`wait` returned with (cart, pendulum)."""
        return np.array(self._counts, dtype=float)

    def write(self, volts: float) -> None:
        """``volts / gain`` on the analog output (the amplifier multiplies by ``gain``)."""
        out = array.array("d", [float(volts) / self.rig.gain])
        try:
            # an expired watchdog holds the output at 0 V until cleared: leave it so
            if self._watchdog and (self.expired or not self._card.watchdog_reload()):
                self.expired = True
                return
            self._card.write_analog(self._ao, len(self._ao), out)
        except self._hil.HILError as err:
            raise self._error("writing the motor voltage", err) from None

    def close(self) -> None:
        """Stop and delete the task, close the board (each step tried even if one fails)."""
        card, task = self._card, self._task
        self._card = self._task = None
        if card is None:
            return
        try:
            if self._watchdog:
                self._watchdog = False
                card.watchdog_stop()
            if task is not None:
                card.task_stop(task)
                card.task_delete(task)
        finally:
            card.close()
