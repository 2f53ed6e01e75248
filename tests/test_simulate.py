"""Closed-loop simulation, integrators' order of accuracy, LQR."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab as pl
from pendulab import lqr
from pendulab.controllers import random_mlp
from pendulab.integrators import ORDER


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["semi-implicit-euler", "rk4"])
@pytest.mark.parametrize("model", ["lab", "simplified"])
def test_order_of_convergence_against_diffrax(model, integrator):
    """Global error (max over 11 times in [0, 1 s]) shrinks like h^order."""
    z0 = np.array([0.05, -0.3, 0.3, 1.0])
    V = 2.0
    ts = np.linspace(0.0, 1.0, 11)
    ref = np.asarray(pl.solve_reference(model, z0, ts, V=V))
    errors = []
    for h in (0.01, 0.005, 0.0025):
        tr = pl.simulate(model, pl.constant(V), z0, 1.0, h=h, integrator=integrator)
        errors.append(np.max(np.abs(tr.z[np.round(ts / h).astype(int)] - ref)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert orders == pytest.approx([ORDER[integrator]] * 2, abs=0.2)


def test_reference_solver_is_accurate():
    """diffrax at 1e-12 agrees with RK4 at a tiny step to ~1e-11."""
    z0 = np.array([0.0, 0.0, 0.2, 0.0])
    ref = np.asarray(pl.solve_reference("lab", z0, [0.0, 0.5]))[-1]
    fine = pl.simulate("lab", pl.zero(), z0, 0.5, h=1e-4, integrator="rk4").z[-1]
    np.testing.assert_allclose(fine, ref, atol=1e-10)


def test_semi_implicit_euler_is_velocities_first():
    p = pl.Params()
    z = (0.01, 0.2, 0.1, -0.5)
    h = 0.01
    xdd, add = pl.lab.accelerations(*z, 1.0, p, np)
    expected = (z[0] + h * (z[1] + h * xdd), z[1] + h * xdd,
                z[2] + h * (z[3] + h * add), z[3] + h * add)
    np.testing.assert_allclose(pl.semi_implicit_euler(pl.lab, z, 1.0, p, h, np), expected,
                               rtol=1e-15)


def test_zero_order_hold_and_saturation():
    pol = pl.linear([0.0, 0.0, 400.0, 0.0])  # saturates for |alpha| > 0.025
    tr = pl.simulate("lab", pol, [0, 0, 0.05, 0], 1.0, h=0.002, control_period=0.01)
    assert len(tr.t) == 501 and tr.t[-1] == pytest.approx(1.0)
    assert np.max(np.abs(tr.V)) <= 10.0
    held = tr.V[:-1].reshape(-1, 5)
    assert np.all(held == held[:, :1])  # constant within each control period
    # The controller saw the state at the start of each period.
    starts = tr.z[:-1:5]
    np.testing.assert_allclose(held[:, 0], np.clip(-400 * starts[:, 2], -10, 10), rtol=1e-12)
    big = pl.simulate("lab", pl.constant(50.0), [0, 0, 0, 0], 0.1)
    assert np.all(big.V == 10.0)  # plant limit on top of the policy's own


def test_batched_simulation_equals_single_runs():
    rng = np.random.default_rng(0)
    z0 = rng.uniform(-0.05, 0.05, (5, 4))
    pol = lqr.design("lab")
    batch = pl.simulate("lab", pol, z0, 2.0)
    assert batch.z.shape == (5, 201, 4) and batch.V.shape == (5, 201)
    for i in range(5):
        single = pl.simulate("lab", pol, z0[i], 2.0)
        np.testing.assert_allclose(batch.z[i], single.z, rtol=1e-12, atol=1e-14)
    # batch over parameter sets and over controllers at once
    ps = pl.params.stack([pl.Params(B_c=b) for b in (4.0, 5.4, 7.0)])
    pols = [random_mlp(jax.random.PRNGKey(k)) for k in range(3)]
    cb = jax.tree.map(lambda *xs: jnp.stack(xs), *pols)
    both = pl.simulate("lab", cb, [0, 0, 0.05, 0], 1.0, ps)
    for i, b in enumerate((4.0, 5.4, 7.0)):
        single = pl.simulate("lab", pols[i], [0, 0, 0.05, 0], 1.0, pl.Params(B_c=b))
        np.testing.assert_allclose(both.z[i], single.z, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kwargs, message", [
    ({"duration": -1.0}, r"simulate: duration = -1 is out of range: allowed \(0, 1e\+06\] s$"),
    ({"duration": float("nan")}, "simulate: duration = nan is out of range"),
    ({"h": 0.0}, r"simulate: h = 0 is out of range: allowed \(0, inf\) s"),
    ({"control_period": 0.015}, r"control_period = 0.015 is out of range: allowed a "
                                r"positive integer multiple of h \(0.01 s\)"),
    ({"duration": 0.005}, "positive integer multiple of the control period"),
    ({"integrator": "euler"}, "integrator = 'euler' is out of range: allowed one of"),
    ({"voltage_limit": -1.0}, r"simulate: voltage_limit = -1 is out of range: "
                              r"allowed \(0, inf\) V"),
])
def test_bad_simulation_arguments(kwargs, message):
    args = {"duration": 1.0, **kwargs}
    duration = args.pop("duration")
    with pytest.raises(pl.PendulabError, match=message):
        pl.simulate("lab", pl.zero(), [0, 0, 0.1, 0], duration, **args)


def test_bad_initial_states():
    with pytest.raises(pl.PendulabError, match=r"simulate: z0 = \[0.0, 0.0, 0.1\] is out of "
                                               r"range: allowed finite states of shape"):
        pl.simulate("lab", pl.zero(), [0, 0, 0.1], 1.0)
    with pytest.raises(pl.PendulabError, match=r"z0 = \[0.0, 0.0, nan, 0.0\] is out of range"):
        pl.simulate("lab", pl.zero(), [0, 0, float("nan"), 0], 1.0)


def test_divergence_is_reported_not_returned():
    with pytest.raises(pl.PendulabError, match="diverged: non-finite state at t = "):
        pl.simulate("lti", pl.linear([0.0, 0.0, -1e6, 0.0], voltage_limit=1e300),
                    [0, 0, 0.1, 0], 50.0, voltage_limit=1e300)


def test_trajectory_csv(tmp_path):
    tr = pl.simulate("lab", pl.zero(), [0, 0, 0.1, 0], 0.05)
    path = tmp_path / "t.csv"
    tr.to_csv(str(path))
    lines = path.read_text().splitlines()
    assert lines[0] == "t,x,x_dot,alpha,alpha_dot,V"
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_allclose(data[:, 1:5], tr.z, rtol=1e-9)
    np.testing.assert_allclose(data[:, 0], tr.t)


@pytest.mark.parametrize("model", ["lab", "lti"])
def test_lqr_stabilises_its_model(model):
    pol = lqr.design(model)
    K = np.asarray(pol.metadata["K"])
    A, B = pl.linearize(model)
    assert np.all(np.linalg.eigvals(np.asarray(A) - np.asarray(B) @ K[None, :]).real < 0)
    tr = pl.simulate(model, pol, [0.05, 0, 0.1, 0], 10.0)
    assert np.max(np.abs(tr.z[-1])) < 1e-3
    assert np.max(np.abs(tr.z[:, 0])) < 0.2


def test_lqr_gain_satisfies_riccati():
    A, B = (np.asarray(m) for m in pl.linearize("lab"))
    Q, R = np.diag(lqr.DEFAULT_Q), np.array([[lqr.DEFAULT_R]])
    K, S, _ = lqr.lqr(A, B, Q, R)
    residual = A.T @ S + S @ A - S @ B @ np.linalg.solve(R, B.T) @ S + Q
    assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(S))
    np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ S))
    with pytest.raises(pl.PendulabError,
                       match=r"lqr: R = \[\[-1.0\]\] is out of range: allowed a finite positive"):
        lqr.lqr(A, B, Q, -1.0)
    with pytest.raises(pl.PendulabError, match=r"lqr: Q.shape = \(3, 3\) is out of range: "
                                               r"allowed \(4,\) weights or \(4, 4\)"):
        lqr.lqr(A, B, [1, 2, 3], 1.0)
