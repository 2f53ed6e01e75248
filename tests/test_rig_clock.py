"""The rig loop in real time (issue 25): the clocked virtual board (``virtual-rt``), the
deadline rule, the board's watchdog, process hygiene, and the Quanser backend's estimate
of how late a sample is.

A clocked run depends on this machine's timing, so the tests assert what holds however
loaded it is: equality with the lockstep board up to the first tick the board had to
hold (``first_held``), and the rules' consequences where a policy overruns on purpose by
far more than any scheduling noise. A test whose run must *complete* runs under
:data:`PATIENT` (max_hold 100 periods, 200 ms): with the default 5 (10 ms) a stall of the
machine alone ends a run with reason deadline (a CI run did, at the 5 ms overrun; three
busy loops beside it on this 2-core machine reproduce it).
"""

from __future__ import annotations

import gc
import json
import os
import time

import numpy as np
import pytest

from pendulab import lqr
from pendulab.cli import main as cli
from pendulab.errors import PendulabError
from pendulab.rig import hygiene as hygiene_module
from pendulab.rig.backend import open_backend
from pendulab.rig.clocked import ClockedBackend, latch
from pendulab.rig.config import RigConfig, load_rig
from pendulab.rig.loop import run_rig
from pendulab.rig.quanser import behind_clock
from pendulab.runlog import read_log

LQR = lqr.design("lab")
#: A rig whose board holds a voltage 100 periods before its watchdog cuts: far above any
#: stall of a loaded machine, so that only an overrun made on purpose trips it.
PATIENT = RigConfig(max_hold=100).validated()
#: The policy calls of the loop's warm-up before the board is armed (rig.loop.warm_up).
WARM_CALLS = 3


class Overrun:
    """The LQR as a plain callable that sleeps ``seconds`` at its ``at``-th call after the
    warm-up's calls (so at engaged sample ``at`` on a board that engages at once), and
    can kill the board's process there instead."""

    def __init__(self, at: int, seconds: float = 0.0, kill: ClockedBackend | None = None):
        self.at, self.seconds, self.kill, self.calls = at + WARM_CALLS + 1, seconds, kill, 0

    def __call__(self, z):
        self.calls += 1
        if self.calls == self.at:
            if self.kill is not None:
                self.kill._proc.kill()
                self.kill._proc.wait()
            time.sleep(self.seconds)
        return LQR.scalar(np.asarray(z))


def _run(tmp_path, name, policy, board="virtual-rt:quanser-ip02", duration=2.0, rig=None):
    rig = RigConfig() if rig is None else rig
    backend = open_backend(board, rig, duration=duration)
    result = run_rig(policy, backend, rig, tmp_path / name, duration=duration)
    return result, read_log(tmp_path / name / "rig.csv")


def _columns(log):
    return {"x": log.x, "alpha": log.alpha, "V": log.V, "x_dot": log.x_dot,
            "alpha_dot": log.alpha_dot}


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    """The lockstep board's 2 s run of the LQR: what the lab gives (tests/test_rig.py)."""
    path = tmp_path_factory.mktemp("lockstep")
    return _run(path, "run", LQR, board="virtual:quanser-ip02")


@pytest.fixture(scope="module")
def lockstep_numpy(tmp_path_factory):
    """The same with the LQR evaluated in NumPy (:class:`Overrun` never overrunning)."""
    path = tmp_path_factory.mktemp("lockstep_numpy")
    return _run(path, "run", Overrun(10**9), board="virtual:quanser-ip02")


@pytest.mark.slow
def test_a_clocked_run_on_time_is_the_lockstep_boards_bit_for_bit(tmp_path, lockstep):
    result, log = _run(tmp_path, "rt", LQR, rig=PATIENT)
    assert result.reason == "completed" and result.compiled_in_loop == 0
    timing = result.board_timing
    assert timing["board_ticks"] >= 1000 and result.max_hold == 100
    assert result.hygiene["gc"] == "paused" and timing["board_hygiene"]["gc"] == "paused"
    # up to the first tick that held a stale voltage (None on an idle machine: all of it)
    upto = len(log.t) if timing["first_held"] is None else timing["first_held"]
    assert upto > 0
    for name, column in _columns(log).items():
        np.testing.assert_array_equal(column[:upto], _columns(lockstep[1])[name][:upto],
                                      err_msg=name)
    summary = json.loads((tmp_path / "rt" / "rig.json").read_text())
    assert summary["board"].startswith("clocked virtual lab preset quanser-ip02")
    assert {"late", "behind_max", "board_timing", "hygiene"} <= set(summary)


