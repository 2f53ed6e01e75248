"""Local sensitivity trajectories (paper section 4.1): methods agree, the naive complex
step fails with ReLU, finite differences and the parameter-ratio identities hold."""

from __future__ import annotations

import numpy as np
import pytest

from pendulab import controllers, lqr
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.sensitivity.local import (
    METHODS,
    compare_methods,
    local_sensitivity,
    naive_clip,
    naive_relu,
    plot_sensitivity,
    relative_mse,
)
from pendulab.simulation import simulate

Z0 = [0.05, 0.0, 0.1, 0.0]
EXACT = ("forward", "reverse", "complex-step")


@pytest.fixture(scope="module")
def lab_lqr():
    return lqr.design("lab")


@pytest.fixture(scope="module")
def lab_mlp(lab_lqr):
    return controllers.linear_as_mlp(lab_lqr.metadata["K"])


@pytest.fixture(scope="module")
def mlp_comparison(lab_mlp):
    return compare_methods("lab", lab_mlp, Z0, 5.0, methods=METHODS, repeats=1)


def _assert_exact_agree(comparison):
    for a in EXACT:
        for b in EXACT:
            if a != b:
                assert comparison.errors[(a, b)] < 1e-10, (a, b, comparison.errors[(a, b)])


@pytest.mark.slow
@pytest.mark.parametrize("model", ["lab", "lti"])
def test_methods_agree_uncontrolled(model):
    c = compare_methods(model, controllers.zero(), Z0, 1.0, methods=METHODS, repeats=1)
    _assert_exact_agree(c)
    # no ReLU in the loop: the naive complex step is exact too
    assert c.errors[("complex-step-naive", "forward")] < 1e-10
    S = c.results["forward"].S
    assert S.shape == (101, 4, 12) and np.abs(S).max() > 1e-3  # not trivially zero


@pytest.mark.slow
def test_methods_agree_with_mlp_controller(mlp_comparison):
    _assert_exact_agree(mlp_comparison)
    assert set(mlp_comparison.seconds) == set(METHODS)
    assert all(s > 0 for s in mlp_comparison.seconds.values())


@pytest.mark.slow
def test_methods_agree_with_lqr_policy(lab_lqr):
    _assert_exact_agree(compare_methods("lab", lab_lqr, Z0, 5.0, repeats=1))


def test_naive_complex_step_fails_with_relu(mlp_comparison):
    """The paper's K_t figure: the naive complex step leaves the AD curves."""
    err = mlp_comparison.errors[("complex-step-naive", "forward")]
    assert err > 1e-2
    naive = mlp_comparison.results["complex-step-naive"].column("K_t")
    exact = mlp_comparison.results["forward"].column("K_t")
    assert relative_mse(naive, exact) > 1e-2
    # the nominal trajectory itself is unaffected (the naive forms are exact on reals)
    np.testing.assert_allclose(mlp_comparison.results["complex-step-naive"].z,
                               mlp_comparison.results["forward"].z, atol=1e-12)


def test_trajectory_matches_simulate(mlp_comparison, lab_mlp):
    traj = simulate("lab", lab_mlp, Z0, 5.0)
    np.testing.assert_allclose(mlp_comparison.results["forward"].z, traj.z, atol=1e-12)
    np.testing.assert_allclose(mlp_comparison.results["forward"].t, traj.t)


def test_central_difference_on_K_t(lab_mlp):
    p = Params()
    eps = 1e-5  # relative step: S = p dz/dp = dz/d(log p)
    up = simulate("lab", lab_mlp, Z0, 2.0, p.replace(K_t=p.K_t * (1 + eps))).z
    down = simulate("lab", lab_mlp, Z0, 2.0, p.replace(K_t=p.K_t * (1 - eps))).z
    fd = (up - down) / (2 * eps)
    S = local_sensitivity("lab", lab_mlp, Z0, 2.0, method="forward").column("K_t")
    assert np.abs(S).max() > 1e-3
    np.testing.assert_allclose(fd, S, atol=1e-5 * np.abs(S).max())


def test_scaling_by_nominal_value():
    """S is scaled by the nominal value: S_g = g dz/dg (a central difference in g)."""
    p = Params(g=9.8)
    S1 = local_sensitivity("lab", controllers.zero(), Z0, 0.5, p).column("g")
    eps = 1e-6
    up = simulate("lab", controllers.zero(), Z0, 0.5, p.replace(g=9.8 + eps)).z
    down = simulate("lab", controllers.zero(), Z0, 0.5, p.replace(g=9.8 - eps)).z
    np.testing.assert_allclose(9.8 * (up - down) / (2 * eps), S1,
                               atol=1e-6 * np.abs(S1).max())
    # a parameter with nominal value 0 has scaled sensitivity 0
    S0 = local_sensitivity("lab", controllers.zero(), Z0, 0.5, Params(B_p=0.0))
    assert np.all(S0.column("B_p") == 0)


