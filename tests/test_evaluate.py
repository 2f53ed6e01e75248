"""pendulab.evaluate and the `evaluate` command: cross-evaluation of controllers x models.

What is checked: every per-run metric against a direct NumPy computation on recorded
`pendulab.simulation` trajectories (success, steps survived, max |x|, RMS voltage, total
variation, settling time); the aggregation (median over settled runs only, diverged runs
explicit); an LQR designed on the lab model succeeds on the whole training box on the lab
model; a zero and a destabilising controller fail, with intervals excluding 0.5; the
Clopper-Pearson bounds against SciPy and their closed forms; determinism and pairing
(the same initial states for every pair); the report files (CSV, markdown, PNGs); every
bad input as a one-line PendulabError, through the API and the command.

All runs use the default 20 s horizon so the compiled kernels are shared between tests.
"""

from __future__ import annotations

import csv
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
import typer
from typer.testing import CliRunner

import pendulab  # noqa: F401  (enables float64)
from pendulab import lqr
from pendulab.cli.evaluate import evaluate_cmd
from pendulab.controllers import Policy, linear, linear_as_mlp, zero
from pendulab.errors import PendulabError
from pendulab.evaluate import (
    CSV_COLUMNS,
    DEFAULT_BOX,
    eval_settings,
    evaluate,
    initial_states,
    pair_metrics,
    write_report,
)
from pendulab.simulation import parse_box, simulate
from pendulab.stats import clopper_pearson

DURATION = 20.0
H = 0.01
N = 2000


@pytest.fixture(scope="module")
def K_lab() -> np.ndarray:
    return np.asarray(lqr.design("lab").metadata["K"])


@pytest.fixture(scope="module")
def controllers(K_lab) -> dict[str, Policy]:
    """A paper-shaped ReLU net computing the lab LQR, V = 0, and V = +K z (destabilising)."""
    return {"lqr-net": linear_as_mlp(K_lab), "zero": zero(), "destab": linear(-K_lab)}


@pytest.fixture(scope="module")
def results(controllers):
    return evaluate(controllers, ["lab", "lti"], episodes=200, duration=DURATION, seed=0)


def by_pair(results):
    return {(r.controller, r.model): r for r in results}


# -- per-run metrics against recorded trajectories ---------------------------------------
def direct_metrics(traj, hold_steps: int, settle_alpha: float = 0.01):
    """The documented metrics, computed on recorded trajectories (n_states, N+1, 4)."""
    x, a, V = traj.z[..., 0], traj.z[..., 2], traj.V[..., :N]  # V[N] is not held
    inside = (np.abs(x) <= 0.2) & (np.abs(a) <= 0.2)
    steps = np.where(inside[:, 0], np.cumprod(inside[:, 1:], axis=1).sum(axis=1), 0)
    out = ~(np.abs(a) <= settle_alpha)
    last_out = np.array([np.flatnonzero(o).max() if o.any() else -1 for o in out])
    k_s = last_out + 1
    settled = N - k_s >= hold_steps
    return {
        "success": inside.all(axis=1),
        "steps": steps,
        "max_abs_x": np.abs(x).max(axis=1),
        "rms_voltage": np.sqrt(np.mean(V**2, axis=1)),
        "voltage_tv_per_s": np.abs(np.diff(V, axis=1)).sum(axis=1) / DURATION,
        "settling_time": np.where(settled, k_s * H, np.nan),
        "settled": settled,
    }


#: Initial states: inside the box (succeed, settle), a fast start that leaves through
#: x or alpha, one outside the bounds from the start (0 steps), one that settles late.
STATES = np.array([
    [0.0, 0.0, 0.05, 0.0],
    [0.06, -0.07, -0.07, 0.08],
    [0.0, 0.0, 0.15, 1.5],
    [0.15, 0.8, 0.0, 0.0],
    [0.25, 0.0, 0.0, 0.0],
    [-0.1, 0.0, 0.19, -0.5],
])


