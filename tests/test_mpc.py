"""The track-aware MPC and the safety filter (issue 28): each checked against a second
method (the LQR it reduces to, a brute-force scan of the voltage, SciPy's
discretisation, a step-by-step simulation of the prediction)."""

from __future__ import annotations

import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

import pendulab as pl
from pendulab import lqr, mpc
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.models import get_model, linearize
from pendulab.runlog import read_log
from pendulab.safety import SafetyFilter, safety_filter
from pendulab.virtual_lab.config import load_config, parse_taps
from pendulab.virtual_lab.lab import run_lab

T = 0.002


@functools.lru_cache(maxsize=1)
def _plant():
    A, B = (np.asarray(a) for a in linearize(get_model("lab"), 0.0, 0.0, pl.Params()))
    return mpc.discretize(A, B, T)


def _lab(duration=6.0, taps="3:+14deg", runs=1):
    import dataclasses

    cfg = load_config("quanser-ip02")
    return dataclasses.replace(cfg, protocol=dataclasses.replace(
        cfg.protocol, runs=runs, duration=duration, taps=parse_taps(taps) if taps else ()))


def test_discretize_matches_scipy():
    A, B = (np.asarray(a) for a in linearize(get_model("lab"), 0.0, 0.0, pl.Params()))
    Ad, Bd = mpc.discretize(A, B, T)
    Ad2, Bd2, *_ = scipy.signal.cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), T, "zoh")
    np.testing.assert_allclose(Ad, Ad2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bd, Bd2, rtol=1e-12, atol=1e-14)


def test_the_mpc_is_the_lqr_where_no_constraint_is_active():
    m = mpc.design("lab")
    Ad, Bd = _plant()
    K, _ = mpc.dlqr(Ad, Bd, np.asarray(lqr.DEFAULT_Q) * T, lqr.DEFAULT_R * T)
    np.testing.assert_allclose(m.K, K[0], rtol=1e-12)
    # the rig-rate discrete LQR is close to the continuous design (within 3 %)
    np.testing.assert_allclose(m.K, lqr.design("lab").metadata["K"], rtol=0.03)
    rng = np.random.default_rng(1)
    for z in rng.normal(0, [0.01, 0.02, 0.005, 0.02], (20, 4)):
        assert m.scalar(z) == pytest.approx(-float(K[0] @ z), abs=1e-9)
    # its derivative is the unconstrained law's
    np.testing.assert_allclose(jax.jacfwd(m)(jnp.zeros(4)), -K[0], rtol=1e-12)


def test_an_active_track_limit_holds_in_the_prediction():
    """Heading for the track end: the MPC's plan, simulated sample by sample on the
    discretised model (the corrections held per block, as the prediction has them), keeps
    the cart inside x_max, where the LQR's (no correction) leaves it; its voltages are
    within the limit at every block's first sample."""
    m = mpc.design("lab", x_max=0.25)
    Ad, Bd = _plant()
    z0 = np.array([0.1, 0.4, 0.0, 0.0])
    lengths = np.r_[1, np.full(m.metadata["blocks"] - 1, m.metadata["block"])]

    def simulate(c):
        z, xs, firsts = z0.copy(), [], []
        for cj, L in zip(c, lengths, strict=True):
            for i in range(L):
                u = -float(m.K @ z) + cj
                if i == 0:
                    firsts.append(u)
                z = Ad @ z + Bd[:, 0] * u
            xs.append(z[0])
        return np.abs(xs).max(), np.abs(firsts).max()

    # feasible: the LQR's plan asks for more than 10 V, the MPC's stays inside both limits
    c = m.plan(z0)
    assert c is not None and np.abs(c).max() > 0.1
    x_peak, u_peak = simulate(c)
    assert x_peak <= 0.25 * (1 + 1e-3) and u_peak <= 10.0 + 1e-6
    assert simulate(np.zeros_like(c))[1] > 10.5
    assert m.scalar(z0) == pytest.approx(-float(m.K @ z0) + c[0], abs=1e-9)
    # beyond reach within 10 V (the cart must first move further to tip the pendulum
    # back): the soft limit gives, by less than the LQR's own plan would overshoot
    z0[:] = (0.2, 0.2, 0.0, 0.0)
    c = m.plan(z0)
    x_peak, u_peak = simulate(c)
    assert 0.25 < x_peak < simulate(np.zeros_like(c))[0] and u_peak <= 10.0 + 1e-6


@pytest.mark.slow
def test_warm_and_cold_starts_give_the_same_voltage():
    cfg = _lab()
    res = run_lab(mpc.design("lab"), cfg)
    obs = np.stack([res.y[0, :, 0], res.v[0, :, 0], res.y[0, :, 1], res.v[0, :, 1]], -1)
    warm = mpc.design("lab")
    got = np.array([warm.scalar(z) for z in obs])
    cold = np.array([mpc.design("lab").scalar(z) for z in obs[::50]])
    np.testing.assert_allclose(got[::50], cold, atol=1e-9)
    np.testing.assert_allclose(got, res.V_cmd[0], atol=1e-9)
    assert warm.stats.failures == 0 and warm.stats.solves == len(obs)


