"""Every report claim's sentence follows its table: each test takes a smoke study's stage
results (tests/data, kept in step with a fresh study by test_reproduce), changes the
numbers a claim reads into a contradicting case, and checks that the measured text and
the verdict change with them. The anomalies of one controller across analyses are
flagged in the generated report."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from pendulab.stats import over_seeds
from pendulab.study.report.anomalies import anomalies
from pendulab.study.report.claims import claims
from pendulab.study.report.paper import PAPER
from pendulab.study.report.render import markdown
from pendulab.study.report.values import count, dist

DATA = Path(__file__).parent / "data" / "smoke-study-results.json"


@pytest.fixture
def results():
    return json.loads(DATA.read_text())


def claim(results, cid):
    return next(c for c in claims(results) if c.id == cid)


def test_every_claim_is_judged_on_the_fixture(results):
    got = claims(results)
    assert [c.id for c in got] == [c.id for c in got if c.id in PAPER]
    assert len(got) == len(PAPER)
    for c in got:
        assert c.measured and c.verdict and c.reason, c.id


def test_counts_are_counts_with_an_interval():
    assert count(5, 5) == "5/5 (95 % CI 48–100 %)"
    assert count(0, 5) == "0/5 (95 % CI 0–52 %)"
    assert count(1, 1) == "1/1"
    # a seed without a value is said in place, not silently dropped from "over n seeds"
    d = {"median": 40.0, "low": 30.0, "high": 50.0, "n": 3, "missing": 1}
    assert dist(d, str, "seed 2, loop unstable at upright") == (
        "40.0 [30.0, 50.0] over 3 seeds (1 more without a value: seed 2, loop unstable "
        "at upright)")


def test_training_names_the_seed_that_does_not_balance_its_own_model(results):
    c = claim(results, "training")
    assert c.verdict == "reproduced"
    assert "LTI-trained on LTI 80/80" in c.measured
    results["evaluate"]["rows"]["lab-seed1@lab"].update(successes=10, success_rate=0.25)
    c = claim(results, "training")
    assert c.verdict == "differs"
    assert "lab-trained seed 1" in c.reason
    assert "lab-trained on lab 50/80" in c.measured and "lab-trained 1/2" in c.measured
    for key in ("lab-seed0@lab", "lti-seed0@lti", "lti-seed1@lti"):
        results["evaluate"]["rows"][key].update(successes=0, success_rate=0.0)
    assert claim(results, "training").verdict == "not reproduced"
    results["train"]["models"]["lti"]["seeds"][1]["converged"] = False
    assert "converged: LTI 1/2 seeds" in claim(results, "training").measured


def test_lti_on_lab_counts_the_seeds_past_the_band(results):
    ev = results["evaluate"]
    assert claim(results, "lti_on_lab").verdict == "not reproduced"
    ev["lti_on_lab_max_x_from_figure_x0"] = {"0": 0.25, "1": 0.1}
    c = claim(results, "lti_on_lab")
    assert c.verdict == "differs" and "passes 0.2 m in 1 of 2 seeds" in c.measured
    ev["lti_on_lab_max_x_from_figure_x0"] = {"0": 0.25, "1": 0.3}
    assert claim(results, "lti_on_lab").verdict == "reproduced"


def _lab(results, seed, proto, name, survived):
    results["lab"]["per_seed"][seed][proto][name]["survived"] = survived


def test_lab_protocol_says_only_what_every_run_shows(results):
    """The smoke run: both balance 6/6, the LTI-trained controller survives no tapped run
    and the lab-trained one 3 of 6 (seed 1's). The old verdict read 'both are stopped by
    the watchdog after the taps' from the medians over seeds."""
    c = claim(results, "lab_protocol")
    assert c.verdict == "not reproduced"
    assert "both controllers balance every run" in c.reason
    assert "LTI-trained controller survives no tapped run, the lab-trained one 3 of 6" in (
        c.reason)
    assert "lab-trained 3/6 (95 % CI 12–88 %), every run in 1/2 seeds" in c.measured
    _lab(results, "1", "taps", "lab-trained", 0)
    assert "the lab-trained one no tapped run" in claim(results, "lab_protocol").reason
    # the paper's outcome: the LTI-trained controller fails balancing runs, the
    # lab-trained one survives every run
    _lab(results, "0", "balance", "LTI-trained", 1)
    for seed in ("0", "1"):
        _lab(results, seed, "taps", "lab-trained", 3)
    c = claim(results, "lab_protocol")
    assert c.verdict == "reproduced" and "fails 2 of 6 balancing runs" in c.reason
    # a seed whose lab-trained controller balances no run (the seed-2 case)
    _lab(results, "1", "balance", "lab-trained", 0)
    c = claim(results, "lab_protocol")
    assert c.verdict == "differs"
    assert "the lab-trained controller fails 3 of 6 balancing runs" in c.reason
    assert "lab-trained 3/6 (95 % CI 12–88 %), every run in 1/2 seeds" in c.measured


def test_uncontrolled_sensitivity_follows_the_dgsm_top_two(results):
    assert claim(results, "uncontrolled_sensitivity").verdict == "reproduced"
    results["dgsm"]["uncontrolled_top2"] = ["g", "m_p"]
    c = claim(results, "uncontrolled_sensitivity")
    assert c.verdict == "not reproduced" and "top two g, m_p" in c.measured


def test_complex_step_follows_the_errors_and_the_timing(results):
    se = results["sensitivity"]
    se["timing"]["seconds"].update({"complex-step": 0.02, "forward": 0.04, "reverse": 2.0})
    assert claim(results, "complex_step").verdict == "reproduced"
    se["controlled_linear"]["errors"]["complex-step vs forward"] = 1e-3
    c = claim(results, "complex_step")
    assert c.verdict == "differs" and "ReLU-controlled linear system 0.001" in c.measured


def test_dgsm_ranking_follows_the_correlation_and_the_rank_of_B_c(results):
    dg = results["dgsm"]["summary"]
    for name in ("LTI-trained", "lab-trained"):
        dg[name]["spearman_vs_paper"].update(median=0.9, low=0.9, high=0.9)
    dg["LTI-trained"]["rank_over_seeds"]["B_c"].update(median=5.0, low=5.0, high=5.0)
    c = claim(results, "dgsm_ranking")
    assert c.verdict == "reproduced" and "rank of B_c: LTI-trained 5.0" in c.measured
    dg["LTI-trained"]["rank_over_seeds"]["B_c"].update(median=11.0, low=11.0, high=11.0)
    c = claim(results, "dgsm_ranking")
    assert c.verdict == "differs" and "B_c does matter more" not in c.reason


def test_mismatch_follows_the_atlas(results):
    atlas = results["robustness"]["atlas"]
    atlas["rank"]["LTI-trained"]["B_c"], atlas["rank"]["lab-trained"]["B_c"] = 1.0, 7.0
    atlas["top3"]["LTI-trained"], atlas["breaks_at_plausible"]["LTI-trained"] = (
        ["B_c", "g", "l_p"], ["B_c+"])
    c = claim(results, "mismatch")
    assert c.verdict == "reproduced" and "LTI-trained B_c+" in c.measured
    atlas["top3"]["LTI-trained"], atlas["breaks_at_plausible"]["LTI-trained"] = (
        ["g", "l_p", "m_p"], [])
    c = claim(results, "mismatch")
    assert c.verdict == "not reproduced" and "(g, l_p, m_p)" in c.reason


def test_transfer_counts_the_seeds_of_each_recipe(results):
    per = results["transfer"]["per_recipe"]
    per["paper"].update(units=8, survived_all_energy=0)
    for survived, verdict in ((8, "reproduced"), (3, "differs"), (0, "not reproduced")):
        per["robust"].update(units=8, survived_all_energy=survived)
        c = claim(results, "transfer")
        assert c.verdict == verdict and f"robust {survived}/8" in c.measured


def test_roa_follows_the_order_over_seeds(results):
    for fraction, verdict, held in ((0.0, "not reproduced", "0 of 2"),
                                    (0.5, "differs", "1 of 2"), (1.0, "reproduced", "2 of 2")):
        results["roa"]["paper_order_fraction"] = fraction
        c = claim(results, "roa")
        assert c.verdict == verdict and f"holds in {held} seeds" in c.measured


def _seed2_case(results, seed="1", name="lab-trained"):
    """A controller with full cross-evaluation success, a 0 % region of attraction, no
    balancing run in the virtual lab and an unstable sampled loop (no margins)."""
    r = copy.deepcopy(results)
    r["roa"]["per_seed"][seed]["uniform"]["systems"][f"{name} on lab"].update(
        successes=0, fraction=0.0)
    r["lab"]["per_seed"][seed]["balance"][name]["survived"] = 0
    ms = r["robustness"]["margins"]
    ms["per_seed"][seed][name].update(
        {k: None for k in ms["per_seed"][seed][name]} | {"stable": False})
    for f in ms["summary"][name]:   # as the stage summarises them
        ms["summary"][name][f] = over_seeds([e[name][f] for e in ms["per_seed"].values()])
    return r


def test_no_anomaly_on_a_consistent_run_and_each_rule_fires_alone(results):
    assert anomalies(results) == []
    r = copy.deepcopy(results)
    r["roa"]["per_seed"]["0"]["uniform"]["systems"]["LTI-trained on lab"]["successes"] = 0
    assert [(a.seed, a.controller, a.analyses) for a in anomalies(r)] == [
        ("0", "LTI-trained", "evaluate vs roa")]
    r = copy.deepcopy(results)
    r["lab"]["per_seed"]["1"]["balance"]["LTI-trained"]["survived"] = 0
    (a,) = anomalies(r)
    assert a.analyses == "evaluate vs lab" and "delay margin on that loop is" in a.likely
    # below the evaluation's 90 % nothing is a contradiction
    r["evaluate"]["rows"]["lti-seed1@lab"].update(successes=20)
    assert anomalies(r) == []


def test_the_seed2_anomaly_is_flagged_in_the_generated_report(results):
    r = _seed2_case(results)
    found = anomalies(r)
    assert [a.analyses for a in found] == ["evaluate vs roa", "evaluate vs lab",
                                           "evaluate vs margins"]
    assert all(a.seed == "1" and a.controller == "lab-trained" for a in found)
    env = {"pendulab": "0", "git_commit": None, "python": "3", "machine": "m", "cpus": 2,
           "system": "s", "created": "now", "packages": {}}
    md = markdown(r, claims(r), env, {"cases": {}, "figure": "errata.png"})
    section = md.split("## Anomalies\n", 1)[1].split("\n## ", 1)[0]
    assert "3 disagreements" in section
    assert "cross-evaluation on the lab model 40/40; region of attraction 0/2048" in section
    assert "virtual lab balancing runs 0/3" in section
    # the robustness table says why seed 1 has no margins, in place
    assert "seed 1, loop unstable at upright" in md
    consistent = markdown(results, claims(results), env, {"cases": {}, "figure": "e.png"})
    assert "No two analyses of the same controller contradict" in consistent
    assert consistent.index("## Claims") < consistent.index("## Environment")


def test_the_training_table_counts_converged_seeds(results):
    from pendulab.study.report.render import section_training

    assert "| lti | 2/2 |" in section_training(results)[1]
    results["train"]["models"]["lab"]["seeds"][0]["converged"] = False
    assert "| lab | 1/2 (not: seed 0) |" in section_training(results)[1]


def _with_filter(results, free_units, survived=2):
    tr = results["transfer"]
    e = copy.deepcopy(tr["per_recipe"]["paper"])
    e.update(survived_all_energy=survived, interventions_free_units=free_units)
    tr["per_recipe"]["paper+filter"] = e
    if "paper+filter" not in tr["recipes"]:
        tr["recipes"].append("paper+filter")
    tr["per_recipe"]["paper"]["survived_all_energy"] = 0
    return results


def test_the_constraints_section_follows_its_numbers(results):
    """The safety filter's sentence counts the controllers behind it that survive and
    those within the interventions' goal, per controller (not an average); the MPC's
    sentence is there only when the MPC was judged."""
    from pendulab.study.report.render import section_constraints

    text = "\n".join(section_constraints(_with_filter(results, [0.004, 0.002])))
    assert "2 of 2 paper controllers survive" in text and "(0 of 2 without)" in text
    assert "at most 0.4 % of the samples" in text and "met by 2 of 2 controllers" in text
    text = "\n".join(section_constraints(_with_filter(results, [0.004, 0.02], survived=1)))
    assert "1 of 2 paper controllers survive" in text
    assert "at most 2.0 % of the samples" in text and "met by 1 of 2 controllers" in text
    text = "\n".join(section_constraints(_with_filter(results, [None, None])))
    assert "its interventions were not measured" in text
    tr = results["transfer"]
    tr["recipes"].remove("paper+filter")
    del tr["per_recipe"]["paper+filter"]
    text = "\n".join(section_constraints(results))
    assert "No recipe of the comparison behind the safety filter" in text
    assert "| paper+filter |" not in text
    assert "is not among this run's recipes" in text
    tr["per_recipe"]["mpc"] = copy.deepcopy(tr["per_recipe"]["lqr"])
    tr["per_recipe"]["mpc"]["energy_largest_tap_deg"] = {"iqm": 15.9, "low": 15.9,
                                                         "high": 15.9, "n": 1}
    text = "\n".join(section_constraints(results))
    assert "at least 15.9 deg for the MPC" in text and "not among" not in text


def test_the_swingup_sections_sentences_follow_their_numbers(results):
    from pendulab.study.report.swingup import section_swingup

    text = "\n".join(section_swingup(results))
    tr = results["swingup"]["trained"]
    assert f"here {tr['passing']} of {len(tr['rows'])} seeds reach 90 %" in text
    assert "never up" in text or tr["rows"][0]["nominal"]["t_up_median"] is not None
    changed = copy.deepcopy(results)
    row = changed["swingup"]["trained"]["rows"][0]
    row["nominal"].update(succeeded=20, rate=1.0, t_up_median=3.25)
    changed["swingup"]["trained"]["passing"] = 1
    text = "\n".join(section_swingup(changed))
    assert "here 1 of 1 seeds reach 90 %" in text and "| 3.25 s |" in text
    changed["swingup"]["trained"] = {"seeds": 0, "steps": 0, "pass_rate": 0.9, "rows": []}
    assert "Not trained in this configuration" in "\n".join(section_swingup(changed))
    changed["swingup"]["nominal"].update(rate=0.5)
    assert "the energy law falls short of it" in "\n".join(section_swingup(changed))
