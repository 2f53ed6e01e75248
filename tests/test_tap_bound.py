"""The tap bound (any voltage sequence against a tap) and the tap-tuned LQR."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pendulab.errors import PendulabError
from pendulab.robustness import tap_bound as tb
from pendulab.robustness.tap_lqr import tap_survival, tune_tap_lqr, verify

#: Coarse but honest: 20 ms periods over 2.5 s keep each problem to about a second.
COARSE = tb.BoundSettings(control_period=0.02, h=0.002, horizon=2.0, window=1.2,
                          iterations=40)


@pytest.fixture(scope="module")
def small_tap():
    return tb.min_peak_travel(0.5, COARSE)


def test_small_tap_recoverable_and_replay_agrees(small_tap):
    r = small_tap
    assert r.recovered and r.value < 0.3 and r.kick == 0.5
    assert abs(r.value - r.linear_value) < 0.1 * r.linear_value  # mild nonlinearity
    # the optimiser's own period map replays its voltages (multiple-shooting defects ~0)
    rollout, _, _ = tb.period_maps(COARSE)
    z = np.asarray(rollout(np.array([0.0, 0.0, 0.0, 0.5]), r.V))
    assert np.max(np.abs(z[:20] - r.z[:20])) < 1e-8
    # another solver (Dormand-Prince 8) and the LQR hand-over: survives, ends balanced
    v = verify(r, handover=1.0)
    assert v.deviation < 1e-5 and abs(v.peak_x - r.peak_x) < 1e-5
    assert v.survives(COARSE)


def test_absurd_tap_not_recoverable():
    # the energy kick of a 2 rad swing: beyond the linearised plant's null-controllable slab
    dv = 2 * 4.7177 * math.sin(1.0)
    assert dv > tb.null_controllable_kick(COARSE)
    assert not tb.min_peak_travel(dv, COARSE).recovered
    # a 2 rad deflection is past the watchdog and, with it lifted, past the track
    lifted = replace(COARSE, alpha_limit=2.5)
    r = tb.min_travel_for_deflection(2.0, settings=lifted)
    assert not (r.recovered and r.value <= 0.3)


def test_kick_bound_below_analytic(small_tap):
    r = tb.largest_survivable_kick(COARSE)
    assert r.recovered and 0.5 < r.kick < tb.null_controllable_kick(COARSE)
    assert abs(r.peak_x - 0.3) < 1e-6          # the track binds
    assert 0 < tb.energy_angle(r.kick) < math.radians(25)


def test_bad_inputs_one_line():
    for call in (lambda: tb.BoundSettings(x_limit=-1), lambda: tb.BoundSettings(horizon=0.015),
                 lambda: tb.min_peak_travel(float("nan")),
                 lambda: tb.min_travel_for_deflection(0.0),
                 lambda: tb.energy_angle(50.0),
                 lambda: tune_tap_lqr(dims=("theta",)), lambda: tune_tap_lqr(rounds=-1),
                 lambda: tap_survival({})):
        with pytest.raises(PendulabError) as err:
            call()
        assert "\n" not in str(err.value)


def test_tuned_lqr_on_tiny_grid():
    kw = dict(runs=1, duration=4.0, iterations=4)
    res = tune_tap_lqr(rounds=1, dims=("alpha",), **kw)
    assert res.policy.metadata["kind"] == "lqr" and len(res.K) == 4
    assert res.tuned.score >= res.paper.score and res.paper.energy_deg > 5.0
    assert res.tuned.closed_loop_deg > 0 and len(res.candidates) == 4
