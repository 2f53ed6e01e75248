"""What in the logs the model cannot explain, said before anyone trusts the intervals.

Three flags, each a plain sentence that ``identify`` warns with and writes into
``fit.md`` and ``fit.json``:

* **marked taps** (the log's ``mark`` column): by hand (a scheduled tap announced to the
  operator, the operator's key press), the samples around them are left out of the fit
  (:data:`pendulab.sysid.problem.MARK_WINDOW`), since no model here has the push; a
  simulated tap (the virtual lab's, exactly at its sample) starts a new segment;
* **saturated samples**: more than :data:`SATURATED_SHARE` of a log's samples sit at its
  largest voltage magnitude (a clamp, not a signal that happens to peak there), where
  a real amplifier may not deliver the commanded voltage and the model assumes it does;
* **segments the model does not explain**: after the fit, a segment whose RMS residual
  is more than :data:`OUTLIER_FACTOR` times the median segment's (and than the noise
  scale, for a log the model fits to its rounding) (an unmarked tap, a
  collision with the end stop, an encoder glitch): the intervals do not cover such data.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pendulab.runlog import RunLog
from pendulab.sysid.problem import MARK_WINDOW, Problem, applied

__all__ = ["OUTLIER_FACTOR", "SATURATED_SHARE", "data_flags", "outlier_segments"]

#: A log with more than this share of its samples at its largest |V| is flagged.
SATURATED_SHARE = 0.01
#: A segment whose RMS residual exceeds this multiple of the median segment's is flagged.
OUTLIER_FACTOR = 5.0
#: At most this many times are listed per flag.
_LISTED = 6


def _times(t: Sequence[float]) -> str:
    shown = ", ".join(f"{v:.3g}" for v in list(t)[:_LISTED])
    return shown + (f" and {len(t) - _LISTED} more" if len(t) > _LISTED else "")


def data_flags(logs: Sequence[RunLog], prob: Problem) -> list[str]:
    """The marked and the saturated samples of ``logs`` (fitted as ``prob``)."""
    out = []
    before, after = MARK_WINDOW
    for i, log in enumerate(logs):
        name = log.source or f"log {i + 1}"
        hand = prob.left_out[i] if i < len(prob.left_out) else ()
        exact = prob.cut_at[i] if i < len(prob.cut_at) else ()
        if hand:
            out.append(f"{name}: {len(hand)} tap{'s' if len(hand) > 1 else ''} by hand "
                       f"marked at t = {_times(hand)} s; the samples from {before:g} s "
                       f"before to {after:g} s after each are left out of the fit (the "
                       "push is not in the model)")
        if exact:
            out.append(f"{name}: {len(exact)} simulated tap{'s' if len(exact) > 1 else ''}"
                       f" at t = {_times(exact)} s; a new segment (a new initial state) "
                       "starts at each, so that the push is not read as the plant's")
        V = np.abs(applied(log).V)
        if V.size and V.max() > 0:
            share = float(np.mean(V >= V.max() * (1 - 1e-9)))
            if share > SATURATED_SHARE:
                out.append(f"{name}: {100 * share:.1f} % of the "
                           f"samples at the voltage limit +/-{V.max():.3g} V (saturated): "
                           "a real amplifier may not deliver the commanded voltage there, "
                           "and the model assumes it does")
    return out


def outlier_segments(prob: Problem, r: np.ndarray) -> list[str]:
    """The segments whose RMS residual (``r``: residuals over the sensors' noise scales,
    the encoders' quantisation, (S, L, 2)) is more than :data:`OUTLIER_FACTOR` times the
    median segment's, or than the noise scale where the median is below it, by log."""
    n = np.maximum(prob.mask.sum(axis=1), 1)
    rms = np.sqrt(np.sum(r**2, axis=(1, 2)) / (2 * n))
    # the residuals are in units of the channels' noise scales: below a few of them a
    # segment is noise, however small the median (a clean simulated log)
    median = max(float(np.median(rms)), 1.0)
    period = prob.static.h * prob.static.substeps
    out = []
    for i, source in enumerate(prob.sources):
        bad = np.flatnonzero((prob.log == i) & (rms > OUTLIER_FACTOR * median))
        if bad.size:
            worst = float(rms[bad].max() / median)
            out.append(f"{source or f'log {i + 1}'}: the model explains {bad.size} segment"
                       f"{'s' if bad.size > 1 else ''} far worse than the rest (RMS "
                       f"residual up to {worst:.0f}x the median segment's), starting at "
                       f"about t = {_times((prob.start[bad] * period).tolist())} s: "
                       "an unmarked tap, a collision or a glitch? Cut it out of the log or "
                       "mark it (the mark column); the intervals do not cover such data")
    return out
