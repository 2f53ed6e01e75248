"""Linear stability margins (pendulab.robustness.loop / margins): textbook guarantees,
closed forms, eigenvalue checks, the virtual lab's delay at which the loop goes unstable,
ReLU-kink detection and the command line."""

from __future__ import annotations

import csv
import json
import math
import warnings

import numpy as np
import pytest

from pendulab import lqr
from pendulab.cli import main
from pendulab.controllers import linear_as_mlp, random_mlp
from pendulab.errors import PendulabError, PendulabWarning
from pendulab.robustness.loop import (
    Loop,
    continuous_loop,
    discrete_loop,
    integrator_map,
    linearize_policy,
)
from pendulab.robustness.margins import boundary_distance, margins
from pendulab.robustness.margins_study import controller_margins


@pytest.fixture(scope="module")
def lqr_lab():
    return lqr.design("lab")


@pytest.mark.parametrize("model,Q,R", [("lab", (35, 0.1, 350, 0.1), 0.02),
                                       ("lti", (1, 1, 10, 1), 1.0),
                                       ("lab", (100, 1, 1000, 1), 0.001)])
def test_lqr_guarantee_continuous(model, Q, R):
    """LQR state feedback: gain margin at least [1/2, inf), phase margin at least 60 deg
    (Kalman's return difference |1 + L| >= 1), on any weights; every check passes."""
    pol = lqr.design(model, None, Q, R)
    lin = linearize_policy(pol, name="lqr")
    m = margins(continuous_loop(model, None, lin.K))
    assert m.stable and m.k_low <= 0.5 and m.k_high == math.inf
    assert m.pm_deg >= 60.0
    loop = continuous_loop(model, None, lin.K)      # Kalman: |1 + L(jw)| >= 1
    assert np.min(np.abs(1 + loop.response(np.geomspace(1e-3, 1e4, 3000)))) >= 1 - 1e-9
    assert all(m.checks.values()), m.checks
    # python-control's single gm is the *lower* factor here (open-loop unstable plant)
    assert m.control["gm"] == pytest.approx(m.k_low, rel=1e-6)


@pytest.mark.parametrize("rate,delay,velocity", [(100.0, 0, "exact"), (500.0, 1, "filter"),
                                                 (500.0, 2, "difference")])
def test_discrete_gain_margins_put_an_eigenvalue_on_the_unit_circle(lqr_lab, rate, delay,
                                                                    velocity):
    """At each reported discrete gain margin, A + k B C has an eigenvalue on |z| = 1 to
    1e-6, and the interval (k_low, k_high) is exactly the stable one (scan of k)."""
    from pendulab.virtual_lab.sensors import velocity_filter

    lin = linearize_policy(lqr_lab)
    cont = continuous_loop("lab", None, lin.K)
    T = 1 / rate
    loop = discrete_loop(cont.A, cont.B, lin.K, T, delay=delay, velocity=velocity,
                         filt=velocity_filter(2 * math.pi * 10, 0.9, T))
    m = margins(loop)
    for k in (m.k_low, m.k_high):
        ev = np.linalg.eigvals(loop.closed(k))
        assert np.min(np.abs(np.abs(ev) - 1.0)) <= 1e-6
        assert abs(boundary_distance(loop.closed(k), T)) <= 1e-6
    ks = np.geomspace(m.k_low / 3, m.k_high * 3, 400)
    stable = np.array([boundary_distance(loop.closed(k), T) < 0 for k in ks])
    assert np.array_equal(stable, (ks > m.k_low) & (ks < m.k_high))
    assert all(m.checks.values()), m.checks


@pytest.mark.slow
def test_delay_margin_matches_the_virtual_lab_ideal_preset(lqr_lab):
    """The discrete delay margin (100 Hz, the ideal preset) predicts the first delay (in
    samples) at which the virtual lab's upright stops being asymptotically stable, within
    one control period. 'Unstable' is a non-decaying oscillation: the +/-10 V saturation
    turns the linear instability into a limit cycle that the watchdog does not trip, so
    the test reads the record (|alpha| over the last second), not the survival."""
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.lab import run_lab

    cfg = load_config("ideal").replace("test", protocol={"duration": 6.0, "runs": 1})
    T = cfg.period
    lin = linearize_policy(lqr_lab)
    cont = continuous_loop("lab", None, lin.K)
    zoh = margins(discrete_loop(cont.A, cont.B, lin.K, T))
    phi = integrator_map("lab", None, T, cfg.plant.h, cfg.plant.integrator)
    own = margins(discrete_loop(cont.A, cont.B, lin.K, T, plant=phi))
    decays = {}
    for n in range(2, 6):
        run = run_lab(lqr_lab, cfg.replace("test", loop={"delay": n}))
        tail = np.abs(run.z[0, -round(1.0 / T):, 2]).max()
        decays[n] = tail < 1e-3
    first_unstable = min(n for n, ok in decays.items() if not ok)
    assert all(decays[n] for n in range(2, first_unstable))
    for m in (zoh, own):
        assert 0.0 <= first_unstable * T - m.delay_s <= T
        assert math.floor(m.delay_samples) + 1 == first_unstable