def test_ratio_pairs_equal_and_opposite(mlp_comparison):
    """ERRATA.md: in the lab model K_t, R_m enter only as K_t/R_m and K_g, r_mp only
    as K_g/r_mp (also in J_m K_g^2 / r_mp^2 after dividing D by r_mp^2)."""
    r = mlp_comparison.results["forward"]
    for a, b in (("K_t", "R_m"), ("K_g", "r_mp")):
        Sa, Sb = r.column(a), r.column(b)
        assert np.abs(Sa).max() > 1e-3
        np.testing.assert_allclose(Sa, -Sb, atol=1e-10 * np.abs(Sa).max())


def test_long_horizon_40s(lab_mlp):
    fwd = local_sensitivity("lab", lab_mlp, Z0, 40.0, method="forward")
    cs = local_sensitivity("lab", lab_mlp, Z0, 40.0, method="complex-step")
    assert fwd.S.shape == (4001, 4, 12)
    assert relative_mse(cs.S, fwd.S) < 1e-10


@pytest.mark.parametrize("kwargs, match", [
    (dict(method="adjoint"), r"local_sensitivity: method = 'adjoint' is out of range: "
                             r"allowed one of forward, reverse, complex-step"),
    (dict(horizon=0.0), r"local_sensitivity: horizon = 0 is out of range: allowed "
                        r"\(0, 3600\] s"),
    (dict(horizon=-1.0), r"local_sensitivity: horizon = -1 is out of range"),
    (dict(horizon=0.015), r"local_sensitivity: horizon = 0\.015 is out of range: allowed a "
                          r"positive integer multiple of the control period"),
    (dict(control_period=0.015), r"control_period = 0\.015 is out of range: allowed a "
                                 r"positive integer multiple of h"),
    (dict(z0=[0.0, 0.0, 0.1]), r"local_sensitivity: z0 = \[0\.0, 0\.0, 0\.1\] is out of "
                               r"range: allowed 4 finite numbers \(x, x_dot, alpha, alpha_dot\)"),
    (dict(z0=[[0.0] * 4] * 2), r"z0 = \[\[0\.0, 0\.0, 0\.0, 0\.0\], \[0\.0, 0\.0, 0\.0, "
                               r"0\.0\]\] is out of range"),
    (dict(z0=[0.0, 0.0, np.nan, 0.0]), r"z0 = \[0\.0, 0\.0, nan, 0\.0\] is out of range"),
    (dict(z0="abcd"), r"z0 = 'abcd' is out of range"),
    (dict(model="nope"), "model = 'nope' is out of range: allowed one of"),
    (dict(step=0.1), r"local_sensitivity: step = 0\.1 is out of range: allowed \(0, 1e-06\]"),
    (dict(step=0.0), r"step = 0 is out of range"),
    (dict(voltage_limit=-1.0), r"voltage_limit = -1 is out of range: allowed \(0, inf\) V"),
    (dict(integrator="euler"), "integrator = 'euler' is out of range: allowed one of"),
    (dict(params=Params(m_c=np.array([1.0, 2.0]))), "local_sensitivity: params: expected one "
                                                    "pendulab Params set"),
    (dict(controller="zero"), "local_sensitivity: controller: expected a pendulab Policy"),
    (dict(controller=controllers.Policy([np.zeros((2, 1, 4))], [np.zeros((2, 1))], ["none"])),
     "local_sensitivity: controller: one policy at a time"),
])
def test_bad_input(kwargs, match):
    args = dict(model="lab", controller=controllers.zero(), z0=Z0, horizon=0.1)
    args.update(kwargs)
    with pytest.raises(PendulabError, match=match) as info:
        local_sensitivity(args.pop("model"), args.pop("controller"), args.pop("z0"),
                          args.pop("horizon"), **args)
    assert "\n" not in str(info.value)


def test_unknown_parameter_name(mlp_comparison, tmp_path):
    r = mlp_comparison.results["forward"]
    with pytest.raises(PendulabError, match=r"LocalSensitivity\.column: param = 'K_x' is out of "
                                            "range: allowed one of m_c, m_p"):
        r.column("K_x")
    with pytest.raises(PendulabError, match="plot_sensitivity: param = 'K_x' is out of range"):
        plot_sensitivity([r], "K_x", tmp_path / "s.png")
    with pytest.raises(PendulabError, match="plot_sensitivity: need at least one result"):
        plot_sensitivity([], "K_t", tmp_path / "s.png")