@pytest.mark.slow
@pytest.mark.parametrize(("name", "model", "hold"), [("lqr-net", "lab", 1.0),
                                                     ("lqr-net", "lti", 19.5),
                                                     ("destab", "lab", 1.0)])
def test_per_run_metrics_match_recorded_trajectories(controllers, name, model, hold):
    s = eval_settings(duration=DURATION, settle_hold=hold)
    m = pair_metrics(model, controllers[name], STATES, s, name=name)
    traj = simulate(model, controllers[name], STATES, DURATION, check_finite=False)
    ref = direct_metrics(traj, round(hold / H))
    for key in ("success", "steps", "settled"):
        np.testing.assert_array_equal(m.per_run[key], ref[key], err_msg=key)
    for key in ("max_abs_x", "rms_voltage", "voltage_tv_per_s", "settling_time"):
        np.testing.assert_allclose(m.per_run[key], ref[key], rtol=1e-9, atol=1e-12,
                                   err_msg=key)
    assert not m.per_run["diverged"].any()
    # the case mix is what the parametrization promises (the test is not vacuous)
    if name == "lqr-net":
        assert 0 < m.successes < len(STATES) and m.per_run["steps"][4] == 0
        assert m.per_run["steps"].min() < N
    else:
        assert m.successes == 0 and np.all(m.per_run["voltage_tv_per_s"] >= 0)
    if hold == 19.5:  # a hold that only the fastest runs meet: settled and unsettled runs
        assert 0 < m.per_run["settled"].sum() < len(STATES)


def test_aggregates_use_settled_runs_only_and_flag_divergence(controllers):
    s = eval_settings(duration=DURATION, settle_hold=19.5)
    m = pair_metrics("lti", controllers["lqr-net"], STATES, s)
    per = m.per_run
    settled = per["settled"]
    assert m.settling_time == np.median(per["settling_time"][settled])
    assert m.settled_fraction == settled.mean()
    assert np.isnan(per["settling_time"][~settled]).all()
    assert m.mean_steps == per["steps"].mean() and m.max_abs_x == per["max_abs_x"].max()
    # a controller whose voltage is NaN: every run diverges, and says so (a callable: a
    # Policy with a NaN bias is refused when it is made)
    def nan_voltage(z):
        return jnp.full(jnp.shape(z)[:-1], jnp.nan)
    d = pair_metrics("lti", nan_voltage, STATES, s)
    assert d.n_diverged == len(STATES) and d.successes == 0
    assert d.max_abs_x == math.inf and math.isnan(d.rms_voltage)
    assert math.isnan(d.voltage_tv_per_s) and math.isnan(d.settling_time)
    assert d.settled_fraction == 0.0


# -- success on the training box -------------------------------------------------------
@pytest.mark.slow
def test_lqr_succeeds_on_the_training_box(results):
    r = by_pair(results)[("lqr-net", "lab")]
    assert r.n == 200 and r.successes == 200 and r.ci_low > 0.95
    assert r.mean_steps == N and r.n_steps == N and r.max_abs_x < 0.2
    assert r.settled_fraction == 1.0 and 0 < r.settling_time < 5.0
    assert 0 < r.rms_voltage < 10 and 0 < r.voltage_tv_per_s < 100 and r.n_diverged == 0


@pytest.mark.parametrize(("name", "model"), [("zero", "lab"), ("zero", "lti"),
                                             ("destab", "lab"), ("destab", "lti")])
def test_bad_controllers_fail(results, name, model):
    r = by_pair(results)[(name, model)]
    assert r.successes == 0 and r.ci_high < 0.5 and r.ci_low == 0.0
    assert r.mean_steps < 200 and r.settled_fraction == 0.0 and math.isnan(r.settling_time)