def test_closed_forms_continuous_first_order():
    """L = kappa / (s - a), a > 0: k_low = a / kappa, no upper margin; crossover
    w = sqrt(kappa^2 - a^2), PM = atan(w / a), delay tau = PM / w; disk at w = 0,
    alpha = 2 (kappa - a) / (kappa + a)."""
    a, kappa = 2.0, 5.0
    loop = Loop(np.array([[a]]), np.array([[1.0]]), np.array([[-kappa]]), None, "test")
    m = margins(loop)
    w = math.sqrt(kappa**2 - a**2)
    assert m.k_low == pytest.approx(a / kappa, rel=1e-9) and m.k_high == math.inf
    assert m.w_gc == pytest.approx(w, rel=1e-9)
    assert m.pm_deg == pytest.approx(math.degrees(math.atan(w / a)), rel=1e-9)
    assert m.delay_s == pytest.approx(math.atan(w / a) / w, rel=1e-9)
    assert m.disk_alpha == pytest.approx(2 * (kappa - a) / (kappa + a), rel=1e-6)
    assert all(m.checks.values()), m.checks


def test_closed_forms_third_order_upper_gain_margin():
    """L = kappa / (s + 1)^3: phase -180 deg at w = sqrt(3), |L| = kappa / 8 there, so
    k_high = 8 / kappa; stable open loop, k_low = 0."""
    kappa = 2.0
    A = np.array([[-1.0, 1, 0], [0, -1, 1], [0, 0, -1]])
    loop = Loop(A, np.array([[0], [0], [1.0]]), np.array([[-kappa, 0, 0]]), None, "test")
    m = margins(loop)
    assert m.k_low == 0.0
    assert m.k_high == pytest.approx(8 / kappa, rel=1e-9)
    assert m.w_high == pytest.approx(math.sqrt(3), rel=1e-9)
    assert all(m.checks.values()), m.checks


def test_closed_forms_discrete_first_order():
    """x_{k+1} = p x_k + V_k, V = -kappa x (p > 1): stable iff |p - k kappa| < 1, so
    k in ((p - 1)/kappa, (p + 1)/kappa) (at z = 1 and z = -1); crossover
    cos(theta) = (1 + p^2 - kappa^2) / (2 p), delay (arg L + pi) / theta samples; disk
    at z = -1, alpha = 2 (1 + p - kappa) / (1 + p + kappa)."""
    p, kappa, T = 1.2, 0.9, 0.01
    loop = Loop(np.array([[p]]), np.array([[1.0]]), np.array([[-kappa]]), T, "test")
    m = margins(loop)
    assert m.k_low == pytest.approx((p - 1) / kappa, rel=1e-9)
    assert m.k_high == pytest.approx((p + 1) / kappa, rel=1e-9)
    assert m.w_high == pytest.approx(math.pi / T)
    theta = math.acos((1 + p * p - kappa * kappa) / (2 * p))
    L = kappa / (np.exp(1j * theta) - p)
    lag = (np.angle(L) + math.pi) % (2 * math.pi)
    assert m.w_gc * T == pytest.approx(theta, rel=1e-9)
    assert m.delay_samples == pytest.approx(lag / theta, rel=1e-9)
    assert m.delay_s == pytest.approx(lag / theta * T, rel=1e-9)
    assert m.disk_alpha == pytest.approx(2 * (1 + p - kappa) / (1 + p + kappa), rel=1e-6)
    assert all(m.checks.values()), m.checks


def test_relu_kink_detected_and_one_sided_jacobians():
    """linear_as_mlp puts units exactly at 0 at the origin: flagged and warned; the AD
    Jacobian there is one-sided (ReLU'(0) = 0) while the mean of the one-sided ones is the
    network's real slope -K. A generic random network has no kink and its Jacobian
    matches central differences."""
    K = np.array([-41.8, -47.9, 190.4, 28.5])
    pol = linear_as_mlp(K, noise=0.0)
    with pytest.warns(PendulabWarning, match="ReLU kink"):
        lin = linearize_policy(pol, name="mlp")
    assert lin.kink and (0, 0) in lin.kink_units and (0, 1) in lin.kink_units
    np.testing.assert_allclose(lin.K_plus, -K, rtol=1e-9)
    np.testing.assert_allclose(lin.K_minus, -K, rtol=1e-9)
    np.testing.assert_allclose(lin.K, -K, rtol=1e-9)
    import jax

    pol2 = random_mlp(jax.random.PRNGKey(3), output_scale=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PendulabWarning)
        lin2 = linearize_policy(pol2)
    assert not lin2.kink and lin2.kink_spread == 0.0
    eps = 1e-6
    fd = [(pol2.scalar(eps * e) - pol2.scalar(-eps * e)) / (2 * eps) for e in np.eye(4)]
    np.testing.assert_allclose(lin2.K, fd, rtol=1e-6, atol=1e-9)