@pytest.mark.parametrize("kwargs, match", [
    (dict(repeats=0), r"compare_methods: repeats = 0 is out of range: allowed an integer in "
                      r"\[1, 1000\]"),
    (dict(methods=()), "compare_methods: methods: give one or more of forward"),
    (dict(methods="forward"), "compare_methods: methods: give one or more of forward"),
    (dict(methods=("forward", "adjoint")), "compare_methods: method = 'adjoint' is out of "
                                          "range"),
    (dict(horizon=0.0), "compare_methods: horizon = 0 is out of range"),
])
def test_compare_methods_bad_input(kwargs, match):
    args = {"horizon": 0.1, **kwargs}
    with pytest.raises(PendulabError, match=match):
        compare_methods("lab", controllers.zero(), Z0, args.pop("horizon"), **args)


@pytest.mark.slow
def test_plot_sensitivity(tmp_path):
    z0 = [0.0, 0.0, 0.1, 0.0]
    K = lqr.design("lab").metadata["K"]
    mlp = controllers.linear_as_mlp(K)
    res = [local_sensitivity("lab", mlp, z0, 1.0, method=m)
           for m in ("reverse", "complex-step-naive")]
    path = tmp_path / "kt.png"
    plot_sensitivity(res, "K_t", path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(NAMES) == res[0].S.shape[2]


def test_naive_forms_exact_on_reals_wrong_on_complex():
    x = np.array([-2.0, -0.5, 0.5, 2.0, 12.0, -12.0])
    np.testing.assert_allclose(np.asarray(naive_relu(x)), np.maximum(x, 0))
    np.testing.assert_allclose(np.asarray(naive_clip(x, 10.0)), np.clip(x, -10, 10))
    s = 1e-30
    # true derivatives: relu' = 0 / 1, clip' = 1 inside the limits and 0 outside;
    # naive: 1 everywhere for a positive step, and relu' = 0 for a negative one
    np.testing.assert_allclose(np.imag(naive_relu(x + 1j * s)) / s, 1.0)
    np.testing.assert_allclose(np.imag(naive_relu(x - 1j * s)) / s, 0.0)
    np.testing.assert_allclose(np.imag(naive_clip(x + 1j * s, 10.0)) / s, 1.0)


def test_naive_stays_wrong_on_a_long_horizon(lab_mlp):
    r = local_sensitivity("lab", lab_mlp, Z0, 20.0, method="complex-step-naive")
    fwd = local_sensitivity("lab", lab_mlp, Z0, 20.0, method="forward")
    assert np.all(np.isfinite(r.z)) and np.all(np.isfinite(fwd.S))
    assert relative_mse(r.S, fwd.S) > 1e-2


@pytest.mark.slow
def test_rk4_with_control_period(lab_lqr):
    kw = dict(integrator="rk4", control_period=0.02, h=0.01)
    c = compare_methods("lab", lab_lqr, Z0, 1.0, methods=("forward", "complex-step"),
                        repeats=1, **kw)  # reverse mode on RK4 compiles slowly
    assert c.errors[("complex-step", "forward")] < 1e-10
    traj = simulate("lab", lab_lqr, Z0, 1.0, **kw)
    np.testing.assert_allclose(c.results["forward"].z, traj.z, atol=1e-12)


@pytest.mark.slow
def test_cli_sensitivity_local(tmp_path, capsys):
    from pendulab.cli import main

    out = tmp_path / "sens"
    assert main(["sensitivity", "local", "--horizon", "0.5", "--out", str(out)]) == 0
    data = np.load(out / "sensitivity.npz")
    assert data["S"].shape == (51, 4, 12)
    assert list(data["param_names"]) == list(NAMES)
    assert (out / "sensitivity-K_t.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "sensitivity-grid.png").read_bytes()[:4] == b"\x89PNG"
    assert "complex-step" in (out / "methods.md").read_text()
    capsys.readouterr()
    for argv, message in ((["--method", "foo"], "--method = 'foo' is out of range: allowed "
                                                "one of forward, reverse, complex-step, "
                                                "complex-step-naive, all"),
                          (["--horizon", "-1"], "horizon = -1 is out of range"),
                          (["--x0", "0,0"], "--x0 = '0,0' is out of range"),
                          (["--param", "Kt"], "--param = 'Kt' is out of range: allowed one "
                                              "of m_c")):
        assert main(["sensitivity", "local", "--out", str(out), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("pendulab: error: ") and message in err
