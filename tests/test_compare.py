"""The comparison (pendulab.compare): its statistics against a direct computation, a
real judgement of the LQR on a short tap protocol, a resumable run folder with a tiny
REINFORCE recipe (judgements stubbed), the nominal plant (``params``) reaching every
training and judgement, and one-line errors for bad input."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import pendulab.compare.judge as judge_module
import pendulab.compare.run as run_module
import pendulab.robustness.tap_bound as tap_bound_module
from pendulab import lqr
from pendulab.cli import main
from pendulab.cli.compare import compare_cmd
from pendulab.compare import (
    CompareConfig,
    JudgeSettings,
    compare,
    interval_estimate,
    iqm,
    probability_of_improvement,
)
from pendulab.compare import recipes as recipes_module
from pendulab.compare.judge import failed_judgement, judge, metric_names, tap_bound_summary
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.stats import stratified_bootstrap
from pendulab.train import load_config as load_train_config
from pendulab.train.config import PRESETS, TrainConfig
from pendulab.virtual_lab.config import load_config, parse_taps


# -- statistics --------------------------------------------------------------------------
def _direct_iqm(x):
    x = np.sort(np.asarray(x, float))
    cut = len(x) // 4
    return float(x[cut:len(x) - cut].mean())


def _direct_poi(x, y):
    return float(np.mean([[1.0 if a > b else 0.5 if a == b else 0.0 for b in y]
                          for a in x]))


def test_iqm_and_probability_of_improvement_match_a_direct_computation():
    rng = np.random.default_rng(3)
    for n in (1, 4, 7, 8, 13):
        x = rng.normal(size=n)
        assert iqm(x) == pytest.approx(_direct_iqm(x), abs=1e-12)
    x, y = [0.2, 0.4, 0.4, 0.9], [0.1, 0.4, 0.5]
    assert probability_of_improvement({"lab": x}, {"lab": y})["p"] == pytest.approx(
        _direct_poi(x, y))
    # strata are averaged; lower-is-better reverses the inequality
    z = {"lab": x, "lti": [1.0, 2.0]}
    w = {"lab": y, "lti": [3.0]}
    p = probability_of_improvement(z, w)
    assert p["p"] == pytest.approx((_direct_poi(x, y) + 0.0) / 2)
    assert p["strata"] == ["lab", "lti"]
    assert probability_of_improvement(z, w, higher_is_better=False)["p"] == pytest.approx(
        (_direct_poi([-v for v in x], [-v for v in y]) + 1.0) / 2)
    assert 0.0 <= p["low"] <= p["p"] <= p["high"] <= 1.0


def test_the_stratified_bootstrap_matches_a_direct_resampling():
    rng = np.random.default_rng(7)
    a, b = rng.normal(0, 1, 8), rng.normal(3, 2, 6)
    lo, hi = stratified_bootstrap([a, b], lambda *s, axis=-1: iqm(
        np.concatenate(s, axis=axis), axis=axis), resamples=4000, seed=1)
    # the same estimator written out: resample within each stratum, pool, IQM
    draws = np.random.default_rng(2)
    stats = [_direct_iqm(np.concatenate([draws.choice(a, a.size), draws.choice(b, b.size)]))
             for _ in range(4000)]
    want = np.percentile(stats, [2.5, 97.5])
    assert lo == pytest.approx(want[0], abs=0.12) and hi == pytest.approx(want[1], abs=0.12)
    # stratified: strata that are constant inside leave nothing to resample
    e = interval_estimate([[0.0] * 4, [1.0] * 4])
    assert (e["iqm"], e["low"], e["high"], e["n"]) == (0.5, 0.5, 0.5, 8)
    # NaN scores are left out and counted; a single score is its own interval
    e = interval_estimate([[1.0, math.nan], [2.0]])
    assert (e["n"], e["missing"]) == (2, 1)
    assert interval_estimate([[0.7]])["low"] == 0.7


# -- one real judgement ------------------------------------------------------------------
@pytest.mark.slow
def test_the_lqr_survives_energy_taps_and_not_closed_loop_ones():
    lab = load_config("quanser-ip02").replace("test", protocol={"runs": 2, "duration": 9.0})
    s = JudgeSettings(eval_episodes=8, preset=lab, taps="3:+14deg,6:-14deg",
                      tap_iterations=2, atlas_runs=0, tap_bound=False)
    out = judge(lqr.design("lab"), "lqr", s.check(), ("lab", "lti"))
    assert out["eval_lab"] == out["eval_lti"] == 1.0
    # docs/virtual-lab.md: the lab LQR catches an energy 14 deg tap in about 1 s, and
    # the cart passes the watchdog to show a closed-loop one
    assert out["energy_survived"] == 1.0 and out["closed_survived"] == 0.0
    assert 0.5 < out["energy_recovery_ccw_s"] < 1.5 and 0.5 < out["energy_recovery_cw_s"] < 1.5
    # two bisection steps: a coarse bracket, but on the right side of 14 deg
    assert out["energy_first_failing_tap_deg"] > 14.0 > out["closed_first_failing_tap_deg"]
    assert out["energy_largest_tap_deg"] > out["closed_largest_tap_deg"]
    assert out["margin_disk"] > 0.3 and out["margin_delay_ms"] > 5
    assert set(metric_names(("lab", "lti"))) - {"reached_threshold", "train_wall_s"} <= set(
        out) | {"atlas_breaks_plausible", "atlas_joint_breaks"}


@pytest.mark.slow
def test_a_filtered_controllers_interventions_are_counted_without_and_with_taps():
    """``interventions_free``: the share of the tap-free runs' samples the filter changed
    (the LQR, already safe, almost never); ``interventions_energy`` from the protocol
    already run; NaN for a controller without the filter."""
    from pendulab.compare.judge import filter_summary
    from pendulab.virtual_lab.lab import run_lab
    from pendulab.virtual_lab.taps import loop_safety_filter

    lab = load_config("quanser-ip02").replace("test", protocol={"runs": 2, "duration": 4.0,
                                                                "taps": ()})
    plain = lqr.design("lab")
    assert all(math.isnan(v) for v in filter_summary(plain, lab, None, "lqr").values())
    guarded = loop_safety_filter(plain, None, lab.period, lab.safety.x_limit,
                                 lab.safety.alpha_limit)
    tapped = lab.replace("test", protocol={"taps": parse_taps("2:+14deg", "taps", "t")})
    energy = run_lab(guarded, tapped, None)
    out = filter_summary(guarded, lab, energy, "lqr+filter")
    assert 0.0 <= out["interventions_free"] <= 0.01
    assert out["interventions_energy"] == pytest.approx(energy.intervention_share)
    assert out["interventions_energy"] >= out["interventions_free"]


# -- the run folder -----------------------------------------------------------------------
#: A REINFORCE recipe that trains in a second and never reaches its threshold.
TINY = TrainConfig(hidden=(4,), horizon=20, max_episodes=40, window=10, threshold=1e9,
                   updates_per_call=10, checkpoint_every=20)


def _fake_judge(calls, plants=None):
    def fake(policy, name, settings, eval_models, *, params=None):
        assert isinstance(policy, Policy)
        calls.append(name)
        if plants is not None:
            plants.append(params)
        if name == "tiny/lab/seed1" and calls.count(name) == 1:
            raise KeyboardInterrupt          # the first run is interrupted here
        out = failed_judgement(eval_models)
        k = float(sum(map(ord, name)) % 5)
        out.update(energy_survived=k / 5, closed_survived=0.0, energy_largest_tap_deg=k,
                   notes=[])
        return out
    return fake


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(PRESETS, "tiny", TINY)
    calls: list[str] = []
    monkeypatch.setattr(run_module, "judge", _fake_judge(calls))
    return calls


@pytest.mark.slow
def test_a_comparison_resumes_and_judges_each_unit_once(tiny, tmp_path):
    cfg = CompareConfig(recipes=("tiny", "lqr"), models=("lab",), seeds=(0, 1),
                        judge=JudgeSettings(tap_bound=False))
    out = tmp_path / "cmp"
    with pytest.raises(KeyboardInterrupt):
        compare(cfg, out)
    assert (out / "judge" / "tiny-lab-seed0.json").exists()
    res = compare(cfg, out)
    assert tiny == ["tiny/lab/seed0", "tiny/lab/seed1", "tiny/lab/seed1", "lqr/lab"]
    units = {u["unit"]: u for u in res.units}
    assert list(units) == ["tiny/lab/seed0", "tiny/lab/seed1", "lqr/lab"]
    # a seed short of its threshold is judged on its last checkpoint's network
    seed0 = units["tiny/lab/seed0"]
    assert seed0["reached_threshold"] is False and seed0["policy"].endswith("-final.json")
    assert Policy.load(seed0["policy"]).metadata["converged"] is False
    again = compare(cfg, out)                                   # nothing left to judge
    assert len(tiny) == 4 and again.aggregate["table"] == res.aggregate["table"]
    with open(out / "results.csv") as f:
        header = next(csv.reader(f))
        f.seek(0)
        rows = list(csv.DictReader(f))
    assert [r["unit"] for r in rows] == list(units)
    assert len(header) == len(set(header)), header      # reached_threshold once (issue 26)
    data = json.loads((out / "results.json").read_text())
    assert data["aggregate"]["poi"]["energy_survived"]["tiny > lqr"]["strata"] == ["lab"]
    report = (out / "report.md").read_text()
    assert "## Probability of improvement" in report and "tiny" in report
    for name in ("aggregate.png", "taps.png", "recovery.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(PendulabError, match=r"other settings \(seeds differ\)"):
        compare(dataclasses.replace(cfg, seeds=(0,)), out)


@pytest.mark.slow
def test_a_comparison_on_an_executor_gives_the_same_results(tiny, tmp_path, here_executor):
    """REINFORCE seeds as parts, judgements as units after every recipe is trained; the
    units, aggregate and tables are those of the one-process run (times aside)."""
    cfg = CompareConfig(recipes=("tiny", "lqr"), models=("lab",), seeds=(0, 1),
                        judge=JudgeSettings(tap_bound=False))
    tiny.append("tiny/lab/seed1")  # the fake judge interrupts only its first call
    ref = compare(cfg, tmp_path / "local")
    got = compare(cfg, tmp_path / "units", executor=here_executor())
    assert tiny[1:] == ["tiny/lab/seed0", "tiny/lab/seed1", "lqr/lab"] * 2

    def timeless(x):
        """JSON text without the measured times and the folders (NaN == NaN there)."""
        def strip(v):
            if isinstance(v, dict):
                return {k: strip(w) for k, w in v.items() if "wall" not in k
                        and k != "policy"}
            return [strip(w) for w in v] if isinstance(v, list) else v
        return json.dumps(strip(x), sort_keys=True)

    assert timeless(got.units) == timeless(ref.units)
    assert timeless(got.aggregate) == timeless(ref.aggregate)
    for u, v in zip(ref.units, got.units, strict=True):
        assert Path(u["policy"]).read_bytes() == Path(v["policy"]).read_bytes()
    again = compare(cfg, tmp_path / "units", executor=here_executor())  # all stored
    assert len(tiny) == 7 and timeless(again.aggregate) == timeless(ref.aggregate)


def _fake_train_ppo(cfg, out, progress=False):
    """A PPO run folder as train_ppo writes it (one seed), without training."""
    out.mkdir(parents=True)
    seed = cfg.seeds[0]
    lqr.design("lab").save(out / f"policy-seed{seed}.json")
    (out / "summary.json").write_text(json.dumps({"status": "complete", "seeds": [
        {"seed": seed, "converged": False, "wall_time_s": 1.0 + seed,
         "wall_time_to_threshold_s": None, "episodes": 3 + seed,
         "policy": f"policy-seed{seed}.json"}]}))


def test_ppo_seeds_are_units_whose_folders_come_back(tiny, tmp_path, here_executor,
                                                      monkeypatch):
    import pendulab.baselines as baselines

    monkeypatch.setattr(recipes_module, "ppo_available", lambda: None)
    monkeypatch.setattr(baselines, "train_ppo", _fake_train_ppo)
    cfg = CompareConfig(recipes=("ppo",), models=("lab",), seeds=(0, 1),
                        judge=JudgeSettings(tap_bound=False))
    ref = compare(cfg, tmp_path / "local")
    got = compare(cfg, tmp_path / "units", executor=here_executor())
    for seed in (0, 1):
        a, b = (tmp_path / d / "train" / "ppo-lab" / f"seed{seed}" for d in ("local", "units"))
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        assert all((a / p.name).read_bytes() == (b / p.name).read_bytes() for p in a.iterdir())
    assert [u["episodes"] for u in got.units] == [u["episodes"] for u in ref.units] == [3, 4]


def test_recipes_that_cannot_run_here_are_skipped_in_one_line(monkeypatch, tmp_path):
    monkeypatch.setattr(recipes_module, "ppo_available", lambda: "train_ppo needs SB3")
    monkeypatch.setattr(recipes_module, "TAP_LQR_MODULE", "pendulab.robustness.no_such")
    seen: list[str] = []
    for recipe in ("ppo", "lqr-taps"):
        assert recipes_module.train_recipe(recipe, "lab", (0,), tmp_path,
                                           skip=seen.append) == []
    assert seen[0] == "compare: recipe ppo skipped: train_ppo needs SB3"
    assert seen[1].startswith("compare: recipe lqr-taps skipped: pendulab.robustness.no_such")
    assert recipes_module.recipe_models("lqr-taps", ("lti",)) == ("lab",)


@pytest.mark.parametrize("kwargs, message", [
    ({"recipes": ("nope",)}, "compare: --recipe = 'nope' is out of range: allowed one of "
                             "paper"),
    ({"models": ("lab", "nope")}, "compare: --model = 'nope' is out of range"),
    ({"recipes": ("lqr", "lqr")}, "compare: --recipe lqr: given twice"),
    ({"seeds": ()}, "compare: --seeds = () is out of range"),
    ({"seeds": (1, 1)}, "compare: --seeds = [1, 1] is out of range: allowed distinct"),
    ({"judge": JudgeSettings(taps="")}, "compare judge: taps = '' is out of range"),
    ({"params": {"B_c": -1.0}}, "compare params: B_c = -1 is out of range: allowed [0, "),
    ({"params": {"B_x": 1.0}}, "compare params: unknown key B_x"),
    ({"params": {"params": {"B_c": 4.2}}}, "compare params: unknown key params"),
    ({"params": 4.2}, "compare: params = 4.2 is out of range"),
])
def test_bad_input_is_one_line(kwargs, message):
    with pytest.raises(PendulabError) as err:
        CompareConfig(**kwargs).resolved()
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_the_command_checks_its_options_before_running(tmp_path):
    with pytest.raises(PendulabError, match="--seeds"):
        compare_cmd(recipe=["lqr"], seeds="3-x", out=tmp_path / "c")
    with pytest.raises(PendulabError, match="--recipe = 'nope'"):
        compare_cmd(recipe=["nope"], out=tmp_path / "c")
    assert not (tmp_path / "c").exists()
    # named as on the command line, and refused before the tap bound runs (issue 26, 15)
    with pytest.raises(PendulabError, match=r"^compare: --episodes = 2000000000 is out of "):
        compare_cmd(recipe=["paper"], episodes=2 * 10**9, out=tmp_path / "c")


def test_a_training_that_cannot_fit_is_refused_before_the_tap_bound(tmp_path, monkeypatch):
    import pendulab.compare.run as run_mod

    def bound(*_a, **_k):
        raise AssertionError("the tap bound ran first")

    monkeypatch.setattr(run_mod, "_bound", bound)
    cfg = CompareConfig(recipes=("paper",), seeds=tuple(range(4096)), max_episodes=10**9)
    with pytest.raises(PendulabError, match=r"^compare: --episodes = 1000000000 needs about "
                       r".* of memory"):
        run_mod.compare(cfg, tmp_path / "c")


# -- the nominal plant -----------------------------------------------------------------------
def test_the_paper_plant_leaves_the_comparison_as_it_was():
    default = CompareConfig().resolved()
    assert default.params == {} and default.plant is None
    # compare.json of a comparison on the paper's table: the keys it had before plants
    assert list(default.to_dict()) == [
        "recipes", "models", "seeds", "quick", "max_episodes", "ppo_timesteps",
        "eval_models", "judge", "bootstrap_resamples", "bootstrap_seed"]
    # the paper's values, given explicitly, are the paper's plant
    same = CompareConfig(params={"B_c": 5.4, "g": 9.8}).resolved()
    assert same.params == {} and same.to_dict() == default.to_dict()
    fitted = CompareConfig(params={"K_m": 0.0081, "B_c": 4.2, "g": 9.8}).resolved()
    assert fitted.params == {"B_c": 4.2, "K_m": 0.0081}          # the table's order
    assert fitted.to_dict() == default.to_dict() | {"params": {"B_c": 4.2, "K_m": 0.0081}}
    assert fitted.plant == Params(B_c=4.2, K_m=0.0081)


@pytest.mark.slow
def test_the_plant_reaches_every_training_and_judgement_and_the_folder(tiny, monkeypatch,
                                                                      tmp_path):
    plants: list = []
    monkeypatch.setattr(run_module, "judge", _fake_judge([], plants))
    designed: list = []
    real_design = lqr.design
    monkeypatch.setattr(lqr, "design", lambda model, params=None, **kw: designed.append(
        params) or real_design(model, params, **kw))
    cfg = CompareConfig(recipes=("tiny", "lqr"), models=("lab",), seeds=(0,),
                        judge=JudgeSettings(tap_bound=False), params={"B_c": 4.2})
    out = tmp_path / "cmp"
    compare(cfg, out)
    assert load_train_config(out / "train" / "tiny-lab").params == {"B_c": 4.2}
    assert designed == [Params(B_c=4.2)]
    assert plants == [Params(B_c=4.2)] * 2                      # tiny/lab/seed0, lqr/lab
    assert json.loads((out / "compare.json").read_text())["params"] == {"B_c": 4.2}
    assert "B_c = 4.2 (paper 5.4)" in (out / "report.md").read_text()
    # nothing of one plant is reused for another, the paper's table included
    for other in ({}, {"B_c": 4.3}):
        with pytest.raises(PendulabError, match=r"other settings \(params differ\)"):
            compare(dataclasses.replace(cfg, params=other), out)


def test_the_judgement_runs_on_the_plant(monkeypatch):
    p = Params(B_c=4.2)
    seen: dict[str, list] = {}

    def record(what, result=None, error=None):
        def fake(*args, **kwargs):
            params = kwargs.get("params", args[2] if len(args) > 2 else None)
            seen.setdefault(what, []).append(params)
            if error is not None:
                raise error
            return result
        return fake

    # the analyses stubbed: each records the plant it is given, none computes
    monkeypatch.setattr(judge_module, "evaluate", record("evaluate", [
        dataclasses.make_dataclass("Row", ["model", "success_rate"])("lab", 1.0)]))
    monkeypatch.setattr(judge_module, "run_lab", record(
        "run_lab", error=PendulabError("compare: tap calibration failed")))
    monkeypatch.setattr(judge_module, "controller_margins", record(
        "margins", error=PendulabError("margins: refused")))
    monkeypatch.setattr(judge_module, "run_atlas", record(
        "atlas", error=PendulabError("atlas: refused")))
    s = JudgeSettings(eval_episodes=1, tap_iterations=1, atlas_runs=1, tap_bound=False)
    out = judge(lqr.design("lab"), "lqr", s.check(), ("lab",), params=p)
    assert set(seen) == {"evaluate", "run_lab", "margins", "atlas"}
    assert all(v == [p] * len(v) for v in seen.values()), seen
    assert len(seen["run_lab"]) > 2        # both protocols and the bisection's points
    assert out["eval_lab"] == 1.0 and "margins: margins: refused" in out["notes"]

    def kick(settings):
        seen["bound"] = [settings.params]
        raise ValueError("stubbed")
    monkeypatch.setattr(tap_bound_module, "largest_survivable_kick", kick)
    monkeypatch.setattr(tap_bound_module, "largest_recoverable_deflection", kick)
    monkeypatch.setattr(tap_bound_module, "min_travel_for_deflection",
                        lambda theta, settings=None: kick(settings))
    assert tap_bound_summary("quanser-ip02", 2.0, 14.0, p)["available"] is False
    assert seen["bound"] == [p]


@pytest.mark.parametrize(("text", "message"), [
    ("[params]\nB_c = -1\n", "B_c = -1 is out of range: allowed [0, 5400] N s/m"),
    ("[params]\nB_x = 1.0\n", "unknown key B_x"),
    (None, "bad.toml: not found"),
])
def test_a_bad_parameter_file_is_a_one_line_error(tmp_path, capsys, text, message):
    bad = tmp_path / "bad.toml"
    if text is not None:
        bad.write_text(text)
    assert main(["compare", "--recipe", "lqr", "--out", str(tmp_path / "c"),
                 "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pendulab: error: ") and message in err, err
    assert err.count("\n") == 1, err
    assert not (tmp_path / "c").exists()


def test_the_command_passes_the_files_plant(tmp_path, monkeypatch):
    import pendulab.compare as compare_package

    seen = {}

    def fake(cfg, out, **_):
        seen["cfg"] = cfg
        return dataclasses.make_dataclass("R", ["aggregate", "files", "wall_time_s"])(
            {"recipes": []}, [], 0.0)
    monkeypatch.setattr(compare_package, "compare", fake)
    fit = tmp_path / "params.toml"
    fit.write_text("[params]\nB_c = 4.2\ng = 9.8\n")            # g is the paper's
    assert main(["compare", "--recipe", "lqr", "--out", str(tmp_path / "c"),
                 "--params", str(fit)]) == 0
    assert seen["cfg"].params == {"B_c": 4.2}
    assert main(["compare", "--recipe", "lqr", "--out", str(tmp_path / "c")]) == 0
    assert seen["cfg"].params == {}


def _judged_types(monkeypatch) -> dict[str, type]:
    """The judgement stubbed: unit -> the type of the controller it was given."""
    seen: dict[str, type] = {}

    def fake(policy, name, settings, eval_models, *, params=None):
        seen[name] = type(policy)
        out = failed_judgement(eval_models)
        out["notes"] = []
        return out

    monkeypatch.setattr(run_module, "judge", fake)
    return seen


@pytest.mark.slow
def test_filtered_recipes_judge_the_base_controllers_behind_the_filter(monkeypatch, tmp_path):
    """``lqr+filter`` reuses ``lqr``'s design (one folder) and judges it behind the safety
    filter; ``tiny+filter`` is seeded as ``tiny`` is (issue 28)."""
    from pendulab.safety import SafetyFilter

    monkeypatch.setitem(PRESETS, "tiny", TINY)
    seen = _judged_types(monkeypatch)
    cfg = CompareConfig(recipes=("lqr", "lqr+filter", "tiny+filter"), models=("lab",),
                        seeds=(0,), judge=JudgeSettings(tap_bound=False))
    res = compare(cfg, tmp_path / "cmp")
    assert [u["unit"] for u in res.units] == ["lqr/lab", "lqr+filter/lab",
                                              "tiny+filter/lab/seed0"]
    assert seen == {"lqr/lab": Policy, "lqr+filter/lab": SafetyFilter,
                    "tiny+filter/lab/seed0": SafetyFilter}
    assert sorted(p.name for p in (tmp_path / "cmp" / "train").iterdir()) == [
        "lqr-lab", "tiny-lab"]
    assert "lqr+filter" in (tmp_path / "cmp" / "report.md").read_text()


def test_a_filtered_controllers_margins_are_its_own():
    from pendulab.compare.judge import margins_summary
    from pendulab.virtual_lab.taps import loop_safety_filter

    pol = lqr.design("lab")
    f = loop_safety_filter(pol, None, 0.002, 0.3, 0.349)
    assert margins_summary(f, "f", "quanser-ip02") == margins_summary(pol, "p",
                                                                      "quanser-ip02")


# -- policy files judged as they are (issue 27) -------------------------------------------
def _stub_judge(monkeypatch, seen):
    def fake(policy, name, settings, eval_models, *, params=None):
        seen.append(name)
        out = failed_judgement(eval_models)
        out.update(notes=[], eval_lab=0.5 if name == "mine" else 1.0)
        return out

    monkeypatch.setattr(run_module, "judge", fake)


def test_a_policy_file_is_judged_beside_the_recipes_and_once(monkeypatch, tmp_path):
    seen: list[str] = []
    _stub_judge(monkeypatch, seen)
    pol = tmp_path / "mine.json"
    lqr.design("lab", Params(B_c=4.2)).save(pol)
    cfg = CompareConfig(recipes=("lqr",), policies=(("mine", str(pol)),),
                        judge=JudgeSettings(tap_bound=False))
    res = compare(cfg, tmp_path / "cmp")
    assert [u["unit"] for u in res.units] == ["lqr/lab", "mine"] and seen == ["lqr/lab", "mine"]
    assert res.aggregate["recipes"] == ["lqr", "mine"]
    assert res.aggregate["table"]["mine"]["eval_lab"]["all"]["iqm"] == 0.5
    report = (tmp_path / "cmp" / "report.md").read_text()
    assert f"Policy files judged as they are: mine (`{pol.resolve()}`)" in report
    assert "| mine |" in report
    compare(cfg, tmp_path / "cmp")                       # resumed: nothing judged again
    assert seen == ["lqr/lab", "mine"]
    lqr.design("lab").save(pol)                          # another controller in the file
    compare(cfg, tmp_path / "cmp")
    assert seen == ["lqr/lab", "mine", "mine"]


@pytest.mark.parametrize(("spec", "message"), [
    ("mine", "--policy 'mine': expected NAME=FILE"),
    ("lqr=POL", "compare: --policy lqr: the name is a recipe"),
    ("a b=POL", "compare: --policy = 'a b' is out of range: allowed a name of letters"),
    ("mine=missing.json", "missing.json"),
])
def test_a_bad_policy_option_is_one_line(spec, message, tmp_path, capsys):
    pol = tmp_path / "p.json"
    lqr.design("lab").save(pol)
    code = main(["compare", "--policy", spec.replace("POL", str(pol)), "--out",
                 str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err
    with pytest.raises(PendulabError, match="given twice"):
        CompareConfig(policies=(("a", str(pol)), ("a", str(pol)))).resolved()


def test_a_policy_trained_on_another_plant_is_named(tmp_path):
    from pendulab.cli.compare import _policy_files

    pol = tmp_path / "fit.json"
    p = lqr.design("lab")
    Policy(p.weights, p.biases, p.activations, metadata={"params": {"B_c": 4.2}}).save(pol)
    with pytest.warns(UserWarning, match=r"--policy fit: trained on another plant \(B_c=4.2\)"):
        assert _policy_files([f"fit={pol}"], None) == (("fit", str(pol)),)


def test_the_mpc_recipe_is_designed_for_the_presets_loop_and_judged_as_the_mpc(
        monkeypatch, tmp_path):
    """``mpc``: one deterministic unit per model; its file is the MPC's rig-rate LQR with
    the design recorded, and the judgement runs the MPC itself (issue 28)."""
    from pendulab.mpc import MPC

    seen = _judged_types(monkeypatch)
    cfg = CompareConfig(recipes=("lqr", "mpc"), models=("lab",), seeds=(0, 1),
                        judge=JudgeSettings(tap_bound=False))
    res = compare(cfg, tmp_path / "cmp")
    assert [u["unit"] for u in res.units] == ["lqr/lab", "mpc/lab"]
    assert seen == {"lqr/lab": Policy, "mpc/lab": MPC}
    record = Policy.load(tmp_path / "cmp" / "train" / "mpc-lab" / "mpc-lab.json")
    assert record.metadata["controller"] == "mpc" and record.metadata["preset"] == (
        "quanser-ip02")


def test_the_mpc_is_judged_without_the_atlas_and_with_its_laws_margins():
    from pendulab.compare.judge import margins_summary
    from pendulab.compare.recipes import mpc_for
    from pendulab.controllers import linear

    m = mpc_for("lab", "quanser-ip02", None)
    assert margins_summary(m, "mpc", "quanser-ip02") == margins_summary(
        linear(np.asarray(m.K)), "K", "quanser-ip02")


def test_a_host_solved_controller_skips_the_atlas_with_a_note(monkeypatch):
    from pendulab.compare.recipes import mpc_for

    monkeypatch.setattr(judge_module, "evaluate", lambda *a, **k: [])
    monkeypatch.setattr(judge_module, "_run", lambda *a, **k: None)
    monkeypatch.setattr(judge_module, "largest_tap", lambda *a, **k: {})
    monkeypatch.setattr(judge_module, "atlas_summary", lambda *a, **k: pytest.fail("atlas"))
    out = judge(mpc_for("lab", "quanser-ip02", None), "mpc/lab",
                JudgeSettings(atlas_runs=8, tap_bound=False), ("lab",))
    assert any(n.startswith("atlas: not run for a controller solved on the host")
               for n in out["notes"])
    assert math.isnan(out["atlas_breaks_plausible"]) and out["margin_stable"] == 1.0