def test_a_failed_solve_gives_the_lqr_voltage_and_is_counted():
    m = mpc.design("lab", iter_limit=0)
    z = np.array([0.2, 0.8, 0.05, 0.3])
    assert m.scalar(z) == pytest.approx(float(np.clip(-m.K @ z, -10, 10)))
    assert m.stats.failures == 1
    assert math.isnan(m.scalar([math.nan, 0, 0, 0]))
    with warnings.catch_warnings():     # a diverged (inf) state: NaN out, no numpy warning
        warnings.simplefilter("error")
        assert math.isnan(m.scalar([math.inf, 0.0, 0.0, 0.0]))


def test_jit_vmap_and_numpy_agree():
    m = mpc.design("lab")
    zb = np.random.default_rng(0).normal(0, [0.05, 0.2, 0.05, 0.3], (6, 4))
    a = np.asarray(jax.jit(jax.vmap(lambda c, z: c(z), in_axes=(None, 0)))(m, zb))
    np.testing.assert_allclose(a, m(zb, np), atol=1e-12)
    assert np.all(np.abs(a) <= 10.0)


@pytest.mark.parametrize("kw, said", [
    ({"block": 0}, "block = 0 is out of range"),
    ({"x_max": 2.0}, "x_max = 2 is out of range: allowed \\(0, 1\\] m"),
    ({"horizon": 1e4}, "horizon = 10000"),
    ({"period": -1.0}, "period = -1 is out of range"),
])
def test_bad_designs_are_one_line(kw, said):
    with pytest.raises(PendulabError, match=said) as err:
        mpc.design("lab", **kw)
    assert "\n" not in str(err.value)


def test_the_mpc_survives_the_protocol_taps_in_the_lab():
    res = run_lab(mpc.design("lab"), _lab(duration=6.0, taps="2:+14deg,4:-14deg"))
    assert res.survived == 1
    assert np.abs(res.z[0, :, 0]).max() < 0.3


# -- the safety filter ---------------------------------------------------------------

def _brute_force_safe(f: SafetyFilter, z, u, rows=3):
    """Whether ``u`` and then the backup keep the prediction inside the limits, by
    stepping the discretised model (no prediction matrices)."""
    Ad, Bd = _plant()
    K = np.asarray(f.K)
    lim = np.asarray(f.limits)
    x = Ad @ z + Bd[:, 0] * u
    for _ in range(f.M.shape[0]):
        vals = np.array([x[0], x[2], -K @ x])[:rows]
        if np.any(np.abs(vals) > lim[:rows] + 1e-9):
            return False
        x = Ad @ x + Bd[:, 0] * (-K @ x)
    return True


def test_the_filter_is_the_identity_where_the_voltage_is_safe():
    pol = lqr.design("lab")
    f = safety_filter(pol)
    rng = np.random.default_rng(2)
    zs = rng.normal(0, [0.01, 0.02, 0.005, 0.02], (50, 4))
    np.testing.assert_array_equal(np.asarray(f(zs)), np.asarray(pol(zs)))
    np.testing.assert_allclose(jax.jacfwd(f)(jnp.zeros(4)), jax.jacfwd(pol)(jnp.zeros(4)))


def test_the_filters_interval_is_the_brute_force_one():
    f = safety_filter(pl.controllers.constant(10.0), horizon=0.4)
    rng = np.random.default_rng(3)
    checked = 0
    for z in rng.normal(0, [0.1, 0.4, 0.03, 0.3], (12, 4)):
        lo, hi = (float(a) for a in f.interval(jnp.asarray(z)))
        for u in np.linspace(-10, 10, 41):
            inside = lo - 1e-9 <= u <= hi + 1e-9
            assert inside == _brute_force_safe(f, z, u), (z, u, lo, hi)
            checked += 1
    assert checked == 12 * 41


def test_the_filter_stops_a_controller_that_drives_off_the_track():
    pol = pl.controllers.constant(-6.0)
    cfg = _lab(duration=6.0, taps=None)
    bare, filt = run_lab(pol, cfg), run_lab(safety_filter(pol), cfg)
    assert bare.survived == 0
    assert filt.survived == 1
    assert filt.intervention_share > 0.2   # the filter alone balances it (42 %)
    log = filt.log(0)
    assert "V_policy" in log.extra
    np.testing.assert_allclose(log.extra["V_policy"], -6.0)