@pytest.mark.slow
def test_a_late_period_holds_the_voltage_and_the_run_goes_on(tmp_path, lockstep_numpy):
    """5 ms (2.5 T) in the policy at sample 300: the board holds the last voltage two or
    three ticks, the loop reads the backlog and catches up; the plant felt it."""
    result, log = _run(tmp_path, "late", Overrun(300, 0.005), rig=PATIENT)
    assert result.reason == "completed"
    assert result.late >= 1 and 2 <= result.behind_max <= result.max_hold
    timing = result.board_timing
    assert timing["held_ticks"] >= 2 and timing["board_watchdog_ticks"] == 0
    first = timing["first_held"]
    assert first is not None and first <= 302
    ref = _columns(lockstep_numpy[1])
    for name, column in _columns(log).items():
        np.testing.assert_array_equal(column[:first], ref[name][:first], err_msg=name)
    assert not np.array_equal(log.x, ref["x"])         # the consequence is physical


@pytest.mark.slow
def test_a_period_later_than_max_hold_cuts_the_motor_with_reason_deadline(tmp_path):
    """200 ms (100 T) at sample 200 against max_hold 25 (50 ms, so that the machine's own
    stalls before it do not end the run first): the board's watchdog latches 0 V after
    max_hold ticks without a new voltage, and the loop ends the run at once with reason
    deadline."""
    rig = RigConfig(max_hold=25).validated()
    result, log = _run(tmp_path, "deadline", Overrun(200, 0.2), rig=rig)
    assert result.reason == "deadline" and not result.survived
    assert result.behind_max > result.max_hold
    assert log.extra["watchdog"][-1] == 4 and log.V[-1] == 0.0
    assert np.all(log.extra["watchdog"][:-1] == 0)
    assert len(log.t) == 201                          # the overrun sample is the last
    assert result.board_timing["board_watchdog_ticks"] >= 5
    assert json.loads((tmp_path / "deadline" / "rig.json").read_text())["reason"] == \
        "deadline"


@pytest.mark.slow
def test_max_hold_is_the_rig_files_rule(tmp_path):
    """max_hold = 0: a single held tick ends the run, at the 5 ms overrun of sample 200 at
    the latest, earlier where the machine itself held one (a CI run's ended at its first
    sample: the log then has a single row, too few for read_log, so the rows are read
    here as text)."""
    rig = RigConfig(max_hold=0).validated()
    backend = open_backend("virtual-rt:quanser-ip02", rig, duration=2.0)
    result = run_rig(Overrun(200, 0.005), backend, rig, tmp_path / "zero", duration=2.0)
    assert result.reason == "deadline" and 1 <= result.rows <= 201
    rows = [ln for ln in (tmp_path / "zero" / "rig.csv").read_text().splitlines()
            if ln and not ln.startswith("#")]
    watchdog = rows[0].split(",").index("watchdog")
    assert len(rows) == result.rows + 1 and rows[-1].split(",")[watchdog] == "4"


@pytest.mark.slow
def test_a_board_process_that_dies_is_a_one_line_error_and_the_record_stays(tmp_path):
    rig = PATIENT
    backend = open_backend("virtual-rt:quanser-ip02", rig, duration=2.0)
    with pytest.raises(PendulabError, match="board's process") as err:
        run_rig(Overrun(100, kill=backend), backend, rig, tmp_path / "dead", duration=2.0)
    assert "\n" not in str(err.value)
    summary = json.loads((tmp_path / "dead" / "rig.json").read_text())
    assert summary["reason"] == "error" and summary["rows"] >= 100
    assert not [f for f in os.listdir("/dev/shm") if f.startswith("pendulab-virtual-rt")] \
        if os.path.isdir("/dev/shm") else True


