"""Per-run metrics of the virtual lab, from the recorded true state and applied voltage.

Times in s, angles in rad; NaN means "does not apply" (the ``fail_time`` of a survivor,
the recovery of a tap the pendulum did not recover from or that came after the failure).
See ``docs/virtual-lab.md`` for what each column means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pendulab.models import wrap_angle
from pendulab.simulation import steps_in
from pendulab.virtual_lab.config import LabConfig
from pendulab.virtual_lab.taps import CALIBRATION_WINDOW

__all__ = ["FALLEN", "NOT_BALANCED", "REASONS", "UPRIGHT", "RunMetrics", "recovery",
           "run_metrics", "swing_events"]

#: Why a run stopped, by status code (0: it survived the whole duration).
REASONS: dict[int, str] = {0: "", 1: "watchdog x", 2: "watchdog alpha", 3: "track end",
                           4: "diverged"}
#: A run from hanging that ran to the end without being balanced there.
NOT_BALANCED = "not balanced at the end"
#: From hanging: the pendulum is up within this of upright, and has fallen past this
#: (horizontal: past it the balance law cannot bring it back; the swing-up must).
UPRIGHT, FALLEN = math.radians(10.0), math.radians(90.0)


@dataclass(frozen=True)
class RunMetrics:
    """One run's metrics (see ``docs/virtual-lab.md`` and :func:`run_metrics`)."""

    run: int
    survived: bool
    fail_time: float
    reason: str
    rms_x: float
    max_abs_x: float
    max_abs_alpha: float
    rms_voltage: float
    voltage_tv_per_s: float
    saturated_fraction: float
    tap_peaks: tuple[float, ...]
    tap_recoveries: tuple[float, ...]
    #: Per tap, the largest deflection to the other side after the peak (rad, >= 0; the
    #: swing back that a +14 deg tap's signed peak does not show); NaN as the peaks.
    tap_swing_backs: tuple[float, ...] = ()
    #: From hanging (``[protocol] start = "hanging"``; NaN and 0 otherwise): the first
    #: time the pendulum is within :data:`UPRIGHT` of upright (s, NaN: never), how often
    #: it fell past :data:`FALLEN` after being up, and how often it came back up after.
    t_upright: float = math.nan
    falls: int = 0
    recoveries: int = 0


def recovery(t: np.ndarray, alpha: np.ndarray, lo: int, hi: int, sign: float,
             band: float, hold: int, peak_len: int) -> tuple[float, float]:
    """(peak deflection in the tap's direction, recovery time) for a tap at sample ``lo``
    whose window ends at ``hi`` (the next tap, the stop or the end).

    Peak: ``max sign * alpha`` over the first ``peak_len`` samples of the window (the
    swing-out; later drift is not the tap's). Recovery: from the tap to the first sample
    at or after the peak from which ``|alpha| <= band`` holds for ``hold`` more samples,
    all inside the window; NaN if there is none."""
    seg = alpha[lo:hi]
    if seg.size == 0:
        return math.nan, math.nan
    k_peak = int(np.argmax(sign * seg[:peak_len]))
    ok = np.abs(seg) <= band
    run = np.zeros(len(ok) + 1, dtype=np.int64)  # run[k]: length of the run of ok from k
    for k in range(len(ok) - 1, -1, -1):
        run[k] = run[k + 1] + 1 if ok[k] else 0
    good = np.nonzero(run[k_peak:-1] > hold)[0]
    rec = math.nan if good.size == 0 else float(t[lo + k_peak + good[0]] - t[lo])
    return float(sign * seg[k_peak]), rec


def _signal_metrics(cfg: LabConfig, x: np.ndarray, alpha: np.ndarray, V: np.ndarray
                    ) -> tuple[float, ...]:
    """(rms_x, max_abs_x, max_abs_alpha, rms_voltage, voltage_tv_per_s, saturated_fraction)
    of the active samples; all NaN for a run with none."""
    n = len(x)
    if n == 0:
        return (math.nan,) * 6
    return (float(np.sqrt(np.mean(x * x))), float(np.max(np.abs(x))),
            float(np.max(np.abs(alpha))), float(np.sqrt(np.mean(V * V))),
            float(np.sum(np.abs(np.diff(V))) / (n * cfg.period)),
            float(np.mean(np.abs(V) >= cfg.actuator.voltage_limit * (1 - 1e-12))))


def swing_back(alpha: np.ndarray, lo: int, hi: int, sign: float, peak_len: int) -> float:
    """The largest deflection against the tap's direction, ``max(-sign alpha, 0)``, from
    the peak (within the first ``peak_len`` samples) to the window's end ``hi``."""
    seg = alpha[lo:hi]
    if seg.size == 0:
        return math.nan
    k_peak = int(np.argmax(sign * seg[:peak_len]))
    return float(max(np.max(-sign * seg[k_peak:]), 0.0))


