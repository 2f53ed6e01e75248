"""Fault injection for training runs (issue 12): damaged checkpoints and metrics.csv,
--require-converged, and sizes refused before anything is allocated.

Every run here uses one tiny configuration (horizon 50, two seeds), so the kernel
compiles once for the whole file. Seed 0 converges at episode 15, seed 1 at 121. The
interrupted run stops after 9 compiled calls (45 episodes per seed): its
``checkpoint.npz`` is that state, ``checkpoint.prev.npz`` the one of call 8.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

import pendulab.train as T
from pendulab._internal import budget
from pendulab.cli.train import NOT_CONVERGED_EXIT
from pendulab.errors import PendulabError, PendulabWarning
from pendulab.train import run as RUN

TINY = T.TrainConfig(model="lab", seeds=(0, 1), horizon=50, window=10, threshold=45.0,
                     max_episodes=200, lr=5e-3, checkpoint_every=10, updates_per_call=5)
OUT_OF_RANGE = "is out of range: allowed"


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Path:
    """An uninterrupted run of TINY."""
    out = tmp_path_factory.mktemp("ref") / "run"
    res = T.train(TINY, out)
    assert [s.converged_at for s in res.seeds] == [15, 121]
    return out


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> Path:
    """TINY stopped after 9 compiled calls (copy it before changing it)."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    res = T.train(TINY, out, callback=lambda info: info.calls < 9)
    assert res.status == "stopped"
    return out


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst


def _rows(out: Path) -> list[list[str]]:
    """metrics.csv without the wall-time column (which differs between runs)."""
    return [r.split(",")[:4] for r in (out / "metrics.csv").read_text().splitlines()]


