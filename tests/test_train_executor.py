"""``train --executor``: the seeds cut into parts (pendulab.train.distributed).

A run trained as parts on a spawn process pool writes the very policy files of the
one-process run, and the same metrics rows and summary but for the measured times.
Stored parts are never trained again: a run whose part failed is resumed, training only
that part, to the same result; a damaged part file is reported and trained again; a
diverging part stops the run without policies. The resume and failure tests run the
parts path in this process (a fake executor), so they cost no worker start-up."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import pendulab.train as T
from pendulab._internal.executor import UnitsFailed, open_executor
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.train import distributed as D

CFG = T.TrainConfig(model="lab", seeds=(0, 2, 5), horizon=200, window=20, threshold=120.0,
                    max_episodes=300, lr=5e-3, checkpoint_every=100)


def _rows(out: Path) -> list[list[str]]:
    return [r.split(",")[:4] for r in (out / "metrics.csv").read_text().splitlines()]


def _summary(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    s.pop("wall_time_s")
    for seed in s["seeds"]:
        seed.pop("wall_time_s")
    return s


def _same_run(a: Path, b: Path) -> None:
    policies = sorted(p.name for p in a.glob("policy-seed*.json"))
    assert policies and policies == sorted(p.name for p in b.glob("policy-seed*.json"))
    for name in policies:
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert _rows(a) == _rows(b) and _summary(a) == _summary(b)
    assert (a / "config.toml").read_bytes() == (b / "config.toml").read_bytes()
    assert not (b / D.PARTS).exists()


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    T.train(CFG, out)
    return out


def test_part_slices_cover_the_seeds_in_order():
    assert D.part_slices(16, 2) == [slice(0, 8), slice(8, 16)]
    assert D.part_slices(3, 2) == [slice(0, 2), slice(2, 3)]
    assert D.part_slices(2, 8) == [slice(0, 1), slice(1, 2)]


@pytest.mark.slow
def test_parts_on_a_spawn_pool_give_the_one_process_run(ref, tmp_path):
    with open_executor("processes:2") as ex:
        result = T.train(CFG, tmp_path / "pool", executor=ex)
    assert result.status == "complete"
    _same_run(ref, tmp_path / "pool")
    # an ordinary run folder: it resumes here, to a higher limit, like any other
    assert T.resume(tmp_path / "pool").status == "complete"


def test_a_failed_part_is_kept_out_and_the_rerun_trains_only_it(ref, tmp_path, monkeypatch,
                                                                here_executor):
    real, calls = D.train_part, []

    def failing(cfg, state):
        if 5 in cfg.seeds:
            raise RuntimeError("node lost")
        return real(cfg, state)

    monkeypatch.setattr(D, "train_part", failing)
    out = tmp_path / "run"
    with pytest.raises(UnitsFailed, match=r"^1 of 2 units failed after 3 attempts: seeds 5 "
                                          r"\(RuntimeError: node lost\)$"):
        T.train(CFG, out, executor=here_executor())
    assert [p.name for p in (out / D.PARTS).iterdir()] == ["part-000.npz"]
    with pytest.raises(PendulabError, match="already holds a training run"):
        T.train(CFG, out, executor=here_executor())

    def counting(cfg, state):
        calls.append(cfg.seeds)
        return real(cfg, state)

    monkeypatch.setattr(D, "train_part", counting)
    T.resume(out, executor=here_executor())
    assert calls == [(5,)]
    _same_run(ref, out)


def test_a_truncated_part_is_reported_and_trained_again(ref, tmp_path, monkeypatch,
                                                        here_executor):
    out = tmp_path / "run"
    monkeypatch.setattr(D, "_merge", lambda *a: pytest.skip("unreachable"))
    with pytest.raises(pytest.skip.Exception):
        T.train(CFG, out, executor=here_executor())
    monkeypatch.undo()
    part = out / D.PARTS / "part-001.npz"
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])  # a truncated copy
    with pytest.warns(UserWarning, match=r"part-001\.npz: .*training that part again"):
        T.resume(out, executor=here_executor())
    _same_run(ref, out)


def test_a_diverging_part_stops_the_run_without_policies(tmp_path, here_executor):
    out = tmp_path / "lr"
    with pytest.raises(T.TrainingDiverged, match=r"non-finite .* in seed 0 at episode \d+"):
        T.train(CFG.replace(lr=1e10), out, executor=here_executor())
    assert json.loads((out / "summary.json").read_text())["status"] == "diverged"
    assert not list(out.glob("policy-*"))


def test_executor_options_are_checked(tmp_path, capsys, here_executor):
    with pytest.raises(PendulabError, match=r"^train: devices = 2 is out of range with "
                                            r"executor here:2: allowed None"):
        T.train(CFG, tmp_path / "a", executor=here_executor(), devices=2)
    assert main(["train", "--executor", "threads", "--out", str(tmp_path / "b")]) == 2
    assert "--executor = 'threads' is out of range" in capsys.readouterr().err
    assert main(["train", "--executor", "processes:2", "--devices", "2", "--out",
                 str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "--devices = 2 is out of range with --executor processes:2" in err
    assert err.count("\n") == 1 and not (tmp_path / "c").exists()