def test_no_intervention_around_a_balancing_lqr():
    res = run_lab(safety_filter(lqr.design("lab")), _lab(duration=6.0, taps=None))
    assert res.survived == 1 and res.intervention_share == 0.0


def test_where_nothing_is_safe_the_backup_drives():
    f = safety_filter(pl.controllers.constant(10.0))
    z = jnp.asarray([0.29, 2.0, 0.2, 1.0])
    assert not bool(f.feasible(z))
    assert float(f(z)) == pytest.approx(float(np.clip(-np.asarray(f.K) @ np.asarray(z), -10,
                                                      10)))


@pytest.mark.parametrize("args, said", [
    ((3.0,), "controller: expected a Policy"),
    ((None,), "controller: expected a Policy"),
])
def test_bad_filters_are_one_line(args, said):
    with pytest.raises(PendulabError, match=said):
        safety_filter(*args)
    f = safety_filter(lqr.design("lab"))
    with pytest.raises(PendulabError, match="already filtered"):
        safety_filter(f)
    with pytest.raises(PendulabError, match="tap = -1"):
        safety_filter(lqr.design("lab"), tap=-1.0)


@pytest.mark.slow
def test_lab_cli_safety_filter_and_mpc(capsys, tmp_path):
    out = tmp_path / "lab"
    code = main(["lab", "--policy", "mpc", "--policy", "lqr", "--safety-filter", "--runs",
                 "1", "--duration", "4", "--no-plots", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "mpc+filter" in text and "lqr+filter" in text and "filter intervened" in text
    summary = (out / "summary.md").read_text()
    assert "the safety filter changed the controller's voltage at" in summary
    log = read_log(out / "lqr_filter" / "run-1.csv")
    assert "V_policy" in log.extra


@pytest.mark.slow
def test_rig_runs_the_mpc_and_the_filter(capsys, tmp_path):
    for extra, name in ((["--policy", "mpc"], "m"), (["--policy", "lqr", "--safety-filter"],
                                                     "f")):
        code = main(["rig", "--board", "virtual:quanser-ip02", "--duration", "2", "--out",
                     str(tmp_path / name), *extra])
        text = capsys.readouterr().out
        assert code == 0 and "completed after 2.000 s" in text, text


@pytest.mark.slow
def test_a_solver_failure_in_the_rig_loop_drives_the_lqr_and_is_reported(tmp_path,
                                                                         monkeypatch):
    """Fault injection: an MPC whose every solve fails (DAQP's exit flag -4, its
    iteration limit) balances on the virtual board as the rig-rate LQR it falls back to,
    and rig.json counts each failure."""
    import json

    import daqp

    from pendulab.rig.backend import open_backend
    from pendulab.rig.config import load_rig
    from pendulab.rig.loop import run_rig

    rig = load_rig()
    broken = mpc.design("lab")
    real = daqp.solve
    monkeypatch.setattr(mpc.daqp, "solve", lambda H, f, *a, **k: (
        np.zeros(len(f)), 0.0, -4, {"iterations": 1000, "lam": np.zeros(len(a[1]))}))
    result = run_rig(broken, open_backend("virtual:quanser-ip02", rig, duration=2.0), rig,
                     tmp_path / "r", duration=2.0)
    assert result.survived
    saved = json.loads((tmp_path / "r" / "rig.json").read_text())["solver"]
    assert saved["solves"] == saved["failures"] == result.rows
    monkeypatch.setattr(mpc.daqp, "solve", real)
    good = run_rig(mpc.design("lab"), open_backend("virtual:quanser-ip02", rig,
                                                   duration=2.0), rig, tmp_path / "g",
                   duration=2.0)
    assert good.solver["failures"] == 0 and good.solver["solves"] == good.rows


@pytest.mark.slow
def test_atlas_runs_filtered_controllers(capsys, tmp_path):
    code = main(["atlas", "--controller", "lqr", "--safety-filter", "--runs", "2",
                 "--iterations", "1", "--knob", "B_c", "--no-joint", "--no-tap",
                 "--no-progress", "--out", str(tmp_path / "a")])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "lqr+filter" in (tmp_path / "a" / "atlas.md").read_text()


def test_the_nonlinear_mpc_without_casadi_says_how_to_install_it(monkeypatch):
    """The ``nmpc`` extra absent: one line naming the package and the install command."""
    import importlib

    import pendulab._internal.optional as optional
    from pendulab.nmpc import design_nmpc

    real = importlib.import_module

    def no_casadi(name, *a, **k):
        if name == "casadi":
            raise ImportError("No module named 'casadi'")
        return real(name, *a, **k)

    monkeypatch.setattr(optional.importlib, "import_module", no_casadi)
    with pytest.raises(PendulabError, match=r"nmpc needs CasADi, which is not installed: "
                                            r"pip install -e \"\.\[nmpc\]\""):
        design_nmpc()
