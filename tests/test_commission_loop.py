"""The rig's loop as commissioning designs for it (``pendulab.commission.loop``): the
controller's velocity filter in every scenario, its margins, the travel cost and the gain
tuning (docs/commission.md, "The velocity filter and the tuned gains")."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pendulab import lqr
from pendulab.commission.loop import (
    TUNE_X_LIMIT,
    compensation_volts,
    linear_gains,
    loop_margins,
    lqr_candidate,
    scenario_lab,
    travel_cost,
    tune_gains,
)
from pendulab.commission.scenarios import Scenario
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import Params

SCENARIO = Scenario({"B_c": 0.1, "K_t": -0.05}, 0.8, {"stiction": 1.0})
TAPS = ["10:+14deg", "25:-14deg"]


def test_a_scenario_runs_the_controllers_filter_and_the_given_watchdog():
    lab = scenario_lab(SCENARIO, runs=5, duration=40.0, taps=TAPS, seed=3, cutoff_hz=60.0)
    assert lab.sensors.filter_cutoff_hz == 60.0 and lab.safety.x_limit == 0.3
    assert lab.plant.coulomb_friction == 0.8 and lab.effects.stiction == 1.0
    wide = scenario_lab(SCENARIO, runs=5, duration=40.0, taps=TAPS, seed=3, cutoff_hz=10.0,
                        x_limit=TUNE_X_LIMIT)
    assert wide.sensors.filter_cutoff_hz == 10.0 and wide.safety.x_limit == TUNE_X_LIMIT
    # the board itself (a hidden rig stays hidden: only its filter changes)
    board = scenario_lab(None, runs=5, duration=40.0, taps=TAPS, seed=3, cutoff_hz=60.0,
                         base="unknown:4001")
    assert board.sensors.filter_cutoff_hz == 60.0 and board.effects.stiction > 0


def test_a_faster_filter_lags_less_in_the_margins():
    """The filter's phase lag at the loop's crossover shrinks with its bandwidth, so the
    LQR's delay margin (the lag it can still take) grows from 10 to 60 Hz."""
    pol = lqr.design("lab")
    slow, fast = (loop_margins(pol, Params(), c) for c in (10.0, 60.0))
    assert slow["stable"] and fast["stable"]
    assert slow["cutoff_hz"] == 10.0 and fast["cutoff_hz"] == 60.0
    assert fast["delay_s"] > slow["delay_s"] and fast["pm_deg"] > slow["pm_deg"]


def _m(survived, x, fail=40.0):
    return SimpleNamespace(survived=survived, max_abs_x=x, fail_time=fail)


def test_the_travel_cost_leads_with_the_worst_run_and_ranks_failures_last():
    assert travel_cost([_m(True, 0.2), _m(True, 0.25)], 40.0) == pytest.approx(
        0.25 + 0.2 * 0.225)
    early, late = travel_cost([_m(False, 0.3, 10.0)], 40.0), \
        travel_cost([_m(False, 0.3, 30.0)], 40.0)
    assert early == pytest.approx(1.2 * (0.4 + 0.75)) and late < early
    assert late > travel_cost([_m(True, 0.389)], 40.0)      # any survivor beats a failure
    with pytest.raises(PendulabError, match="not finite"):
        travel_cost([_m(True, math.nan)], 40.0)


def test_only_a_linear_controller_has_gains_to_tune():
    pol = lqr.design("lab")
    assert np.allclose(linear_gains(pol), np.asarray(pol.weights[0]).reshape(4))
    net = Policy([np.ones((2, 4)), np.ones((1, 2))], [np.zeros(2), np.zeros(1)],
                 ["relu", "none"])
    with pytest.raises(PendulabError, match="only a linear controller"):
        linear_gains(net)


def test_tuning_never_returns_worse_gains_and_keeps_their_signs():
    """A short search on one cheap scenario (1 run of 27 s, both taps): the result's
    cost is at most the start's, it is what the record says, and each gain keeps its
    sign (the search is over log gains)."""
    from pendulab.virtual_lab.lab import run_lab

    lab = scenario_lab(SCENARIO, runs=1, duration=27.0, taps=TAPS, seed=1, cutoff_hz=60.0,
                       x_limit=TUNE_X_LIMIT)
    start = lqr.design("lab")
    seen = []
    tuned, rec = tune_gains(start, [lab], Params(), 12, lambda k, j: seen.append((k, j)))
    assert rec["evaluations"] == len(seen) and 12 <= len(seen) <= 14
    assert seen[0][1] == pytest.approx(rec["cost_from"])
    assert rec["cost"] <= rec["cost_from"] and rec["cost"] == pytest.approx(
        min(j for _, j in seen))
    w0, w = linear_gains(start), linear_gains(tuned)
    assert np.all(np.sign(w) == np.sign(w0)) and np.allclose(w, rec["gains"])
    assert travel_cost(run_lab(tuned, lab).metrics, 27.0) == pytest.approx(rec["cost"])
    assert tuned.metadata["tuned"] == rec and tuned.voltage_limit == start.voltage_limit


def test_the_lqr_reach_was_measured_with_the_default_filter():
    """The reach the certification reports is measured at commissioning's default filter:
    a new default needs the reach measured again (docs/commission.md)."""
    from pendulab.commission.config import DEFAULT_CUTOFF_HZ
    from pendulab.commission.loop import LQR_REACH, LQR_REACH_CUTOFF_HZ

    assert LQR_REACH_CUTOFF_HZ == DEFAULT_CUTOFF_HZ and LQR_REACH[0] < LQR_REACH[1]


def test_the_compensation_pushes_as_hard_as_the_friction_it_cancels():
    """The compensated voltage's motor force (models.motor_force at any speed) is the
    fraction of the fitted Coulomb force."""
    from pendulab.models import motor_force

    p = Params().replace(K_t=0.0065, B_c=5.0)
    V = compensation_volts(1.3, p, 1.0)
    assert float(motor_force(0.4, V, p) - motor_force(0.4, 0.0, p)) == pytest.approx(1.3)
    assert compensation_volts(1.3, p, 0.5) == pytest.approx(V / 2)
    assert compensation_volts(0.0, p, 1.0) == 0.0


def test_a_compensated_candidate_has_its_lqrs_margins():
    """The margins see the LQR (the compensation cancels a friction the linear plant
    lacks); the candidate itself pushes with the cart beyond v0, and no volts is the
    plain LQR."""
    q = (35.0, 0.1, 350.0, 0.1, 0.01)
    plain = lqr_candidate(Params(), q, 0.0, 0.05)
    comp = lqr_candidate(Params(), q, 0.9, 0.05)
    assert len(plain.weights) == 1 and comp.metadata["compensation"]["volts"] == 0.9
    assert loop_margins(comp, Params(), 60.0) == loop_margins(plain, Params(), 60.0)
    z = np.array([0.0, 0.06, 0.0, 0.0])      # past v0, short of saturation
    assert comp.scalar(z) - plain.scalar(z) == pytest.approx(0.9)
    assert comp.scalar(-z) - plain.scalar(-z) == pytest.approx(-0.9)
    with pytest.raises(PendulabError, match="only a linear controller"):
        linear_gains(comp)
