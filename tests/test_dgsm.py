"""DGSM (pendulab.sensitivity.dgsm): the estimator on functions with known indices, the closed-loop
derivatives against finite differences, SALib as the second method, rankings and ties,
the box and the CLI."""

from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pendulab import controllers, lqr
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.sensitivity import dgsm

ISHIGAMI_A, ISHIGAMI_B = 7.0, 0.1


def ishigami(X):
    x1, x2, x3 = X[..., 0], X[..., 1], X[..., 2]
    return (jnp.sin(x1) + ISHIGAMI_A * jnp.sin(x2) ** 2
            + ISHIGAMI_B * x3**4 * jnp.sin(x1))


def ishigami_total():
    """Analytic total indices of the Ishigami function on [-pi, pi]^3."""
    a, b = ISHIGAMI_A, ISHIGAMI_B
    v1 = 0.5 * (1 + b * np.pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = b**2 * np.pi**8 * (1 / 18 - 1 / 50)
    var = v1 + v2 + v13
    return np.array([(v1 + v13) / var, v2 / var, v13 / var])


@pytest.fixture(scope="module")
def lqr_policy():
    return lqr.design("lab")


def test_linear_function_bound_is_12_over_pi2_times_the_total_index():
    # Y = c . p, p_k ~ U[a_k, b_k]: nu_k = c_k^2, S_tot_k = c_k^2 w_k^2/12 / Var Y, so the
    # bound (w_k^2 nu_k / (pi^2 Var Y)) is exactly 12/pi^2 times the total index
    rng = np.random.default_rng(0)
    c = np.array([1.0, -2.0, 0.5, 0.0])
    w = np.array([1.0, 0.5, 2.0, 1.0])
    P = rng.uniform(0, 1, (20000, 4)) * w
    Y = (P @ c)[:, None]
    G = np.broadcast_to(c, (P.shape[0], 1, 4))
    res = dgsm.dgsm(Y, G, w, n_bootstrap=50)
    s_tot = c**2 * w**2 / 12 / np.sum(c**2 * w**2 / 12)
    np.testing.assert_allclose(res.nu[0], c**2)
    np.testing.assert_allclose(res.bound[0], 12 / np.pi**2 * s_tot, rtol=0.03, atol=1e-12)
    assert res.bound[0, 3] == 0.0
    assert np.all(res.ci_low <= res.bound + 1e-15) and np.all(res.bound <= res.ci_high + 1e-15)


def test_ishigami_sobol_total_matches_analytic_and_dgsm_bounds_it():
    low, high = np.full(3, -np.pi), np.full(3, np.pi)
    st = dgsm.sobol_total_indices(lambda X: np.asarray(ishigami(jnp.asarray(X))), low, high,
                                  4096, seed=1)
    exact = ishigami_total()
    np.testing.assert_allclose(st.total[0], exact, atol=0.03)
    assert st.evaluations == 4096 * 5

    P = low + np.random.default_rng(2).uniform(size=(8192, 3)) * (high - low)
    Y = np.asarray(ishigami(jnp.asarray(P)))[:, None]
    G = np.asarray(jax.vmap(jax.grad(ishigami))(jnp.asarray(P)))[:, None, :]
    res = dgsm.dgsm(Y, G, high - low, n_bootstrap=200)
    assert np.all(res.ci_high[0] >= exact)      # the Sobol–Kucherenko inequality
    assert np.all(res.bound[0] >= 0.9 * exact)


def test_nu_agrees_with_salib_finite_difference_dgsm():
    from SALib.analyze import dgsm as salib_dgsm
    from SALib.sample import finite_diff

    problem = {"num_vars": 3, "names": ["x1", "x2", "x3"], "bounds": [[-np.pi, np.pi]] * 3}
    X = finite_diff.sample(problem, 4000, delta=1e-6, seed=3)
    Y = np.asarray(ishigami(jnp.asarray(X)))
    ref = salib_dgsm.analyze(problem, X, Y, seed=3)
    base = X[::4]
    G = np.asarray(jax.vmap(jax.grad(ishigami))(jnp.asarray(base)))[:, None, :]
    ours = dgsm.dgsm(np.asarray(ishigami(jnp.asarray(base)))[:, None], G,
                     np.full(3, 2 * np.pi), n_bootstrap=20)
    np.testing.assert_allclose(ours.nu[0], ref["vi"], rtol=1e-4)
    np.testing.assert_allclose(ours.bound[0], ref["dgsm"], rtol=1e-4)


def test_closed_loop_gradients_match_central_differences(lqr_policy):
    sys = dgsm.closed_loop("lab", lqr_policy, (0.0, 0.0, 0.1, 0.0), 1.0)
    p0 = np.asarray(Params().as_array(), float)
    Y, G = sys.evaluate(p0[None], with_grad=True)
    for k in (0, 2, 5, 7):
        dp = np.zeros(12)
        dp[k] = 1e-6 * p0[k]
        fd = (sys.evaluate((p0 + dp)[None]) - sys.evaluate((p0 - dp)[None]))[0] / (2 * dp[k])
        np.testing.assert_allclose(G[0, :, k], fd, rtol=1e-5, atol=1e-9)
    # Y is the l2 norm of the simulated trajectory (trapezoid on the plant steps)
    from pendulab.simulation import simulate
    z = np.asarray(simulate("lab", lqr_policy, [0, 0, 0.1, 0], 1.0).z)
    np.testing.assert_allclose(Y[0], np.sqrt(np.trapezoid(z**2, dx=0.01, axis=0)), rtol=1e-12)


@pytest.fixture(scope="module")
def lqr_result(lqr_policy):
    sys = dgsm.closed_loop("lab", lqr_policy, (0.0, 0.0, 0.1, 0.0), 1.0)
    return dgsm.global_sensitivity(sys, samples=256, n_bootstrap=200, label="lqr")


def test_structural_ties_and_their_ranks(lqr_result):
    groups = {frozenset(g) for g in lqr_result.ties}
    assert groups == {frozenset({"K_t", "R_m"}), frozenset({"K_g", "r_mp"})}
    rk = dgsm.rank(lqr_result)
    assert rk.labels["K_t"] == rk.labels["R_m"] and "/" in rk.labels["K_t"]
    assert rk.labels["K_g"] == rk.labels["r_mp"]
    # rank labels cover positions 1..12 exactly once
    positions = sorted({int(x) for lab in rk.labels.values() for x in lab.split("/")})
    assert positions == list(range(1, 13))
    md = dgsm.ranking_table({"lqr": rk})
    assert md.count("\n") == 14 and f"| K_t | {rk.labels['K_t']} |" in md


def test_uncontrolled_ties_back_emf_with_the_motor_ratio():
    # with V = 0 the motor force is -K_g^2 K_t K_m x_dot / (R_m r_mp^2): K_m joins K_t/R_m
    sys = dgsm.closed_loop("lab", controllers.zero(), (0.0, 0.0, 0.1, 0.0), 1.0)
    res = dgsm.global_sensitivity(sys, samples=64, n_bootstrap=20)
    assert frozenset({"K_t", "R_m", "K_m"}) in {frozenset(g) for g in res.ties}
    top = dgsm.rank(res, "alpha").order[:2]
    assert set(top) == {"l_p", "g"}                 # the paper: led by l_p and g


def test_bound_lies_above_salib_total_indices(lqr_policy):
    sys = dgsm.closed_loop("lab", lqr_policy, (0.0, 0.0, 0.1, 0.0), 1.0)
    box = dgsm.ParameterBox.around()
    res = dgsm.global_sensitivity(sys, box, samples=512, n_bootstrap=200)
    st = dgsm.sobol_total(sys, box, 256)
    m = res.measures
    big = st.total > 0.01
    assert np.all(m.ci_high[big] >= st.total[big] - st.conf[big])


def test_box_validation_and_overrides():
    box = dgsm.ParameterBox.around(overrides={"B_c": 0.5, "m_c": (0.5, 1.5)})
    d = box.as_dict()
    assert d["B_c"] == pytest.approx([2.7, 8.1]) and d["m_c"] == [0.5, 1.5]
    assert d["g"] == pytest.approx([9.8 * 0.9, 9.8 * 1.1])
    assert dgsm.parse_box_overrides(["B_c=0.2", "m_c=0.5:1.5"]) == {"B_c": 0.2,
                                                                    "m_c": (0.5, 1.5)}
    P = box.sample(64, seed=0)
    assert P.shape == (64, 12)
    assert np.all(P >= np.asarray(box.low)) and np.all(P <= np.asarray(box.high))
    np.testing.assert_array_equal(P, box.sample(64, seed=0))


@pytest.mark.parametrize("kwargs, match", [
    (dict(overrides={"mass": 0.1}), "ParameterBox.around: unknown key mass: allowed m_c, m_p"),
    (dict(overrides={"m_c": (-0.1, 1.0)}), r"ParameterBox.around: low of m_c = -0\.1 is out "
                                           r"of range: allowed \[0.00094, 940\] kg"),
    (dict(overrides={"l_p": (0.0, 1.0)}),
     r"low of l_p = 0 is out of range: allowed \[0.0003302, 330.2\] m"),
    (dict(overrides={"B_c": (6.0, 4.0)}), r"high of B_c = 4 is out of range: allowed \[6, "
                                          r"5400\] N s/m"),
    (dict(overrides={"B_c": (4.0, 5.0, 6.0)}), r"B_c = \[4\.0, 5\.0, 6\.0\] is out of range: "
                                               r"allowed \(low, high\)"),
    (dict(overrides={"B_c": (4.0, float("inf"))}), "high of B_c = inf is out of range"),
    (dict(overrides={"B_c": 1.5}), r"relative half-width of B_c = 1\.5 is out of range: "
                                   r"allowed \[0, 1\)"),
    (dict(relative=1.0), r"ParameterBox.around: relative = 1 is out of range: allowed \[0, 1\)"),
    (dict(relative=True), "relative = True is out of range"),
    (dict(params=Params(m_c=np.array([1.0, 2.0]))), "params: expected one pendulab Params set"),
    (dict(relative=0.1, where="--box", overrides={"g": (-1, 1)}), "--box: low of g = -1"),
])
def test_box_bad_input(kwargs, match):
    with pytest.raises(PendulabError, match=match) as info:
        dgsm.ParameterBox.around(**kwargs)
    assert "\n" not in str(info.value)


def test_box_constructor_and_sample_errors():
    with pytest.raises(PendulabError, match="ParameterBox: need 12 lower and upper bounds"):
        dgsm.ParameterBox((0.0,), (1.0,))
    box = dgsm.ParameterBox.around()
    with pytest.raises(PendulabError, match="ParameterBox: low of m_c = 0 is out of range"):
        dgsm.ParameterBox((0.0, *box.low[1:]), box.high)
    with pytest.raises(PendulabError, match=r"ParameterBox\.sample: n = 0 is out of range"):
        box.sample(0)
    with pytest.raises(PendulabError, match=r"ParameterBox\.sample: seed = -1 is out of range"):
        box.sample(8, seed=-1)


@pytest.mark.parametrize("item, match", [
    ("B_c", "--box = 'B_c' is out of range: allowed NAME=R or NAME=LOW:HIGH"),
    ("B_c=", "--box = 'B_c=' is out of range"),
    ("B_c=a:b", "--box = 'B_c=a:b' is out of range"),
    ("B_c=1:2:3", "--box = 'B_c=1:2:3' is out of range"),
    ("foo=0.1", "--box: unknown key foo: allowed m_c"),
])
def test_parse_box_overrides_bad_input(item, match):
    with pytest.raises(PendulabError, match=match):
        dgsm.parse_box_overrides([item])


@pytest.mark.parametrize("kwargs, match", [
    (dict(n_bootstrap=0), r"dgsm: n_bootstrap = 0 is out of range: allowed an integer in "
                          r"\[1, 100000\]"),
    (dict(confidence=1.0), r"dgsm: confidence = 1 is out of range: allowed \(0, 1\)"),
    (dict(seed=-2), "dgsm: seed = -2 is out of range: allowed an integer >= 0"),
    (dict(values=np.zeros((1, 1)), grads=np.zeros((1, 1, 2))),
     "dgsm: samples = 1 is out of range: allowed an integer >= 2"),
    (dict(grads=np.zeros((5, 1, 3))), r"dgsm: values must be \(N, m\) and grads \(N, m, d\)"),
    (dict(values=np.full((5, 1), np.nan)), "dgsm: non-finite values or derivatives"),
])
def test_estimator_bad_input(kwargs, match):
    args = {"values": np.zeros((5, 1)), "grads": np.zeros((5, 1, 2)), "width": [1.0, 1.0],
            **kwargs}
    with pytest.raises(PendulabError, match=match):
        dgsm.dgsm(args.pop("values"), args.pop("grads"), args.pop("width"), **args)


def test_global_sobol_rank_and_output_errors(lqr_result, tmp_path):
    sys = dgsm.closed_loop("lab", controllers.zero(), (0, 0, 0.1, 0), 0.1)
    with pytest.raises(PendulabError, match="global_sensitivity: samples = 1 is out of range"):
        dgsm.global_sensitivity(sys, samples=1)
    with pytest.raises(PendulabError, match="global_sensitivity: n_bootstrap = 0 is out of"):
        dgsm.global_sensitivity(sys, samples=4, n_bootstrap=0)
    with pytest.raises(PendulabError, match="sobol_total_indices: n_base = 100 is out of "
                                            "range: allowed a power of 2 in \\[2, 1048576\\]"):
        dgsm.sobol_total(sys, dgsm.ParameterBox.around(), 100)
    with pytest.raises(PendulabError, match="rank: by = 'theta' is out of range: allowed one "
                                            "of mean, x, x_dot, alpha, alpha_dot"):
        dgsm.rank(lqr_result, "theta")
    with pytest.raises(PendulabError, match="write_outputs: systems need distinct labels"):
        dgsm.write_outputs(tmp_path, [lqr_result, lqr_result])
    with pytest.raises(PendulabError, match="plot_bounds: need at least one result"):
        dgsm.plot_bounds([], tmp_path / "x.png")
    with pytest.raises(PendulabError, match=r"ClosedLoop.evaluate: P must be \(N, 12\)"):
        sys.evaluate(np.zeros((3, 11)))
    with pytest.raises(PendulabError, match=r"ClosedLoop\.evaluate: chunk = 0 is out of range"):
        sys.evaluate(np.zeros((3, 12)), chunk=0)


def test_horizon_and_divergence_errors():
    with pytest.raises(PendulabError, match=r"closed_loop: horizon = 0 is out of range: "
                                            r"allowed \(0, 3600\] s"):
        dgsm.closed_loop("lab", controllers.zero(), (0, 0, 0.1, 0), 0.0)
    with pytest.raises(PendulabError, match=r"closed_loop: z0 = \(0, 0, 0\.1\) is out of "
                                            r"range: allowed 4 finite numbers"):
        dgsm.closed_loop("lab", controllers.zero(), (0, 0, 0.1), 1.0)
    with pytest.raises(PendulabError, match="closed_loop: controller: expected a pendulab "
                                            "Policy"):
        dgsm.closed_loop("lab", lambda z: 0.0, (0, 0, 0.1, 0), 1.0)
    with pytest.raises(PendulabError, match=r"closed_loop: voltage_limit = -1 is out of "
                                            r"range: allowed \(0, inf\) V"):
        dgsm.closed_loop("lab", controllers.zero(), (0, 0, 0.1, 0), 1.0, voltage_limit=-1)
    with pytest.raises(PendulabError, match=r"closed_loop: h = 0 is out of range"):
        dgsm.closed_loop("lab", controllers.zero(), (0, 0, 0.1, 0), 1.0, h=0.0)
    sys = dgsm.closed_loop("lab", controllers.constant(10.0), (0, 0, 0.1, 0), 1.0)
    P = np.asarray(Params().as_array(), float)[None].copy()
    P[0, NAMES.index("g")] = 1e308     # the pendulum accelerations overflow to inf
    with pytest.raises(PendulabError, match="diverged"):
        sys.evaluate(P)


@pytest.mark.slow
def test_cli_global_writes_measures_ranking_and_figure(tmp_path, lqr_policy, capsys):
    pol = tmp_path / "lqr.json"
    lqr_policy.save(pol)
    out = tmp_path / "g"
    rc = main(["sensitivity", "global", "--controller", "zero", "--controller", str(pol),
               "--samples", "32", "--sobol-samples", "16", "--bootstrap", "50",
               "--box", "B_c=0.3", "--no-progress", "--out", str(out)])
    assert rc == 0
    for name in ("measures.csv", "ranking.csv", "ranking.md", "dgsm.png", "summary.json"):
        assert (out / name).stat().st_size > 0
    rows = list(csv.DictReader((out / "measures.csv").open()))
    assert len(rows) == 2 * 4 * 12
    assert {r["system"] for r in rows} == {"zero@lab", "lqr@lab"}
    bc = next(r for r in rows if r["parameter"] == "B_c")
    assert float(bc["low"]) == pytest.approx(5.4 * 0.7)
    assert all(r["sobol_total"] != "" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["systems"][1]["label"] == "lqr@lab"
    assert "| parameter | zero@lab | lqr@lab |" in (out / "ranking.md").read_text()


@pytest.mark.parametrize("args, message", [
    (["--box", "m_c=-1:2"], "--box: low of m_c = -1 is out of range: allowed [0.00094, 940] kg"),
    (["--box", "foo=0.1"], "--box: unknown key foo"),
    (["--box", "B_c"], "--box = 'B_c' is out of range: allowed NAME=R or NAME=LOW:HIGH"),
    (["--horizon", "0"], "--horizon = 0 is out of range: allowed (0, 3600] s"),
    (["--sobol-samples", "100"], "--sobol-samples = 100 is out of range: allowed 0 (skip) or "
                                 "a power of 2"),
    (["--sobol-samples", "1"], "--sobol-samples = 1 is out of range"),
    (["--sobol-samples", "-4"], "--sobol-samples = -4 is out of range"),
    (["--samples", "1"], "--samples = 1 is out of range: allowed an integer in [2, 4194304]"),
    (["--bootstrap", "0"], "--bootstrap = 0 is out of range: allowed an integer in [1, 100000]"),
    (["--relative", "1.5"], "--relative = 1.5 is out of range: allowed [0, 1)"),
    (["--seed", "-1"], "--seed = -1 is out of range: allowed an integer >= 0"),
    (["--rank-by", "theta"], "--rank-by = 'theta' is out of range: allowed one of mean, x"),
    (["--x0", "0,0,1"], "--x0 = '0,0,1' is out of range"),
    (["--model", "lab", "--model", "lti"], "--model: give one model or one per"),
    (["--label", "a", "--label", "b"], "--label: give one per --controller"),
])
def test_cli_global_bad_input_is_one_line(tmp_path, capsys, args, message):
    rc = main(["sensitivity", "global", "--no-progress", "--samples", "8",
               "--out", str(tmp_path / "x"), *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
