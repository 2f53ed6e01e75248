"""What identification says about data its model cannot explain (pendulab.sysid.flags):
taps marked in the log are kept out of the segments (by hand: a window around the mark;
simulated: a new segment at it), an unmarked push shows as a segment far worse than the
rest, and a log at its voltage limit is flagged, each in one warning sentence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pendulab.models import get_model
from pendulab.params import Params
from pendulab.runlog import RunLog
from pendulab.simulation import integrate_held
from pendulab.sysid.fit import fit_states
from pendulab.sysid.flags import data_flags, outlier_segments
from pendulab.sysid.problem import MARK_WINDOW, build_problem, residuals
from pendulab.sysid.run import identify

RATE = 250.0


def _log(seconds=8.0, mark=(), kick_at=None, kick=0.6, clip=None, source="log") -> RunLog:
    """A clean hanging run of the lab model driven by a sum of sines (RK4, 1 ms steps,
    the voltage held per sample); ``kick_at`` (s): the pendulum's velocity jumps by
    ``kick`` rad/s just before that sample (a tap); ``mark``: ``(time, code)`` pairs in
    the mark column; ``clip``: the voltage clamped there."""
    t = np.arange(int(seconds * RATE)) / RATE
    V = 1.5 * (np.sin(2 * math.pi * 0.7 * t) + 0.6 * np.sin(2 * math.pi * 2.3 * t + 1.0))
    if clip is not None:
        V = np.clip(V, -clip, clip)
    z = np.array([0.0, 0.0, math.pi + 0.2, 0.0])
    model, p, k_kick = get_model("lab"), Params(), None if kick_at is None else round(
        kick_at * RATE)
    pos = np.zeros((len(t), 2))
    for k in range(len(t)):
        if k == k_kick:
            z = z + np.array([0.0, 0.0, 0.0, kick])
        pos[k] = z[0], z[2]
        z, _ = integrate_held(model, p, z, V[k], h=0.001, substeps=4, integrator="rk4",
                              xp=np)
    extra = {}
    if mark:
        m = np.zeros(len(t))
        for when, code in mark:
            m[round(when * RATE)] = code
        extra["mark"] = m
    return RunLog(t, pos[:, 0], pos[:, 1], V, meta={"rate_hz": RATE, "mounting": "hanging"},
                  source=source, extra=extra)


def _segments(prob):
    """The fitted segments as (first, end) sample pairs."""
    return [(int(a), int(a + m.sum())) for a, m in zip(prob.start, prob.mask, strict=True)]


def test_a_tap_by_hand_is_left_out_and_a_simulated_one_starts_a_segment():
    log = _log(mark=((3.0, 1), (6.1, 3)))
    prob = build_problem([log], ("B_p",), segment=1.0)
    segs = _segments(prob)
    kept = np.zeros(len(log.t), bool)
    for a, b in segs:
        kept[a:b] = True
    before, after = MARK_WINDOW
    window = (log.t >= 3.0 - before) & (log.t < 3.0 + after)
    assert not kept[window].any() and kept[~window].all()
    assert round(6.1 * RATE) in [a for a, _ in segs]          # a fresh start at the tap
    assert round((3.0 + after) * RATE) in [a for a, _ in segs]
    assert prob.left_out == ((3.0,),) and prob.cut_at == ((6.1,),)
    flags = data_flags([log], prob)
    assert len(flags) == 2
    assert "1 tap by hand marked at t = 3 s" in flags[0]
    assert "1 simulated tap at t = 6.1 s; a new segment" in flags[1]


def test_a_log_with_taps_only_is_one_line_error():
    from pendulab.errors import PendulabError
    log = _log(seconds=1.0, mark=((0.2, 2),))
    with pytest.raises(PendulabError, match="nothing is left to fit"):
        build_problem([log], ("B_p",), segment=0.5)


def test_a_voltage_held_at_its_limit_is_flagged_and_a_peak_is_not():
    clean, clipped = _log(seconds=4.0), _log(seconds=4.0, clip=1.2, source="clipped")
    assert data_flags([clean], build_problem([clean], ("B_p",))) == []
    (flag,) = data_flags([clipped], build_problem([clipped], ("B_p",)))
    assert flag.startswith("clipped: ") and "at the voltage limit +/-1.2 V (saturated)" in flag


def test_an_unmarked_push_is_a_segment_far_worse_than_the_rest():
    log = _log(kick_at=4.3, source="pushed")
    prob = build_problem([log], (), Params(), segment=1.0)
    sol = fit_states(prob, np.zeros(0))
    (flag,) = outlier_segments(prob, residuals(prob, sol.phi, sol.z0))
    assert flag.startswith("pushed: the model explains 1 segment far worse")
    assert "starting at about t = 4 s" in flag
    clean = _log()
    prob = build_problem([clean], (), Params(), segment=1.0)
    sol = fit_states(prob, np.zeros(0))
    assert outlier_segments(prob, residuals(prob, sol.phi, sol.z0)) == []


@pytest.mark.slow
def test_identify_reads_the_marks_and_warns_on_an_unmarked_push():
    """The same pushed run: unmarked, its estimate is biased and the push is flagged;
    marked as a simulated tap, the segment starts afresh and the truth is recovered."""
    kw = {"kick_at": 4.3}
    marked = identify([_log(mark=((4.3, 3),), **kw)], ("B_c", "B_p"), segment=1.0)
    assert not any("far worse" in f for f in marked.flags)
    for name, value in zip(marked.names, marked.value, strict=True):
        assert value == pytest.approx(getattr(Params(), name), rel=1e-4), name
    with pytest.warns(UserWarning, match="far worse than the rest"):
        unmarked = identify([_log(**kw)], ("B_c", "B_p"), segment=1.0)
    assert any("far worse" in f for f in unmarked.flags)
