"""The mismatch atlas (issue 13): knobs, lock-step bisection, success definitions,
the uncertainty table, the command and its files."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab import controllers, lqr
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.evaluate.core import DEFAULT_BOX, eval_settings, initial_states, pair_metrics
from pendulab.params import Params
from pendulab.robustness.atlas import imperfection_config, run_atlas
from pendulab.robustness.atlas_report import CSV_COLUMNS, write_atlas
from pendulab.robustness.bisect import bisect_lockstep
from pendulab.robustness.knobs import select_knobs
from pendulab.robustness.uncertainty import load_uncertainty
from pendulab.virtual_lab.config import LabConfig, load_config
from pendulab.virtual_lab.lab import run_lab

RUNS = 16


@pytest.fixture(scope="module")
def ctrl():
    return lqr.design("lab")


@pytest.fixture(scope="module")
def bad(ctrl):
    """The LQR with its cart gains cut to 30 %: balances nominally, but fragile."""
    return controllers.linear(np.asarray(ctrl.metadata["K"]) * [0.3, 0.3, 1.0, 1.0])


def test_bisection_finds_a_known_threshold():
    """A synthetic success that drops at a known value, on a log1p knob, a linear knob
    and an integer knob at once; a knob whose threshold lies past its end is not broken."""
    cfg = LabConfig()
    knobs = select_knobs(cfg, ["B_c+", "m_c-", "delay", "K_m+"])
    thresholds = [2.0, -0.3, 17, 50.0]          # K_m+ is searched only up to +9
    calls = []

    def evaluate(points):
        calls.append(len(points))
        return [64 if abs(v) < abs(thresholds[i]) else 10 for i, v in points]

    res = bisect_lockstep(knobs, evaluate, 64, lambda k, n: k / n < 0.5, iterations=14)
    b, m, d, km = res
    assert b.broken and b.last_ok < 2.0 <= b.value and b.value - b.last_ok < 2e-3 * 10
    assert m.broken and m.last_ok > -0.3 >= m.value and m.last_ok - m.value < 1e-3
    assert d.broken and (d.last_ok, d.value) == (16, 17)       # whole numbers, adjacent
    assert not km.broken and km.value == 9.0
    assert max(calls) == 4 and len(calls) <= 15                # lock-step: one call a step


@pytest.mark.parametrize("preset", ["quanser-ip02", "ideal"])
def test_every_knob_end_is_a_valid_configuration(preset):
    """32 knobs; each imperfection's search end is a configuration the lab accepts, and
    the start of each is the preset's own value."""
    cfg = load_config(preset)
    knobs = select_knobs(cfg)
    assert len(knobs) == 32 and len([k for k in knobs if k.kind == "parameter"]) == 24
    for k in knobs:
        if k.kind == "imperfection":
            imperfection_config(cfg, k, k.end)
            if k.name != "cutoff" or cfg.sensors.velocity == "filter":
                assert imperfection_config(cfg, k, k.start)[0] == cfg


@pytest.mark.slow
def test_breaking_value_agrees_with_a_direct_check(ctrl):
    """l_p+ breaks the LQR under the criterion; evaluate's own pair_metrics (a second
    method) gives success >= level just below and < level at the breaking value."""
    a = run_atlas({"lqr": ctrl}, runs=RUNS, knobs=["l_p+"], joint=False, tap=False,
                  iterations=6)
    row = a.rows[0]
    assert row.status == "broken" and 0 < row.last_ok < row.value
    s = eval_settings(episodes=RUNS)
    z0 = initial_states(RUNS, DEFAULT_BOX, 0)
    l_p = Params().l_p

    def direct(delta):
        return pair_metrics("lab", ctrl, z0, s, name="lqr").successes if delta is None else \
            pair_metrics("lab", ctrl, z0, eval_settings(
                episodes=RUNS, params=Params(l_p=l_p * (1 + delta))), name="lqr").successes

    assert direct(row.last_ok) / RUNS >= 0.5
    assert direct(row.value) == row.successes and row.successes / RUNS < 0.5
    assert row.ci[0] <= row.successes / RUNS <= row.ci[1]


@pytest.mark.slow
def test_protocol_breaking_delay_agrees_with_run_lab(ctrl):
    """Protocol success on a short preset: the loop delay at which the LQR breaks agrees
    with the virtual lab's own run_lab one sample below and at the breaking value."""
    cfg = load_config("quanser-ip02").replace(protocol={"duration": 4.0, "runs": 8})
    a = run_atlas({"lqr": ctrl}, cfg, runs=8, success="protocol", knobs=["delay=60"],
                  joint=False, tap=False)
    row = a.rows[0]
    assert row.status == "broken" and row.last_ok == row.value - 1
    for d, ok in ((row.last_ok, True), (row.value, False)):
        got = run_lab(ctrl, cfg.replace(loop={"delay": int(d)})).survived
        assert (got / 8 >= 0.5) is ok