# -- confidence intervals -------------------------------------------------------------
@pytest.mark.parametrize(("k", "n"), [(0, 200), (200, 200), (1, 10), (37, 50), (5, 7)])
def test_clopper_pearson(k, n):
    lo, hi = clopper_pearson(k, n)
    ci = scipy.stats.binomtest(k, n).proportion_ci(0.95, method="exact")
    assert (lo, hi) == (ci.low, ci.high)
    # the definition: P(X >= k | lo) = P(X <= k | hi) = 2.5 % (closed forms at the ends)
    if k == 0:
        assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-10)
    elif k == n:
        assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / n), rel=1e-10)
    else:
        assert scipy.stats.binom.sf(k - 1, n, lo) == pytest.approx(0.025, rel=1e-6)
        assert scipy.stats.binom.cdf(k, n, hi) == pytest.approx(0.025, rel=1e-6)


def test_result_intervals_are_clopper_pearson(results):
    for r in results:
        assert (r.ci_low, r.ci_high) == clopper_pearson(r.successes, r.n)
        assert r.success_rate == r.successes / r.n


# -- determinism and pairing ---------------------------------------------------------------
def rows(results):
    return [json.dumps(r.as_row(), default=str) for r in results]  # NaN-safe comparison


def test_deterministic_and_paired(results, controllers):
    again = evaluate(controllers, ["lab", "lti"], episodes=200, duration=DURATION, seed=0)
    assert rows(again) == rows(results)
    z0 = initial_states(200, DEFAULT_BOX, 0)
    assert np.all(np.abs(z0) < 0.08)
    for r in results:  # every pair started from the same states
        np.testing.assert_array_equal(r.initial_states, z0)
    # one pair alone gives the numbers it gave inside the full evaluation
    alone = evaluate({"destab": controllers["destab"]}, ["lti"], duration=DURATION)
    assert rows(alone) == rows([by_pair(results)[("destab", "lti")]])
    other = initial_states(200, DEFAULT_BOX, 1)
    assert not np.array_equal(other, z0)


def test_box_forms():
    lo, hi = parse_box((-0.1, 0.2))
    assert lo.tolist() == [-0.1] * 4 and hi.tolist() == [0.2] * 4
    lo, hi = parse_box([[-1, -2, -3, -4], [1, 2, 3, 4]])
    assert lo.tolist() == [-1, -2, -3, -4] and hi.tolist() == [1, 2, 3, 4]
    z = initial_states(500, [[-1, -2, -3, -4], [1, 2, 3, 4]], 3)
    assert np.all(np.abs(z) <= [1, 2, 3, 4]) and np.all(np.abs(z).max(axis=0) > [0.9, 1.8,
                                                                                 2.7, 3.6])


