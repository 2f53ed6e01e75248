"""``pendulab reproduce`` end to end on the smoke preset: every section is filled, every
number in the report came from this run, finished stages are reused and changed inputs
redo what depends on them."""

from __future__ import annotations

import copy
import json
import re
import shutil
from pathlib import Path

import pytest

from pendulab._internal.imports import closure
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.study import config as reproduce
from pendulab.study import stage as stage_mod
from pendulab.study.pipeline import run_study
from pendulab.study.report.claims import claims
from pendulab.study.report.render import SECTIONS, markdown, slug
from pendulab.study.report.values import lookup
from pendulab.study.report.write import environment

pytestmark = pytest.mark.slow

STAGES = ("train", "evaluate", "sensitivity", "dgsm", "roa", "lab", "robustness", "transfer",
          "swingup", "report")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    run = tmp_path_factory.mktemp("study")
    lines: list[str] = []
    results = run_study(run, reproduce.PRESETS["smoke"], log=lines.append)
    return run, results, lines


def _stage_results(run):
    return {s: json.loads((run / s / "result.json").read_text()) for s in STAGES}


def test_every_section_and_claim_is_filled(study):
    run, _, _ = study
    md = (run / "report.md").read_text()
    for section in SECTIONS:
        assert f"## {section}\n" in md, section
    assert "n/a" not in md.split("## Claims")[1].split("## Training")[0]
    report = json.loads((run / "report.json").read_text())
    ids = [c["id"] for c in report["claims"]]
    assert ids == ["training", "lti_on_lab", "lab_protocol", "uncontrolled_sensitivity",
                   "complex_step", "dgsm_ranking", "mismatch", "transfer", "roa"]
    for c in report["claims"]:
        assert c["verdict"] in ("reproduced", "not reproduced", "differs")
        assert c["measured"] and c["reason"] and c["paper"]
    assert "The study's nominal plant: the paper's table (Table TableOfParam)." in md
    assert "plant is not the paper's" not in md
    html = (run / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 10
    assert "data:image/gif;base64," in html
    for figure in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (run / figure).stat().st_size > 1000, figure


def test_every_reported_value_comes_from_the_stage_results(study):
    run, _, _ = study
    stage = _stage_results(run)
    report = json.loads((run / "report.json").read_text())
    n = 0
    for c in report["claims"]:
        for name, v in c["values"].items():
            assert lookup(stage, v["source"]) == v["value"], (c["id"], name)
            n += 1
    assert n >= 25


def test_claims_follow_the_results_not_constants(study):
    run, _, _ = study
    stage = _stage_results(run)
    changed = copy.deepcopy(stage)
    changed["roa"]["summary"]["uniform"]["LTI-trained on LTI"]["median"] = 0.123456
    text = next(c for c in claims(changed) if c.id == "roa").measured
    assert "12.3 %" in text
    changed["dgsm"]["uncontrolled_top2"] = ["m_c", "K_g"]
    verdict = next(c for c in claims(changed) if c.id == "uncontrolled_sensitivity").verdict
    assert verdict == "not reproduced"


def _keys(v, path=""):
    """Every key path of the nested dicts in ``v`` (lists are leaves)."""
    if not isinstance(v, dict):
        return {path}
    return {p for k, x in v.items() for p in _keys(x, f"{path}.{k}")} | {path}


def test_the_claims_fixture_has_the_shape_of_a_fresh_study(study):
    """tests/data/smoke-study-results.json, which test_claims runs every claim on, has
    every key a fresh smoke study's results have, and no other: a stage that changes
    its result's layout fails here until the fixture is regenerated."""
    run, _, _ = study
    fresh = _stage_results(run)
    fixture = json.loads((Path(__file__).parent / "data" /
                          "smoke-study-results.json").read_text())
    for name in STAGES[:-1]:
        assert _keys(fixture[name]) == _keys(fresh[name]), name


def test_environment_is_recorded(study):
    run, _, _ = study
    env = json.loads((run / "report.json").read_text())["environment"]
    assert env["pendulab"] and env["packages"]["jax"] and env["cpus"] >= 1
    md = (run / "report.md").read_text()
    assert "| git commit |" in md and "| jax |" in md


def test_rerun_reuses_and_a_change_redoes_only_what_depends_on_it(study):
    run, results, _ = study
    lines: list[str] = []
    again = run_study(run, reproduce.PRESETS["smoke"], log=lines.append)
    assert all("reused" in line for line in lines), lines
    assert again["roa"] == results["roa"]
    # a lost result (an interrupted stage) is recomputed, identically
    (run / "roa" / "result.json").unlink()
    lines.clear()
    redone = run_study(run, reproduce.PRESETS["smoke"], log=lines.append)
    # (its key is unchanged, so the stages after it are still valid and reused)
    assert [ln.split(":")[0] for ln in lines if "done in" in ln] == [
        "[5/10] region of attraction"]
    assert redone["roa"]["summary"] == results["roa"]["summary"]
    # a changed size: only the stages that depend on it
    lines.clear()
    cfg = reproduce.PRESETS["smoke"].replace(lab_runs=2)
    run_study(run, cfg, log=lines.append)
    redone_stages = [ln for ln in lines if "done in" in ln]
    assert len(redone_stages) == 2 and "virtual lab" in redone_stages[0]
    assert json.loads((run / "lab" / "result.json").read_text())["runs"] == 2


def test_stages_on_an_executor_give_the_same_results(study, tmp_path, here_executor):
    """The DGSM, region-of-attraction and transfer stages through their distributed
    paths (units run here: here_executor) reproduce the one-process results; the stages
    before them are the study's own, copied (so reused: same keys, same files)."""
    import shutil

    run, results, _ = study
    for name in ("study.json", "train", "evaluate", "sensitivity"):
        src, dst = run / name, tmp_path / name
        shutil.copytree(src, dst) if src.is_dir() else shutil.copy(src, dst)
    lines: list[str] = []
    got = run_study(tmp_path, reproduce.PRESETS["smoke"], only=["roa"], log=lines.append,
                    executor=here_executor())
    assert [ln.split(":")[0] for ln in lines if "done in" in ln] == [
        "[4/5] DGSM rankings", "[5/5] region of attraction"]

    def timeless(x):
        if isinstance(x, dict):
            return {k: timeless(v) for k, v in x.items() if "wall" not in k}
        return [timeless(v) for v in x] if isinstance(x, list) else x

    for stage in ("dgsm", "roa"):
        assert json.dumps(timeless(got[stage]), sort_keys=True) == \
            json.dumps(timeless(results[stage]), sort_keys=True), stage


def test_bad_settings_are_one_line_errors():
    with pytest.raises(PendulabError, match=r"StudyConfig: roa_duration = 0.5 is out of "
                                            r"range: allowed \[1, inf\) s"):
        reproduce.PRESETS["smoke"].replace(roa_duration=0.5).validate()
    with pytest.raises(PendulabError, match="StudyConfig: unknown key roa_sample: allowed"):
        reproduce.PRESETS["smoke"].replace(roa_sample=3)


@pytest.mark.parametrize(("argv", "message"), [
    (["--preset", "huge"],
     "reproduce: --preset = 'huge' is out of range: allowed one of quick, full, smoke"),
    (["--full", "--quick"], "--full and --quick: choose one"),
    (["--roa-samples", "0"],
     "StudyConfig: roa_samples = 0 is out of range: allowed an integer >= 1"),
    (["--sobol-samples", "48"],
     "sobol_samples = 48 is out of range: allowed 0 (skip) or a power of 2"),
    (["--only", "plots"],
     "run_study: only = 'plots' is out of range: allowed one of train, evaluate"),
    (["--set", "roa_duration=abc"],
     "--set: roa_duration = 'abc' is out of range: allowed a float"),
    (["--set", "colour=red"],
     "--set: KEY = 'colour' is out of range: allowed KEY=VALUE with KEY one of"),
    (["--set", "roa_duration=0.5"], "roa_duration = 0.5 is out of range: allowed [1, inf) s"),
])
def test_bad_command_lines_are_one_line_errors(tmp_path, capsys, argv, message):
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_report_tables_are_rendered_from_the_results(study):
    """Mutate one number per section and check that the markdown shows it."""
    run, _, _ = study
    stage = _stage_results(run)
    env = environment()
    errata = stage["report"]["errata"]
    changed = copy.deepcopy(stage)
    changed["train"]["models"]["lab"]["wall_time_s"] = 4321.0
    changed["evaluate"]["summary"]["lab@lti"]["success_rate"]["median"] = 0.3141
    changed["sensitivity"]["timing"]["seconds"]["forward"] = 98.765
    first = str(changed["dgsm"]["seeds"][0])
    changed["dgsm"]["summary"]["lab-trained"]["rank_over_seeds"]["B_p"]["median"] = 7.77
    changed["roa"]["summary"]["uniform"]["LQR on lab"]["median"] = 0.5555
    changed["robustness"]["atlas"]["rank"]["LTI-trained"]["J_m"] = 11.25
    changed["robustness"]["margins"]["summary"]["LTI-trained"]["pm_deg"]["median"] = 42.42
    entry = changed["lab"]["per_seed"][first]["balance"]["lab-trained"]
    entry["voltage_tv_per_s"][0] = 12345.0
    changed["transfer"]["per_recipe"]["robust"]["train_wall_s"].update(
        iqm=987.6, low=None, high=None)
    key = next(iter(errata["cases"]))
    errata = copy.deepcopy(errata)
    errata["cases"][key]["max_abs_dalpha"] = 0.000777
    md = markdown(changed, claims(changed), env, errata)
    for text in ("4321.0 s", "31.4 %", "98.77", "7.8", "55.5 %", "12345", "0.000777",
                 "11.25", "42.4", "987.6"):
        assert text in md, text


def test_verdicts_are_read_against_the_measurements(study):
    """The complex-step verdict says which JAX mode it beats; the ROA verdict is 'not
    reproduced' when the paper's order holds in no seed; the lab claim says how taps are
    sized, how far the pendulum deflects and that the carts sit off centre."""
    run, _, _ = study
    stage = _stage_results(run)
    changed = copy.deepcopy(stage)
    t = changed["sensitivity"]["timing"]["seconds"]
    t.update({"complex-step": 0.02, "forward": 0.01, "reverse": 2.0})
    cs = next(c for c in claims(changed) if c.id == "complex_step")
    assert cs.verdict == "differs"
    assert "beats reverse-mode JAX (100x) but not forward-mode JAX" in cs.reason
    t.update({"forward": 0.04})
    assert next(c for c in claims(changed) if c.id == "complex_step").verdict == "reproduced"
    for fraction, verdict in ((0.0, "not reproduced"), (0.5, "differs"), (1.0, "reproduced")):
        changed["roa"]["paper_order_fraction"] = fraction
        assert next(c for c in claims(changed) if c.id == "roa").verdict == verdict
    atlas = changed["robustness"]["atlas"]
    atlas["rank"]["LTI-trained"]["B_c"], atlas["rank"]["lab-trained"]["B_c"] = 1.0, 7.0
    for top, broken, verdict in ((["B_c", "g", "l_p"], ["B_c+"], "reproduced"),
                                 (["B_c", "g", "l_p"], [], "differs"),
                                 (["g", "l_p", "m_p"], [], "not reproduced")):
        atlas["top3"]["LTI-trained"], atlas["breaks_at_plausible"]["LTI-trained"] = top, broken
        assert next(c for c in claims(changed) if c.id == "mismatch").verdict == verdict
    per = changed["transfer"]["per_recipe"]
    per["paper"].update(units=8, survived_all_energy=0)
    for survived, verdict in ((8, "reproduced"), (7, "reproduced"), (3, "differs"),
                              (0, "not reproduced")):
        per["robust"].update(units=8, survived_all_energy=survived)
        got = next(c for c in claims(changed) if c.id == "transfer")
        assert got.verdict == verdict and f"robust {survived}/8" in got.measured
    lab = next(c for c in claims(stage) if c.id == "lab_protocol").measured
    assert "sized by energy" in lab and "peak deflection after a tap" in lab
    assert "RMS distance from the centre" in lab and "30 cm watchdog" in lab


def test_the_report_has_contents_and_labelled_tables(study):
    run, _, _ = study
    md = (run / "report.md").read_text()
    for section in SECTIONS:
        assert f"[{section}](#{slug(section)})" in md, section
    html = (run / "report.html").read_text()
    assert '<a href="#region-of-attraction">' in html and '<h2 id="region-of-attraction">' in html
    first = json.loads((run / "roa" / "result.json").read_text())["seeds"][0]
    assert f"Seed {first}, uniform sampling: paired differences" in md
    assert "max tap peak [deg]" in md and "Taps are sized by energy" in md
    # the 12-parameter grid reads at page width: parameters down, four states across
    from matplotlib.image import imread
    height, width = imread(run / "sensitivity" / "controlled_linear-grid.png").shape[:2]
    assert height > width and width <= 1600, (height, width)


def _first_float_set(doc, value):
    """``doc`` with its first float (depth first) replaced by ``value``."""
    done = []

    def walk(v):
        if isinstance(v, float) and not done:
            done.append(v)
            return value
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x) for x in v]
        return v

    out = walk(doc)
    assert done, "no float in the result"
    return out