@pytest.mark.slow
def test_robust_within_range_and_lqr_beats_a_bad_controller(ctrl, bad):
    """The LQR is not broken by B_c up to +900 %; the detuned controller breaks earlier
    (and at the plausible size or not, consistently with its own count)."""
    a = run_atlas({"lqr": ctrl, "bad": bad}, runs=RUNS, knobs=["B_c+"], joint=False,
                  tap=False, iterations=5)
    good, weak = a.rows
    assert good.status == "not broken" and good.value == 9.0 and good.successes / RUNS >= 0.5
    assert weak.status == "broken" and weak.value < 9.0
    for r in a.rows:
        assert r.breaks_at_plausible == (r.plausible_successes / RUNS < 0.5)


def test_uncertainty_table_is_strict(tmp_path):
    u = load_uncertainty()
    assert u.parameters["B_c"] == (-0.5, 0.5) and u.parameters["m_c"] == (-0.02, 0.02)
    f = tmp_path / "u.toml"
    f.write_text("[parameters]\nB_c = [-0.2, 1.0]\n")
    assert load_uncertainty(f).parameters["B_c"] == (-0.2, 1.0)
    for text, msg in (("[parameters]\nB_x = 0.1\n", "unknown key B_x"),
                      ("[parameter]\n", "unknown key parameter"),
                      ("[parameters]\nm_c = 1.5\n", "m_c = 1.5 is out of range: allowed "
                                                    "[0, 0.999]"),
                      ("[imperfections]\ndelay = -1\n", "delay = -1 is out of range"),
                      ("[parameters\n", "invalid TOML")):
        f.write_text(text)
        with pytest.raises(PendulabError, match=msg.replace("[", r"\[")):
            load_uncertainty(f)


