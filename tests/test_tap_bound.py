"""The tap bound (any voltage sequence against a tap) and the tap-tuned LQR."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from pendulab.errors import PendulabError
from pendulab.robustness import tap_bound as tb
from pendulab.robustness.tap_lqr import plot_tap_trajectory, tap_survival, tune_tap_lqr, verify

#: Coarse but honest: 20 ms periods over 2.5 s keep each problem to about a second.
COARSE = tb.BoundSettings(control_period=0.02, h=0.002, horizon=2.0, window=1.2,
                          iterations=40)


@pytest.fixture(scope="module")
def small_tap():
    return tb.min_peak_travel(0.5, COARSE)


@pytest.mark.slow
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


@pytest.mark.slow
def test_absurd_tap_not_recoverable():
    # the energy kick of a 2 rad swing: beyond the linearised plant's null-controllable slab
    dv = 2 * 4.7177 * math.sin(1.0)
    assert dv > tb.null_controllable_kick(COARSE)
    assert not tb.min_peak_travel(dv, COARSE).recovered
    # a 2 rad deflection is past the watchdog and, with it lifted, past the track
    lifted = replace(COARSE, alpha_limit=2.5)
    r = tb.min_travel_for_deflection(2.0, settings=lifted)
    assert not (r.recovered and r.value <= 0.3)


@pytest.fixture(scope="module")
def max_kick():
    return tb.largest_survivable_kick(COARSE)


def test_kick_bound_below_analytic(max_kick):
    r = max_kick
    assert r.recovered and 0.5 < r.kick < tb.null_controllable_kick(COARSE)
    assert abs(r.peak_x - 0.3) < 1e-6          # the track binds
    assert 0 < tb.energy_angle(r.kick) < math.radians(25)


def test_tv_term_keeps_the_value_and_removes_the_chatter(small_tap):
    bare = tb.min_peak_travel(0.5, replace(COARSE, tv_weight=0.0))
    assert abs(small_tap.value - bare.value) < 0.01 * bare.value
    assert small_tap.total_variation < 0.5 * bare.total_variation


@pytest.fixture(scope="module")
def closed_loop_10deg():
    return tb.min_travel_for_deflection(math.radians(10.0), settings=COARSE)


@pytest.mark.slow
def test_closed_loop_deflection_is_the_taps_own_swing(closed_loop_10deg, small_tap, tmp_path):
    r, theta = closed_loop_10deg, math.radians(10.0)
    k = r.peak_index
    assert r.recovered and r.value < 0.3
    # alpha rises from the tap to the peak node (no swing the other way first), reaching
    # theta within the calibration window
    assert np.all(r.z[:k + 1, 3] >= -1e-6) and np.all(np.diff(r.z[:k + 1, 2]) >= -1e-8)
    assert r.z[k, 2] >= theta - 1e-6 and r.t[k] <= COARSE.window + 1e-9
    plot_tap_trajectory([small_tap, r], tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 1000


@pytest.fixture(scope="module")
def max_deflection():
    return tb.largest_recoverable_deflection(COARSE)


def test_largest_deflection_rises_and_the_track_binds(max_deflection):
    r = max_deflection
    k = r.peak_index
    assert r.recovered and np.all(r.z[:k + 1, 3] >= -1e-6)
    assert math.radians(10.0) < r.value < COARSE.alpha_limit   # below the watchdog's cap
    assert abs(r.peak_x - 0.3) < 1e-5                           # the track binds
    assert r.value <= r.linear_value + 0.02


@pytest.fixture
def cli(monkeypatch):
    """``main``, with ``tap-bound`` registered for the test where the app lacks it."""
    from pendulab.cli import app, main
    from pendulab.cli.tap_bound import tap_bound_cmd

    if not any(c.name == "tap-bound" for c in app.registered_commands):
        monkeypatch.setattr(app, "registered_commands", list(app.registered_commands))
        app.command("tap-bound")(tap_bound_cmd)
    return main


def test_cli_writes_json_md_png(cli, tmp_path, capsys, monkeypatch, max_kick, small_tap,
                                max_deflection, closed_loop_10deg):
    # the command's own work is the four solves the tests above check: reuse them (the
    # settings are --quick's but for the horizon and iterations), check what it writes
    import pendulab.cli.tap_bound as cmd

    monkeypatch.setattr(cmd, "QUICK", {"control_period": COARSE.control_period,
                                       "h": COARSE.h, "window": COARSE.window})
    seen = {}

    def solved(name, r):
        def f(*args, settings=None, **kw):
            seen[name] = settings if settings is not None else args[-1]
            return r
        return f

    monkeypatch.setattr(tb, "largest_survivable_kick", solved("kick", max_kick))
    monkeypatch.setattr(tb, "min_peak_travel", solved("travel", small_tap))
    monkeypatch.setattr(tb, "largest_recoverable_deflection", solved("dfl", max_deflection))
    monkeypatch.setattr(tb, "min_travel_for_deflection", solved("cl", closed_loop_10deg))
    out = tmp_path / "b"
    assert cli(["tap-bound", "--out", str(out), "--angle", "10deg", "--quick",
                "--horizon", "2"]) == 0
    assert {s.horizon for s in seen.values()} == {2.0} and len(seen) == 4
    assert seen["cl"].x_limit == 0.3 and seen["cl"].voltage_limit == 10.0
    doc = json.loads((out / "bound.json").read_text())
    cl = doc["closed_loop"]
    assert cl["angle_deg"] == pytest.approx(10.0) and cl["survivable"] is True
    assert cl["min_travel"]["value"] == closed_loop_10deg.value
    assert doc["energy"]["largest_kick"]["recovered"] and 15 < doc["energy"]["energy_deg"] < 20
    assert cl["largest_deflection"]["value_deg"] == pytest.approx(
        math.degrees(max_deflection.value))
    assert "| problem |" in (out / "bound.md").read_text()
    assert (out / "bound.png").stat().st_size > 1000
    assert "bound.json" in capsys.readouterr().out


@pytest.mark.parametrize("argv,words", [
    (["--angle", "abc"], "--angle = 'abc' is out of range"),
    (["--angle", "25deg"], "--angle = 25deg is out of range"),
    (["--horizon", "0.015", "--quick"], "--horizon = 0.015 is out of range"),
    (["--preset", "nope"], "--preset = 'nope' is out of range"),
])
def test_cli_bad_input_is_one_line(cli, tmp_path, capsys, argv, words):
    assert cli(["tap-bound", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and "\n" not in err and "Traceback" not in err


def test_bad_inputs_one_line():
    for call in (lambda: tb.BoundSettings(x_limit=-1), lambda: tb.BoundSettings(horizon=0.015),
                 lambda: tb.min_peak_travel(float("nan")),
                 lambda: tb.min_travel_for_deflection(0.0),
                 lambda: tb.energy_angle(50.0), lambda: tb.BoundSettings(tv_weight=-1),
                 lambda: tb.largest_recoverable_deflection(COARSE, dv=-1.0),
                 lambda: tune_tap_lqr(dims=("theta",)), lambda: tune_tap_lqr(rounds=-1),
                 lambda: tap_survival({})):
        with pytest.raises(PendulabError) as err:
            call()
        assert "\n" not in str(err.value)


@pytest.mark.slow
def test_tuned_lqr_on_tiny_grid():
    kw = dict(runs=1, duration=4.0, iterations=4)
    res = tune_tap_lqr(rounds=1, dims=("alpha",), **kw)
    assert res.policy.metadata["kind"] == "lqr" and len(res.K) == 4
    assert res.tuned.score >= res.paper.score and res.paper.energy_deg > 5.0
    assert res.tuned.closed_loop_deg > 0 and len(res.candidates) == 4