def _assert_same_result(run: Path, ref: Path) -> None:
    assert _rows(run) == _rows(ref)
    for name in ("policy-seed0.json", "policy-seed1.json"):
        assert (run / name).read_text() == (ref / name).read_text()
    a = T.load_checkpoint(run / "checkpoint.npz", TINY.resolved())[0]
    b = T.load_checkpoint(ref / "checkpoint.npz", TINY.resolved())[0]
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                     strict=True))


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    from pendulab.cli import main

    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        path.write_bytes(bytes(data[:len(data) // 2]))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "bit flip":
        data[len(data) // 2] ^= 0x10
        path.write_bytes(bytes(data))
    else:
        raise AssertionError(how)


# -- damaged checkpoints -------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("how", ["truncated", "empty", "bit flip"])
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(stopped, ref, tmp_path, capsys,
                                                             how):
    """Before: BadZipFile / EOFError tracebacks (the CLI: 'aborted', exit 130)."""
    run = _copy(stopped, tmp_path)
    _damage(run / "checkpoint.npz", how)
    code, out, err = _cli(capsys, "train", "--resume", str(run), "--no-progress")
    assert code == 0, err
    _assert_same_result(run, ref)
    warnings = [line for line in err.splitlines() if line.startswith("pendulab: warning:")]
    assert len(warnings) == 1 and "resuming from checkpoint.prev.npz" in warnings[0]
    assert "2/2 seeds converged (all converged)" in out


@pytest.mark.parametrize("how", ["truncated", "empty", "bit flip"])
def test_damage_is_found_by_the_loader(stopped, tmp_path, how):
    run = _copy(stopped, tmp_path)
    assert T.load_checkpoint(run / "checkpoint.prev.npz", TINY.resolved())[2] == 8
    _damage(run / "checkpoint.npz", how)
    with pytest.raises(T.CheckpointDamaged, match=r"checkpoint\.npz: (unreadable|damaged)"):
        T.read_checkpoint(run / "checkpoint.npz", TINY.resolved())


def test_with_no_good_checkpoint_training_starts_again(stopped, ref, tmp_path):
    run = _copy(stopped, tmp_path)
    _damage(run / "checkpoint.npz", "truncated")
    _damage(run / "checkpoint.prev.npz", "empty")
    with pytest.warns(PendulabWarning, match="no good checkpoint"):
        res = T.resume(run)
    _assert_same_result(run, ref)
    assert len(res.notes) == 1 and "no good checkpoint" in res.notes[0]
    assert "from episode 0" in res.notes[0] and "\n" not in res.notes[0]


def test_the_checksum_catches_changed_content_in_a_valid_file(stopped, tmp_path):
    """A well-formed npz whose numbers changed (the zip CRC is recomputed) is refused;
    before, it was loaded as it was."""
    run = _copy(stopped, tmp_path)
    path = run / "checkpoint.npz"
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["leaf000"] = arrays["leaf000"] + np.float32(1e-3)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(T.CheckpointDamaged, match="content checksum mismatch"):
        T.read_checkpoint(path, TINY.resolved())


def test_a_checkpoint_of_another_config_is_an_error_not_a_fallback(stopped, tmp_path):
    run = _copy(stopped, tmp_path)
    other = tmp_path / "other"
    T.train(TINY.replace(lr=1e-3), other, callback=lambda info: info.calls < 1)
    shutil.copy(other / "checkpoint.npz", run / "checkpoint.npz")
    with pytest.raises(PendulabError, match=r"does not belong to this config\.toml"):
        T.resume(run)


# -- damaged metrics.csv --------------------------------------------------------------------
def _cut_half(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:p.stat().st_size // 2])


def _empty(p: Path) -> None:
    p.write_bytes(b"")


def _delete(p: Path) -> None:
    p.unlink()


def _flip_a_digit(p: Path) -> None:
    data = bytearray(p.read_bytes())
    i = len(data) // 3
    while not chr(data[i]).isdigit():
        i += 1
    data[i] = ord("x")
    p.write_bytes(bytes(data))


def _tear_last_line(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:-5])


CUT = r"metrics\.csv: cut or damaged from row {} of the 60 rows the checkpoint covers; " \
      r"rows {}-60 restored from the checkpoint's copy$"


@pytest.mark.parametrize("damage, note", [
    (_cut_half, CUT.format(r"(\d+)", r"\1")), (_empty, CUT.format(1, 1)),
    (_delete, r"metrics\.csv: missing; rewritten from the checkpoint's copy of its 60 rows$"),
    (_flip_a_digit, CUT.format(r"(\d+)", r"\1")), (_tear_last_line, CUT.format(60, 60)),
], ids=["cut", "empty", "deleted", "flipped", "torn"])
def test_a_damaged_metrics_csv_is_restored_from_the_checkpoint(stopped, ref, tmp_path,
                                                                damage, note):
    """Before: the rows were silently lost (the finished metrics.csv lacked them)."""
    run = _copy(stopped, tmp_path)
    before = (run / "metrics.csv").read_bytes()
    damage(run / "metrics.csv")
    with pytest.warns(PendulabWarning, match="metrics.csv"):
        res = T.resume(run)
    _assert_same_result(run, ref)
    # the restored rows are the original bytes, wall times included
    assert (run / "metrics.csv").read_bytes()[:len(before)] == before
    assert len(res.notes) == 1 and re.search(note, res.notes[0]), res.notes


def test_rows_past_the_checkpoint_are_cut_silently(stopped, ref, tmp_path):
    """A crash between the rows' append and the checkpoint: rows beyond it, a torn line."""
    run = _copy(stopped, tmp_path)
    with open(run / "metrics.csv", "ab") as fh:
        fh.write(b"0,45,50.0,50,1.0\r\n1,45,3.0,4,1.0\r\n0,46,2")
    res = T.resume(run)
    _assert_same_result(run, ref)
    assert res.notes == []


def test_missing_rows_without_a_copy_are_refused_in_one_line(stopped, tmp_path):
    """A checkpoint without a copy of its rows (format /1, or save_checkpoint without
    metrics): missing rows cannot be restored, so the resume refuses (before: the rows
    were silently lost)."""
    run = _copy(stopped, tmp_path)
    cfg = TINY.resolved()
    state, wall, calls = T.load_checkpoint(run / "checkpoint.npz", cfg)
    T.save_checkpoint(run / "checkpoint.npz", cfg, state, wall, calls)
    (run / "checkpoint.prev.npz").unlink()
    _cut_half(run / "metrics.csv")
    with pytest.raises(PendulabError, match=r"metrics\.csv: holds \d+ of the 60 rows the "
                                            r"checkpoint covers.*restore metrics\.csv") as e:
        T.resume(run)
    assert "\n" not in str(e.value)


# -- --require-converged ----------------------------------------------------------------------
def test_require_converged_exits_3_naming_the_seeds(tmp_path, capsys):
    """Not converging exits 0 unless --require-converged (before: no such option)."""
    run = tmp_path / "run"
    T.train(TINY.replace(threshold=1e6, max_episodes=20), run)
    code, out, err = _cli(capsys, "train", "--resume", str(run), "--no-progress",
                          "--require-converged")
    assert code == NOT_CONVERGED_EXIT == 3
    assert err == ("pendulab: error: 2/2 seeds did not converge within 20 episodes: "
                   "seeds 0, 1 (--require-converged)\n")
    assert "0/2 seeds converged (not converged: 0, 1)" in out
    code, out, err = _cli(capsys, "train", "--resume", str(run), "--no-progress")
    assert code == 0 and "0/2 seeds converged (not converged: 0, 1)" in out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["converged"] == [] and summary["not_converged"] == [0, 1]


def test_require_converged_on_a_new_run(tmp_path, capsys, monkeypatch, ref):
    monkeypatch.setitem(T.PRESETS, "paper", TINY)
    code, _, err = _cli(capsys, "train", "--no-progress", "--require-converged",
                        "--out", str(tmp_path / "ok"))
    assert code == 0, err
    code, _, err = _cli(capsys, "train", "--no-progress", "--require-converged",
                        "--episodes", "30", "--out", str(tmp_path / "short"))
    assert code == 3 and "1/2 seeds did not converge within 30 episodes: seed 1" in err
    assert "--require-converged" in _cli(capsys, "train", "--help")[1]


# -- sizes, before anything is allocated ----------------------------------------------------
def test_hidden_layers_may_have_equal_widths():
    """Before: hidden = (16, 16) was refused (the seeds' "distinct" rule applied)."""
    assert TINY.replace(hidden=(16, 16)).resolved().hidden == (16, 16)


@pytest.mark.parametrize("change, message", [
    ({"hidden": tuple(range(1, 18))}, r"len\(hidden\) = 17 is out of range: allowed at most 16"),
    ({"seeds": tuple(range(4097))}, r"len\(seeds\) = 4097 is out of range: allowed at most "
                                    "4096"),
    ({"horizon": 10**6 + 1}, "horizon = 1000001"),
    ({"max_episodes": 10**9 + 1}, "max_episodes = 1000000001"),
    ({"hidden": (4097,)}, r"hidden\[0\] = 4097"),
])
def test_size_like_settings_have_hard_bounds(change, message):
    """Before: more than 16 layers or 4096 seeds passed (they were bounded nowhere)."""
    with pytest.raises(PendulabError, match=f"^TrainConfig: {message}") as err:
        TINY.replace(**change).resolved()
    assert OUT_OF_RANGE in str(err.value) and "\n" not in str(err.value)


@pytest.fixture
def no_allocation(monkeypatch):
    """A 2 GB machine on which a run that got as far as allocating its state fails the
    test (instead of exhausting the real machine's memory)."""
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(2e9))

    def refuse(cfg):
        raise AssertionError("the run allocated its state before checking its size")

    monkeypatch.setattr(RUN, "initial_state", refuse)


@pytest.mark.parametrize("change, message", [
    ({"horizon": 10**6, "episodes_per_update": 1024},
     r"train: horizon = 1000000 needs about \S+ [GT]B of memory, this machine has 2 GB free: "
     "lower horizon or episodes_per_update"),
    ({"seeds": tuple(range(4096)), "hidden": (4096, 4096)},
     r"train: len\(seeds\) = 4096 needs about .* TB of memory.*: train fewer seeds or a "
     r"smaller network \(hidden = \[4096, 4096\], window = 10\)"),
    ({"max_episodes": 10**9}, r"train: max_episodes = 1000000000 needs about .* GB of memory"),
])
def test_a_run_too_big_for_the_memory_is_one_line(tmp_path, no_allocation, change, message):
    with pytest.raises(PendulabError, match=f"^{message}") as err:
        T.train(TINY.replace(**change), tmp_path / "run")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "run").exists()


def test_the_cli_names_its_options_in_the_size_refusal(tmp_path, capsys, no_allocation,
                                                       stopped):
    code, _, err = _cli(capsys, "train", "--no-progress", "--episodes", "1000000000",
                        "--seeds", "0-7", "--out", str(tmp_path / "o"))
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("pendulab: error: train: --episodes = 1000000000 needs about") and \
        "lower --episodes or train fewer seeds" in err
    run = _copy(stopped, tmp_path)
    code, _, err = _cli(capsys, "train", "--no-progress", "--resume", str(run),
                        "--episodes", "1000000000")
    assert code == 2 and err.startswith("pendulab: error: train: --episodes = 1000000000 needs")


def test_a_run_too_big_for_the_disk_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(budget, "available_disk", lambda path: 1e6)
    with pytest.raises(PendulabError, match=r"^train: max_episodes = 1000000 needs about "
                                            r"\S+ MB of disk at .*: lower max_episodes"):
        T.train(TINY.replace(max_episodes=10**6, seeds=tuple(range(8))), tmp_path / "run")
