"""The virtual lab from hanging (issue 29): ``[protocol] start = "hanging"``, the angle
watchdog off, the swing-up's metrics (time to upright, falls, recoveries), and the energy
law read through the loop's late velocity estimates."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab.cli import main as cli
from pendulab.params import Params
from pendulab.sensing import estimate_lag, pendulum_rate, velocity_filter
from pendulab.virtual_lab.config import load_config
from pendulab.virtual_lab.draws import initial_states
from pendulab.virtual_lab.metrics import NOT_BALANCED, swing_events


def test_the_filters_lag_is_two_zeta_over_the_cutoff_at_low_frequency():
    """Second method: the continuous filter's H(s) ~ s (1 - 2 zeta s / wc), a derivative
    2 zeta / wc late; the discrete filter's phase at a low frequency gives the same."""
    wc, zeta, T = 2 * math.pi * 10.0, 0.9, 0.002
    for method in ("bilinear", "zoh"):
        lag = velocity_filter(wc, zeta, T, method).lag(0.05)
        assert lag == pytest.approx(2 * zeta / wc, rel=0.05)
    p = Params()
    assert estimate_lag("filter", T, p, wc, zeta) == pytest.approx(
        velocity_filter(wc, zeta, T).lag(float(pendulum_rate(p))))
    assert estimate_lag("difference", T, p) == T / 2 and estimate_lag("exact", T, p) == 0.0
    assert load_config("quanser-ip02").velocity_lag() == pytest.approx(0.0286, abs=1e-4)
    with pytest.raises(ValueError, match="omega"):
        velocity_filter(wc, zeta, T).lag(0.0)


def test_the_energy_read_from_a_late_velocity_is_conserved_on_a_free_swing():
    """Second method: a free swing about a fixed pivot (``J alpha'' = m g l sin alpha``,
    SciPy's RK45) conserves energy; read with a velocity 29 ms late as if it were now it
    swings by 0.1 J, read at the angle that velocity belongs to (the law's
    ``velocity_lag``) it stays within a tenth of that (the error is second order in the
    lag: 6 mJ)."""
    from scipy.integrate import solve_ivp

    from pendulab.errors import PendulabError
    from pendulab.swingup import energy_swingup, pendulum_energy

    p = Params()
    k = float(p.m_p * p.g * p.l_p / p.J_p)
    sol = solve_ivp(lambda t, y: [y[1], k * math.sin(y[0])], (0, 4), [2.0, 0.0],
                    dense_output=True, rtol=1e-10, atol=1e-12)
    tau = 0.0286
    t = np.linspace(0.5, 4.0, 2000)
    alpha, late = sol.sol(t)[0], sol.sol(t - tau)[1]
    seen = np.stack([np.zeros_like(t), np.zeros_like(t), alpha, late], -1)
    truth = float(pendulum_energy(np.array([0, 0, 2.0, 0]), p, np))
    naive = np.asarray(energy_swingup(p).energy(seen))
    aware = np.asarray(energy_swingup(p, velocity_lag=tau).energy(seen))
    assert np.ptp(naive) > 0.1 and np.max(np.abs(aware - truth)) < 0.1 * np.ptp(naive)
    assert np.allclose(np.asarray(energy_swingup(p).energy(seen)),
                       pendulum_energy(seen, p, np))
    with pytest.raises(PendulabError, match="velocity_lag = -1"):
        energy_swingup(velocity_lag=-1)


def test_the_swing_events_count_falls_and_recoveries():
    t = np.arange(12, dtype=float)
    deg = np.radians([180, 120, 60, 5, 2, 100, 170, -150, -30, 3, 1, 0])
    assert swing_events(t, deg) == (3.0, 1, 1)
    assert swing_events(t, np.radians(np.full(12, 150.0))) == (math.nan, 0, 0) or \
        math.isnan(swing_events(t, np.radians(np.full(12, 150.0)))[0])
    # up, fallen, never back
    assert swing_events(t[:7], deg[:7]) == (3.0, 1, 0)


def test_a_hanging_start_draws_around_hanging_at_rest():
    cfg = load_config("quanser-ip02").replace("t", protocol={"start": "hanging", "runs": 50})
    z0 = initial_states(cfg)
    box = cfg.protocol.initial_box
    assert np.all(np.abs(z0[:, 2] - math.pi) <= box[2]) and np.all(z0[:, 1] == 0.0)
    assert np.all(np.abs(z0[:, 0]) <= box[0]) and np.all(np.abs(z0[:, 3]) <= box[3])


