"""``pendulab reproduce --params FILE``: the study on a given plant.

The paper's table (every preset) leaves the stage inputs as they were, a file of the
paper's values is the same study, another plant changes the keys of exactly the stages
that use it (every one: the transfer stage's comparison takes it too), a bad file is one
line, the trained plant is the file's, and the report names the plant (the claims judged
on it: tests/test_reproduce.py, on the smoke study).
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from pendulab._internal.imports import import_graph
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.study.config import PRESETS, parse_setting
from pendulab.study.pipeline import STAGES
from pendulab.study.report.plant import describe_plant, off_plant_stages
from pendulab.study.report.render import section_plant
from pendulab.study.stage import PACKAGE_ROOT, StageContext, stage_keys
from pendulab.study.stages.common import plant
from pendulab.train import load_config

USES_PLANT = {"train", "evaluate", "sensitivity", "dgsm", "roa", "lab", "robustness",
              "transfer", "swingup", "report"}


@pytest.fixture(scope="module")
def keys():
    graph = import_graph(PACKAGE_ROOT)
    return lambda cfg: stage_keys(cfg.validate(), STAGES, PACKAGE_ROOT, graph)


def test_the_paper_plant_leaves_every_stage_input_as_it_was():
    for cfg in PRESETS.values():
        assert cfg.params == {} and plant(cfg) is None
        for stage in STAGES:
            inputs = stage.inputs(cfg)
            assert "params" not in inputs and "plant" not in inputs, stage.name
    smoke = PRESETS["smoke"]
    by_name = {s.name: s for s in STAGES}
    assert by_name["train"].inputs(smoke) == {"seeds": [0, 1], "max_episodes": 20_000}
    assert by_name["roa"].inputs(smoke) == {"samples": 2048, "adaptive": 2048,
                                            "duration": 40.0}
    assert by_name["report"].inputs(smoke) == {"format": 1}


def test_another_plant_changes_the_keys_of_the_stages_that_use_it(keys):
    smoke = PRESETS["smoke"]
    paper = keys(smoke)
    # the paper's values, given explicitly (a file of them), are the paper's plant
    assert keys(smoke.replace(params={"B_c": 5.4, "g": 9.8}, params_source="a.toml")) == paper
    fitted = keys(smoke.replace(params={"B_c": 4.2}, params_source="fit/params.toml"))
    assert {k for k in paper if paper[k] != fitted[k]} == USES_PLANT
    other = keys(smoke.replace(params={"B_c": 4.3}, params_source="fit/params.toml"))
    assert {k for k in fitted if fitted[k] != other[k]} == USES_PLANT
    # the same values from another file: only the report, which names the file
    renamed = keys(smoke.replace(params={"B_c": 4.2}, params_source="rig2/params.toml"))
    assert {k for k in fitted if fitted[k] != renamed[k]} == {"report"}


def test_bad_plants_are_one_line_errors():
    with pytest.raises(PendulabError, match=r"StudyConfig params: B_c = -1 is out of range: "
                                            r"allowed \[0, 5400\] N s/m"):
        PRESETS["smoke"].replace(params={"B_c": -1.0}).validate()
    with pytest.raises(PendulabError, match="StudyConfig params: unknown key B_x"):
        PRESETS["smoke"].replace(params={"B_x": 1.0}).validate()
    assert parse_setting("params.K_m=0.008") == ("params", {"K_m": 0.008})


@pytest.mark.parametrize(("text", "message"), [
    ("[params]\nB_c = -1\n", "B_c = -1 is out of range: allowed [0, 5400] N s/m"),
    ("[params]\nB_x = 1.0\n", "unknown key B_x"),
    ("", "no parameters given"),
    ("[params\n", "bad.toml"),
    (None, "bad.toml: not found"),
])
def test_a_bad_parameter_file_is_a_one_line_error(tmp_path, capsys, text, message):
    bad = tmp_path / "bad.toml"
    if text is not None:
        bad.write_text(text)
    argv = ["reproduce", "--out", str(tmp_path / "run"), "--params", str(bad),
            "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("pendulab: error: ") and message in err, err
    assert err.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


def test_the_file_and_set_make_the_plant(tmp_path, monkeypatch):
    import pendulab.study.pipeline as pipeline

    seen = {}
    monkeypatch.setattr(pipeline, "run_study", lambda out, cfg, **_: seen.update(cfg=cfg) or {})
    fit = tmp_path / "params.toml"
    fit.write_text("[params]\nB_c = 4.2\nK_m = 0.0081\ng = 9.8\n")
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--params", str(fit),
                 "--set", "params.K_m=0.0079", "--set", "params.J_m=4e-7"]) == 0
    cfg = seen["cfg"]
    assert cfg.params == {"B_c": 4.2, "K_m": 0.0079, "J_m": 4e-7}   # g is the paper's
    assert cfg.params_source == f"{fit} + --set params.K_m=0.0079 + --set params.J_m=4e-7"
    assert plant(cfg).B_c == 4.2 and plant(cfg).m_c == 0.94


def test_the_transfer_stage_compares_on_the_plant(tmp_path, monkeypatch):
    import pendulab.study.stages.transfer as transfer

    smoke = PRESETS["smoke"]
    stage = next(s for s in STAGES if s.name == "transfer")
    assert stage.inputs(smoke.replace(params={"B_c": 4.2})) == stage.inputs(smoke) | {
        "params": {"B_c": 4.2}}
    seen = {}

    def fake(cfg, out, **_):
        seen["cfg"] = cfg
        return SimpleNamespace(aggregate={"recipes": [], "table": {}, "poi": {}}, units=[],
                               bound={}, skipped=[])
    monkeypatch.setattr(transfer, "compare", fake)
    for params, want in (({"B_c": 4.2, "g": 9.8}, {"B_c": 4.2}), ({}, {})):
        ctx = StageContext(tmp_path, tmp_path, smoke.replace(params=params), {}, False,
                           lambda _: None)
        assert transfer.run_transfer(ctx)["params"] == want
        assert seen["cfg"].params == want
        assert seen["cfg"].resolved().plant == (Params(**want) if want else None)


def test_the_report_names_the_plant_and_a_stage_that_is_not_on_it():
    paper = {"study_config": PRESETS["smoke"].as_dict()}
    assert describe_plant(paper) == "the paper's table (Table TableOfParam)"
    # a transfer result of the paper's table: one of a pendulab before compare had a plant
    fitted = {"study_config": PRESETS["smoke"].replace(
        params={"B_c": 4.2}, params_source="fit/params.toml").as_dict(),
        "train": {"params": {"B_c": 4.2}}, "transfer": {"params": {}}}
    text = "\n".join(section_plant(fitted))
    assert "`fit/params.toml`, which differs from the paper's table in B_c = 4.2 N s/m " \
           "(paper 5.4)" in text
    assert "| B_c | 4.2 | 5.4 | N s/m | x 0.778 |" in text
    assert off_plant_stages(fitted) == ["transfer"]
    assert "The transfer stage ran on the paper's table instead (its result was computed " \
           "by an older pendulab" in text
    fitted["transfer"] = {"params": {"B_c": 4.2}}           # today's transfer stage
    assert off_plant_stages(fitted) == []
    assert "instead" not in "\n".join(section_plant(fitted))
    assert "| m_c | 0.94 | 0.94 | kg |  |" in text              # every parameter is shown
    assert section_plant(paper) == [
        "## Plant\n", "The study's nominal plant: the paper's table (Table TableOfParam).\n"]


@pytest.mark.slow
def test_the_study_trains_on_the_files_plant_and_reuses_it(tmp_path, capsys):
    """The train stage end to end (one seed, the fewest episodes): both models are
    trained on the file's B_c, and a rerun with the same plant reuses the stage."""
    fit = tmp_path / "params.toml"
    fit.write_text("[params]\nB_c = 4.2\n")
    run = tmp_path / "run"
    argv = ["reproduce", "--out", str(run), "--params", str(fit), "--only", "train",
            "--seeds", "0", "--max-episodes", "100", "--no-progress"]
    assert main(argv) == 0
    result = json.loads((run / "train" / "result.json").read_text())
    for model in ("lti", "lab"):
        assert load_config(run / "train" / model).params == {"B_c": 4.2}, model
        assert result["models"][model]["params"] == {"B_c": 4.2}
    study = json.loads((run / "study.json").read_text())["config"]
    assert study["params"] == {"B_c": 4.2} and study["params_source"] == str(fit)
    capsys.readouterr()
    assert main(argv) == 0
    assert "train (REINFORCE, LTI and lab models): reused" in capsys.readouterr().out