# -- the report ------------------------------------------------------------------------
@pytest.mark.slow
def test_report_files(results, tmp_path):
    paths = write_report(results, tmp_path / "eval", plot_duration=5.0)
    out = tmp_path / "eval"
    with (out / "metrics.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == CSV_COLUMNS and len(table) == 6
    for row, r in zip(table, results, strict=True):
        assert (row["controller"], row["model"]) == (r.controller, r.model)
        assert int(row["successes"]) == r.successes
        assert float(row["ci_high"]) == pytest.approx(r.ci_high, rel=1e-9)
        assert row["settling_time"] == "nan" if math.isnan(r.settling_time) else (
            float(row["settling_time"]) == pytest.approx(r.settling_time))
    md = (out / "metrics.md").read_text()
    assert "| lqr-net | lab | 200/200 | 100.0 [98.2, 100.0] |" in md
    assert "not settled" in md and "Clopper-Pearson" in md
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["trajectories_destab.png", "trajectories_grid.png",
                    "trajectories_lqr-net.png", "trajectories_zero.png"]
    for p in pngs:
        assert (out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({p})" in md
    assert set(paths) == {out / "metrics.csv", out / "metrics.md", *(out / p for p in pngs)}
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries


# -- the command ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def app() -> typer.Typer:
    app = typer.Typer()
    app.command()(evaluate_cmd)
    return app


def invoke(app, *args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.slow
def test_command_writes_report(app, tmp_path, K_lab):
    lqr.design("lab").save(tmp_path / "lab.json")
    zero().save(tmp_path / "zero.json")
    out = tmp_path / "eval"
    res = invoke(app, "--policy", tmp_path / "lab.json", "--policy", tmp_path / "zero.json",
                 "--model", "lab", "--model", "lti", "--episodes", 40, "--seed", 3,
                 "--box", "-0.05,0.05", "--plot-duration", 3, "--out", out)
    assert res.exit_code == 0, res.output + repr(res.exception)
    with (out / "metrics.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [(r["controller"], r["model"]) for r in table] == [
        ("lab", "lab"), ("lab", "lti"), ("zero", "lab"), ("zero", "lti")]
    assert table[0]["path"] == str(tmp_path / "lab.json") and table[0]["n"] == "40"
    assert table[0]["successes"] == "40" and table[2]["successes"] == "0"
    assert len(list(out.glob("*.png"))) == 3 and "success   40/40" in res.output
    # the command and the API give the same numbers
    api = evaluate({"lab": Policy.load(tmp_path / "lab.json")}, ["lab"], episodes=40, seed=3,
                   box=(-0.05, 0.05))
    assert float(table[0]["mean_steps"]) == api[0].mean_steps
    assert float(table[0]["rms_voltage"]) == pytest.approx(api[0].rms_voltage, rel=1e-9)


def good_policy(tmp_path):
    path = tmp_path / "p.json"
    zero().save(path)
    return path


@pytest.mark.parametrize(("args", "needle"), [
    ((), "--policy: give at least one"),
    (("--policy", "{tmp}/missing.json"), "not found"),
    (("--policy", "{tmp}/bad.json"), "invalid JSON"),
    (("--policy", "{tmp}/wrong.json"), "format = 'other' is out of range"),
    (("--policy", "{tmp}/p.json", "--policy", "{tmp}/p.json"), "given twice"),
    (("--policy", "{tmp}/p.json", "--model", "nope"), "model = 'nope' is out of range"),
    (("--policy", "{tmp}/p.json", "--episodes", 0), "evaluate: episodes = 0 is out of range: "
                                                     "allowed an integer in [1, 10000000]"),
    (("--policy", "{tmp}/p.json", "--duration", 0.015), "duration = 0.015 is out of range: "
                                                        "allowed a positive integer multiple "
                                                        "of h (0.01 s)"),
    (("--policy", "{tmp}/p.json", "--duration", -1), "evaluate: duration = -1 is out of "
                                                     "range: allowed (0, 3600] s"),
    (("--policy", "{tmp}/p.json", "--box", "0.1,-0.1"), "is inverted"),
    (("--policy", "{tmp}/p.json", "--box", "0.1,0.1"), "is empty"),
    (("--policy", "{tmp}/p.json", "--box", "1,2,3"), "--box = '1,2,3' is out of range: "
                                                     "allowed 2 or 8"),
    (("--policy", "{tmp}/p.json", "--x0", "0,0,a,0"), "--x0 = '0,0,a,0' is out of range: "
                                                      "allowed 4 comma"),
    (("--policy", "{tmp}/p.json", "--seed", -1), "evaluate: seed = -1 is out of range: "
                                                 "allowed an integer >= 0"),
    (("--policy", "{tmp}/p.json", "--settle-hold", 30), "settle_hold = 30 is out of range: "
                                                       "allowed [0, 20] s"),
    (("--policy", "{tmp}/p.json", "--plot-duration", 0.015), "--plot-duration = 0.015 is out "
                                                            "of range: allowed a positive "
                                                            "integer multiple of h"),
    (("--policy", "{tmp}/p.json", "--plot-duration", -2), "--plot-duration = -2 is out of "
                                                          "range: allowed (0, 3600] s"),
    (("--policy", "{tmp}/p.json", "--out", "{tmp}/p.json"), "is not a folder"),
])
def test_command_errors(app, tmp_path, args, needle):
    good_policy(tmp_path)
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "wrong.json").write_text(json.dumps({"format": "other"}))
    res = invoke(app, *(str(a).format(tmp=tmp_path) for a in args))
    err = res.exception
    assert isinstance(err, PendulabError), (res.output, err)
    assert needle in str(err) and "\n" not in str(err)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"controllers": {}}, "give at least one controller"),
    ({"controllers": {"": zero()}}, "controller name = '' is out of range: allowed a "
                                     "non-empty string"),
    ({"controllers": {"a": 3}}, "expected a pendulab Policy"),
    ({"models": []}, "at least one model"),
    ({"models": ["lab", "lab"]}, "given twice"),
    ({"models": ["lab", "LTI"]}, "model = 'LTI' is out of range: allowed one of"),
    ({"episodes": 0}, "evaluate: episodes = 0 is out of range: allowed an integer in "
                      "[1, 10000000]"),
    ({"episodes": 2.5}, "evaluate: episodes = 2.5 is out of range: allowed an integer in "
                        "[1, 10000000]"),
    ({"episodes": True}, "evaluate: episodes = True is out of range"),
    ({"duration": 0.0}, "evaluate: duration = 0 is out of range: allowed (0, 3600] s"),
    ({"h": -0.01}, "evaluate: h = -0.01 is out of range: allowed (0, inf) s"),
    ({"duration": 20.005}, "multiple of h"),
    ({"box": (0.08, -0.08)}, "x interval (0.08, -0.08) is inverted"),
    ({"box": [[0, 0, 0, 0], [1, 1, 0, 1]]}, "alpha interval (0, 0) is empty"),
    ({"box": (0, 1, 2)}, "got shape (3,)"),
    ({"box": (0, math.inf)}, "must be finite"),
    ({"seed": -3}, "evaluate: seed = -3 is out of range: allowed an integer >= 0"),
    ({"params": {"m_c": 1.0}}, "evaluate: params: expected a pendulab Params or None"),
    ({"settle_alpha": 0.0}, "evaluate: settle_alpha = 0 is out of range: allowed (0, inf) rad"),
    ({"settle_hold": -1.0}, "evaluate: settle_hold = -1 is out of range: allowed [0, 20] s"),
    ({"settle_hold": 0.015}, "settle_hold = 0.015 is out of range: allowed a positive "
                             "integer multiple of h"),
    ({"x_bound": -1.0}, "evaluate: x_bound = -1 is out of range: allowed (0, inf) m"),
    ({"alpha_bound": "0.2"}, "evaluate: alpha_bound = '0.2' is out of range: allowed (0, "
                             "inf) rad"),
    ({"voltage_limit": 0}, "evaluate: voltage_limit = 0 is out of range: allowed (0, inf) V"),
])
def test_api_errors(kwargs, needle):
    args = {"controllers": {"zero": zero()}, "models": ["lab"], **kwargs}
    with pytest.raises(PendulabError) as info:
        evaluate(args.pop("controllers"), args.pop("models"), **args)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_pair_and_state_errors(controllers):
    with pytest.raises(PendulabError, match="pair_metrics: settings: expected an EvalSettings"):
        pair_metrics("lab", controllers["zero"], STATES, {"duration": 20.0})
    with pytest.raises(PendulabError, match="initial_states: episodes = -1 is out of range"):
        initial_states(-1)
    with pytest.raises(PendulabError, match=r"initial_states: seed = 0\.5 is out of range"):
        initial_states(3, seed=0.5)


def test_report_errors(results, tmp_path):
    with pytest.raises(PendulabError, match="non-empty list of PairMetrics"):
        write_report([], tmp_path)
    with pytest.raises(PendulabError, match=r"write_report: x0 = \(0, 0, 0.1\) is out of "
                                             r"range: allowed 4 finite numbers"):
        write_report(results, tmp_path, x0=(0, 0, 0.1))
    with pytest.raises(PendulabError, match=r"write_report: plot_duration = 0.015 is out of "
                                             "range: allowed a positive integer multiple"):
        write_report(results, tmp_path, plot_duration=0.015)
    (tmp_path / "file").write_text("")
    with pytest.raises(PendulabError, match="is not a folder"):
        write_report(results, tmp_path / "file")
    other = evaluate({"zero": zero()}, ["lab"], episodes=10, duration=DURATION)
    with pytest.raises(PendulabError, match="different settings"):
        write_report([results[0], other[0]], tmp_path)
