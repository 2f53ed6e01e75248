"""The backend interface of the rig loop and :func:`open_backend`, the ``--board`` parser.

A backend is the rig as the loop sees it: :meth:`Backend.open`, :meth:`Backend.wait` for
the next sample instant of the board's clock, :meth:`Backend.read` the two encoders (raw
counts: cart, pendulum), :meth:`Backend.write` the motor voltage, :meth:`Backend.close`.
The loop (:func:`pendulab.rig.loop.run_rig`) is the same for every backend; what differs
is where the counts come from and where the volts go:

* ``virtual:PRESET`` (:class:`~pendulab.rig.virtual.VirtualBackend`): the virtual lab's
  true plant of a preset (``virtual:quanser-ip02``, ``virtual:ideal`` or
  ``virtual:path/to/lab.toml``), stepped one controller period per :meth:`wait`;
* ``virtual-rt:PRESET`` (:class:`~pendulab.rig.clocked.ClockedBackend`): the same plant
  on the wall clock, in a process of its own: it does not wait for the loop, so a late
  loop reads stale samples and its voltages reach the plant late, as on a board;
* ``BOARD:ID`` (:class:`~pendulab.rig.quanser.QuanserBackend`): a Quanser board through
  ``quanser.hardware.HIL`` (``q2_usb:0``, ``q8_usb:0``, ...).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from pendulab._internal.validate import out_of_range
from pendulab.rig.config import RigConfig

__all__ = ["BOARD_TYPES", "VIRTUAL", "Approach", "Backend", "open_backend", "parse_board"]

#: Board types of Quanser's HIL API that have encoder inputs and an analog output (the
#: names its ``HIL.open`` takes); ``--board`` accepts these.
BOARD_TYPES = ("q2_usb", "q8_usb", "q8", "q8_series", "q4", "qpid", "qpid_e", "qpide",
               "q8_embedded", "qube_servo2_usb", "qube_servo3_usb", "qube_servo_usb")

#: ``(positions (2,), velocities (2,), samples, resolutions (2,))``: the linear approach
#: the velocity estimator is taken to have seen before the first sample, through encoders
#: of those resolutions (0: exact), for a backend that starts mid-raise as the virtual
#: lab's protocol does; None: the estimator starts at rest at the first sample.
Approach = tuple[np.ndarray, np.ndarray, int, np.ndarray]


@runtime_checkable
class Backend(Protocol):
    """What the rig loop needs of a rig. ``rate`` (Hz) is the sample clock;
    ``resolutions`` the (cart m, pendulum rad) per count the counts are in; ``approach``
    (:data:`Approach`) is None on hardware; ``name`` describes the rig for the log;
    ``voltage_delay`` the samples after its write that a voltage reaches the motor (the
    log says so, for system identification); ``realtime`` whether the board keeps its
    clock whatever the loop does (False: it waits for the loop, and the loop's deadline
    rule, :func:`pendulab.rig.loop.run_rig`, does not apply)."""

    name: str
    rate: float
    resolutions: tuple[float, float]
    approach: Approach | None
    voltage_delay: int
    realtime: bool

    def open(self) -> None:
        """Connect, zero the encoders, start the sample clock."""

    def wait(self) -> None:
        """Block until the next sample instant (the first call: the first sample)."""

    def behind(self) -> int:
        """Samples the board's clock has run past the one :meth:`wait` returned (0: the
        loop is on time)."""

    def read(self) -> np.ndarray:
        """The encoder counts ``(cart, pendulum)`` at the current sample (float array)."""

    def write(self, volts: float) -> None:
        """Drive the motor with ``volts`` (motor volts, already clamped) from now on."""

    def close(self) -> None:
        """Stop the clock and disconnect (after 0 V has been written)."""


#: The ``--board`` kinds that run the virtual lab's plant.
VIRTUAL = ("virtual", "virtual-rt")


def parse_board(text: str) -> tuple[str, str]:
    """``--board``: ``virtual:PRESET``, ``virtual-rt:PRESET`` or ``BOARD:ID`` ->
    ``(kind, rest)``."""
    kind, sep, rest = str(text).partition(":")
    if not sep or not rest or (kind not in VIRTUAL and kind not in BOARD_TYPES):
        raise out_of_range("", "--board", text, "virtual:PRESET (quanser-ip02, ideal or a "
                           "TOML file), virtual-rt:PRESET (the same on the wall clock) or "
                           "BOARD:ID with BOARD one of "
                           + ", ".join(BOARD_TYPES) + " (e.g. q2_usb:0)")
    return kind, rest


def open_backend(board: str, rig: RigConfig, *, duration: float, seed: int = 0,
                 run: int = 0, params: Any = None, taps: Any = None, preset: Any = None,
                 z0: Any = None, realtime: Any = ()) -> Backend:
    """The backend ``--board`` names (not yet opened).

    Parameters
    ----------
    board
        ``virtual:PRESET``, ``virtual-rt:PRESET`` or ``BOARD:ID`` (see
        :func:`parse_board`).
    rig
        The rig file.
    duration, seed, run
        For the virtual backend: the protocol's duration (s) and seed, and which of its
        runs to stand in for (the same draws as :func:`pendulab.virtual_lab.run_lab`).
    params
        The virtual plant's nominal parameters (default: the paper's table).
    taps
        For the virtual backend: :class:`~pendulab.virtual_lab.config.Tap` s that land on
        its plant (None: the preset's). A real board's taps are the operator's: the loop
        marks and announces them (:func:`pendulab.rig.loop.run_rig`).
    realtime
        For ``virtual-rt``: the steps of :func:`pendulab.rig.hygiene.hygiene` its process
        takes (``pendulab rig --realtime``).
    preset, z0
        For the virtual backend: a lab configuration to use instead of the one the board
        names (an identification experiment's, built from it), and the plant's state at
        the first sample (None: the protocol's draw).
    """
    kind, rest = parse_board(board)
    if kind in VIRTUAL:
        from pendulab.rig.clocked import ClockedBackend
        from pendulab.rig.virtual import VirtualBackend

        extra = {} if kind == "virtual" else {"realtime": realtime}
        board_class = VirtualBackend if kind == "virtual" else ClockedBackend
        return board_class(rest if preset is None else preset, rig, duration=duration,
                           seed=seed, run=run, params=params, taps=taps, z0=z0, **extra)
    from pendulab.rig.quanser import QuanserBackend

    return QuanserBackend(kind, rest, rig)
