"""Experiments that identify (pendulab.virtual_lab.excite, `pendulab lab --excite`).

What is checked: the signals (the chirp is SciPy's logarithmic chirp and ends at 5 Hz; the
PRBS is a maximal-length sequence of +/-A bits that change only on the bit clock; the steps
are held levels within +/-A; each reproducible by seed, another seed or run another
realisation); hanging runs stay hanging with the watchdog off, the position loop tracks its
reference and is exactly V_cmd = k_p (r - x_meas), a free swing has the hanging period and
decays, a track end still stops a run; K_t/R_m and K_g/r_mp cannot be separated; upright
runs balance with the added voltage from the protocol's start; initial states differ by
seed even without noise; a zero excitation leaves the lab's program bit for bit; the logs
read back exactly with read_log; the command end to end (logs, the experiment's truth
file or one per run, its config file, several experiments in one folder) and its
one-line errors.

Short runs (4 s, 2 runs) on few compiled kernels: the ideal preset (100 Hz) for most,
quanser-ip02 for one hanging and one upright experiment.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

import pendulab  # noqa: F401  (float64)
from pendulab import lqr
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.params import Params, read_toml_params
from pendulab.runlog import read_log, write_log
from pendulab.virtual_lab.config import load_config, preset
from pendulab.virtual_lab.draws import initial_states
from pendulab.virtual_lab.excite import (
    POSITION_GAIN,
    PRBS_BIT,
    PRBS_REGISTER,
    STEP_HOLD,
    chirp,
    chirp_frequency,
    prbs_bits,
    run_experiment,
    waveform,
)
from pendulab.virtual_lab.lab import run_lab
from pendulab.virtual_lab.report import RUN_COLUMNS

T_SIG = np.arange(3000) / 100.0  # 30 s at 100 Hz


# -- signals ------------------------------------------------------------------------------
def test_chirp_is_a_logarithmic_sweep_from_0_2_to_5_hz():
    s = chirp(T_SIG, 0.05, 30.0)
    ref = 0.05 * scipy.signal.chirp(T_SIG, 0.2, 30.0, 5.0, method="logarithmic", phi=-90)
    np.testing.assert_allclose(s, ref, rtol=0, atol=1e-12)
    assert s[0] == 0.0 and np.max(np.abs(s)) <= 0.05
    assert chirp_frequency(0.0, 30.0) == pytest.approx(0.2)
    assert chirp_frequency(30.0, 30.0) == pytest.approx(5.0)
    # zero crossings in the last second: twice the frequency there (4.5 to 5 Hz)
    tail = s[T_SIG >= 29.0]
    assert 8 <= np.count_nonzero(np.diff(np.sign(tail)) != 0) <= 11
    head = s[T_SIG < 2.0]  # 0.2-0.25 Hz: not half a period yet
    assert np.count_nonzero(np.diff(np.sign(head[1:])) != 0) == 0
    assert np.array_equal(waveform("chirp", T_SIG, 0.05, 0), waveform("chirp", T_SIG, 0.05, 9))


def test_prbs_is_a_maximal_length_sequence_on_the_bit_clock():
    n = 2**PRBS_REGISTER - 1
    bits = prbs_bits(3 * n, start=1)
    assert np.array_equal(bits[:n], bits[n:2 * n])                      # period 1023 ...
    assert all(not np.array_equal(bits[:50], bits[k:k + 50]) for k in range(1, n))  # ... not less
    assert np.count_nonzero(bits[:n]) == 2 ** (PRBS_REGISTER - 1)        # 512 ones, 511 zeros
    s = waveform("prbs", T_SIG, 1.5, seed=3)
    assert set(np.unique(s)) == {-1.5, 1.5}
    changes = T_SIG[1:][np.diff(s) != 0]
    np.testing.assert_allclose(changes / PRBS_BIT, np.round(changes / PRBS_BIT), atol=1e-9)
    assert np.array_equal(s, waveform("prbs", T_SIG, 1.5, seed=3))
    assert not np.array_equal(s, waveform("prbs", T_SIG, 1.5, seed=4))
    assert not np.array_equal(s, waveform("prbs", T_SIG, 1.5, seed=3, run=1))


def test_steps_are_held_levels_within_the_amplitude():
    s = waveform("steps", T_SIG, 0.05, seed=0)
    assert np.max(np.abs(s)) <= 0.05
    levels = s[::round(STEP_HOLD * 100)]
    assert len(np.unique(levels)) == len(levels) == 15
    np.testing.assert_array_equal(s, np.repeat(levels, round(STEP_HOLD * 100)))
    assert np.array_equal(s, waveform("steps", T_SIG, 0.05, seed=0))
    assert not np.array_equal(s, waveform("steps", T_SIG, 0.05, seed=1))
    assert not np.any(waveform("free-swing", T_SIG, 1.0, seed=0))


@pytest.mark.parametrize(("args", "message"), [
    (("wobble", T_SIG, 1.0), "waveform: name = 'wobble' is out of range: allowed one of chirp"),
    (("prbs", -T_SIG, 1.0), "waveform: t = 'shape (3000,)' is out of range"),
    (("prbs", T_SIG, -1.0), "waveform: amplitude = -1 is out of range"),
    (("prbs", T_SIG, 1.0, -2), "waveform: seed = -2 is out of range"),
])
def test_bad_waveforms_are_one_line(args, message):
    with pytest.raises(PendulabError, match=r"^" + message.replace("(", r"\(").replace(
            ")", r"\)")):
        waveform(*args)


# -- hanging: the gantry experiment -------------------------------------------------------
@pytest.fixture(scope="module")
def hanging_steps():
    return run_experiment("steps", "quanser-ip02", mounting="hanging", duration=4.0, runs=2)


def test_hanging_runs_stay_hanging_and_the_position_loop_tracks(hanging_steps):
    res, logs = hanging_steps
    assert res.survived == 2 and not res.config.safety.watchdog and res.mounting == "hanging"
    assert np.all(np.abs(res.z[:, :, 2] - math.pi) < math.radians(60))
    r = res.excitation / POSITION_GAIN
    assert np.all(np.abs(r) <= 0.05)
    # V_cmd is the loop's k_p (r - x_meas); at the end of each 2 s hold the cart is there
    np.testing.assert_allclose(res.V_cmd, POSITION_GAIN * (r - res.y[:, :, 0]), atol=1e-12)
    ends = [round(k * STEP_HOLD * 500) - 1 for k in (1, 2)]
    assert np.max(np.abs(res.z[:, ends, 0] - r[:, ends])) < 2e-3
    assert "steps (held 2 s) of the cart's reference" in logs[0].meta["notes"]
    assert logs[0].mounting == "hanging" and logs[0].rate_hz == 500.0


def test_the_logs_read_back_exactly(hanging_steps, tmp_path):
    res, logs = hanging_steps
    back = read_log(write_log(logs[1], tmp_path / "run.csv"))
    for name in ("t", "x", "alpha", "V", "x_dot", "alpha_dot"):
        assert np.array_equal(getattr(back, name), getattr(logs[1], name)), name
    assert list(back.extra) == list(RUN_COLUMNS[6:-1])  # V_cmd and the true state, no mark
    np.testing.assert_array_equal(back.extra["true_alpha"], res.z[1, :, 2])
    np.testing.assert_array_equal(back.extra["V_cmd"], res.V_cmd[1])
    np.testing.assert_array_equal(back.alpha, res.y[1, :, 1])
    assert back.meta["x_resolution"] == res.config.sensors.x_resolution


def test_a_free_swing_has_the_hanging_period_and_decays():
    res, _ = run_experiment("free-swing", "ideal", duration=4.0, runs=2, seed=5)
    a = res.z[:, :, 2] - math.pi
    start = np.abs(a[:, 0])
    assert np.all((start > math.radians(14.9)) & (start < math.radians(25.1)))
    assert np.all(np.abs(a[:, -140:]).max(axis=1) < 0.85 * start)   # the last period
    # half periods between zero crossings: the hanging pendulum's about a nearly fixed
    # pivot, pi sqrt(4 l_p / (3 g))
    p = Params()
    half = math.pi * math.sqrt(4 * p.l_p / (3 * p.g))
    for i in range(2):
        crossings = res.t[np.flatnonzero(np.diff(np.sign(a[i])) != 0)]
        assert len(crossings) >= 5
        assert np.mean(np.diff(crossings)) == pytest.approx(half, rel=0.05)
    assert np.max(np.abs(res.excitation)) == 0.0 and np.max(np.abs(res.z[:, :, 0])) < 0.03


def test_a_track_end_stops_a_hanging_run():
    # 0.4 s of loop delay make the position loop unstable: the cart runs into a track end
    cfg = preset("ideal").replace(loop={"delay": 40})
    res, logs = run_experiment("steps", cfg, duration=4.0, runs=2)
    assert [m.reason for m in res.metrics] == ["track end"] * 2
    assert len(logs[0].t) == res.rows(0) < res.config.n_samples
    assert abs(logs[0].extra["true_x"][-1]) >= cfg.safety.track_limit


def test_seeds_change_the_initial_states_even_without_noise():
    a, _ = run_experiment("chirp", "ideal", duration=4.0, runs=2, seed=0)
    b, _ = run_experiment("chirp", "ideal", duration=4.0, runs=2, seed=1)
    c, _ = run_experiment("chirp", "ideal", duration=4.0, runs=2, seed=0)
    assert a.config.sensors.x_noise == a.config.sensors.alpha_noise == 0
    assert np.array_equal(a.z, c.z) and not np.array_equal(a.z0, b.z0)
    assert not np.array_equal(a.z0[0], a.z0[1])
    np.testing.assert_allclose(a.z0[:, 2], math.pi, atol=0.031)


def test_k_t_over_r_m_and_k_g_over_r_mp_cannot_be_separated():
    # the model contains K_t, R_m only as K_t / R_m and K_g, r_mp only as K_g / r_mp: scaling
    # both of a pair leaves the record unchanged (to rounding), scaling one does not
    base = preset("ideal")
    ref, _ = run_experiment("chirp", base, duration=4.0, runs=2)
    for pair in (("K_t", "R_m"), ("K_g", "r_mp")):
        both, _ = run_experiment("chirp", base.replace(plant={"param_offset": dict.fromkeys(
            pair, 0.3)}), duration=4.0, runs=2)
        one, _ = run_experiment("chirp", base.replace(plant={"param_offset": {pair[0]: 0.3}}),
                                duration=4.0, runs=2)
        np.testing.assert_allclose(both.z, ref.z, rtol=0, atol=1e-10)
        np.testing.assert_allclose(both.V, ref.V, rtol=0, atol=1e-8)
        assert np.max(np.abs(one.z[..., 2] - ref.z[..., 2])) > 1e-3


# -- upright: the controller's user's experiment ------------------------------------------
def test_upright_runs_balance_with_the_added_voltage():
    K = lqr.design("lab")
    res, logs = run_experiment("prbs", "quanser-ip02", mounting="upright", controller=K,
                               name="lab-lqr", duration=4.0, runs=2, seed=2)
    assert res.survived == 2 and res.config.safety.watchdog
    assert np.max(np.abs(res.z[:, :, 2])) < 0.06 and set(np.unique(res.excitation)) == {-1, 1}
    np.testing.assert_array_equal(res.z0, initial_states(res.config))   # the protocol's start
    u = np.asarray(K(np.stack([res.y[..., 0], res.v[..., 0], res.y[..., 1], res.v[..., 1]],
                              axis=-1)))
    np.testing.assert_allclose(res.V_cmd, u + res.excitation, atol=1e-12)
    assert logs[0].mounting == "upright" and "added to lab-lqr's voltage" in logs[0].meta["notes"]


def test_zero_excitation_is_the_protocol_bit_for_bit():
    cfg = preset("ideal").replace(protocol={"duration": 4.0, "runs": 2})
    K = lqr.design("lab")
    a = run_lab(K, cfg)
    b = run_lab(K, cfg, excitation=np.zeros((2, cfg.n_samples)))
    assert np.array_equal(a.z, b.z) and np.array_equal(a.V, b.V) and a.excitation is None
    with pytest.raises(PendulabError, match=r"^virtual lab: excitation must be finite with "
                                            r"shape \(2, 400\)"):
        run_lab(K, cfg, excitation=np.zeros((2, 3)))


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"signal": "wobble"}, "run_experiment: signal = 'wobble' is out of range"),
    ({"mounting": "sideways"}, "run_experiment: mounting = 'sideways' is out of range"),
    ({"controller": "lqr", "mounting": "upright"}, "run_experiment: controller = 'str'"),
    ({"controller": lqr.design("lab")}, "controller = 'Policy' is out of range: allowed None"),
    ({"amplitude": 0.3}, "run_experiment: amplitude = 0.3 is out of range: allowed (0, 0.2] m"),
    ({"amplitude": 11, "mounting": "upright"}, "amplitude = 11 is out of range: allowed (0, 10] V"),
    ({"amplitude": 1.0, "mounting": "upright", "signal": "free-swing"}, "allowed none for"),
    ({"duration": -1}, "run_experiment: duration = -1 is out of range"),
    ({"duration": 1.005}, "duration = 1.005 is out of range: allowed a positive integer"),
    ({"runs": 0}, "run_experiment: runs = 0 is out of range"),
    ({"seed": -1}, "run_experiment: seed = -1 is out of range"),
    ({"params": {"B_c": 1.0}}, "run_experiment: params = 'dict' is out of range"),
    ({"config": "nowhere"}, "run_experiment: config = 'nowhere' is out of range"),
])
def test_bad_experiments_are_one_line(kwargs, message):
    args = {"signal": "chirp", "config": "ideal", **kwargs}
    with pytest.raises(PendulabError) as err:
        run_experiment(args.pop("signal"), args.pop("config"), **args)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


# -- the command --------------------------------------------------------------------------
def test_cli_writes_logs_truth_and_config(tmp_path, capsys):
    out = tmp_path / "x"
    code = main(["lab", "--excite", "steps", "--preset", "ideal", "--duration", "4",
                 "--runs", "2", "--true-offset", "B_c=0.3,B_p=-0.4,J_m=0.2", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = captured.out.splitlines()
    assert lines[0] == f"{out / 'steps-hanging-1.csv'}: 400 samples at 100 Hz, ran to the end"
    assert lines[1].startswith(f"{out / 'steps-hanging-2.csv'}: ")
    assert sorted(p.name for p in out.iterdir()) == [
        "steps-hanging-1.csv", "steps-hanging-2.csv", "steps-hanging-config.toml",
        "steps-hanging-truth.toml"]
    assert lines[-1] == (f"wrote 2 log(s) and steps-hanging-truth.toml, "
                         f"steps-hanging-config.toml into {out}")
    truth, given = read_toml_params(out / "steps-hanging-truth.toml")
    p = Params()
    assert truth.B_c == pytest.approx(1.3 * p.B_c) and truth.B_p == pytest.approx(0.6 * p.B_p)
    assert truth.J_m == pytest.approx(1.2 * p.J_m) and truth.m_c == p.m_c and len(given) == 12
    cfg = load_config(out / "steps-hanging-config.toml")
    assert cfg.plant.param_offset == {"B_c": 0.3, "B_p": -0.4, "J_m": 0.2}
    assert not cfg.safety.watchdog and cfg.protocol.duration == 4.0
    log = read_log(out / "steps-hanging-2.csv")
    assert log.mounting == "hanging" and len(log.t) == 400 and "run 2 of 2" in log.meta["notes"]
    # a second experiment in the same folder keeps the first one's files
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["lab", "--excite", "free-swing", "--preset", "ideal", "--duration", "2",
                 "--true-offset", "B_c=0.1", "--out", str(out)]) == 0
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert all(after[name] == data for name, data in before.items())
    assert {"free-swing-hanging-1.csv", "free-swing-hanging-truth.toml",
            "free-swing-hanging-config.toml"} <= set(after)


def test_cli_upright_and_a_spread_writes_one_truth_per_run(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text('base = "ideal"\n[plant]\nparam_spread = { K_m = 0.1 }\n')
    pol = tmp_path / "mine.json"
    lqr.design("lab").save(pol)
    out = tmp_path / "up"
    code = main(["lab", "--excite", "chirp", "--mounting", "upright", "--policy", str(pol),
                 "--amplitude", "0.5", "--preset", str(rig), "--duration", "4", "--runs", "2",
                 "--seed", "4", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert {p.name for p in out.iterdir()} == {
        "chirp-upright-1.csv", "chirp-upright-2.csv", "chirp-upright-truth-1.toml",
        "chirp-upright-truth-2.toml", "chirp-upright-config.toml"}
    k = [read_toml_params(out / f"chirp-upright-truth-{i}.toml")[0].K_m for i in (1, 2)]
    assert k[0] != k[1] and all(abs(v / Params().K_m - 1) <= 0.1 for v in k)
    log = read_log(out / "chirp-upright-1.csv")
    assert log.mounting == "upright" and "added to mine's voltage, amplitude 0.5 V" in \
        log.meta["notes"] and "seed 4" in log.meta["notes"]
    assert np.max(np.abs(log.alpha)) < 0.1


@pytest.mark.parametrize(("argv", "words"), [
    (["--excite", "wobble"], ["--excite = 'wobble' is out of range", "chirp, prbs"]),
    (["--excite", "chirp", "--mounting", "side"], ["--mounting = 'side' is out of range"]),
    (["--excite", "chirp", "--policy", "lqr"], ["--policy: not with --mounting hanging"]),
    (["--excite", "chirp", "--mounting", "upright", "--policy", "lqr", "--policy", "zero"],
     ["--policy: give one balancing controller"]),
    (["--excite", "chirp", "--amplitude", "0.5"], ["--amplitude = 0.5 is out of range", "m"]),
    (["--excite", "chirp", "--taps", "1:+5deg"], ["--taps: not with --excite"]),
    (["--excite", "chirp", "--sweep", "delay=1"], ["--sweep: not with --excite"]),
    (["--mounting", "upright", "--policy", "lqr"], ["--mounting: only with --excite"]),
    (["--amplitude", "1", "--policy", "lqr"], ["--amplitude: only with --excite"]),
    (["--excite", "chirp", "--true-offset", "B_c"], ["--true-offset = 'B_c'", "NAME=REL"]),
    (["--excite", "chirp", "--true-offset", "X=1"], ["--true-offset = 'X=1'", "m_c, m_p"]),
    (["--excite", "chirp", "--true-offset", "B_c=abc"], ["--true-offset B_c = 'abc'"]),
    (["--excite", "chirp", "--true-offset", "B_c=20"],
     ["--true-offset B_c = 20 is out of range", "[-1, 10)"]),
    (["--excite", "chirp", "--duration", "0"], ["--duration = 0 is out of range"]),
    (["--excite", "chirp", "--runs", "0"], ["--runs = 0 is out of range"]),
])
def test_cli_bad_options_are_one_line_and_exit_2(tmp_path, capsys, argv, words):
    code = main(["lab", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("pendulab: error: "), err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "o").exists()
