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


def test_the_catch_takes_a_pendulum_that_would_rise_within_e_short_only():
    """The catch's energy window is -E_short < E < E_catch: at 28 deg from upright, one
    moving up with the energy to rise to about 20 deg is caught, one that would stop at
    about 27.5 deg (E just under -E_short) is left to fall back and be pumped again; past
    E_catch (thrown over the top) neither."""
    from pendulab.params import Params
    from pendulab.swingup import energy_swingup

    p = Params()
    c = energy_swingup(p)
    mgl, a = p.m_p * p.g * p.l_p, math.radians(28.0)

    def moving_up_with(E):                 # alpha > 0 and alpha_dot < 0: toward upright
        ad = -math.sqrt(2 * (E - mgl * (math.cos(a) - 1)) / p.J_p)
        return np.array([0.0, 0.0, a, ad])

    E_short = float(c.metadata["E_short"])
    assert E_short == pytest.approx(0.0825)
    E_rises_to_20 = mgl * (math.cos(math.radians(20.0)) - 1)
    modes = c.mode(np.stack([moving_up_with(E_rises_to_20), moving_up_with(-E_short - 1e-3),
                             moving_up_with(0.2)]))
    assert modes.tolist()[0] == 0 and modes.tolist()[1] != 0 and modes.tolist()[2] != 0
    assert energy_swingup(p, E_short=0.2).mode(moving_up_with(-E_short - 1e-3)) == 0
    with pytest.raises(PendulabError, match="swing-up: E_short"):
        energy_swingup(E_short=0.0)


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


# -- the certified catch region ----------------------------------------------------------
def test_the_lyapunov_matrix_is_the_lqr_riccati_solution_and_decreases():
    """For the LQR designed with the same Q, R, P is its Riccati solution (a second
    computation: pendulab.lqr.lqr), and v = z'Pz decreases along the linear loop."""
    from pendulab import lqr
    from pendulab.models import linearize
    from pendulab.swingup import lyapunov_matrix

    A, B = (np.asarray(m) for m in linearize("lab", 0.0, 0.0))
    K, S, _ = lqr.lqr(A, B, lqr.DEFAULT_Q, lqr.DEFAULT_R)
    P = lyapunov_matrix(K)
    np.testing.assert_allclose(P, S, rtol=1e-6, atol=1e-8)
    Acl = A - B @ K.reshape(1, 4)
    assert np.all(np.linalg.eigvalsh(Acl.T @ P + P @ Acl) < 0)


def test_the_certified_region_catches_its_draws_and_wraps_the_angle():
    from pendulab import lqr
    from pendulab.roa import roa_labels
    from pendulab.swingup import certified_catch, energy_swingup

    K = np.asarray(lqr.design("lab").metadata["K"])
    region = certified_catch(K, samples=40, seed=1, levels=(0.5, 1.0, 2.0, 1e4),
                             duration=3.0)
    # every level up to the region's had all its draws caught; the last tried did not
    assert region.level in region.levels[:-1] and region.caught[-1] < 40
    assert all(c == 40 for lv, c in zip(region.levels, region.caught, strict=True)
               if lv <= region.level)
    assert 0.9 < region.confidence_bound < 1.0
    # a fresh draw inside is caught too (a second sample: the certificate's claim)
    from pendulab.swingup.catch import ellipsoid_draws

    z0 = ellipsoid_draws(region.P, region.level, 40, np.random.default_rng(99))
    assert bool(np.all(region.contains(z0, np)))
    ok = roa_labels("lab", lqr.design("lab"), z0, duration=3.0, h=0.002, x_limit=0.35)
    assert ok.mean() >= 0.95
    # alpha wrapped: a state one turn away is the same state
    z = np.array([0.01, 0.0, 0.05, 0.0])
    assert float(region.value(z + np.array([0, 0, 2 * math.pi, 0]), np)) == pytest.approx(
        float(region.value(z, np)))
    # the swing-up with it catches exactly inside the region
    c = energy_swingup(catch=region)
    inside = z0[:5]
    assert (np.asarray(c.mode(inside)) == 0).all()
    far = np.array([0.0, 0.0, math.radians(25), 0.0])      # inside 30 deg, outside the set
    assert not bool(region.contains(far, np)) and int(c.mode(far)) != 0
    assert int(energy_swingup().mode(far)) == 0             # the angle test takes it


def test_a_region_with_no_certified_level_is_refused():
    from pendulab import lqr
    from pendulab.swingup import certified_catch, energy_swingup

    K = np.asarray(lqr.design("lab").metadata["K"])
    with pytest.raises(PendulabError, match="certified_catch: samples"):
        certified_catch(K, samples=3)
    region = certified_catch(K, samples=20, levels=(1e6,), duration=2.0)
    assert region.level == 0.0
    with pytest.raises(PendulabError, match="the certified level is 0"):
        energy_swingup(catch=region)


