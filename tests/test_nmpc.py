"""The nonlinear MPC (issue 28's offline reference): the LQR where no limit is active,
the track kept after a tap, the same dynamics as the rest of pendulab, a failed solve
handled. Skipped cleanly without the ``nmpc`` extra (CasADi)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab.errors import PendulabError
from pendulab.params import Params

casadi = pytest.importorskip("casadi")

from pendulab.models import get_model  # noqa: E402
from pendulab.nmpc import casadi_step, design_nmpc  # noqa: E402
from pendulab.simulation import integrate_held, simulate  # noqa: E402
from pendulab.virtual_lab.sensors import tap_velocity  # noqa: E402


@pytest.fixture(scope="module")
def nm():
    return design_nmpc("lab", dt=0.02, horizon=1.0)


def test_it_is_the_lqr_where_no_limit_is_active(nm):
    """Near upright the optimum is the discrete LQR's law at dt (its terminal cost is
    that LQR's Riccati solution), up to the model's nonlinearity over the horizon."""
    for z in ([0.01, 0.0, 0.01, 0.0], [-0.02, 0.05, -0.005, 0.02]):
        u_lqr = -float(nm.K @ np.asarray(z))
        assert nm.scalar(z) == pytest.approx(u_lqr, rel=2e-3, abs=1e-4)
    assert nm.failures == 0


def test_the_prediction_is_the_lab_models_own_dynamics():
    """The CasADi step integrates pendulab's lab accelerations (the one function every
    other part uses): it matches pendulab's RK4 at the same step and held voltage."""
    p = Params()
    F = casadi_step(casadi, get_model("lab"), p, 4)
    z = np.array([0.05, -0.1, 0.2, 0.5])
    got = np.asarray(F(z, 3.0, 0.02)).ravel()
    want, _ = integrate_held(get_model("lab"), p, tuple(z), 3.0, h=0.005, substeps=4,
                             integrator="rk4", xp=np)
    np.testing.assert_allclose(got, np.asarray(want, float), rtol=0, atol=1e-10)


@pytest.mark.slow
def test_after_a_tap_the_plan_keeps_the_track_and_the_closed_loop_balances(nm):
    dv = tap_velocity(math.radians(14.0), Params())
    Z, U = nm.plan([0.0, 0.0, 0.0, dv])
    assert np.max(np.abs(U)) <= 10.0 + 1e-6
    assert np.max(np.abs(Z[:, 0])) <= nm.metadata["x_max"] + 1e-4
    assert U[0] < -9.0          # a counter-clockwise fall is caught by driving the cart left
    nm.reset()
    tr = simulate("lab", nm, np.array([0.0, 0.0, 0.0, dv]), 3.0, control_period=0.02,
                  h=0.002, integrator="rk4")
    z = np.asarray(tr.z)
    assert np.max(np.abs(z[:, 0])) < 0.3 and np.max(np.abs(z[:, 2])) < math.radians(20)
    assert abs(z[-1, 2]) < math.radians(2.0)


def test_a_failed_solve_applies_the_lqrs_saturated_voltage_and_is_counted(nm, monkeypatch):
    z = np.array([0.01, 0.0, 0.02, 0.0])
    before = nm.failures
    monkeypatch.setattr(nm, "solve", lambda z, run="plan": (None, None, False))
    assert nm.scalar(z) == pytest.approx(float(np.clip(-nm.K @ z, -10, 10)))
    monkeypatch.undo()
    # the real failure path: an iteration limit of 1 cannot converge
    tight = design_nmpc("lab", horizon=0.5, max_iter=1)
    u = tight.scalar([0.05, 0.0, 0.1, 0.5])
    assert tight.failures == 1 and abs(u) <= 10.0
    with pytest.raises(PendulabError, match="IPOPT found no solution"):
        tight.plan([0.05, 0.0, 0.1, 0.5])
    assert nm.failures == before
    assert math.isnan(nm.scalar([math.nan, 0, 0, 0]))


def test_bad_settings_are_one_line_errors():
    with pytest.raises(PendulabError, match="nmpc: dt"):
        design_nmpc(dt=0.0)
    with pytest.raises(PendulabError, match="at most 1000 samples"):
        design_nmpc(dt=0.001, horizon=5.0)