@pytest.mark.parametrize("args, msg", [
    (["--level", "1.5"], "level = 1.5 is out of range: allowed (0, 1)"),
    (["--level", "0"], "level = 0 is out of range"),
    (["--knob", "B_x"], "--knob = 'B_x' is out of range"),
    (["--knob", "m_c-=-1.5"], "m_c- limit = -1.5 is out of range: allowed [-0.999, 0)"),
    (["--success", "lab"], "success = 'lab' is out of range: allowed one of criterion"),
    (["--runs", "0"], "runs = 0 is out of range"),
])
def test_cli_bad_input_is_one_line(args, msg, tmp_path, capsys):
    code = main(["atlas", "--controller", "lqr", "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and msg in err and "Traceback" not in err


@pytest.mark.slow
def test_outputs_exist_and_agree(ctrl, bad, tmp_path):
    """Every file is written; the CSV, JSON and the rows agree; breaks-at-plausible is
    the plausible count against the level; the charts are PNGs."""
    cfg = load_config("quanser-ip02").replace(protocol={"duration": 4.0})
    a = run_atlas({"lqr": ctrl, "bad": bad}, cfg, runs=4, knobs=["B_c+", "K_t-", "friction",
                                                                "tap"], iterations=2)
    paths = write_atlas(a, tmp_path)
    names = {p.name for p in paths}
    assert {"atlas.csv", "atlas.md", "atlas.json", "tornado.png", "tornado-lqr.png",
            "tornado-bad.png"} <= names
    for p in paths:
        assert p.stat().st_size > 100
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader((tmp_path / "atlas.csv").open()))
    data = json.loads((tmp_path / "atlas.json").read_text())
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == len(data["rows"]) == 2 * 4
    for r, j, row in zip(rows, data["rows"], a.rows, strict=True):
        assert r["knob"] == j["knob"] == row.knob.name and r["status"] == j["status"]
        assert int(r["plausible_successes"]) == j["plausible_successes"]
        assert (r["breaks_at_plausible"] == "True") == (int(r["plausible_successes"]) / 4
                                                         < 0.5)
        if j["breaking_value"] is not None:
            assert math.isclose(float(r["breaking_value"]), j["breaking_value"], rel_tol=1e-5)
    assert len(data["joint_worst_case"]) == 2 and len(data["largest_tap"]) == 2
    assert "| lqr | B_c+ | not broken | beyond +900 % |" in (tmp_path / "atlas.md").read_text()


def test_a_batch_that_does_not_fit_the_memory_is_one_line(tmp_path, capsys, monkeypatch):
    """The lab's batched call is estimated before it runs (a 100 kB machine here)."""
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", "100000")
    out = tmp_path / "a"
    code = main(["atlas", "--controller", "lqr", "--knob", "delay", "--runs", "4",
                 "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and err.startswith("pendulab: error: atlas: --runs = 4 needs about")
    assert "lower --runs" in err and not (out / "atlas.csv").exists()


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0, 1, 3])
def test_the_traced_delay_gives_the_compiled_delays_voltages(delay):
    """The atlas's ring buffer (one program for every delay) against the lab's FIFO."""
    import dataclasses

    import jax.numpy as jnp

    from pendulab.virtual_lab.draws import run_keys, true_params
    from pendulab.virtual_lab.kernel import run_kernel, shared_inputs
    from pendulab.virtual_lab.lab import loop_static

    cfg = load_config("ideal").replace("test", loop={"delay": delay},
                                       protocol={"runs": 2, "duration": 3.0, "taps": ()})
    shared = shared_inputs(cfg, [])
    keys = jnp.stack([k[2] for k in run_keys(cfg.protocol.seed, 2)])
    z0 = jnp.asarray([[0.0, 0.0, 0.05, 0.0], [0.01, 0.0, -0.04, 0.1]])
    p = true_params(cfg, Params())
    ctrl = lqr.design("lab")
    fifo = run_kernel(ctrl, shared, p, z0, keys, s=loop_static(cfg))
    ring_static = dataclasses.replace(loop_static(cfg), delay=0, ring=16)
    ring = run_kernel(ctrl, {**shared, "delay": jnp.asarray(delay)}, p, z0, keys,
                      s=ring_static)
    for a, b in zip(fifo[0], ring[0], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(fifo[1]), np.asarray(ring[1]))


@pytest.mark.slow
def test_the_tap_peak_is_measured_on_the_bisections_own_runs(ctrl):
    """The largest tap's peak deflection comes from the runs that judged the tap (no
    second lab run): the kernel's window maximum is the virtual lab's own metric of the
    same runs (the lab's loop with the atlas's static part, so the same program)."""
    import dataclasses
    import math as m

    from pendulab.robustness.atlas_runs import (
        lab_base,
        lab_point,
        lab_successes,
        mid_run_sample,
        peak_window,
    )
    from pendulab.virtual_lab.draws import initial_states as lab_starts
    from pendulab.virtual_lab.lab import loop_static
    from pendulab.virtual_lab.sections import Tap

    cfg = load_config("quanser-ip02").replace("test", protocol={"runs": 3, "duration": 6.0,
                                                                "taps": ()})
    base = lab_base(cfg, Params(), lab_starts(cfg), [ctrl])
    pt = lab_point(base, 0, tap_deg=9.0)
    # the lab's own loop as the atlas runs it: no friction term when there is no friction
    pt = dataclasses.replace(pt, static=dataclasses.replace(loop_static(cfg), delay=0,
                                                            ring=pt.static.ring))
    res = lab_successes(base, [pt], window=peak_window(cfg))
    assert res.shape == (1, 2) and res[0, 0] == 3
    assert lab_successes(base, [pt]).tolist() == [3]          # the same survivals without
    tapped = cfg.replace("test", protocol={
        "taps": (Tap(mid_run_sample(cfg) * cfg.period, m.radians(9.0)),)})
    lab = run_lab(ctrl, tapped, Params())
    want = max(r.tap_peaks[-1] for r in lab.metrics)
    assert lab.survived == 3 and 0.5 * m.radians(9.0) > want > 0
    assert res[0, 1] == pytest.approx(want, rel=2e-3)


@pytest.mark.slow
def test_new_programs_run_beside_compiled_ones(ctrl, bad):
    """A call whose program is new (another controller rate) runs in a worker thread
    beside the compiled ones: every point's survivals are those of one call per point."""
    from pendulab.robustness.atlas_points import imperfection_config
    from pendulab.robustness.atlas_runs import lab_base, lab_point, lab_successes
    from pendulab.virtual_lab.draws import initial_states as lab_starts

    cfg = load_config("quanser-ip02").replace("test", protocol={"runs": 2, "duration": 3.0,
                                                                "taps": ()})
    base = lab_base(cfg, Params(), lab_starts(cfg), [ctrl, bad])
    rate = next(k for k in select_knobs(cfg, ["rate"]))
    pts = [lab_point(base, 0), lab_point(base, 1)]
    pts += [lab_point(base, c, imperfection_config(cfg, rate, v)[0])
            for c, v in ((0, 8), (1, 8), (0, 40))]
    widths: dict = {}
    lab_successes(base, pts[:2], widths)                     # the base program compiled
    together = lab_successes(base, pts, widths)
    alone = [int(lab_successes(base, [p])[0]) for p in pts]
    assert together.tolist() == alone and together.dtype == np.int64


def test_the_joint_search_finds_the_worst_corner_of_a_monotone_box():
    """Beyond ENUMERATE_CORNERS the joint worst case is a local search: where each
    parameter moves success one way whatever the others do (here a random separable
    score, and one with interactions that keep each direction's sign), it finds the
    enumeration's worst corner, screening a small share of the corners."""
    import itertools

    from pendulab.robustness.corners import ENUMERATE_CORNERS, worst_corner

    rng = np.random.default_rng(3)
    n = 12
    w = rng.normal(size=n)
    pair = rng.uniform(0, 0.1, (n, n)) * np.sign(np.outer(w, w))  # reinforcing each sign
    calls = []

    def score(cs):
        calls.append(len(cs))
        b = np.asarray(cs, float)
        return [(float(v),) for v in b @ w + np.einsum("ki,ij,kj->k", b, pair, b)]

    corner, seen = worst_corner(score, n)
    steps = len(calls)
    every = list(itertools.product((0, 1), repeat=n))
    keys = score(every)
    assert corner == every[int(np.argmin([k[0] for k in keys]))]
    assert 2**n > ENUMERATE_CORNERS and seen <= 4 * (n + 1) * n and steps <= n + 3
    assert worst_corner(lambda cs: [(sum(c),) for c in cs], 4) == ((0, 0, 0, 0), 16)