def test_a_board_without_a_loop_delay_is_refused_in_one_line(tmp_path, capsys):
    code = cli(["rig", "--board", "virtual-rt:ideal", "--policy", "lqr", "--duration", "1",
                "--out", str(tmp_path / "r"), "--no-keys"])
    err = capsys.readouterr().err
    assert code == 2 and "delay = 0 is out of range: allowed >= 1" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_the_cli_reports_the_clocked_timing(tmp_path, capsys):
    rig = tmp_path / "patient.toml"
    rig.write_text(f"[safety]\nmax_hold = {PATIENT.max_hold}\n")
    code = cli(["rig", "--board", "virtual-rt:quanser-ip02", "--policy", "lqr", "--rig",
                str(rig), "--duration", "1", "--out", str(tmp_path / "r"), "--no-keys"])
    out = capsys.readouterr().out
    assert code == 0 and "late samples" in out and "max_hold 100" in out


def test_latch_takes_the_last_write_before_the_tick():
    values, times = np.zeros(4), np.zeros(4, dtype=np.int64)
    assert latch(values, times, 0, 100) == (None, -1)
    for i, (v, t) in enumerate([(1.0, 10), (2.0, 20), (3.0, 30), (4.0, 40), (5.0, 50),
                                (6.0, 60)]):
        values[i % 4], times[i % 4] = v, t
    assert latch(values, times, 6, 55) == (5.0, 4)     # the ring wrapped
    assert latch(values, times, 6, 61) == (6.0, 5)
    assert latch(values, times, 6, 60) == (5.0, 4)     # at the tick itself: too late
    assert latch(values, times, 6, 25) == (None, -1)   # older than the ring remembers


def test_the_quanser_estimate_of_lateness_follows_the_clock():
    T = 0.002
    assert behind_clock(None, 5.0, 10, T) == 0
    assert behind_clock((1.0, 0), 1.0 + 10 * T, 10, T) == 0      # on time
    assert behind_clock((1.0, 0), 1.0 + 12.5 * T, 10, T) == 2    # read 2.5 T late
    assert behind_clock((1.0, 0), 1.0 + 5 * T, 10, T) == 0       # ahead: buffered fast


def test_realtime_steps_are_checked_in_one_line(tmp_path, capsys):
    assert hygiene_module.parse_steps("all") == hygiene_module.STEPS
    assert hygiene_module.parse_steps("fifo, affinity,fifo") == ("fifo", "affinity")
    code = cli(["rig", "--board", "virtual:quanser-ip02", "--realtime", "turbo",
                "--duration", "1", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--realtime = 'turbo' is out of range: allowed all or a comma-separated list " \
           "of affinity, fifo, mlock" in err


@pytest.mark.parametrize("value,text", [
    (-1, "max_hold = -1 is out of range: allowed an integer in [0, 1000]"),
    (2.5, "max_hold = 2.5 is out of range"),
])
def test_max_hold_is_checked_in_one_line(tmp_path, value, text):
    path = tmp_path / "rig.toml"
    path.write_text(f"[safety]\nmax_hold = {value}\n")
    with pytest.raises(PendulabError, match=text.replace("[", r"\[").replace("]", r"\]")):
        load_rig(path)


def test_hygiene_reports_each_step_applied_or_refused_and_undoes_it(monkeypatch):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    enabled = gc.isenabled()
    with hygiene_module.hygiene("all") as report:
        assert not gc.isenabled()
        assert report["gc"] == "paused"
        assert report["sched_fifo"].startswith("refused: Operation not permitted")
        assert report["affinity"].startswith("refused: Operation not permitted")
        assert report["mlock"].startswith(("applied", "refused"))
    assert gc.isenabled() == enabled
    with hygiene_module.hygiene(None) as report:
        assert set(report) == {"gc"}
    with hygiene_module.hygiene("affinity", gc_pause=False) as report:
        assert set(report) == {"affinity"} and gc.isenabled() == enabled


def test_hygiene_applied_is_undone(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: calls.append(cores))
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: calls.append(a[1]))
    with hygiene_module.hygiene(["affinity", "fifo"], core="first") as report:
        assert report["affinity"] == "applied: cpu 0"
        assert report["sched_fifo"] == f"applied: priority {hygiene_module.FIFO_PRIORITY}"
    assert calls[0] == {0} and calls[1] == os.SCHED_FIFO
    assert calls[-1] == {0, 1}                        # the affinity restored last


def test_importing_pendulab_makes_jax_cpu_dispatch_synchronous():
    """A compiled call runs in the loop's own thread, not on a worker it waits for (the
    priority inversion that made periods late under load: docs/rig.md)."""
    import jax

    assert jax.config.values["jax_cpu_enable_async_dispatch"] is False
