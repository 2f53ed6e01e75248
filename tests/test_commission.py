"""``pendulab commission``: settings, scenarios drawn from a fit, the resumable steps, the
report and the command's one-line errors; one slow end-to-end run on a hidden
development rig (docs/commission.md: the benchmark's seeds 1001-1024 are never used here).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pendulab.cli import main
from pendulab.commission import run as run_mod
from pendulab.commission.config import DEFAULT_CANDIDATES, STEPS, CommissionConfig
from pendulab.commission.report import write_report
from pendulab.commission.scenarios import (
    ABSORBED,
    CERTIFY,
    DESIGN,
    FitSummary,
    draw_scenarios,
    protocol_config,
    training_randomization,
)
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.robustness.uncertainty import default_uncertainty
from pendulab.virtual_lab.unknown import EFFECTS

BOX = {k: tuple(v) for k, v in default_uncertainty().parameters.items()}
FIT = FitSummary(Params().replace(B_c=6.0, K_t=0.007),
                 {"B_c": (5.0, 7.0), "K_t": (0.0065, 0.0075), "B_p": (0.001, 0.004),
                  "F_c": (0.8, 1.2)}, coulomb=1.0)


# -- settings ------------------------------------------------------------------------


@pytest.mark.parametrize(("change", "text"), [
    ({"threshold": 1.5}, "threshold = 1.5 is out of range: allowed (0, 1]"),
    ({"threshold": 0.0}, "threshold = 0 is out of range"),
    ({"scenarios": 10}, "scenarios = 10 is out of range"),
    ({"chirp_amplitude": 0.3}, "chirp_amplitude = 0.3 is out of range"),
    ({"candidates": ((1.0, 2.0),)}, "candidates = [1.0, 2.0] is out of range"),
    ({"candidates": ((1.0, 1.0, 1.0, 1.0, 0.0),)}, "R > 0"),
    ({"fit": ()}, "fit = '()' is out of range"),
    ({"runs": 2, "scenarios": 20}, "at least 100 protocol runs"),
    ({"taps": "10:+5deg"}, "taps = '10:+5deg' is out of range"),
    ({"recipes": ("fast",)}, "recipes = 'fast' is out of range"),
    ({"train_episodes": 10}, "train_episodes = 10 is out of range"),
    ({"cutoff_hz": 0.0}, "cutoff_hz = 0 is out of range: allowed [1, 100]"),
    ({"cutoff_hz": float("nan")}, "cutoff_hz = nan is out of range"),
    ({"cutoff_hz": 300.0}, "cutoff_hz = 300 is out of range"),
    ({"tune": 5}, "tune = 5 is out of range: allowed 0 (off) or 10 to 10000"),
    ({"tune": -1}, "tune = -1 is out of range"),
    ({"tune_scenarios": 13}, "tune_scenarios = 13 is out of range: allowed an integer in [1, 12]"),
    ({"compensation": -0.5}, "compensation = -0.5 is out of range: allowed [0, 2]"),
    ({"compensation_velocity": 0.0}, "compensation_velocity = 0 is out of range: allowed "
                                     "(0, 1] m/s"),
])
def test_settings_are_checked_in_one_line(change, text):
    with pytest.raises(PendulabError, match=None) as err:
        CommissionConfig(**change)
    assert text in str(err.value) and "\n" not in str(err.value)


@pytest.mark.slow
def test_a_setting_redoes_its_step_and_those_after_it_only():
    base = run_mod.step_keys("virtual:unknown:7", CommissionConfig(), Params(), BOX)
    assert list(base) == list(STEPS)
    for change, first in [({"scenarios": 30}, "certify"), ({"chirp_amplitude": 0.05},
                                                            "experiments"),
                          ({"candidates": DEFAULT_CANDIDATES[:2]}, "design"),
                          ({"recipes": ("robust",)}, "design"), ({"train_episodes": 500}, "design"),
                          ({"cutoff_hz": 30.0}, "design"), ({"tune": 50}, "design"),
                          ({"compensation": 1.0}, "design"),
                          ({"compensation_velocity": 0.1}, "design"),
                          ({"deploy": False}, "deploy")]:
        keys = run_mod.step_keys("virtual:unknown:7", CommissionConfig(**change), Params(),
                                 BOX)
        changed = [s for s in STEPS if keys[s] != base[s]]
        assert changed == list(STEPS[STEPS.index(first):]), change
    other = run_mod.step_keys("virtual:unknown:8", CommissionConfig(), Params(), BOX)
    assert all(other[s] != base[s] for s in STEPS)


# -- scenarios -----------------------------------------------------------------------


def test_scenarios_are_drawn_from_the_fit_the_box_and_the_effect_ranges():
    scen = draw_scenarios(FIT, Params(), BOX, 40, seed=3, stream=CERTIFY)
    nominal = Params()
    absorbed = {a for n in FIT.intervals for a in ABSORBED.get(n, ())}
    assert absorbed == {"R_m", "K_g", "r_mp", "K_m"}
    for s in scen:
        for name in NAMES:
            value = getattr(nominal, name) * (1 + s.offsets[name])
            if name in FIT.intervals:      # a normal draw in log p: within 5 sd
                lo, hi = np.log(FIT.intervals[name])
                sd = (hi - lo) / (2 * 1.959964)
                assert lo - 3 * sd < math.log(value) < hi + 3 * sd, name
            elif name in absorbed:
                assert s.offsets[name] == 0.0, name
            else:
                lo, hi = BOX[name]
                assert lo - 1e-12 <= s.offsets[name] <= hi + 1e-12, name
        assert 0.6 <= s.coulomb <= 1.6
        ranges = {r.key: r for r in EFFECTS}
        assert ranges["stiction"].low * s.coulomb <= s.effects["stiction"] \
            <= ranges["stiction"].high * s.coulomb
        for key in ("dead_zone", "cable_stiffness", "amplifier_gain", "jitter"):
            assert ranges[key].low <= s.effects[key] <= ranges[key].high, key
    # the same draws again; the design's stream is another
    assert draw_scenarios(FIT, Params(), BOX, 40, seed=3, stream=CERTIFY) == scen
    design = draw_scenarios(FIT, Params(), BOX, 40, seed=3, stream=DESIGN)
    assert all(a != b for a, b in zip(design, scen, strict=True))
    # the fitted parameters spread over their intervals
    bc = np.log([Params().B_c * (1 + s.offsets["B_c"]) for s in scen])
    assert bc.min() < math.log(5.4) < bc.max()


def test_the_fitted_parameters_are_drawn_jointly_with_the_fits_correlation():
    """log p ~ N(centre, Sigma): the interval's centre and half-width / 1.96 per name, the
    fit's cluster-robust correlation between them; a name the fit did not correlate is
    drawn independently."""
    fit = FitSummary(FIT.params, FIT.intervals, 1.0,
                     {("B_c", "K_t"): 0.7, ("K_t", "B_c"): 0.7, ("K_t", "F_c"): -0.4})
    scen = draw_scenarios(fit, Params(), BOX, 1500, seed=1, stream=CERTIFY)
    logs = {n: np.log([getattr(Params(), n) * (1 + s.offsets[n]) for s in scen])
            for n in ("B_c", "K_t", "B_p")}
    logs["F_c"] = np.log([s.coulomb for s in scen])
    for name, (lo, hi) in FIT.intervals.items():
        centre, sd = 0.5 * math.log(lo * hi), math.log(hi / lo) / (2 * 1.959964)
        assert np.mean(logs[name]) == pytest.approx(centre, abs=0.1 * sd), name
        assert np.std(logs[name]) == pytest.approx(sd, rel=0.05), name
        # about 95 % inside the interval, as the fit's interval says
        inside = np.mean((logs[name] >= math.log(lo)) & (logs[name] <= math.log(hi)))
        assert 0.93 < inside < 0.97, name
    r = np.corrcoef(np.stack([logs["B_c"], logs["K_t"], logs["F_c"], logs["B_p"]]))
    assert r[0, 1] == pytest.approx(0.7, abs=0.03)
    assert r[1, 2] == pytest.approx(-0.4, abs=0.04)
    assert abs(r[0, 3]) < 0.05 and abs(r[1, 3]) < 0.05
    # a point interval is that value; no interval at all is no draw
    point = FitSummary(Params(), {"B_c": (6.0, 6.0), "K_t": (0.007, 0.008)})
    assert {round(Params().B_c * (1 + s.offsets["B_c"]), 9)
            for s in draw_scenarios(point, Params(), BOX, 5, seed=0, stream=CERTIFY)} == {6.0}
    assert len(draw_scenarios(FitSummary(Params(), {}), Params(), BOX, 2, seed=0,
                              stream=CERTIFY)) == 2
    # without a correlation the draws are independent
    free = draw_scenarios(FIT, Params(), BOX, 1500, seed=1, stream=CERTIFY)
    bc, kt = (np.log([getattr(Params(), n) * (1 + s.offsets[n]) for s in free])
              for n in ("B_c", "K_t"))
    assert abs(np.corrcoef(bc, kt)[0, 1]) < 0.05


def test_a_widened_interval_past_the_labs_range_is_clipped():
    wide = FitSummary(Params(), {"B_p": (0.0001, 0.05)})      # 50 x widened: to 20 x nominal
    scen = draw_scenarios(wide, Params(), BOX, 50, seed=0, stream=CERTIFY)
    top = max(s.offsets["B_p"] for s in scen)
    assert 5.0 < top < 9.0 + 1e-9
    protocol_config(max(scen, key=lambda s: s.offsets["B_p"]), runs=5, duration=40.0,
                    taps=["10:+14deg"], seed=0)


def test_training_randomizes_what_the_fit_knows_as_the_scenarios_draw_it():
    import pendulab.train as T

    table = training_randomization(FIT, BOX)
    absorbed = {a for n in FIT.intervals for a in ABSORBED.get(n, ())}
    assert not absorbed & set(table) and "F_c" not in table      # F_c: not a parameter
    for name, (lo, hi) in table.items():
        value = getattr(FIT.params, name)
        if name in FIT.intervals:
            assert value * (1 + lo) == pytest.approx(FIT.intervals[name][0])
            assert value * (1 + hi) == pytest.approx(FIT.intervals[name][1])
        else:
            assert (lo, hi) == BOX[name]
    assert set(table) == ({"B_c", "K_t", "B_p"} | set(BOX)) - absorbed - \
        {k for k, v in BOX.items() if v == (0.0, 0.0)}
    # an interval past the training's bounds is cut to them, and the table is valid
    wide = training_randomization(FitSummary(Params(), {"B_p": (1e-6, 1.0)}), BOX)
    assert wide["B_p"] == [-0.95, 9.0]
    T.preset("robust").replace(params={"B_c": 6.0}, randomize=wide).resolved()


def test_a_scenario_is_a_valid_lab_protocol():
    (s,) = draw_scenarios(FIT, Params(), BOX, 1, seed=0, stream=DESIGN)
    cfg = protocol_config(s, runs=5, duration=40.0, taps=["10:+14deg", "25:-14deg"], seed=4)
    assert cfg.protocol.runs == 5 and cfg.protocol.tap_calibration == "energy"
    assert cfg.plant.coulomb_friction == pytest.approx(s.coulomb)
    assert cfg.effects.dead_zone == pytest.approx(s.effects["dead_zone"])
    assert [round(math.degrees(t.angle)) for t in cfg.protocol.taps] == [14, -14]


def test_the_fit_summary_reads_fit_json():
    doc = {"fitted": {"B_c": {"value": 6.0, "ci95": [5.9, 6.1], "ci95_widened": [4, 8],
                              "ci95_robust": [5, 7]},
                      "F_c": {"value": 1.0, "ci95": [0.99, 1.01], "ci95_widened": None}},
           "effects": {"F_c": {"value": 1.0}}}
    fit = FitSummary.from_fit_json(doc, Params())
    assert fit.params.B_c == 6.0 and fit.coulomb == 1.0
    assert fit.intervals == {"B_c": (5.0, 7.0), "F_c": (0.99, 1.01)}
    assert fit.correlation == {}          # a fit.json before correlation_robust
    doc["correlation_robust"] = {"names": ["B_c", "F_c"], "matrix": [[1, 0.5], [0.5, 1]]}
    assert FitSummary.from_fit_json(doc, Params()).correlation == {
        ("B_c", "F_c"): 0.5, ("F_c", "B_c"): 0.5}


# -- the steps, resumable (cheap stand-ins for the real steps) -------------------------


@pytest.fixture
def steps(monkeypatch):
    calls: list[str] = []
    failing: set[str] = set()

    def make(name):
        def step(ctx):
            calls.append(name)
            if name in failing:
                raise PendulabError(f"{name} failed")
            (ctx.dir / f"{name}.txt").write_text(f"{name} of {ctx.board}")
            earlier = {k: v.get("value") for k, v in ctx.results.items()}
            return {"value": len(calls), "earlier": earlier}
        return step

    monkeypatch.setattr(run_mod, "_RUNNERS", {n: make(n) for n in STEPS[:-1]})
    monkeypatch.setattr(run_mod, "_report", make("report"))
    return calls, failing


def _commission(out, cfg=None, **kw):
    return run_mod.commission("virtual:unknown:7", out, cfg, progress=False,
                              log=lambda _line: None, **kw)


def test_a_rerun_reuses_every_step_and_gives_the_same_result(tmp_path, steps):
    fake_steps = steps[0]
    first = _commission(tmp_path)
    assert fake_steps == list(STEPS)
    again = _commission(tmp_path)
    assert fake_steps == [*STEPS, "report"]        # the report is always written anew
    assert {k: v for k, v in again.items() if k != "report"} == \
        {k: v for k, v in first.items() if k != "report"}


@pytest.mark.slow
def test_a_damaged_file_redoes_its_step_and_those_after_it(tmp_path, steps):
    fake_steps = steps[0]
    _commission(tmp_path)
    (tmp_path / "3-design" / "design.txt").write_text("flipped")
    fake_steps.clear()
    _commission(tmp_path)
    assert fake_steps == ["design", "certify", "deploy", "report"]
    (tmp_path / "2-identify" / "step.json").write_text('{"trunc')
    fake_steps.clear()
    _commission(tmp_path)
    assert fake_steps == list(STEPS[1:])
    # an edited result (a value, or NaN) is not reused either: the step is redone
    for value in ("12345", "NaN"):
        path = tmp_path / "4-certify" / "step.json"
        rec = json.loads(path.read_text())
        text = path.read_text().replace(f'"value": {rec["result"]["value"]}',
                                        f'"value": {value}', 1)
        assert text != path.read_text()
        path.write_text(text)
        fake_steps.clear()
        _commission(tmp_path)
        assert fake_steps == ["certify", "deploy", "report"]


def test_an_interrupted_commissioning_resumes_where_it_stopped(tmp_path, steps):
    calls, failing = steps
    failing.add("certify")
    with pytest.raises(PendulabError, match="certify failed"):
        _commission(tmp_path)
    assert not (tmp_path / "4-certify" / "step.json").exists()
    failing.clear()
    calls.clear()
    res = _commission(tmp_path)
    assert calls == ["certify", "deploy", "report"]
    assert res["certify"]["earlier"]["design"] == 3


def test_redo_and_a_changed_setting_redo_from_that_step(tmp_path, steps):
    fake_steps = steps[0]
    _commission(tmp_path)
    fake_steps.clear()
    _commission(tmp_path, redo=["identify"])
    assert fake_steps == list(STEPS[1:])
    fake_steps.clear()
    _commission(tmp_path, CommissionConfig(threshold=0.5))
    assert fake_steps == ["certify", "deploy", "report"]
    with pytest.raises(PendulabError, match="redo = 'fit' is out of range"):
        _commission(tmp_path, redo=["fit"])


def test_bad_folders_and_boards_are_one_line(tmp_path, steps):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(PendulabError, match="exists and is not a folder"):
        _commission(f)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "1-experiments").write_text("not a folder")
    with pytest.raises(PendulabError, match="is not a folder"):
        _commission(tmp_path / "run")
    with pytest.raises(PendulabError, match="board"):
        run_mod.commission("nonsense", tmp_path / "b", progress=False)


def test_the_commands_defaults_are_the_apis():
    import inspect

    from pendulab.cli.commission import commission_cmd

    params = inspect.signature(commission_cmd).parameters
    cfg = CommissionConfig()
    for name in ("threshold", "scenarios", "seed", "deploy", "safety_filter", "cutoff_hz",
                 "tune"):
        assert params[name].default == getattr(cfg, name), name


def test_the_command_checks_its_options_in_one_line(tmp_path, capsys):
    for args, text in [
        (["--threshold", "1.5"], "--threshold = 1.5 is out of range: allowed (0, 1]"),
        (["--scenarios", "5"], "scenarios = 5 is out of range"),
        (["--redo", "fit"], "redo = 'fit' is out of range"),
        (["--board", "virtual:unknown:x"], "unknown:SEED"),
        (["--train", "robust,fast"], "recipes = 'fast' is out of range"),
        (["--cutoff-hz", "0.5"], "cutoff_hz = 0.5 is out of range"),
        (["--tune", "3"], "tune = 3 is out of range"),
        (["--compensation", "2.5"], "compensation = 2.5 is out of range: allowed [0, 2]"),
    ]:
        argv = ["commission", "--board", "virtual:unknown:7", "--out", str(tmp_path / "o"),
                "--no-progress", *args]
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and text in err, (args, err)


# -- the report ----------------------------------------------------------------------


def _results(deployed: bool) -> dict:
    per = [{"survived": 5 if i % 4 else 3, "max_abs_x": 0.2 + 0.004 * i,
            "max_abs_alpha": 0.1, "reasons": []} for i in range(24)]
    cert = {"p_hat": 0.75, "ci95": [0.53, 0.90], "passed": 18, "scenarios": 24,
            "runs_survived": 108, "runs": 120, "run_rate": 0.9, "run_ci95": [0.83, 0.95],
            "threshold": 0.9, "deploy": deployed,
            "reasons": [] if deployed else ["below the threshold 0.90"],
            "margins": {"loop": "discrete+delay1+filter", "stable": True, "cutoff_hz": 60.0,
                        "k_low": 0.2,
                        "k_high": 2.7, "pm_deg": 33.0, "delay_s": 0.017, "disk_alpha": 0.5},
            "tap_bound": {"travel_m": 0.245, "x_limit": 0.3, "tap_deg": 14.0,
                          "lqr_reach_m": [0.212, 0.242], "lqr_reach_cutoff_hz": 60.0},
            "per_scenario": per, "folder": "4-certify"}
    dep = ({"deployed": True, "survived": 5, "runs": 5, "first_time_right": True,
            "failures": [], "folder": "5-deploy"} if deployed else
           {"deployed": False, "why": "below the threshold 0.90", "folder": "5-deploy"})
    return {"experiments": {"logs": [{"file": "chirp-hanging.csv", "signal": "chirp",
                                      "role": "fit"}], "folder": "1-experiments"},
            "identify": {"folder": "2-identify", "pendulum_zero": {
                "measured": True, "rad": 0.0023, "counts": 1.5, "se_counts": 0.01,
                "windows": 8, "warning": "the pendulum encoder's zero is +1.50 counts off"}},
            "design": {"candidates": [
                {"name": "LQR Q=[35, 0.1, 350, 0.1], R=0.02", "feasible": True,
                 "passed": 10, "scenarios": 12, "median_max_abs_x": 0.25,
                 "margins": {"disk_alpha": 0.5}},
                {"name": "robust recipe trained on the fit", "feasible": False,
                 "how": "did not reach its threshold in 300 episodes", "margins": None}],
                "chosen": 0, "folder": "3-design"},
            "certify": cert, "deploy": dep}


@pytest.mark.parametrize("deployed", [True, False])
def test_the_report_shows_the_prediction_beside_the_outcome(tmp_path, deployed):
    (tmp_path / "2-identify").mkdir()
    (tmp_path / "6-report").mkdir()
    fit = {"fitted": {"B_c": {"value": 6.0, "nominal": 5.4, "unit": "N s/m",
                              "ci95": [5.9, 6.1], "ci95_widened": [5.0, 7.0]}},
           "adequacy": {"warnings": ["the residuals are not white <b>"]}}
    (tmp_path / "2-identify" / "fit.json").write_text(json.dumps(fit))
    path = write_report(tmp_path, _results(deployed), CommissionConfig(), "virtual:unknown:7")
    page = path.read_text()
    assert path.name == "commission.html" and (tmp_path / "6-report" / "scenarios.png").is_file()
    assert "P(5/5) = 0.75" in page and "&lt;b&gt;" in page and "<script" not in page
    assert "robust recipe trained on the fit" in page and "300 episodes" in page
    assert "at least 0.245 m" in page and "beyond the LQR family's reach" in page
    assert "none from 0.242 m, with a 60 Hz velocity filter" in page
    assert "velocity filter 60 Hz (deployed with it)" in page
    assert "zero error (the free swing's centre): +1.50 counts" in page
    assert '<p class="warn">the pendulum encoder&#x27;s zero is +1.50 counts off</p>' in page
    assert ("survived 5/5" in page and "first time right" in page) if deployed else \
        "Not deployed" in page


# -- end to end on a hidden development rig --------------------------------------------


@pytest.mark.slow
def test_commissioning_a_hidden_rig_end_to_end_and_resuming(tmp_path):
    # the recipe's training cut short: a candidate that is not made, and says why
    cfg = CommissionConfig(design_scenarios=2, scenarios=20, threshold=0.05,
                           candidates=DEFAULT_CANDIDATES[:2], recipes=("robust",),
                           train_episodes=200)
    out = tmp_path / "c"
    res = run_mod.commission("virtual:unknown:77", out, cfg, progress=False,
                             log=lambda _l: None)
    assert res["certify"]["runs"] == 100 and 0.0 <= res["certify"]["p_hat"] <= 1.0
    assert 0.1 < res["certify"]["tap_bound"]["travel_m"] < 0.3
    assert res["deploy"]["deployed"] and res["deploy"]["runs"] == 5
    kept = Policy.load(out / "3-design" / "controller.json")
    assert len(kept.weights) == 1 and "compensation" not in kept.metadata   # off by default
    trained = res["design"]["candidates"][-1]
    assert not trained["feasible"] and "did not reach its threshold" in trained["how"]
    # the encoder's zero error, measured from the free swing (the truth read only here)
    from pendulab.virtual_lab.unknown import unknown_sections
    zero, truth = res["identify"]["pendulum_zero"], unknown_sections(77)["effects"]
    assert zero["measured"] and abs(zero["rad"] - truth["alpha_offset"]) < 1e-4
    page = (out / "commission.html").read_text()
    assert "unknown:77" in page
    # the hidden rig stays hidden: no file holds its truth
    for p in out.rglob("*"):
        if p.is_file() and p.suffix in (".toml", ".csv", ".json"):
            text = p.read_text()
            assert "true_x" not in text and "param_offset" not in text, p
    lines: list[str] = []
    again = run_mod.commission("virtual:unknown:77", out, cfg, progress=False,
                               log=lines.append)
    assert [ln.endswith("reused") for ln in lines] == [True] * 5 + [False]
    assert again["certify"]["p_hat"] == res["certify"]["p_hat"]
    # another filter and a tuned candidate: the fit is reused, the design on is redone
    lines.clear()
    tuned = run_mod.commission("virtual:unknown:77", out,
                               cfg.replace(cutoff_hz=30.0, tune=10, compensation=1.0),
                               progress=False, log=lines.append)
    assert [ln.endswith("reused") for ln in lines] == [True] * 2 + [False] * 4
    row = next(c for c in tuned["design"]["candidates"] if c["kind"] == "tuned")
    assert "tuned in 1" in row["how"] and row["margins"]["cutoff_hz"] == 30.0
    # the LQR candidates compensate the fitted Coulomb friction; the tuned one starts plain
    lqrs = [c for c in tuned["design"]["candidates"] if c["kind"] == "lqr"]
    volts = lqrs[0]["compensation_volts"]
    assert 0.1 < volts < 3.0 and all("Coulomb compensation" in c["name"] for c in lqrs)
    kept = Policy.load(out / "3-design" / "controller.json")
    if tuned["design"]["candidates"][tuned["design"]["chosen"]]["kind"] == "lqr":
        assert kept.metadata["compensation"] == {"volts": volts, "velocity": 0.05}
    assert tuned["certify"]["margins"]["cutoff_hz"] == 30.0
    assert res["certify"]["margins"]["cutoff_hz"] == CommissionConfig().cutoff_hz == 60.0


# -- identification that runs off ------------------------------------------------------


def test_a_parameter_that_runs_off_is_fixed_and_the_others_refitted(tmp_path, monkeypatch):
    import pendulab.runlog
    import pendulab.sysid.report
    import pendulab.sysid.run as sysid_run
    from pendulab._internal.progress import ProgressRows
    from pendulab.commission.steps import StepContext, identify

    calls = []

    class Fitted:
        converged, adequacy = True, None

        def __init__(self, names):
            self.names = tuple(names)

        def get(self, name):
            return 1.0

    def fake_fit(train, names, **_kw):
        calls.append(list(names))
        for gone in ("B_p", "l_p"):
            if gone in names:
                raise sysid_run.RunOffError(f"identify: {gone} ran off toward infinity", gone)
        return Fitted(names)

    monkeypatch.setattr(sysid_run, "identify", fake_fit)
    monkeypatch.setattr(pendulab.sysid.report, "write_fit", lambda res, folder: None)
    monkeypatch.setattr(pendulab.runlog, "read_log", lambda path: None)
    results = {"experiments": {"folder": "1-experiments", "logs": [
        {"file": "a.csv", "role": "fit"}, {"file": "b.csv", "role": "validation"}]}}
    ctx = StepContext(tmp_path, tmp_path, "virtual:unknown:7", CommissionConfig(), Params(),
                      BOX, None, results, lambda _q: False, ProgressRows(False))
    res = identify(ctx)
    assert calls == [["B_c", "B_p", "K_t", "F_c", "l_p"], ["B_c", "K_t", "F_c", "l_p"],
                     ["B_c", "K_t", "F_c"]]
    assert res["converged"] and list(res["fitted"]) == ["B_c", "K_t", "F_c"]
    assert [d["name"] for d in res["dropped"]] == ["B_p", "l_p"]
    assert res["warnings"][0].startswith("B_p is not fitted: identify: B_p ran off")
    # nothing left to fit: a refusal with the reason, not an error
    ctx = StepContext(tmp_path, tmp_path, "virtual:unknown:7",
                      CommissionConfig(fit=("B_p",)), Params(), BOX, None, results,
                      lambda _q: False, ProgressRows(False))
    res = identify(ctx)
    assert not res["converged"] and "every parameter ran off" in res["why"]


def test_a_run_off_error_crosses_processes_whole():
    import pickle

    from pendulab.sysid.run import RunOffError

    err = pickle.loads(pickle.dumps(RunOffError("identify: B_p ran off", "B_p")))
    assert isinstance(err, PendulabError) and err.name == "B_p" and "ran off" in str(err)


def test_a_design_chosen_behind_the_filter_runs_behind_it():
    """The design step's ``safety_filter`` flag wraps the kept LQR in the rig's filter
    (certify and deploy use it); without the flag the policy runs bare."""
    from pendulab import lqr
    from pendulab.commission.steps import filtered
    from pendulab.rig.config import load_rig
    from pendulab.safety import SafetyFilter

    pol = lqr.design("lab")
    wrapped = filtered(pol, Params(), {"safety_filter": True}, load_rig())
    assert isinstance(wrapped, SafetyFilter) and wrapped.controller is pol
    assert wrapped.metadata["period"] == load_rig().period
    assert filtered(pol, Params(), {}, load_rig()) is pol
    assert CommissionConfig().safety_filter is False
    assert "safety_filter" in CommissionConfig().inputs("design")


def test_a_real_board_is_deployed_with_the_designed_velocity_filter(tmp_path, monkeypatch):
    """``deploy`` on a real board runs the rig file with commissioning's ``cutoff_hz`` in
    place of its own (the filter is the controller's); one at or past the rig's Nyquist
    rate is a one-line error before any motion (board and loop faked)."""
    from dataclasses import replace

    import pendulab.rig.backend
    import pendulab.rig.loop
    from pendulab import lqr
    from pendulab._internal.progress import ProgressRows
    from pendulab.commission.steps import StepContext
    from pendulab.commission.steps import _deploy_real as deploy_real  # the real board's
    from pendulab.rig.config import load_rig

    seen = []
    monkeypatch.setattr(pendulab.rig.backend, "open_backend",
                        lambda board, rig, **_kw: seen.append(("open", rig.cutoff_hz)))
    monkeypatch.setattr(pendulab.rig.loop, "run_rig", lambda policy, backend, rig, *_a, **_k:
                        seen.append(("run", rig.cutoff_hz)) or
                        type("Res", (), {"reason": "completed"})())

    def ctx(cfg, rig):
        return StepContext(tmp_path, tmp_path, "q2_usb:0", cfg, Params(), BOX, rig, {},
                           lambda _q: True, ProgressRows(False))

    rig = load_rig()
    assert rig.cutoff_hz == 10.0
    res = deploy_real(ctx(CommissionConfig(cutoff_hz=60.0), rig), lqr.design("lab"))
    assert res["survived"] == 5 and seen == [("open", 60.0), ("run", 60.0)] * 5
    slow = replace(rig, rate=100.0)
    with pytest.raises(PendulabError, match="cutoff_hz = 60 is out of range") as err:
        deploy_real(ctx(CommissionConfig(cutoff_hz=60.0), slow), lqr.design("lab"))
    assert "\n" not in str(err.value) and len(seen) == 10