def test_a_damaged_file_is_named_with_the_redo_that_repairs_it(study, tmp_path, capsys):
    src, _, _ = study
    run = tmp_path / "copy"
    shutil.copytree(src, run)
    cfg = reproduce.PRESETS["smoke"].replace(lab_runs=2)   # as the test before left it
    policy = next((run / "train" / "lab").glob("policy-seed*.json"))
    data = bytearray(policy.read_bytes())
    data[len(data) // 2] ^= 0x01                 # one flipped bit, still valid-looking JSON
    policy.write_bytes(bytes(data))
    with pytest.raises(PendulabError, match=(
            rf"reproduce: train/lab/{policy.name} is missing or changed since the train "
            r"stage wrote it .*rerun with --redo train")):
        run_study(run, cfg, log=lambda _: None)
    # the command line says it in one line, exit code 2
    argv = ["reproduce", "--out", str(run), "--preset", "smoke", "--no-progress",
            "--lab-runs", "2"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--redo train" in err and err.count("\n") == 1, err
    # --redo repairs a stage: shown on a cheap one, a truncated DGSM table
    policy.write_bytes(bytes(data[:len(data) // 2] + bytes([data[len(data) // 2] ^ 1])
                             + data[len(data) // 2 + 1:]))
    measures = next((run / "dgsm").rglob("measures.csv"))
    good = measures.read_bytes()
    measures.write_bytes(good[:10])
    with pytest.raises(PendulabError, match="--redo dgsm"):
        run_study(run, cfg, log=lambda _: None)
    lines: list[str] = []
    run_study(run, cfg, redo=["dgsm"], log=lines.append)
    assert measures.read_bytes() == good
    assert [ln.split(":")[0] for ln in lines if "done in" in ln] == ["[4/10] DGSM rankings"]
    with pytest.raises(PendulabError, match="redo = 'trian' is out of range"):
        run_study(run, cfg, redo=["trian"])
    # a stage's result.json is checked too: an edited value, or NaN, is never reported
    result = run / "roa" / "result.json"
    good = result.read_text()
    for value in (0.926, float("nan")):
        result.write_text(json.dumps(_first_float_set(json.loads(good), value)))
        with pytest.raises(PendulabError, match=r"reproduce: roa/result.json is missing or "
                           r"changed since the roa stage wrote it .*--redo roa"):
            run_study(run, cfg, log=lambda _: None)
    result.write_text(good)
    run_study(run, cfg, log=lambda _: None)


def test_a_code_change_redoes_the_stages_that_run_it(study, monkeypatch):
    run, _, _ = study
    cfg = reproduce.PRESETS["smoke"].replace(lab_runs=2)   # as the test before left it
    real = stage_mod.code_digest

    def edited_dgsm(mods, root, graph):  # as if pendulab/sensitivity/dgsm.py had changed
        return real(mods, root, graph) + (
            "-edited" if "pendulab.sensitivity.dgsm" in closure(graph, mods) else "")

    monkeypatch.setattr(stage_mod, "code_digest", edited_dgsm)
    lines: list[str] = []
    run_study(run, cfg, log=lines.append)
    assert [ln.split(":")[0] for ln in lines if "done in" in ln] == [
        "[4/10] DGSM rankings", "[10/10] report"]


def test_on_another_plant_the_report_says_what_each_claim_was_judged_on(study):
    """The smoke study's results as if on a fitted plant: the claim against the paper's
    printed ranking table is not comparable, the others are judged on the plant (their
    reason says so); a transfer result recorded on the paper's table (an older pendulab's,
    before the comparison took a plant) says that, and one on the plant is judged on it."""
    run, _, _ = study
    stage = _stage_results(run)
    fitted = copy.deepcopy(stage)
    for name in STAGES:
        if name != "transfer" and "params" in fitted[name]:
            fitted[name]["params"] = {"B_c": 4.2}
    fitted["study_config"] = reproduce.PRESETS["smoke"].replace(
        params={"B_c": 4.2}, params_source="fit/params.toml").as_dict()
    paper = {c.id: c for c in claims(stage)}
    on_fit = {c.id: c for c in claims(fitted)}
    assert on_fit["dgsm_ranking"].verdict == "not comparable"
    assert f"compared with it regardless: {paper['dgsm_ranking'].verdict}" in (
        on_fit["dgsm_ranking"].reason)
    for cid in ("training", "lti_on_lab", "lab_protocol", "roa", "mismatch"):
        assert on_fit[cid].verdict == paper[cid].verdict, cid
        assert on_fit[cid].reason.endswith("judged on this study's plant, not the paper's "
                                           "(see Plant)"), cid
    assert "measured on the paper's table, not on this study's plant (transfer stage" in (
        on_fit["transfer"].reason)
    md = markdown(fitted, list(on_fit.values()), environment(), stage["report"]["errata"])
    assert ("**This study's plant is not the paper's:** `fit/params.toml`, which differs "
            "from the paper's table in B_c = 4.2 N s/m (paper 5.4)") in md
    assert "| B_c | 4.2 | 5.4 | N s/m | x 0.778 |" in md and "**not comparable**" in md
    transfer = md.split("## Training that transfers")[1]
    assert "this stage ran on the paper's table, not on this study's plant" in transfer
    fitted["transfer"]["params"] = {"B_c": 4.2}
    on_fit = {c.id: c for c in claims(fitted)}
    assert on_fit["transfer"].verdict == paper["transfer"].verdict
    assert on_fit["transfer"].reason.endswith("judged on this study's plant, not the "
                                              "paper's (see Plant)")


def _chromium() -> str | None:
    """A Chromium for Playwright: Debian's (what .ci/run installs), or Playwright's own."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    return None


def test_the_report_opens_in_a_real_browser(study, tmp_path):
    """The self-contained report.html in headless Chromium: no console error, every
    image decoded, the claims table there; a screenshot kept where ``PENDULAB_ARTIFACTS``
    says (CI's artifact folder), else in the test's folder."""
    import os

    sync_api = pytest.importorskip("playwright.sync_api", reason="the browser extra")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (.ci/run installs Debian's)")
    run, _, _ = study
    out = Path(os.environ.get("PENDULAB_ARTIFACTS") or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    errors: list[str] = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto((run / "report.html").resolve().as_uri())
            images = page.evaluate("Array.from(document.images).map("
                                   "i => [i.complete && i.naturalWidth > 0, i.alt])")
            claims_rows = page.locator("h2#claims + table tr").count()
            page.screenshot(path=str(out / "report-screenshot.png"), full_page=False)
        finally:
            browser.close()
    assert errors == []
    assert len(images) >= 10 and all(ok for ok, _ in images), images
    assert all(alt for _, alt in images)                 # every figure says what it shows
    assert claims_rows >= 1 + 9                          # a header and every claim
    assert (out / "report-screenshot.png").stat().st_size > 10_000
