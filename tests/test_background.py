"""A stage that reads no other runs in a second process (pendulab.study.background): its
result, log lines and wall time come back where the pipeline collects it, its failure is
raised there as its own one line, a process that dies is named, and a study that stops
early terminates it."""

from __future__ import annotations

import os
import time

import pytest

from pendulab.errors import PendulabError
from pendulab.study.background import Background, enabled
from pendulab.study.config import PRESETS
from pendulab.study.stage import Stage


def _inputs(cfg):
    return {}


def _works(ctx):
    ctx.log("    half way")
    (ctx.dir / "out.txt").write_text(f"pid {os.getpid()}")
    return {"seeds": list(ctx.config.seeds), "value": 0.5}


def _fails(ctx):
    ctx.log("    about to fail")
    raise PendulabError("transfer: --recipe = 'nope' is out of range")


def _dies(ctx):
    os._exit(3)


def _sleeps(ctx):
    (ctx.dir / "started").write_text("")
    time.sleep(60)
    return {}


def _stage(run):
    return Stage("transfer", "a test stage", run, _inputs)


@pytest.mark.slow
def test_a_stage_in_the_background_gives_its_result_lines_and_time(tmp_path):
    bg = Background(_stage(_works), tmp_path, tmp_path, PRESETS["smoke"])
    result, wall, lines = bg.join()
    assert result == {"seeds": [0, 1], "value": 0.5} and lines == ["    half way"]
    assert 0 < wall < 60
    assert (tmp_path / "out.txt").read_text() != f"pid {os.getpid()}"   # another process


@pytest.mark.slow
def test_its_failure_is_raised_where_it_is_collected(tmp_path):
    bg = Background(_stage(_fails), tmp_path, tmp_path, PRESETS["smoke"])
    with pytest.raises(PendulabError, match=r"^transfer: --recipe = 'nope' is out of range$"):
        bg.join()


@pytest.mark.slow
def test_a_process_that_dies_is_named_in_one_line(tmp_path):
    bg = Background(_stage(_dies), tmp_path, tmp_path, PRESETS["smoke"])
    with pytest.raises(PendulabError, match=r"ended without a result \(exit code 3"):
        bg.join()


def test_why_a_process_ended_says_what_its_exit_code_says():
    """Out of memory only where a signal killed it; an exit of its own points to its
    error on standard error (a study script without the __main__ guard, for one)."""
    from pendulab.study.background import ended_without_result

    killed = ended_without_result("transfer", -9)
    assert "killed by SIGKILL: out of memory, or killed" in killed and "\n" not in killed
    assert "killed by SIGTERM)" in ended_without_result("transfer", -15)
    own = ended_without_result("transfer", 1)
    assert "exit code 1" in own and "out of memory" not in own
    assert "standard error" in own and "__main__" in own and "\n" not in own
    assert own.startswith("reproduce: the transfer stage's process ended without a result")


def test_stop_terminates_a_running_stage(tmp_path):
    bg = Background(_stage(_sleeps), tmp_path, tmp_path, PRESETS["smoke"])
    t0 = time.perf_counter()
    bg.stop()
    assert time.perf_counter() - t0 < 10 and not bg._proc.is_alive()


def test_background_needs_two_cores_no_executor_and_not_turned_off(monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.delenv("PENDULAB_BACKGROUND", raising=False)
    assert enabled(None) and not enabled(object())
    monkeypatch.setenv("PENDULAB_BACKGROUND", "0")
    assert not enabled(None)
    monkeypatch.delenv("PENDULAB_BACKGROUND")
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert not enabled(None)


@pytest.mark.slow
def test_ctrl_c_is_the_studys_the_stage_process_ignores_it(tmp_path):
    import signal

    bg = Background(_stage(_sleeps), tmp_path, tmp_path, PRESETS["smoke"])
    t0 = time.perf_counter()
    while not (tmp_path / "started").exists() and time.perf_counter() - t0 < 60:
        time.sleep(0.05)                           # the stage runs: its handlers are set
    os.kill(bg._proc.pid, signal.SIGINT)
    time.sleep(0.5)
    assert bg._proc.is_alive()                     # only the study stops it
    bg.stop()
    assert not bg._proc.is_alive()


@pytest.mark.slow
def test_a_study_killed_outright_takes_its_stage_process_with_it(tmp_path):
    """SIGKILL runs no clean-up in the study: the stage's process notices its parent is
    gone and ends within a second or two."""
    import signal
    import subprocess
    import sys

    (tmp_path / "stagefns.py").write_text(
        "import time\n"
        "def inputs(cfg):\n"
        "    return {}\n"
        "def sleeps(ctx):\n"
        "    (ctx.dir / 'started').write_text('')\n"
        "    time.sleep(120)\n"
        "    return {}\n")
    (tmp_path / "study.py").write_text(
        "import sys, time\n"
        "from pathlib import Path\n"
        "import stagefns\n"
        "from pendulab.study.background import Background\n"
        "from pendulab.study.config import PRESETS\n"
        "from pendulab.study.stage import Stage\n"
        "if __name__ == '__main__':\n"
        "    d = Path(sys.argv[1])\n"
        "    bg = Background(Stage('transfer', 't', stagefns.sleeps, stagefns.inputs), d, d,\n"
        "                    PRESETS['smoke'])\n"
        "    print(bg._proc.pid, flush=True)\n"
        "    time.sleep(120)\n")
    study = subprocess.Popen([sys.executable, str(tmp_path / "study.py"), str(tmp_path)],
                             stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    child = int(study.stdout.readline())
    t0 = time.perf_counter()
    while not (tmp_path / "started").exists() and time.perf_counter() - t0 < 60:
        time.sleep(0.05)
    study.send_signal(signal.SIGKILL)
    study.wait()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 10:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the stage's process outlived the study by 10 s")