def test_saturated_origin_and_bad_arguments_are_one_line():
    from pendulab.controllers import constant

    with pytest.raises(PendulabError, match=r"V\(0\) = 12 V is saturated"):
        linearize_policy(constant(12.0))
    with pytest.raises(PendulabError, match="delay = -1 is out of range"):
        controller_margins({"lqr": lqr.design("lab")}, delay=-1)
    with pytest.raises(PendulabError, match="plant = 'rk9' is out of range"):
        controller_margins({"lqr": lqr.design("lab")}, discrete=True, plant="rk9")


@pytest.mark.parametrize("argv,words", [
    (["--delay", "-1"], "delay = -1 is out of range"),
    (["--delay", "101"], "delay = 101 is out of range: allowed an integer in [0, 100]"),
    (["--rate", "0", "--discrete"], "rate = 0 is out of range"),
    # issue 26, item 9: a period of 1e300 s overflowed the hold (LinAlgError traceback)
    (["--rate", "1e-300", "--discrete"], "rate = 1e-300 is out of range: allowed [1, 100000]"),
    (["--model", "nope"], "nope"),
    (["--preset", "nope"], "--preset = 'nope' is out of range"),
    (["--controller", "constant:12"], "saturated"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, words):
    code = main(["margins", "--controller", "lqr", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and words in err and "\n" not in err and "Traceback" not in err


def test_cli_writes_one_row_per_controller_and_variant(tmp_path, capsys, lqr_lab):
    pol = tmp_path / "lab.json"
    lqr.design("lti").save(pol)
    out = tmp_path / "m"
    code = main(["margins", "--controller", "lqr", "--controller", str(pol), "--discrete",
                 "--delay", "1", "--filter", "--preset", "quanser-ip02", "--out", str(out),
                 "--no-plots"])
    assert code == 0
    text = capsys.readouterr().out
    assert "discrete+delay1+filter" in text and "FAILED" not in text
    rows = list(csv.DictReader((out / "margins.csv").open()))
    assert [(r["controller"], r["variant"]) for r in rows] == [
        (c, v) for c in ("lqr", "lab") for v in ("continuous", "discrete",
                                                 "discrete+delay1+filter")]
    doc = json.loads((out / "margins.json").read_text())
    assert doc["rows"][0]["k_high"] == "inf" and doc["meta"]["rate_hz"] == 500.0
    assert float(rows[2]["T_s"]) == 0.002 and rows[2]["checks_failed"] == ""
    assert "| controller |" in (out / "margins.md").read_text()


def test_an_unstable_nominal_loop_is_a_row_not_a_crash(tmp_path, capsys):
    """The open loop (zero controller) has no margins: stable = false, margins NaN."""
    out = tmp_path / "m"
    assert main(["margins", "--controller", "zero", "--controller", "lqr", "--discrete",
                 "--out", str(out), "--no-plots"]) == 0
    rows = {(r["controller"], r["variant"]): r
            for r in csv.DictReader((out / "margins.csv").open())}
    zero_row = rows[("zero", "continuous")]
    assert zero_row["stable"].lower() == "false" and math.isnan(float(zero_row["pm_deg"]))
    assert rows[("lqr", "continuous")]["stable"].lower() == "true"
    capsys.readouterr()


@pytest.mark.slow
def test_an_output_path_that_is_a_file_or_in_use_is_one_line(tmp_path, capsys):
    from pendulab._internal.lock import RunLock

    busy = tmp_path / "busy"
    a_file = tmp_path / "f"
    a_file.write_text("")
    assert main(["margins", "--controller", "lqr", "--out", str(a_file)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and str(a_file) in err
    with RunLock(busy, "test"):          # in-process re-entrant; another process is refused
        import subprocess
        import sys
        done = subprocess.run([sys.executable, "-m", "pendulab", "margins", "--controller",
                               "lqr", "--out", str(busy), "--no-plots"],
                              capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "is using this folder" in done.stderr, done.stderr
    assert done.stderr.count("\n") == 1