# -- the protocol from hanging ------------------------------------------------------------
def test_the_protocol_judges_time_to_upright_the_hold_and_the_track():
    from pendulab.swingup.protocol import judge, summary

    t = np.arange(0, 45.0, 0.01)
    alpha = np.where(t < 3.0, math.pi, 0.01)               # up at 3 s, held
    z = np.zeros((5, len(t), 4))
    z[:, :, 2] = alpha
    z[1, :, 2] = np.where(t < 16.0, math.pi, 0.0)           # up too late
    z[2, 2000, 2] = math.radians(25)                        # up, then not held
    z[3, 100, 0] = 0.36                                     # off the track
    z[4, :, 2] += 2 * np.pi                                 # a turn more: still upright
    j = judge(t, z)
    assert j["ok"].tolist() == [True, False, False, False, True]
    assert j["t_up"][0] == pytest.approx(3.0) and j["t_up"][1] == pytest.approx(16.0)
    assert not judge(t, z[:1], status=np.array([1]))["ok"][0]  # the lab stopped it
    s = summary(j)
    assert (s["runs"], s["succeeded"]) == (5, 2) and s["low"] < 0.4 < s["high"]


def test_box_corners_are_corners_of_the_box():
    from pendulab.params import Params
    from pendulab.swingup.protocol import box_corners

    p0 = Params()
    P = box_corners({"B_c": (-0.5, 0.5), "K_t": (-0.1, 0.1), "m_c": (0.0, 0.0)}, 6, 2,
                    np.random.default_rng(0))
    B = np.asarray(P.B_c) / float(p0.B_c)
    assert B.shape == (12,) and set(np.round(B, 12)) <= {0.5, 1.5}
    assert np.all(B[::2] == B[1::2])                         # each corner repeated
    assert np.all(np.asarray(P.m_c) == float(p0.m_c))        # a point is not a box side


@pytest.mark.slow
def test_the_region_of_attraction_of_the_swing_up_wraps_the_angle(tmp_path):
    """``roa`` runs the swing-up as any controller; its success test reads the angle
    wrapped (``wrap_angle``): from hanging the law brings the pendulum up on either side,
    a turn apart. The early-exit labels of ``run_study`` equal the plain ones."""
    from pendulab import roa
    from pendulab.roa.labels import plain_labels
    from pendulab.swingup import energy_swingup
    from pendulab.swingup.protocol import hanging_starts

    c = energy_swingup()
    z0 = hanging_starts(8, np.random.default_rng(0))
    kw = {"duration": 12.0, "h": 0.002, "x_limit": 0.35, "integrator": "rk4",
          "dtype": np.float64}
    wrapped = roa.roa_labels("lab", c, z0, wrap_angle=True, **kw)
    plain = roa.roa_labels("lab", c, z0, **kw)
    assert wrapped.all() and 0 < plain.sum() < len(plain)     # some came up a turn away
    cfg = roa.ROAConfig(systems=(roa.System(label="swing-up", model="lab", controller=c),),
                        samples=8, box=((-0.05, -0.01, math.pi - 0.1, -0.5),
                                        (0.05, 0.01, math.pi + 0.1, 0.5)),
                        duration=12.0, h=0.002, integrator="rk4", x_limit=0.35,
                        wrap_angle=True, dtype="float64", segment=4.0)
    res = roa.run_study(cfg, seed=0, out_dir=tmp_path / "roa", plot=False)
    (est,) = res.estimates
    assert est.successes == est.n == 8
    samples = np.load(tmp_path / "roa" / "samples.npz")
    assert np.array_equal(plain_labels(cfg, samples["z0"]), samples["labels"])
    assert '"wrap_angle": true' in (tmp_path / "roa" / "summary.json").read_text()


def test_a_swing_up_is_plotted_on_a_full_turn(tmp_path, capsys):
    """``simulate --plot`` of a swing-up draws the angle wrapped on (-180, 180] deg (its
    default axis stops at 4x the 0.2 rad bound, where a swing-up is off the plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pendulab.cli import main as cli

    seen = {}
    real = plt.close

    def keep(fig=None):
        if fig is not None and hasattr(fig, "axes"):
            seen["ylim"] = fig.axes[1].get_ylim()
            seen["y"] = fig.axes[1].lines[0].get_ydata()
        return real(fig)

    plt.close = keep
    try:
        code = cli(["simulate", "--controller", "swingup", "--x0", "0,0,3.1316,0",
                    "--duration", "8", "--h", "0.002", "--integrator", "rk4", "--plot",
                    str(tmp_path / "su.png"), "--out", str(tmp_path / "su.csv")])
    finally:
        plt.close = real
    assert code == 0 and (tmp_path / "su.png").read_bytes()[:4] == b"\x89PNG"
    lo, hi = seen["ylim"]
    assert lo < -180 and hi > 180
    y = np.asarray(seen["y"], float)
    assert np.nanmax(np.abs(y)) <= 180 and np.isnan(y).any()      # broken where it wraps