def _tap_metrics(cfg: LabConfig, t: np.ndarray, alpha: np.ndarray, n: int
                 ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """(peaks, recoveries, swing-backs) of every tap, NaN for taps at or after the stop
    (sample ``n``)."""
    pr = cfg.protocol
    hold = steps_in(pr.recovery_hold, cfg.period)
    peak_len = steps_in(CALIBRATION_WINDOW, cfg.period)
    taps = pr.taps
    peaks, recs, backs = [], [], []
    for i, tap in enumerate(taps):
        lo = int(np.searchsorted(t, tap.time - 1e-12))
        hi = int(np.searchsorted(t, taps[i + 1].time - 1e-12)) if i + 1 < len(taps) else len(t)
        sign = math.copysign(1.0, tap.angle)
        peak, rec = (math.nan, math.nan) if lo >= n else recovery(
            t, alpha, lo, min(hi, n), sign, pr.recovery_band, hold, peak_len)
        peaks.append(peak)
        recs.append(rec)
        backs.append(math.nan if lo >= n else swing_back(alpha, lo, min(hi, n), sign,
                                                         peak_len))
    return tuple(peaks), tuple(recs), tuple(backs)


def swing_events(t: np.ndarray, alpha: np.ndarray) -> tuple[float, int, int]:
    """(time to upright, falls, recoveries) of a run from hanging, ``alpha`` wrapped: the
    first sample within :data:`UPRIGHT`; then each time past :data:`FALLEN` after being up
    is a fall, each return within :data:`UPRIGHT` after a fall a recovery."""
    a = np.abs(alpha)
    level = np.where(a < UPRIGHT, 1, np.where(a > FALLEN, -1, 0))
    k = np.nonzero(level)[0]
    if not np.any(level[k] == 1):
        return math.nan, 0, 0
    first = int(k[np.argmax(level[k] == 1)])
    seq = level[k[k >= first]]
    changes = seq[np.concatenate([[True], seq[1:] != seq[:-1]])]   # 1, -1, 1, ...
    falls = int(np.sum(changes == -1))
    return float(t[first]), falls, int(np.sum(changes == 1)) - 1


def _balanced_at_end(cfg: LabConfig, alpha: np.ndarray) -> bool:
    """Within the balance watchdog's angle (``[safety] alpha_limit``) over the last second
    of the run (the whole run if shorter)."""
    last = min(len(alpha), steps_in(1.0, cfg.period))
    return bool(last and np.all(np.abs(alpha[-last:]) <= cfg.safety.alpha_limit))


def run_metrics(cfg: LabConfig, run: int, t: np.ndarray, z: np.ndarray, V: np.ndarray,
                active: np.ndarray, status: int, fail_time: float) -> RunMetrics:
    """Metrics of one run from its record (true state; ``active`` samples only).

    From hanging (``[protocol] start = "hanging"``) the angle is wrapped, the run
    *survives* when it runs to the end balanced there (:func:`_balanced_at_end`; reason
    :data:`NOT_BALANCED` otherwise), and :func:`swing_events` gives the time to upright,
    the falls and the recoveries.

    ``rms_x = sqrt(mean x^2)``; ``voltage_tv_per_s = sum |V_k - V_{k-1}| / (n T)`` (the
    chattering measure of :mod:`pendulab.evaluate.core`); ``saturated_fraction`` of samples
    at the voltage limit; per tap the peak signed deflection ``sign(theta) alpha`` within
    :data:`~pendulab.virtual_lab.taps.CALIBRATION_WINDOW` s, the recovery time (see
    :func:`recovery`) and the swing back to the other side (:func:`swing_back`), NaN for
    taps at or after the failure.

    Parameters
    ----------
    cfg
        The configuration that ran.
    run
        The run's index (0-based; :attr:`RunMetrics.run` counts from 1).
    t, z, V, active
        The run's record: sample times ``(n,)``, true states ``(n, 4)``, applied voltages
        ``(n,)`` and the mask of samples before the stop.
    status, fail_time
        The kernel's status code (:data:`REASONS`) and failure time (s).

    Returns
    -------
    RunMetrics
    """
    act = np.asarray(active, bool)
    if cfg.protocol.start != "hanging":
        peaks, recs, backs = _tap_metrics(cfg, t, z[:, 2], int(act.sum()))
        return RunMetrics(run + 1, status == 0, fail_time if status else math.nan,
                          REASONS[status], *_signal_metrics(cfg, z[act, 0], z[act, 2],
                                                            V[act]), peaks, recs, backs)
    alpha = wrap_angle(np.asarray(z[:, 2]))
    peaks, recs, backs = _tap_metrics(cfg, t, alpha, int(act.sum()))
    swing = swing_events(t[act], alpha[act])
    balanced = status == 0 and _balanced_at_end(cfg, alpha)
    reason = REASONS[status] if status else ("" if balanced else NOT_BALANCED)
    return RunMetrics(run + 1, balanced, fail_time if status else math.nan, reason,
                      *_signal_metrics(cfg, z[act, 0], alpha[act], V[act]), peaks, recs,
                      backs, *swing)