def test_a_bad_start_is_one_line(tmp_path, capsys):
    code = cli(["lab", "--policy", "swingup", "--start", "upside-down", "--out",
                str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--start = 'upside-down' is out of range" in err and "hanging" in err


@pytest.mark.slow
def test_from_hanging_the_lab_swings_up_and_a_knock_over_is_swung_up_again(tmp_path, capsys):
    """Through the loop (quantized encoders, the 10 Hz filter, one sample of delay): every
    run up and balanced; a +60 deg tap at 12 s throws the pendulum over and the same law
    swings it up again. Without the lag (the energy read from the late velocity as if it
    were now) the pump stops early and nothing gets up (docs/swingup.md)."""
    code = cli(["lab", "--policy", "swingup", "--start", "hanging", "--runs", "3",
                "--duration", "24", "--taps", "12:+60deg", "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0 and "survived 3/3" in out and "up 3/3" in out
    rows = list(csv.DictReader(io.StringIO((tmp_path / "o" / "summary.csv").read_text())))
    assert [int(r["falls"]) for r in rows] == [1, 1, 1]
    assert [int(r["recoveries"]) for r in rows] == [1, 1, 1]
    assert all(float(r["t_upright"]) < 8.0 and float(r["max_abs_x"]) < 0.3 for r in rows)
    md = (tmp_path / "o" / "summary.md").read_text()
    assert "## From hanging" in md and "| swingup | 3/3 | 3/3 |" in md
    assert (tmp_path / "o" / "swingup" / "overlay.png").stat().st_size > 10_000

    from pendulab.swingup import energy_swingup
    from pendulab.virtual_lab.lab import run_lab

    cfg = load_config("quanser-ip02").replace("t", protocol={"start": "hanging", "runs": 3,
                                                             "duration": 15.0})
    unaware = run_lab(energy_swingup(velocity_lag=0.0), cfg)
    assert unaware.survived == 0
    assert {m.reason for m in unaware.metrics} == {NOT_BALANCED}
    assert all(math.isnan(m.t_upright) for m in unaware.metrics)


# -- the rig loop from hanging --------------------------------------------------------------
@pytest.mark.parametrize(("argv", "text"), [
    (["--start", "sideways"], "--start = 'sideways' is out of range: allowed one of "
                              "upright, hanging"),
    (["--reswing"], "--reswing: only with --start hanging"),
    (["--start", "hanging", "--excite", "chirp"], "--start hanging: not with --excite"),
])
def test_rig_start_options_are_one_line(tmp_path, capsys, argv, text):
    code = cli(["rig", "--board", "virtual:quanser-ip02", "--policy", "swingup", "--out",
                str(tmp_path / "r"), "--no-keys", *argv])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and text in err


@pytest.mark.slow
def test_the_virtual_board_from_hanging_is_the_labs_run_and_arms_after_the_catch(
        tmp_path, capsys):
    """``rig --start hanging`` on the virtual board: the lab's run 1 from hanging bit for
    bit (the same loop); the balance watchdog arms 1 s after the catch, so a tap that
    knocks the pendulum over then ends the run, and with --reswing it is swung up again."""
    from pendulab.runlog import read_log
    from pendulab.swingup import energy_swingup
    from pendulab.virtual_lab.lab import run_lab

    def rig(name, *extra, duration="12"):
        code = cli(["rig", "--board", "virtual:quanser-ip02", "--policy", "swingup",
                    "--start", "hanging", "--duration", duration, "--out",
                    str(tmp_path / name), "--no-keys", *extra])
        out = capsys.readouterr().out
        assert code == 0, out
        return out, read_log(tmp_path / name / "rig.csv"), json.loads(
            (tmp_path / name / "rig.json").read_text())

    out, log, summary = rig("up")
    assert summary["reason"] == "completed" and "caught (balance watchdog armed)" in out
    # one run, as the board is one: batched, the law's sin and cos may round otherwise
    cfg = load_config("quanser-ip02").replace("t", protocol={"start": "hanging", "runs": 1,
                                                             "duration": 12.0})
    ref = run_lab(energy_swingup(velocity_lag=cfg.velocity_lag()), cfg).log(0)
    for name in ("x", "alpha", "x_dot", "alpha_dot"):
        np.testing.assert_array_equal(getattr(log, name), getattr(ref, name), err_msg=name)
    np.testing.assert_array_equal(log.V[:-1], ref.V[1:])
    caught = summary["caught_at"]
    assert 3.0 < caught < 9.0 and "started hanging" in log.meta["notes"]

    _, log, summary = rig("knocked", "--taps", "10:+60deg")
    assert summary["reason"] == "watchdog-alpha" and log.extra["watchdog"][-1] == 2
    assert 10.0 < log.t[-1] < 10.5

    _, log, summary = rig("reswing", "--taps", "10:+60deg", "--reswing", duration="20")
    assert summary["reason"] == "completed" and summary["caught_at"] is None
    alpha = np.mod(log.alpha + np.pi, 2 * np.pi) - np.pi
    assert np.abs(alpha[10_000 // 2:]).max() > math.radians(90)     # it fell over
    assert np.all(np.abs(alpha[-500:]) < math.radians(2))            # and is up again


@pytest.mark.slow
def test_the_swing_up_runs_on_the_clocked_board_compiled_before_it_is_armed(tmp_path, capsys):
    """On the board that keeps the wall clock (``virtual-rt``) the swing-up law runs from
    hanging to the catch with nothing compiled in the loop; under a patient rig file
    (max_hold 100: a loaded machine's stalls must not end the run, tests/test_rig_clock.py)
    the run completes, caught."""
    rig = tmp_path / "patient.toml"
    rig.write_text("[safety]\nmax_hold = 100\n")
    code = cli(["rig", "--board", "virtual-rt:quanser-ip02", "--policy", "swingup",
                "--start", "hanging", "--duration", "10", "--rig", str(rig), "--out",
                str(tmp_path / "rt"), "--no-keys"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "rt" / "rig.json").read_text())
    assert summary["reason"] == "completed" and summary["compiled_in_loop"] == 0
    assert summary["caught_at"] is not None and summary["caught_at"] < 9.0
