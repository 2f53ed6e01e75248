"""The virtual lab (pendulab.virtual_lab.lab*, `pendulab lab`).

What is checked: the ideal preset reproduces pendulab.simulation (trajectory and voltage) and
an LQR that balances in simulate balances there; the quantizer (error <= q/2, multiples of
q, in the lab's recorded measurements too); the velocity filter's frequency response
against its discrete transfer function and the analytic H(jw), its low-frequency delay
2 zeta / wc, and the lab's recorded estimates against an independent host recursion; the
loop delay shifts the applied voltage by exactly k samples; the watchdog (x and alpha)
and the track end stop a run with the right reason at the right time; Coulomb friction
goes through the model as its equivalent voltage; taps (energy calibration on the free
hanging pendulum, closed-loop calibration in the ideal lab, direction); seeds (same seed:
same runs; other seed: other runs; noise per run); initial states and parameter draws;
preset TOML round trip and one-line errors for bad fields; sweeps; the command end to end
and its one-line errors. The realism check: the lab-model LQR survives the quanser-ip02
preset, whose filter, quantization and loop make it chatter.

Most runs share a few compiled kernels (ideal, 5 s, 3 runs; quanser-ip02 defaults).
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab import lqr
from pendulab.cli import main
from pendulab.controllers import constant, linear_as_mlp, zero
from pendulab.errors import PendulabError
from pendulab.integrators import semi_implicit_euler
from pendulab.models import lab, motor_force
from pendulab.params import Params
from pendulab.runlog import read_log
from pendulab.simulation import simulate
from pendulab.virtual_lab.config import LabConfig, load_config, preset
from pendulab.virtual_lab.draws import initial_states, true_params
from pendulab.virtual_lab.lab import run_lab, run_protocol
from pendulab.virtual_lab.metrics import swing_back
from pendulab.virtual_lab.report import RUN_COLUMNS, write_report, write_sweep
from pendulab.virtual_lab.sections import PENDULUM_COUNT, Tap, parse_taps
from pendulab.virtual_lab.sensors import (
    analytic_response,
    filter_rest_state,
    filter_step,
    friction_voltage,
    pendulum_rate,
    quantize,
    tap_velocity,
    velocity_filter,
)
from pendulab.virtual_lab.sweeps import sweep
from pendulab.virtual_lab.taps import tap_velocities

DURATION, RUNS = 5.0, 3


@pytest.fixture(scope="module")
def K():
    return lqr.design("lab")


@pytest.fixture(scope="module")
def ideal() -> LabConfig:
    return preset("ideal").replace(protocol={"duration": DURATION, "runs": RUNS})


@pytest.fixture(scope="module")
def quanser_lqr(K):
    return run_lab(K, "quanser-ip02", name="lqr")


# -- ideal preset = the training simulation --------------------------------------------------------
@pytest.mark.slow
def test_ideal_preset_reproduces_simulate_and_lqr_balances(K, ideal):
    res = run_lab(K, ideal)
    n = ideal.n_samples
    ref = simulate("lab", K, res.z0, DURATION)
    np.testing.assert_allclose(res.z, ref.z[:, :n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.V, ref.V[:, :n], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.y, res.z[:, :, [0, 2]])  # exact measurements
    assert np.max(np.abs(ref.z[:, -1])) < 1e-2  # balanced in simulate ...
    assert res.survived == RUNS and all(m.reason == "" for m in res.metrics)  # ... and here
    assert np.all(res.active) and np.all(np.isnan(res.fail_time))
    # a paper-shaped ReLU network that passes the training simulation passes the ideal lab
    net = linear_as_mlp(K.metadata["K"])
    res = run_lab(net, ideal)
    ref = simulate("lab", net, res.z0, DURATION)
    np.testing.assert_allclose(res.z, ref.z[:, :n], rtol=0, atol=1e-12)
    assert res.survived == RUNS and np.max(np.abs(ref.z[:, -1])) < 1e-2


def test_plant_steps_within_a_period_are_the_held_steps_of_simulate(K, ideal):
    # two plant steps per controller period: the lab's per-step scan (which checks every
    # step for a track end) must be simulation's control period, V held over both steps
    cfg = ideal.replace(plant={"h": 0.005, "integrator": "rk4"})
    assert cfg.substeps == 2
    res = run_lab(K, cfg)
    ref = simulate("lab", K, res.z0, DURATION, h=0.005, control_period=0.01,
                   integrator="rk4")
    n = cfg.n_samples
    np.testing.assert_allclose(res.z, ref.z[:, ::2][:, :n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.V, ref.V[:, ::2][:, :n], rtol=0, atol=1e-12)


# -- sensors ---------------------------------------------------------------------------------------
def test_quantizer_error_is_at_most_half_a_count():
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.5, 0.5, 10_000)
    for q in (22.7485e-6, PENDULUM_COUNT, 0.01):
        yq = np.asarray(quantize(y, q))
        assert np.max(np.abs(yq - y)) <= q / 2 * (1 + 1e-9)
        np.testing.assert_allclose(yq / q, np.round(yq / q), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(quantize(y, 0.0)), y)  # resolution 0: exact


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bilinear", "zoh"])
def test_filter_frequency_response(method):
    wc, zeta, T = 2 * np.pi * 10, 0.9, 1 / 500
    f = velocity_filter(wc, zeta, T, method)
    A, B, C, D = f.arrays()
    k = np.arange(4000)
    for hz in (0.5, 2.0, 10.0, 30.0):
        w = 2 * np.pi * hz
        u = np.sin(w * k * T)
        state, out = np.zeros((1, 2)), []
        for uk in u:  # the lab's own recursion, one channel
            state, v = filter_step(state, np.array([uk]), A, B, C, D)
            out.append(float(v[0]))
        tail = slice(2000, None)  # transient gone (time constant 1/(zeta wc) = 18 ms)
        basis = np.column_stack([np.sin(w * k * T), np.cos(w * k * T)])[tail]
        a, b = np.linalg.lstsq(basis, np.asarray(out)[tail], rcond=None)[0]
        measured = complex(a, b)  # out = Re(H e^{jwt}) with sin input: a + jb = H
        exact = f.frequency_response(w)[0]
        assert abs(measured - exact) < 1e-8 * abs(exact)
        analytic = analytic_response(w, wc, zeta)
        tol = 0.01 if method == "bilinear" else 0.1  # zoh adds ~T/2 of delay
        assert abs(exact - analytic) < tol * abs(analytic) * max(1.0, hz / 10), hz
    # low frequency: a derivative delayed by 2 zeta / wc (29 ms)
    w = 2 * np.pi * 0.2
    phase = np.angle(f.frequency_response(w)[0] / (1j * w))
    assert phase / -w == pytest.approx(2 * zeta / wc, rel=0.05 if method == "bilinear" else 0.1)


@pytest.mark.slow
def test_lab_velocity_estimates_are_the_filter_on_the_quantized_encoders(quanser_lqr):
    res = quanser_lqr
    cfg = res.config
    se = cfg.sensors
    q = np.array([se.x_resolution, se.alpha_resolution])
    for i in range(len(res.metrics)):  # every measurement is a whole number of counts
        np.testing.assert_allclose(res.y[i] / q, np.round(res.y[i] / q), atol=1e-6)
        assert np.max(np.abs(res.y[i] - res.z[i][:, [0, 2]]) / q) <= 0.5 + 1e-6
    # independent host replay of the estimator: history of the approach, then the samples
    f = velocity_filter(2 * np.pi * se.filter_cutoff_hz, se.filter_damping, cfg.period)
    A, B, C, D = f.arrays()
    z0 = res.z0[0]
    n_hist = round(cfg.protocol.history * cfg.loop.rate)
    ts = -(n_hist - np.arange(n_hist)) * cfg.period
    hist = q * np.round((np.array([z0[0], z0[2]]) + np.outer(ts, [z0[1], z0[3]])) / q)
    w = hist[0][:, None] * filter_rest_state(f, 1.0)[None, :]
    for y in hist:
        w, _ = filter_step(w, y, A, B, C, D)
    est = []
    for y in res.y[0]:
        w, v = filter_step(w, y, A, B, C, D)
        est.append(v)
    np.testing.assert_allclose(res.v[0], np.asarray(est), rtol=1e-9, atol=1e-9)


# -- loop, watchdog, track, friction ---------------------------------------------------------------
def test_delay_shifts_the_applied_voltage_by_exactly_k_samples(K, ideal):
    d = 2
    cfg = ideal.replace(loop={"delay": d})
    res = run_lab(K, cfg)
    np.testing.assert_array_equal(res.V[:, :d], 0.0)  # not engaged before t = 0
    np.testing.assert_array_equal(res.V[:, d:], np.clip(res.V_cmd[:, :-d], -10, 10))
    step = run_lab(constant(3.0), cfg.replace(safety={"watchdog": False}))
    np.testing.assert_array_equal(step.V[0, :4], [0.0, 0.0, 3.0, 3.0])
    undelayed = run_lab(K, ideal)
    assert not np.allclose(undelayed.V, res.V)


def test_watchdog_alpha_stops_the_run_at_the_first_sample_outside(ideal):
    z0 = np.array([[0, 0, 0.05, 0], [0, 0, -0.05, 0], [0.01, 0, 0.1, 0.2]])
    res = run_lab(zero(), ideal, z0=z0)
    ref = simulate("lab", zero(), z0, DURATION)
    limit = ideal.safety.alpha_limit
    for i, m in enumerate(res.metrics):
        k = int(np.argmax(np.abs(ref.z[i, :, 2]) > limit))
        assert np.all(np.abs(ref.z[i, :k, 0]) <= ideal.safety.x_limit)
        assert (m.survived, m.reason) == (False, "watchdog alpha")
        assert m.fail_time == pytest.approx(ref.t[k], abs=1e-12)
        assert res.rows(i) == k + 1 and not res.active[i, k] and res.active[i, k - 1]
        assert np.all(res.V[i, k:] == 0.0)  # the motor is cut


def test_watchdog_x_and_track_end(K, ideal):
    z0 = np.array([[0.25, 0.6, 0, 0], [-0.25, -0.6, 0, 0], [0.2, 0.8, 0.01, 0]])
    res = run_lab(K, ideal, z0=z0)
    ref = simulate("lab", K, z0, DURATION)
    for i, m in enumerate(res.metrics):
        k = int(np.argmax(np.abs(ref.z[i, :, 0]) > ideal.safety.x_limit))
        assert k > 0 and np.all(np.abs(ref.z[i, :k + 1, 2]) <= ideal.safety.alpha_limit)
        assert (m.reason, m.fail_time) == ("watchdog x", pytest.approx(ref.t[k], abs=1e-12))
    # without the watchdog the cart runs into the end of the track
    free = ideal.replace(safety={"watchdog": False})
    z0 = np.zeros((RUNS, 4))
    res = run_lab(constant(6.0), free, z0=z0)
    ref = simulate("lab", constant(6.0), z0, DURATION, check_finite=False)
    k = int(np.argmax(np.abs(ref.z[0, :, 0]) >= free.safety.track_limit))
    assert all(m.reason == "track end" for m in res.metrics)
    assert res.metrics[0].fail_time == pytest.approx(ref.t[k], abs=1e-12)


def test_coulomb_friction_enters_as_its_equivalent_voltage(ideal):
    p = Params()
    F_c, v_eps, x_dot = 1.5, 0.05, 0.2
    dv = float(friction_voltage(x_dot, F_c, v_eps, p))
    force = float(motor_force(x_dot, dv, p) - motor_force(x_dot, 0.0, p))
    assert force == pytest.approx(-F_c * math.tanh(x_dot / v_eps), rel=1e-12)
    cfg = ideal.replace(plant={"coulomb_friction": F_c, "friction_smoothing": v_eps,
                               "param_offset": {"g": -1.0}}, safety={"watchdog": False})
    z0 = np.tile([0.0, 0.3, 0.0, 0.0], (RUNS, 1))
    res = run_lab(zero(), cfg, z0=z0)
    p0 = p.replace(g=0.0)
    dv0 = friction_voltage(0.3, F_c, v_eps, p0)
    z1 = semi_implicit_euler(lab, tuple(z0[0]), dv0, p0, cfg.plant.h)
    np.testing.assert_allclose(res.z[0, 1], np.asarray(z1), rtol=1e-13)
    smooth = run_lab(zero(), cfg.replace(plant={"coulomb_friction": 0.0}), z0=z0)
    assert abs(res.z[0, -1, 0]) < 0.8 * abs(smooth.z[0, -1, 0])  # friction stops it sooner


# -- taps ------------------------------------------------------------------------------------------
def test_tap_energy_calibration_swings_the_hanging_pendulum_by_the_angle():
    p = Params()
    for deg in (5.0, 14.0, -14.0):
        theta = math.radians(deg)
        w = tap_velocity(theta, p)
        assert math.copysign(1, w) == math.copysign(1, theta)
        assert w == pytest.approx(float(pendulum_rate(p)) * theta, rel=0.01)  # small angle
        tr = simulate("lab", zero(), [0.0, 0.0, math.pi, w], 2.0, p)
        swing = np.max(np.sign(theta) * (tr.z[:, 2] - math.pi))
        assert swing == pytest.approx(abs(theta), rel=0.06)  # the free cart takes ~5 %


def test_a_taps_swing_back_is_the_other_sides_deflection_after_the_peak():
    t = np.arange(300) * 0.01
    alpha = 0.2 * np.sin(2 * np.pi * t) * np.exp(-t)      # out to +0.16, back to -0.10
    back = swing_back(alpha, 0, 300, 1.0, peak_len=50)
    assert back == pytest.approx(-alpha[25:].min()) and 0.05 < back < 0.17
    assert swing_back(alpha, 0, 300, -1.0, peak_len=50) == pytest.approx(
        alpha[np.argmin(alpha[:50]):].max())                # a cw tap: back is positive
    assert swing_back(np.abs(alpha), 0, 300, 1.0, 50) == 0.0   # never to the other side
    assert math.isnan(swing_back(alpha, 300, 300, 1.0, 50))


def test_taps_in_the_lab_push_in_the_requested_direction(K, ideal):
    for text in ("1:+14deg", "1:-14deg"):
        (tap,) = parse_taps(text)
        res = run_lab(K, ideal.replace(protocol={"taps": (tap,)}), z0=np.zeros((RUNS, 4)))
        kick = tap_velocity(tap.angle, Params())
        assert res.kicks == (kick,) and np.sign(kick) == np.sign(tap.angle)
        k = round(tap.time / ideal.period)
        assert np.all(res.z[:, :k] == 0.0)  # at rest upright until the tap
        np.testing.assert_allclose(res.z[:, k, 3], kick)  # applied just before sample k
        # the log marks that sample 3, a simulated tap (identify starts a segment there)
        assert np.flatnonzero(res.log(0).extra["mark"]).tolist() == [k]
        assert res.log(0).extra["mark"][k] == 3.0
        assert np.all(np.sign(res.z[:, k + 1: k + 4, 2]) == np.sign(tap.angle))
        m = res.metrics[0]
        assert m.survived and m.tap_peaks[0] > 0  # signed: in the tap's direction
        assert 0 < m.tap_recoveries[0] < 2.0
        assert m.tap_swing_backs[0] >= 0.0      # the LQR's swing to the other side
    # the same push from either side: the lab LQR is symmetric
    assert m.tap_peaks[0] == pytest.approx(
        run_lab(K, ideal.replace(protocol={"taps": parse_taps("1:+14deg")}),
                z0=np.zeros((RUNS, 4))).metrics[0].tap_peaks[0], rel=1e-9)


def test_closed_loop_tap_calibration_deflects_by_the_angle(K, ideal):
    for deg in (1.0, -1.0):
        taps = (Tap(1.0, math.radians(deg)),)
        cfg = ideal.replace(protocol={"taps": taps, "tap_calibration": "closed-loop"})
        res = run_lab(K, cfg, z0=np.zeros((RUNS, 4)))
        assert np.sign(res.kicks[0]) == np.sign(deg)
        # the ideal lab from rest is the calibration's simulation: the peak is the angle
        assert res.metrics[0].tap_peaks[0] == pytest.approx(math.radians(abs(deg)), rel=1e-3)
        assert abs(res.kicks[0]) > abs(tap_velocity(math.radians(deg), Params()))
    cfg = cfg.replace(protocol={"taps": (Tap(1.0, math.radians(1.0)),)})
    with pytest.raises(PendulabError, match="without any tap"):  # +2 V tips it over to +
        tap_velocities(cfg, Params(), constant(2.0))


# -- seeds, initial states, parameter draws --------------------------------------------------------
def test_runs_are_reproducible_per_seed_and_differ_across_seeds(K, quanser_lqr):
    cfg = quanser_lqr.config
    again = run_lab(K, cfg)
    np.testing.assert_array_equal(again.z, quanser_lqr.z)
    other = run_lab(K, cfg.replace(protocol={"seed": 1}))
    assert not np.allclose(other.z0, quanser_lqr.z0)
    assert len({tuple(z) for z in quanser_lqr.z0}) == len(quanser_lqr.metrics)  # per run
    noisy = cfg.replace(sensors={"alpha_noise": 2e-3})
    z0 = np.tile(quanser_lqr.z0[0], (cfg.protocol.runs, 1))
    a, b = run_lab(K, noisy, z0=z0), run_lab(K, noisy, z0=z0)
    np.testing.assert_array_equal(a.y, b.y)
    assert not np.allclose(a.y[0], a.y[1])  # same start, each run its own noise
    c = run_lab(K, noisy.replace(protocol={"seed": 7}), z0=z0)
    assert not np.allclose(a.y[0], c.y[0])


def test_initial_states_of_both_starts():
    cfg = preset("quanser-ip02").replace(protocol={"runs": 40})
    z = initial_states(cfg)
    pr = cfg.protocol
    assert np.all(np.abs(z[:, 0]) <= pr.initial_box[0]) and np.all(z[:, 1] == 0)
    np.testing.assert_allclose(np.abs(z[:, 2]), pr.engage_angle)
    assert np.all(np.sign(z[:, 3]) == -np.sign(z[:, 2]))  # still moving toward upright
    assert np.all(np.abs(z[:, 3]) <= 1.5 * pr.raise_speed)
    assert len(set(np.sign(z[:, 2]))) == 2  # raised from both sides
    near = initial_states(cfg.replace(protocol={"start": "near-upright"}))
    assert np.all(np.abs(near) <= np.asarray(pr.initial_box))
    np.testing.assert_array_equal(initial_states(cfg)[:5],
                                  initial_states(cfg.replace(protocol={"runs": 5})))


def test_true_parameters_offsets_and_spreads():
    cfg = preset("quanser-ip02").replace(
        protocol={"runs": 50}, plant={"param_offset": {"B_c": 0.2}, "param_spread": {"K_m": 0.1}})
    p = true_params(cfg)
    nom = Params()
    np.testing.assert_allclose(p.B_c, 1.2 * nom.B_c)
    ratio = np.asarray(p.K_m) / nom.K_m
    assert np.all(np.abs(ratio - 1) <= 0.1) and np.std(ratio) > 0.02
    np.testing.assert_array_equal(p.m_c, nom.m_c)


# -- presets and TOML ------------------------------------------------------------------------------
def test_presets_and_toml_round_trip(tmp_path):
    assert preset("quanser-ip02") == LabConfig()  # the shipped file is the documented default
    cfg = preset("ideal").replace(
        protocol={"taps": parse_taps("10:+14deg,20:-0.1rad"), "runs": 2},
        plant={"param_offset": {"B_c": -0.3}, "param_spread": {"K_m": 0.05}})
    path = tmp_path / "my-lab.toml"
    cfg.to_toml(path)
    assert load_config(path) == cfg
    assert load_config(str(path)).protocol.taps[0].angle == pytest.approx(math.radians(14))
    partial = tmp_path / "partial.toml"
    partial.write_text('base = "ideal"\n[loop]\ndelay = 3\n')
    got = load_config(partial)
    assert got.loop.delay == 3 and got.plant.h == 0.01 and got.sensors.velocity == "exact"
    partial.write_text("[loop]\ndelay = 3\n")  # no base: quanser-ip02
    assert load_config(partial) == LabConfig().replace(loop={"delay": 3})


@pytest.mark.parametrize(("toml", "words"), [
    ("[loop]\ndelay = -1\n", ["[loop]: delay = -1 is out of range", "[0, 1000]"]),
    ("[loop]\ndelay = 1.5\n", ["[loop]: delay = 1.5 is out of range", "an integer"]),
    ("[loop]\nrate = 2000.0\n", ["[loop]: rate = 2000 is out of range", "1000"]),
    ("[loop]\nrate = 300.0\n", ["[loop]: rate = 300 is out of range",
                                  "whole number of plant steps"]),
    ("[sensors]\nvelocity = \"magic\"\n", ["[sensors]: velocity = 'magic'", "filter"]),
    ("[sensors]\nfilter_cutoff_hz = 400.0\n", ["[sensors]: filter_cutoff_hz = 400",
                                               "Nyquist"]),
    ("[actuator]\ndac_resolution = 20.0\n", ["[actuator]: dac_resolution = 20", "[0, 10] V"]),
    ("[safety]\nx_limit = 0.5\n", ["[safety]: x_limit = 0.5", "track_limit"]),
    ("[safety]\nwatchdog = 1\n", ["[safety]: watchdog = 1", "true or false"]),
    ("[protocol]\ntaps = [\"10:+14\"]\n", ["[protocol]: taps[0] = '10:+14'",
                                          "TIME:ANGLEdeg"]),
    ("[protocol]\ntaps = \"10:+14deg\"\n", ["[protocol]: taps = '10:+14deg'", "a list"]),
    ("[protocol]\ntaps = [\"50:+14deg\"]\n", ["[protocol]: taps[0].time = 50",
                                              "within the run"]),
    ("[protocol]\ntaps = [\"5:0deg\"]\n", ["[protocol]: taps[0].angle = 0", "nonzero"]),
    ("[protocol]\nduration = 40.001\n", ["[protocol]: duration = 40.001", "multiple of"]),
    ("[protocol]\nstart = \"near-upright\"\ninitial_box = [0.02, 0.01, 0.3, 0.05]\n",
     ["[protocol]: initial_box[2] = 0.3", "engage_angle"]),
    ("[protocol]\ninitial_box = [0.02, 0.01]\n", ["[protocol]: initial_box", "4 half-widths"]),
    ("[protocol]\nruns = 0\n", ["[protocol]: runs = 0 is out of range", "[1, 10000]"]),
    ("[plant]\nparam_offset = { Q = 0.1 }\n", ["[plant] param_offset: unknown key Q", "B_c"]),
    ("[plant]\nparam_spread = { B_c = 0.6 }\nparam_offset = { B_c = -0.5 }\n",
     ["[plant]: param_offset.B_c = -0.5", "negative"]),
    ("[plant]\nmodel = \"moon\"\n", ["[plant]: model = 'moon'", "lab"]),
    ("[plant]\nwobble = 1\n", ["[plant]: unknown key wobble"]),
    ("[loop]\n[wobble]\n", ["unknown key wobble: allowed name, description, base, plant"]),
    ("loop = 3\n", ["[loop] = 3 is out of range: allowed a table"]),
    ("name = 3\n", ["name = 3 is out of range: allowed a string"]),
    ("base = \"moon\"\n", ["base = 'moon' is out of range", "ideal"]),
    ("[loop\n", ["invalid TOML"]),
])
def test_bad_fields_give_one_line_errors(tmp_path, toml, words):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(PendulabError) as err:
        load_config(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    for w in words:
        assert w in msg, msg


def test_unknown_preset():
    with pytest.raises(PendulabError, match=r"^load_config: preset = 'lab9' is out of range: "
                       r"allowed one of ideal, quanser-ip02, unknown:SEED \(a hidden rig\) "
                       r"or a TOML file$"):
        load_config("lab9")
    with pytest.raises(PendulabError, match=r"^preset: name = 'lab9' is out of range"):
        preset("lab9")
    with pytest.raises(PendulabError, match=r"^LabConfig \[loop\]: delay = -2 is out of range"):
        LabConfig().replace(loop={"delay": -2})
    with pytest.raises(PendulabError, match=r"^LabConfig: unknown key wobble"):
        LabConfig().replace(wobble={})
    with pytest.raises(PendulabError, match=r"^virtual lab \[plant\]: friction_smoothing = "
                       r"1e-05 is out of range: allowed >= "):
        run_lab(zero(), LabConfig().replace(plant={"coulomb_friction": 5.0,
                                                   "friction_smoothing": 1e-5}))


# -- realism check ---------------------------------------------------------------------------------
def test_lab_lqr_survives_the_quanser_preset_but_chatters(quanser_lqr, K):
    res = quanser_lqr
    assert res.survived == 5 and res.config.protocol.duration == 40.0
    ideal = run_lab(K, preset("ideal"), z0=res.z0)
    tv_rig = np.median([m.voltage_tv_per_s for m in res.metrics])
    tv_ideal = np.median([m.voltage_tv_per_s for m in ideal.metrics])
    assert tv_rig > 50 * tv_ideal  # filter + quantization + 500 Hz: the motor chatters
    assert max(m.rms_x for m in res.metrics) < 0.01


# -- sweeps, reports and the command ---------------------------------------------------------------
def test_sweep_and_report_files(K, ideal, tmp_path):
    result = sweep({"lqr": K, "zero": zero()}, ideal, "friction", [0.0, 0.5])
    assert result.survived == {"lqr": (RUNS, RUNS), "zero": (0, 0)}
    assert result.interval("zero")[0, 0] == 0.0
    paths = write_sweep(result, tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "sweep-friction.csv")))
    assert len(rows) == 4 and rows[0]["survived"] == str(RUNS)
    assert paths[1].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(PendulabError, match=r"^--sweep: knob = 'wobble' is out of range"):
        sweep({"lqr": K}, ideal, "wobble", [1.0])
    with pytest.raises(PendulabError, match=r"^--sweep delay=1.5: delay = 1.5 is out of range"):
        sweep({"lqr": K}, ideal, "delay", [1.5])
    with pytest.raises(PendulabError, match=r"^--sweep friction=-1 \[plant\]: "
                       r"coulomb_friction = -1 is out of range"):
        sweep({"lqr": K}, ideal, "friction", [-1.0])
    with pytest.raises(PendulabError, match=r"^--sweep delay: 10000 values is out of range: "
                       r"allowed at most 100"):       # issue 26, item 8: before any run
        sweep({"lqr": K}, ideal, "delay", list(range(10_000)))
    results = run_protocol({"lqr": K, "zero": zero()}, ideal)
    written = write_report(results, tmp_path / "rep", plots=False)
    assert {p.name for p in written} >= {"summary.csv", "summary.md", "config.toml"}
    assert load_config(tmp_path / "rep" / "config.toml") == ideal


@pytest.mark.slow
def test_cli_end_to_end(tmp_path, capsys, K):
    pol = tmp_path / "lab-lqr.json"
    K.save(pol)
    out = tmp_path / "lab"
    code = main(["lab", "--policy", str(pol), "--policy", "zero", "--preset", "ideal",
                 "--runs", str(RUNS), "--duration", str(DURATION), "--taps", "2:+5deg",
                 "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "lab-lqr" in captured.out and "survived 3/3" in captured.out
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert len(rows) == 2 * RUNS
    assert {r["survived"] for r in rows if r["controller"] == "zero"} == {"0"}
    assert {r["reason"] for r in rows if r["controller"] == "zero"} == {"watchdog alpha"}
    assert "tap1_recovery" in rows[0]
    # the run CSVs are pendulab.log/1 logs: measured signals, V, the estimates, V_cmd and
    # the true state, read back exactly by read_log
    run1 = read_log(out / "lab-lqr" / "run-1.csv")
    header = next(ln for ln in open(out / "lab-lqr" / "run-1.csv") if not ln.startswith("#"))
    assert header.strip() == ",".join(RUN_COLUMNS)
    # times as k / rate: "0.07", never "0.07000000000000001"
    times = [ln.split(",", 1)[0] for ln in open(out / "lab-lqr" / "run-1.csv")
             if not ln.startswith("#")][1:]
    assert max(map(len, times)) <= 4 and times[7] == "0.07"
    assert len(run1.t) == round(DURATION * 100) and run1.rate_hz == 100.0
    assert run1.mounting == "upright" and "controller lab-lqr, run 1 of 3" in run1.meta["notes"]
    assert set(run1.extra) == set(RUN_COLUMNS[6:])
    assert len(read_log(out / "zero" / "run-1.csv").t) < len(run1.t)
    for name in ("lab-lqr/runs.png", "lab-lqr/overlay.png", "zero/runs.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| lab-lqr | 3/3 |" in (out / "summary.md").read_text()
    code = main(["lab", "--policy", str(pol), "--preset", "ideal", "--runs", str(RUNS),
                 "--duration", str(DURATION), "--sweep", "delay=0,2", "--no-plots",
                 "--out", str(tmp_path / "sw")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "delay -> survived 0: 3/3, 2: 3/3" in captured.out
    assert (tmp_path / "sw" / "sweep-delay.csv").exists()


@pytest.mark.parametrize(("argv", "words"), [
    (["--delay", "-1"], ["error: --delay = -1 is out of range", "[0, 1000]"]),
    (["--preset", "nowhere"], ["error: --preset = 'nowhere' is out of range"]),
    (["--rate", "2000"], ["error: --rate = 2000 is out of range", "1000"]),
    (["--taps", "10:+14"], ["error: --taps = '10:+14' is out of range", "TIME:ANGLEdeg"]),
    (["--taps", "50:+14deg"], ["error: --taps[0].time = 50 is out of range", "within"]),
    (["--duration", "0"], ["error: --duration = 0 is out of range", "(0, 3600] s"]),
    (["--sweep", "delay"], ["error: --sweep = 'delay' is out of range", "KNOB=V1,V2"]),
    (["--sweep", "delay=1,x"], ["error: --sweep delay = '1,x' is out of range"]),
    (["--sweep", "delay="], ["error: --sweep delay = '' is out of range", "one or more"]),
    (["--sweep", "wobble=1,2"], ["--sweep: knob = 'wobble' is out of range"]),
    (["--runs", "0"], ["error: --runs = 0 is out of range", "[1, 10000]"]),
    (["--tap-calibration", "push"], ["error: --tap-calibration = 'push'", "energy"]),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, words):
    code = main(["lab", "--policy", "lqr", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("pendulab: error: ")
    for w in words:
        assert w in err, err
    assert not (tmp_path / "o").exists()


def test_cli_needs_a_policy(capsys):
    assert main(["lab", "--preset", "ideal"]) == 2
    assert "--policy" in capsys.readouterr().err
