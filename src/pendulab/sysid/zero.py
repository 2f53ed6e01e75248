r"""The pendulum encoder's zero error, from a hanging free swing.

The encoders count from where they were zeroed, with the pendulum hanging (docs/rig.md).
If it was still swinging, or rested off centre within its pivot's friction, every angle
reads :math:`\alpha_{seen} = \alpha + \delta`. Gravity puts the hanging equilibrium at
:math:`\alpha = \pi` exactly, whatever the pendulum's shape, so a swing's centre is
:math:`\pi + \delta`:

.. math:: \alpha_{seen}(t) - \pi = \delta + e^{-s t} (A \cos \omega t + B \sin \omega t)

fitted by least squares in windows of :data:`WINDOW` seconds, half overlapping (the
frequency and the decay drift with the amplitude; within a window they hold), ``delta``
the median of the windows' constants, its standard error from their spread. On the 16
hidden development rigs it was tried on (docs/commission.md) the error was below 0.012
counts.

Why it matters: the LQR balances where its voltage is zero, so a zero error parks the cart
at :math:`x = -K_\alpha \delta / K_x` (about 4 m/rad times ``delta`` for commissioning's
LQR: 6-7 mm a count), travel a tap's excursion then lacks. Commissioning reports it and warns
above :data:`WARN_COUNTS`; it does not correct for it (a real board zeroes its encoders at
every run, so the experiments' error is not the deployment's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from pendulab.errors import PendulabError
from pendulab.runlog import RunLog

__all__ = ["MIN_SWING", "WARN_COUNTS", "WINDOW", "Zero", "pendulum_zero", "zero_record"]

#: Seconds per window of the fit (about three swings of the IP02's pendulum).
WINDOW = 4.0
#: The least swing (rad, peak) that tells a centre: about 6 encoder counts.
MIN_SWING = 0.01
#: The zero error (encoder counts) above which commissioning warns: more than the pivot's
#: friction lets a pendulum at rest sit off centre (about 0.9 count at 1e-3 N m).
WARN_COUNTS = 1.0


@dataclass(frozen=True)
class Zero:
    """The zero error ``value`` (rad, ``alpha_seen - alpha``), its standard error ``se``
    (rad) and the number of windows it is the median of."""

    value: float
    se: float
    windows: int


def _window_centre(t: np.ndarray, a: np.ndarray, w0: float) -> float:
    def residual(p: np.ndarray) -> np.ndarray:
        c, A, B, w, s = p
        return c + np.exp(-s * t) * (A * np.cos(w * t) + B * np.sin(w * t)) - a

    return float(least_squares(residual, [a.mean(), a[0], 0.0, w0, 0.0]).x[0])


def pendulum_zero(log: RunLog, window: float = WINDOW) -> Zero:
    """The zero error of ``log``, a free swing with the pendulum hanging (module
    docstring); one line where the log is not one."""
    where = f"pendulum zero: {log.source or 'the log'}"
    if log.mounting != "hanging":
        raise PendulabError(f"{where}: mounting = {log.mounting!r}; allowed hanging "
                            "(a free swing about the hanging equilibrium)")
    t, a = np.asarray(log.t, float), np.asarray(log.alpha, float) - np.pi
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
        raise PendulabError(f"{where}: the log has a non-finite time or angle")
    if len(t) < 3 or t[-1] - t[0] < 1.5 * window:
        raise PendulabError(f"{where}: {t[-1] - t[0] if len(t) else 0:g} s long; allowed "
                            f"at least {1.5 * window:g} s of swing (two windows)")
    if np.ptp(a) < 2 * MIN_SWING:
        raise PendulabError(f"{where}: the pendulum swings {np.ptp(a) / 2:.3g} rad; allowed "
                            f"at least {MIN_SWING:g} rad (release it from an angle)")
    spectrum = np.abs(np.fft.rfft(a - a.mean()))
    freq = np.fft.rfftfreq(len(a), float(np.median(np.diff(t))))
    w0 = 2 * np.pi * freq[1 + int(np.argmax(spectrum[1:]))]
    centres = []
    for start in np.arange(t[0], t[-1] - window + 1e-9, window / 2):
        m = (t >= start) & (t < start + window)
        if np.ptp(a[m]) >= 2 * MIN_SWING:     # the swing has not died out here
            centres.append(_window_centre(t[m] - start, a[m], w0))
    if len(centres) < 2:
        raise PendulabError(f"{where}: {len(centres)} of its {window:g} s windows swing by "
                            f"{MIN_SWING:g} rad; allowed at least 2")
    c = np.asarray(centres)
    return Zero(float(np.median(c)), float(c.std(ddof=1) / np.sqrt(len(c))), len(c))


def zero_record(log: RunLog) -> dict:
    """What commissioning keeps of :func:`pendulum_zero` on ``log``: the error in rad and
    in encoder counts (the log's ``alpha_resolution``, else the IP02's 4096 a turn), its
    standard error, the windows, and a warning above :data:`WARN_COUNTS` (``None``
    otherwise); or the reason it could not be measured."""
    count = float(log.meta.get("alpha_resolution") or 2 * np.pi / 4096)
    try:
        z = pendulum_zero(log)
    except PendulabError as err:
        return {"measured": False, "why": str(err), "warning": None}
    counts = z.value / count
    warning = None if abs(counts) <= WARN_COUNTS else (
        f"the pendulum encoder's zero is {counts:+.2f} counts off (the centre of "
        f"{log.source or 'the free swing'}): it was zeroed with the pendulum not at rest; "
        f"a balancing LQR parks the cart 6-7 mm off centre a count; every run zeroes "
        f"the encoders again, so let the pendulum hang still before each")
    return {"measured": True, "rad": z.value, "counts": counts, "se_counts": z.se / count,
            "windows": z.windows, "warning": warning}
