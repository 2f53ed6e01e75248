"""System identification (pendulab.sysid, ``pendulab identify``): the fit recovers a known
plant from clean logs to 1e-6, finds the structural ties K_t/R_m and K_g/r_mp from the
sensitivity matrix, writes usable outputs, and refuses bad input in one line.

The statistical check (95 % intervals covering the truth in >= 90 % of 20 noisy
virtual-lab repetitions) takes minutes and lives in ``benchmarks/bench_sysid.py``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params, read_toml_params
from pendulab.runlog import RunLog, read_log, write_log
from pendulab.sysid.problem import applied, build_problem, jacobian_blocks, predict, residuals
from pendulab.sysid.run import identify

RATE = 250.0
TRUTH = Params(B_c=5.4 * 1.3, B_p=0.0024 * 0.6, J_m=3.9e-7 * 1.2)


def _hanging_log(seed: int, seconds: float = 6.0) -> RunLog:
    """A clean hanging run of the lab model with TRUTH: a sum of sines on the motor."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * RATE)) / RATE
    f, ph = rng.uniform(0.4, 4.0, 3), rng.uniform(0, 2 * math.pi, 3)
    V = sum(a * np.sin(2 * math.pi * fi * t + p)
            for a, fi, p in zip((1.5, 1.0, 0.5), f, ph, strict=True))
    meta = {"rate_hz": RATE, "mounting": "hanging"}
    blank = RunLog(t, 0 * t, 0 * t, V, meta=meta, source=f"log{seed}")
    z0 = np.array([0.0, 0.0, math.pi + rng.uniform(-0.4, 0.4), 0.0])
    pos = predict(build_problem([blank], (), TRUTH, segment=seconds), np.zeros(0), z0[None])[0]
    return RunLog(t, pos[:, 0], pos[:, 1], V, meta=meta, source=f"log{seed}")


@pytest.fixture(scope="module")
def logs():
    return [_hanging_log(1), _hanging_log(2)]


@pytest.fixture(scope="module")
def fit_all(logs):
    return identify(logs, "all", bootstrap=2, validation=[_hanging_log(3)])


