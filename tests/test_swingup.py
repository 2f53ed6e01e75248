"""The swing-up bound (issue 29): the least time found from hanging at rest to upright at
rest inside the track, replayed by a second integrator. Skipped without CasADi."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab.errors import PendulabError
from pendulab.swingup import SwingupSettings, min_time_swingup, replay


def test_bad_settings_are_one_line_errors():
    with pytest.raises(PendulabError, match="swing-up bound: x_limit"):
        SwingupSettings(x_limit=-0.1)
    with pytest.raises(PendulabError, match="swing-up bound: samples"):
        SwingupSettings(samples=3)


def test_without_casadi_it_says_how_to_install_it(monkeypatch):
    import importlib

    import pendulab._internal.optional as optional

    real = importlib.import_module
    monkeypatch.setattr(optional.importlib, "import_module", lambda name, *a, **k: (
        (_ for _ in ()).throw(ImportError(name)) if name == "casadi" else real(name, *a, **k)))
    with pytest.raises(PendulabError, match=r"swing-up bound needs CasADi"):
        min_time_swingup()


@pytest.mark.slow
def test_the_fastest_swing_up_found_stays_inside_and_replays_to_upright():
    pytest.importorskip("casadi")
    s = SwingupSettings()
    b = min_time_swingup(s, guesses=(5.0,))
    # bang-bang at the voltage limit, the cart at its limit: the problem's active set
    assert 1.0 < b.T < 4.0 and b.agreeing == 1
    assert b.max_travel <= s.x_limit + 1e-6 and np.max(np.abs(b.V)) <= s.voltage_limit + 1e-6
    assert b.saturated > 0.5
    np.testing.assert_allclose(b.z[0], [0, 0, math.pi, 0], atol=1e-9)
    np.testing.assert_allclose(b.z[-1], 0.0, atol=1e-6)
    # a second integrator (pendulab's RK4 at a quarter of the step) reaches upright too
    r = replay(b)
    assert np.max(np.abs(r - b.z)) < 1e-5
    assert abs(r[-1, 2]) < 1e-5


# -- the energy swing-up -----------------------------------------------------------------
def _swing(controller, z0, seconds):
    from pendulab.simulation import simulate

    tr = simulate("lab", controller, np.asarray(z0, float), seconds, control_period=0.002,
                  h=0.002, integrator="rk4")
    z = np.asarray(tr.z)
    return np.asarray(tr.t), z, np.mod(z[..., 2] + np.pi, 2 * np.pi) - np.pi


def test_the_energy_and_the_regions_of_the_law():
    from pendulab.params import Params
    from pendulab.swingup import energy_swingup, pendulum_energy

    p = Params()
    assert float(pendulum_energy(np.array([0, 0, math.pi, 0.0]), p)) == pytest.approx(
        -2 * p.m_p * p.g * p.l_p)
    assert float(pendulum_energy(np.zeros(4), p)) == 0.0
    c = energy_swingup(p)
    modes = c.mode(np.array([[0, 0, 0.1, 0], [0, 0, math.pi, 0.1], [0, 0, 2.0, 1.0],
                             [0, 0, 1.0, 0.5]]))
    assert modes.tolist() == [0, 1, 2, 2]
    # inside the catch it is the LQR exactly; hanging at rest it pumps at the limit
    z = np.array([0.01, 0.0, 0.1, 0.0])
    assert float(c(z)) == pytest.approx(-float(np.asarray(c.K) @ z))
    assert abs(float(c(np.array([0, 0, math.pi, 0.0])))) == pytest.approx(10.0)


def test_bad_gains_are_one_line_errors():
    from pendulab.swingup import energy_swingup

    with pytest.raises(PendulabError, match="swing-up: catch_deg"):
        energy_swingup(catch_deg=120)
    with pytest.raises(PendulabError, match="swing-up: k_p"):
        energy_swingup(k_p=0.0)


@pytest.mark.slow
def test_it_swings_up_from_hanging_inside_the_track_and_stays_up():
    """Issue 29's protocol on the nominal lab model (exact state): from hanging at rest
    with small perturbations, up within 15 s, balanced after, the cart inside 0.35 m."""
    from pendulab.swingup import energy_swingup

    rng = np.random.default_rng(7)
    n = 24
    z0 = np.stack([rng.normal(0, 0.005, n), rng.normal(0, 0.005, n),
                   math.pi + rng.normal(0, 0.02, n), rng.normal(0, 0.05, n)], -1)
    t, z, alpha = _swing(energy_swingup(), z0, 25.0)
    up = np.abs(alpha) < math.radians(10)
    assert up.any(axis=1).all()
    first = np.argmax(up, axis=1)
    assert np.max(t[first]) < 15.0
    assert all((np.abs(alpha[i, k:]) < math.radians(20)).all() for i, k in enumerate(first))
    assert np.max(np.abs(z[..., 0])) <= 0.35
    assert np.max(np.abs(alpha[:, -1])) < math.radians(1.0)


@pytest.mark.slow
def test_a_pendulum_knocked_over_is_swung_up_again():
    """A push that the catch cannot hold throws the pendulum over; the same law (no
    memory) swings it up again and balances it."""
    from pendulab.swingup import energy_swingup

    _, z, alpha = _swing(energy_swingup(), [0.0, 0.0, 0.0, 4.0], 25.0)
    fell = np.abs(alpha) > math.radians(90)
    assert fell.any()                                    # it went over
    after = np.argmax(fell)
    assert (np.abs(alpha[after:]) < math.radians(10)).any()
    assert np.max(np.abs(alpha[-500:])) < math.radians(1.0)   # balanced at the end
    assert np.max(np.abs(z[:, 0])) <= 0.35


def test_the_energy_target_moves_where_pumping_stops():
    from pendulab.params import Params
    from pendulab.swingup import energy_swingup, pendulum_energy

    p = Params()
    alpha = math.radians(60.0)
    # E = -0.02 J at 60 deg: the alpha_dot that leaves that much short of upright's
    ad = math.sqrt(2 * (-0.02 - p.m_p * p.g * p.l_p * (math.cos(alpha) - 1)) / p.J_p)
    z = np.array([0.0, 0.0, alpha, -ad])
    assert float(pendulum_energy(z, p)) == pytest.approx(-0.02)
    assert int(energy_swingup(p).mode(z)) == 3                  # coast: enough energy
    assert int(energy_swingup(p, E_target=0.15).mode(z)) == 2   # still short: stage


@pytest.mark.slow
def test_through_the_virtual_labs_loop_an_energy_target_swings_it_up():
    """docs/swingup.md: with the rig's quantization, velocity filter and delay (the
    virtual lab's kernel, watchdog off, started hanging) the default law stalls short of
    upright; pumping toward 0.15 J above upright's gets every run up."""
    import jax.numpy as jnp

    from pendulab.params import Params
    from pendulab.robustness.atlas_runs import lab_base, lab_point
    from pendulab.swingup import energy_swingup
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.kernel import run_kernel

    cfg = load_config("quanser-ip02").replace("t", safety={"watchdog": False},
                                               protocol={"runs": 8, "duration": 15.0,
                                                         "taps": ()})
    rng = np.random.default_rng(0)
    z0 = np.stack([np.zeros(8), np.zeros(8), math.pi + rng.normal(0, 0.02, 8),
                   rng.normal(0, 0.05, 8)], -1)

    def final_angles(c):
        base = lab_base(cfg, Params(), z0, [c])
        pt = lab_point(base, 0)
        rec = run_kernel(c, pt.shared, pt.params, jnp.asarray(z0), jnp.asarray(base.keys),
                         s=pt.static)[0]
        z = np.asarray(rec[0])
        return np.mod(z[:, -1, 2] + np.pi, 2 * np.pi) - np.pi, np.max(np.abs(z[..., 0]))

    stalled, _ = final_angles(energy_swingup())
    assert np.all(np.abs(stalled) > math.radians(20))
    up, x_max = final_angles(energy_swingup(E_target=0.15, E_catch=0.25))
    assert np.all(np.abs(up) < math.radians(2)) and x_max < 0.35