def test_the_jacobian_is_the_derivative_of_the_residuals(logs):
    prob = build_problem(logs[:1], ("B_c", "l_p"), segment=2.0)
    phi, z0 = np.array([0.1, -0.05]), prob.z0 + 0.01
    j_phi, j_z = jacobian_blocks(prob, phi, z0)
    eps = 1e-6
    for i in range(2):
        d = np.eye(2)[i] * eps
        fd = (residuals(prob, phi + d, z0) - residuals(prob, phi - d, z0)) / (2 * eps)
        assert np.allclose(j_phi[..., i], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    dz = np.zeros_like(z0)
    dz[:, 3] = eps
    fd = (residuals(prob, phi, z0 + dz) - residuals(prob, phi, z0 - dz)) / (2 * eps)
    assert np.allclose(j_z[..., 3], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_clean_logs_give_back_the_true_plant_to_1e_6(fit_all):
    assert fit_all.converged
    assert set(fit_all.names) >= {"B_c", "B_p", "J_m"}
    for name, value in zip(fit_all.names, fit_all.value, strict=True):
        truth = getattr(TRUTH, name)
        assert abs(value - truth) <= 1e-6 * truth, name


@pytest.mark.slow
def test_the_structural_ties_are_found_not_assumed(fit_all):
    an = fit_all.analysis
    assert an.rank == 6 and len(an.names) == 12
    assert an.singular_values[5] > 1e-4 > 1e-9 > an.singular_values[6]
    ties = {frozenset((a, b)): k for a, b, k in an.ties}
    assert ties[frozenset(("K_t", "R_m"))] == pytest.approx(-1.0, abs=1e-6)
    assert ties[frozenset(("K_g", "r_mp"))] == pytest.approx(-1.0, abs=1e-6)
    # R_m is fitted and estimates R_m / K_t: K_t looks exactly like 1 / R_m
    assert fit_all.selection.absorbed["K_t"] == {"R_m": pytest.approx(-1.0, abs=1e-6)}
    assert "K_t" not in fit_all.names and "r_mp" not in fit_all.names
    combos = {n: (text, exact) for n, text, exact in fit_all.combinations()}
    assert "/ K_t" in combos["R_m"][0] and combos["R_m"][1]


@pytest.mark.slow
def test_the_bootstrap_and_validation_are_reported(fit_all):
    assert fit_all.bootstrap_runs == 2 and np.all(np.isfinite(fit_all.bootstrap_sigma))
    (row,) = fit_all.validation
    assert row["nrmse_x_fitted"] < 1e-6 < row["nrmse_x_nominal"]
    assert row["nrmse_alpha_fitted"] < 1e-6 < row["nrmse_alpha_nominal"]


@pytest.mark.slow
def test_identify_writes_params_usable_by_every_command(logs, tmp_path, capsys):
    paths = [str(write_log(log, tmp_path / f"{log.source}.csv")) for log in logs]
    args = [a for p in paths for a in ("--log", p)]
    code = main(["identify", *args, "--fit", "all",
                 "--bootstrap", "0", "--no-progress", "--out", str(tmp_path / "fit")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "B_c   = 7.02" in out and "identifies" in out
    fitted, given = read_toml_params(tmp_path / "fit" / "params.toml")
    assert given == frozenset(NAMES)
    assert fitted.B_c == pytest.approx(TRUTH.B_c, rel=1e-6)
    doc = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert doc["format"] == "pendulab.fit/1" and doc["converged"]
    ties = {frozenset((t["a"], t["b"])): t["combination"]
            for t in doc["identifiability"]["ties"]}
    assert ties[frozenset(("K_t", "R_m"))] in ("K_t / R_m", "R_m / K_t")
    assert ties[frozenset(("K_g", "r_mp"))] in ("K_g / r_mp", "r_mp / K_g")
    for name in ("fit.md", "fit-0.png", "fit-1.png", "residuals.png", "correlation.png"):
        assert (tmp_path / "fit" / name).stat().st_size > 0
    # the fitted plant drives the other commands
    code = main(["lqr", "--params", str(tmp_path / "fit" / "params.toml"),
                 "--out", str(tmp_path / "lqr.json")])
    assert code == 0


@pytest.mark.slow
def test_a_fit_that_does_not_converge_exits_3_without_params(logs, tmp_path, capsys):
    path = write_log(logs[0], tmp_path / "a.csv")
    out = tmp_path / "fit"
    out.mkdir()
    (out / "params.toml").write_text("[params]\nB_c = 1.0\n")  # a stale earlier fit
    code = main(["identify", "--log", str(path), "--fit", "all", "--max-iterations", "1",
                 "--bootstrap", "0", "--no-plots", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 3
    assert "did not converge" in err and "no params.toml" in err
    assert not (out / "params.toml").exists()
    assert json.loads((out / "fit.json").read_text())["converged"] is False


@pytest.mark.parametrize("args, message", [
    (["--fit", "B_x"], "--fit = 'B_x' is out of range"),
    (["--fix", "m_q"], "--fix = 'm_q' is out of range"),
    (["--fit", "B_c", "--fix", "B_c"], "leave no parameter to fit"),
    (["--segment", "0.001"], "--segment = 0.001 is out of range"),
    # issue 26, items 3-5: no traceback, and refused before the fit
    (["--segment", "nan"], "--segment = nan is out of range"),
    (["--segment", "inf"], "--segment = inf is out of range"),
    (["--segment", "1e300"], "--segment = 1e+300 is out of range"),
    (["--bootstrap", "2", "--seed", "-1"], "--seed = -1 is out of range"),
    (["--bootstrap", "1000000000"], "--bootstrap = 1000000000 is out of range: allowed an "
                                    "integer in [0, 1000]"),
    (["--bootstrap", "-1"], "--bootstrap = -1 is out of range"),
    (["--bootstrap", "1"], "--bootstrap = 1 is out of range: allowed 0 (none) or >= 2"),
    (["--max-iterations", "0"], "--max-iterations = 0 is out of range"),
    (["--model", "nope"], "model"),
    (["--model", "lti"], "cannot predict a hanging run"),
])
def test_bad_options_are_one_line_errors(logs, tmp_path, capsys, args, message):
    path = write_log(logs[0], tmp_path / "a.csv")
    code = main(["identify", "--log", str(path), *args, "--out", str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_a_parameter_without_information_is_one_line_without_a_numpy_warning(
        logs, tmp_path, capsys):
    path = write_log(logs[0], tmp_path / "a.csv")       # two-sample segments: no information
    code = main(["identify", "--log", str(path), "--segment", "0.008", "--out",
                 str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert code == 2 and "RuntimeWarning" not in err and "overflow" not in err, err
    assert err.strip().splitlines()[-1].endswith("is inf: the fit is not usable (a parameter "
                                                 "without information: fix it with --fix)")


def test_bad_inputs_are_one_line_errors(logs, tmp_path, capsys):
    a = write_log(logs[0], tmp_path / "a.csv")
    other = RunLog(logs[0].t * 2, logs[0].x, logs[0].alpha, logs[0].V,
                   meta={"rate_hz": RATE / 2, "mounting": "hanging"})
    b = write_log(other, tmp_path / "b.csv")
    zero = tmp_path / "zero.toml"
    zero.write_text("[params]\nJ_m = 0.0\n")
    (tmp_path / "file").write_text("")
    cases = [
        (["--log", str(a), "--log", str(b)], "different sample rates"),
        (["--log", str(a), "--fit", "J_m", "--params", str(zero)], "J_m = 0 is out of range"),
        (["--log", str(a), "--out", str(tmp_path / "file")], "is not a folder"),
        (["--log", str(tmp_path / "missing.csv")], "not found"),
        ([], "--log: give at least one"),
    ]
    for args, message in cases:
        code = main(["identify", *args])
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_a_fit_too_large_for_the_memory_is_refused_before_it_starts(logs, tmp_path, capsys,
                                                                    monkeypatch):
    path = write_log(logs[0], tmp_path / "a.csv")
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(2**20))  # a machine with 1 MiB free
    code = main(["identify", "--log", str(path), "--no-progress", "--out",
                 str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert code == 2 and "needs about" in err and "fit fewer or shorter logs" in err, err
    assert not (tmp_path / "f").exists()


def test_a_logged_voltage_delay_moves_the_voltage_to_where_it_acted(tmp_path):
    t = np.arange(6) / RATE
    log = RunLog(t, t * 1.0, t * 2.0, np.arange(6.0),
                 meta={"rate_hz": RATE, "voltage_delay": 2}, source="d")
    back = read_log(write_log(log, tmp_path / "d.csv"))
    assert back.voltage_delay == 2
    shifted = applied(back)
    assert np.array_equal(shifted.t, t[2:]) and np.array_equal(shifted.x, t[2:])
    assert np.array_equal(shifted.V, [0.0, 1.0, 2.0, 3.0])  # row k was driven by V[k - 2]
    (tmp_path / "bad.csv").write_text("# voltage_delay: 1.5\nt,x,alpha,V\n0,0,0,0\n1,0,0,0\n")
    with pytest.raises(PendulabError, match=r"voltage_delay = '1\.5' is out of range"):
        read_log(tmp_path / "bad.csv")


@pytest.mark.slow
def test_coulomb_friction_is_fitted_beside_the_table(tmp_path, capsys):
    """A rig with Coulomb friction (the fit's own law): F_c, B_c and K_t come back, the
    friction is reported as an effect (fit.json, params.toml's comment), not a parameter;
    and the Jacobian column of F_c is the derivative of the residuals."""
    from pendulab.sysid.problem import build_problem, jacobian_blocks, residuals
    from pendulab.sysid.report import fit_document, params_toml
    from pendulab.sysid.run import identify
    from pendulab.virtual_lab import load_config
    from pendulab.virtual_lab.excite import run_experiment

    cfg = load_config("quanser-ip02").replace(plant={
        "coulomb_friction": 0.8, "friction_smoothing": 0.005,
        "param_offset": {"B_c": 0.2, "K_t": -0.05}})
    _, logs = run_experiment("chirp", cfg, mounting="hanging", runs=1, seed=1, duration=10.0)
    prob = build_problem(logs, ["B_c", "F_c"])
    assert prob.static.friction and prob.extras == {"F_c": 0.3}
    phi, z0 = np.array([0.05, 0.4]), prob.z0
    j_phi, _ = jacobian_blocks(prob, phi, z0)
    step = np.array([0.0, 1e-6])
    num = (residuals(prob, phi + step, z0) - residuals(prob, phi - step, z0)) / 2e-6
    np.testing.assert_allclose(j_phi[..., 1], num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    res = identify(logs, ["B_c", "K_t", "F_c"])
    assert res.converged
    want = {"B_c": 5.4 * 1.2, "K_t": 7.67e-3 * 0.95, "F_c": 0.8}
    for name, value in want.items():
        assert res.get(name) == pytest.approx(value, rel=1e-3), name
    doc = fit_document(res)
    assert doc["effects"]["F_c"]["fitted"] and doc["fitted"]["F_c"]["unit"] == "N"
    # the cluster-robust correlation, for the commissioning's joint draws: the robust
    # standard errors' matrix, symmetric with a unit diagonal
    corr = doc["correlation_robust"]
    assert corr["names"] == list(res.names)
    C = np.array(corr["matrix"])
    assert np.allclose(C, C.T) and np.allclose(np.diag(C), 1.0)
    s = res.sigma_robust
    assert np.allclose(C * np.outer(s, s), res.cov_robust)
    assert "F_c" not in params_toml(res).split("[params]")[1]
    # a fit without friction on these logs explains them worse
    plain = identify(logs, ["B_c", "K_t"])
    assert plain.residuals[0].rms > 10 * res.residuals[0].rms


def test_adequacy_widens_by_the_ar1_factor_and_warns():
    from pendulab.sysid.adequacy import FAR_NRMSE, judge
    from pendulab.sysid.run import ChannelStats

    white = [ChannelStats("a", "x", 1e-5, 1e-3, 0.02), ChannelStats("a", "alpha", 1e-4, 2e-3,
                                                                     0.1)]
    ok = judge(white, [{"nrmse_x_fitted": 1e-3, "nrmse_alpha_fitted": 2e-3}])
    assert ok.adequate and ok.inflation == pytest.approx(np.sqrt(1.1 / 0.9))
    red = [*white, ChannelStats("b", "x", 1e-3, 0.2, 0.99)]
    bad = judge(red, [{"nrmse_x_fitted": 0.4, "nrmse_alpha_fitted": 0.01}])
    assert bad.inflation == pytest.approx(np.sqrt(1.99 / 0.01) * 0.4 / 0.2)
    assert len(bad.warnings) == 2 and "x of b" in bad.warnings[0]
    assert f"above {FAR_NRMSE:g}" in bad.warnings[1]


@pytest.mark.slow
def test_a_rig_the_model_does_not_explain_is_not_fitted_silently():
    """The amplifier 40 % low, strong stiction and a dead zone: the fit warns, and its
    widened intervals are many times the Fisher ones."""
    from pendulab.errors import PendulabWarning
    from pendulab.sysid.run import identify
    from pendulab.virtual_lab import load_config
    from pendulab.virtual_lab.excite import run_experiment

    cfg = load_config("quanser-ip02").replace(
        plant={"coulomb_friction": 1.0, "friction_smoothing": 0.005},
        effects={"amplifier_gain": 0.6, "stiction": 3.0, "dead_zone": 0.3})
    _, logs = run_experiment("chirp", cfg, mounting="hanging", runs=2, seed=1, duration=8.0,
                             amplitude=0.1)
    with pytest.warns(PendulabWarning, match="the residuals are not white"):
        res = identify(logs[:1], ["B_c", "K_t", "F_c"], validation=logs[1:])
    assert not res.adequacy.adequate and res.adequacy.inflation > 5
    assert any("validation log" in w for w in res.adequacy.warnings)
    np.testing.assert_allclose(res.sigma_widened, res.sigma * res.adequacy.inflation)
    # the cluster-robust intervals: wider than Fisher's where the errors are correlated
    assert np.all(res.sigma_robust > res.sigma)
    np.testing.assert_allclose(np.log(res.interval_robust[:, 1] / res.value),
                               1.959963984540054 * res.sigma_robust)
    # a smaller chirp barely moves the cart: B_c runs off to 0, said in one line
    _, small = run_experiment("chirp", cfg, mounting="hanging", runs=1, seed=1, duration=8.0)
    with pytest.raises(PendulabError, match=r"^identify: B_c ran off toward 0 .* the model "
                       r"does not explain the logs"):
        identify(small, ["B_c", "K_t", "F_c"])
