"""The rig bridge (pendulab.rig, ``pendulab rig``): a fake ``quanser.hardware`` backed by
the virtual plant drives the Quanser backend end to end; every exit writes 0 V last; the
virtual backend reproduces the virtual lab's run."""

from __future__ import annotations

import os
import signal
import sys
import types
from typing import ClassVar

import numpy as np
import pytest

from pendulab import lqr
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.params import Params, read_toml_params
from pendulab.rig import load_rig, open_backend, run_rig
from pendulab.rig.config import RigConfig
from pendulab.rig.virtual import VirtualBackend
from pendulab.runlog import read_log
from pendulab.virtual_lab import load_config, parse_taps, run_lab


class FakeHILError(Exception):
    def get_error_message(self):
        return str(self)


class FakeHIL:
    """The calls of Quanser's examples (``HIL.open``, ``write_analog``, the encoder
    reader task), backed by the virtual plant; every call is recorded in ``calls``."""

    instances: ClassVar[list[FakeHIL]] = []
    interrupt_at: ClassVar[int | None] = None

    def __init__(self):
        self.calls: list[tuple] = []
        # a board's write drives the motor within its own period: no loop delay
        no_delay = load_config("quanser-ip02").replace(loop={"delay": 0})
        self.plant = VirtualBackend(no_delay, RigConfig(), duration=2.0)
        self.samples = 0
        FakeHIL.instances.append(self)

    def open(self, board_type, identifier):
        assert (board_type, identifier) == ("q2_usb", "0")
        self.calls.append(("open",))
        self.plant.open()

    def set_encoder_counts(self, channels, n, counts):
        assert list(channels) == [0, 1] and n == 2 and list(counts) == [0, 0]

    def write_analog(self, channels, n, voltages):
        assert list(channels) == [0] and n == 1
        self.calls.append(("write", voltages[0]))
        self.plant.write(voltages[0])

    expire_at: ClassVar[int | None] = None

    def watchdog_set_analog_expiration_state(self, channels, n, voltages):
        assert list(channels) == [0] and n == 1 and list(voltages) == [0.0]
        self.calls.append(("watchdog-state",))

    def watchdog_start(self, timeout):
        assert timeout == pytest.approx(6 / 500)      # max_hold + 1 periods
        self.calls.append(("watchdog-start",))

    def watchdog_reload(self):
        """False from sample ``expire_at`` on (the board's output then holds 0 V)."""
        expired = FakeHIL.expire_at is not None and self.samples >= FakeHIL.expire_at
        if expired:
            self.plant.write(0.0)
        return not expired

    def watchdog_stop(self):
        self.calls.append(("watchdog-stop",))

    def task_create_encoder_reader(self, samples_in_buffer, channels, n):
        assert samples_in_buffer >= 1 and list(channels) == [0, 1] and n == 2
        return "task"

    def task_start(self, task, clock, frequency, samples):
        assert clock == FakeClock.HARDWARE_CLOCK_0 and frequency == 500.0
        self.calls.append(("start",))

    def task_read_encoder(self, task, samples, counts):
        assert samples == 1
        if FakeHIL.interrupt_at is not None and self.samples == FakeHIL.interrupt_at:
            raise KeyboardInterrupt
        self.samples += 1
        self.plant.wait()
        counts[0], counts[1] = (int(c) for c in self.plant.read())

    def task_stop(self, task):
        self.calls.append(("stop",))

    def task_delete(self, task):
        self.calls.append(("delete",))

    def close(self):
        self.calls.append(("close",))


class FakeClock:
    HARDWARE_CLOCK_0 = 0


@pytest.fixture
def fake_hil(monkeypatch):
    hardware = types.ModuleType("quanser.hardware")
    hardware.HIL, hardware.HILError, hardware.Clock = FakeHIL, FakeHILError, FakeClock
    package = types.ModuleType("quanser")
    package.hardware = hardware
    monkeypatch.setitem(sys.modules, "quanser", package)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hardware)
    FakeHIL.instances, FakeHIL.interrupt_at, FakeHIL.expire_at = [], None, None
    yield FakeHIL
    FakeHIL.interrupt_at = FakeHIL.expire_at = None


def _writes_zero_last(card: FakeHIL) -> None:
    """0 V is the last voltage written, and the board is closed after it."""
    writes = [c for c in card.calls if c[0] == "write"]
    assert writes[-1] == ("write", 0.0)
    assert card.calls[-1] == ("close",)
    assert card.calls.index(writes[-1]) < len(card.calls) - 1


def test_quanser_board_balances_end_to_end_and_the_log_reads_back(fake_hil, tmp_path,
                                                                   capsys):
    code = main(["rig", "--board", "q2_usb:0", "--policy", "lqr", "--duration", "2",
                 "--out", str(tmp_path)])
    assert code == 0, capsys.readouterr().err
    assert "completed after 2.000 s" in capsys.readouterr().out
    (card,) = fake_hil.instances
    _writes_zero_last(card)
    assert card.calls[:2] == [("open",), ("write", 0.0)]
    assert ("stop",) in card.calls and ("delete",) in card.calls
    log = read_log(tmp_path / "rig.csv")
    assert len(log.t) == 1000 and log.rate_hz == 500.0
    assert np.max(np.abs(log.alpha)) < 0.06 and np.max(np.abs(log.x)) < 0.1
    assert np.any(np.abs(log.V) > 0.1)
    assert np.array_equal(log.extra["V_cmd"].clip(-10, 10), log.V)


@pytest.mark.slow
def test_a_rig_log_is_fitted_by_pendulab_identify(fake_hil, tmp_path, capsys):
    """The rig's log is what system identification reads: the plant behind the fake
    board (the virtual lab's quanser-ip02, the paper's table) comes back from it."""
    assert main(["rig", "--board", "q2_usb:0", "--policy", "lqr", "--duration", "2",
                 "--out", str(tmp_path / "run")]) == 0
    code = main(["identify", "--log", str(tmp_path / "run" / "rig.csv"), "--fit", "l_p,B_c",
                 "--bootstrap", "0", "--no-plots", "--no-progress",
                 "--out", str(tmp_path / "fit")])
    assert code == 0, capsys.readouterr().err
    fitted, _ = read_toml_params(tmp_path / "fit" / "params.toml")
    assert fitted.l_p == pytest.approx(Params().l_p, rel=0.01)
    assert fitted.B_c == pytest.approx(Params().B_c, rel=0.2)


def test_an_exception_in_the_policy_writes_zero_volts_last(fake_hil, tmp_path):
    design = lqr.design("lab")
    calls = []

    def failing(s):
        calls.append(1)
        if len(calls) == 200:
            raise RuntimeError("policy bug")
        return design(s)

    backend = open_backend("q2_usb:0", load_rig(), duration=2.0)
    with pytest.raises(RuntimeError, match="policy bug"):
        run_rig(failing, backend, load_rig(), tmp_path, duration=2.0)
    _writes_zero_last(fake_hil.instances[0])
    # the rows before it are on disk (the warm-up's three calls come before the loop)
    assert len(read_log(tmp_path / "rig.csv").t) == 196


def test_nothing_compiles_after_the_board_is_armed(fake_hil, tmp_path, monkeypatch):
    import jax

    import pendulab.rig.loop as loop_mod
    from pendulab.controllers import random_mlp

    # a network shape no other test compiles: without the warm-up, its first engaged
    # period would compile it (seconds of 0 V right after the pendulum is let go)
    policy = random_mlp(jax.random.key(3), sizes=(4, 7, 1))
    counts = []
    real = loop_mod._compiled

    def counted():
        counts.append(real())
        return counts[-1]

    monkeypatch.setattr(loop_mod, "_compiled", counted)
    backend = open_backend("q2_usb:0", load_rig(), duration=0.5)
    result = run_rig(policy, backend, load_rig(), tmp_path, duration=0.5)
    assert result.compiled_in_loop == 0 and result.rows > 0
    assert counts[1] == counts[2] and counts[3] == counts[-1]  # warm-up and loop: nothing


def test_the_boards_watchdog_is_armed_and_its_expiry_ends_the_run(fake_hil, tmp_path):
    """The board's own watchdog (0 V after max_hold + 1 periods without a reload) is armed
    before the clock starts and stopped at the end; an expiry is a deadline."""
    fake_hil.expire_at = 300
    backend = open_backend("q2_usb:0", load_rig(), duration=2.0)
    result = run_rig(lqr.design("lab"), backend, load_rig(), tmp_path, duration=2.0)
    (card,) = fake_hil.instances
    names = [c[0] for c in card.calls]
    assert names.index("watchdog-state") < names.index("watchdog-start") < \
        names.index("start")
    assert "watchdog-stop" in names and names.index("watchdog-stop") < names.index("close")
    assert result.reason == "deadline" and 299 <= result.rows <= 302
    log = read_log(tmp_path / "rig.csv")
    assert log.extra["watchdog"][-1] == 4 and log.V[-1] == 0.0
    # nothing was written to the board after the expiry (it holds 0 V itself)
    writes = [c for c in card.calls if c[0] == "write"]
    assert len(writes) <= 300


def test_a_policy_that_is_not_finite_at_rest_is_not_armed(fake_hil, tmp_path):
    backend = open_backend("q2_usb:0", load_rig(), duration=0.5)
    with pytest.raises(PendulabError, match=r"^rig: the policy gives nan V at the upright "
                       "rest state: the board is not armed$"):
        run_rig(lambda s: float("nan"), backend, load_rig(), tmp_path, duration=0.5)
    assert not fake_hil.instances        # never opened


def test_ctrl_c_writes_zero_volts_last_and_keeps_the_log(fake_hil, tmp_path, capsys):
    fake_hil.interrupt_at = 300
    code = main(["rig", "--board", "q2_usb:0", "--duration", "2", "--out", str(tmp_path)])
    assert code == 130
    assert "interrupted" in capsys.readouterr().out
    _writes_zero_last(fake_hil.instances[0])
    assert len(read_log(tmp_path / "rig.csv").t) == 300


def test_sigterm_writes_zero_volts_last(fake_hil, tmp_path):
    design = lqr.design("lab")
    calls = []

    def terminated_midway(s):
        calls.append(1)
        if len(calls) == 100:
            os.kill(os.getpid(), signal.SIGTERM)
        return design(s)

    before = signal.getsignal(signal.SIGTERM)
    backend = open_backend("q2_usb:0", load_rig(), duration=2.0)
    result = run_rig(terminated_midway, backend, load_rig(), tmp_path, duration=2.0)
    # the 100th call, three of them the warm-up's before the loop
    assert result.reason == "terminated" and 96 <= result.rows <= 98
    assert signal.getsignal(signal.SIGTERM) is before
    _writes_zero_last(fake_hil.instances[0])


def test_the_watchdog_cuts_the_motor_and_ends_the_run(fake_hil, tmp_path):
    backend = open_backend("q2_usb:0", load_rig(), duration=2.0)
    result = run_rig(lambda s: 5.0, backend, load_rig(), tmp_path, duration=2.0)
    assert result.reason in ("watchdog-x", "watchdog-alpha") and not result.survived
    log = read_log(tmp_path / "rig.csv")
    assert log.V[-1] == 0.0 and np.all(log.V[:-1] == 5.0)
    assert abs(log.x[-1]) > 0.3 or abs(log.alpha[-1]) > np.radians(20)
    assert log.extra["watchdog"][-1] == {"watchdog-x": 1, "watchdog-alpha": 2}[result.reason]
    assert np.all(log.extra["watchdog"][:-1] == 0)
    _writes_zero_last(fake_hil.instances[0])


def test_a_real_boards_taps_are_announced_and_marked(fake_hil, tmp_path, capsys):
    code = main(["rig", "--board", "q2_usb:0", "--duration", "1", "--taps", "0.5:+10deg",
                 "--out", str(tmp_path)])
    assert code == 0
    assert "pendulab rig: tap now (t = 0.50 s)" in capsys.readouterr().err
    log = read_log(tmp_path / "rig.csv")
    assert list(np.flatnonzero(log.extra["mark"])) == [250]
    assert np.max(np.abs(log.alpha)) < np.radians(5)  # nobody tapped: the fake has no hand
    # the codes are integers in the file (issue 27: they read "0.0")
    rows = [line.split(",") for line in (tmp_path / "rig.csv").read_text().splitlines()
            if line[:1].isdigit()]
    assert {r[7] for r in rows} == {"0"} and {r[9] for r in rows} == {"0", "1"}


def test_a_dry_run_writes_only_zero_volts(fake_hil, tmp_path):
    code = main(["rig", "--board", "q2_usb:0", "--duration", "0.5", "--dry-run",
                 "--out", str(tmp_path)])
    assert code == 0
    writes = [c[1] for c in fake_hil.instances[0].calls if c[0] == "write"]
    assert set(writes) == {0.0}
    log = read_log(tmp_path / "rig.csv")
    assert np.all(log.V == 0.0) and np.any(log.extra["V_cmd"] != 0.0)


def test_without_quanser_hardware_the_error_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "quanser", None)
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)
    code = main(["rig", "--board", "q2_usb:0", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "quanser.hardware" in err and "Quanser SDK and QUARC" in err and "PyPI" in err


@pytest.mark.slow
@pytest.mark.parametrize("taps", [None, "2.5:+6deg"])
def test_the_virtual_board_gives_the_virtual_labs_run(tmp_path, capsys, taps):
    code = main(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr",
                 "--duration", "5", "--seed", "3", "--out", str(tmp_path),
                 *(["--taps", taps] if taps else [])])
    assert code == 0, capsys.readouterr().err
    rig = read_log(tmp_path / "rig.csv")
    cfg = load_config("quanser-ip02").replace(protocol={
        "duration": 5.0, "seed": 3, "taps": parse_taps(taps) if taps else []})
    lab = run_lab(lqr.design("lab"), cfg)
    # the log's own record: the tap marked where it landed, the watchdog quiet, periods
    marks = np.flatnonzero(rig.extra["mark"])
    assert list(marks) == ([1250] if taps else [])
    assert np.all(rig.extra["watchdog"] == 0) and rig.extra["period"][0] == 0.0
    assert np.all(rig.extra["period"][1:] > 0)
    if taps:
        assert np.ptp(rig.alpha[1250:1500]) > np.radians(3)  # the tap swung the pendulum
    assert lab.metrics[0].survived
    ref = lab.log(0)
    assert len(rig.t) == len(ref.t) == 2500
    np.testing.assert_array_equal(rig.t, ref.t)
    # bit for bit: the same draws, plant steps, encoder grid, filter and policy
    for name in ("x", "alpha", "x_dot", "alpha_dot"):
        np.testing.assert_array_equal(getattr(rig, name), getattr(ref, name), err_msg=name)
    np.testing.assert_array_equal(rig.extra["V_cmd"], ref.extra["V_cmd"])
    # the rig logs the voltage it wrote; the lab the voltage the plant got, one sample later
    np.testing.assert_array_equal(rig.V[:-1], ref.V[1:])
    assert ref.V[0] == 0.0


@pytest.mark.parametrize(("board", "text"), [
    ("q9_usb:0", "--board = 'q9_usb:0' is out of range"),
    ("virtual:", "--board = 'virtual:' is out of range"),
    ("virtual:nope", "--board virtual:PRESET = 'nope' is out of range"),
])
def test_bad_boards_are_one_line_errors(board, text, tmp_path, capsys):
    assert main(["rig", "--board", board, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1


def test_the_rig_file_is_checked_and_its_signs_are_undone(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nvoltage_limit = 12.0\n")
    with pytest.raises(PendulabError, match=r"\[safety\]: voltage_limit = 12"):
        load_rig(bad)
    bad.write_text("[encoders]\nalpha_sign = 2\n")
    with pytest.raises(PendulabError, match="alpha_sign = 2 is out of range: allowed 1 or -1"):
        load_rig(bad)
    # every limit is bounded by the rig (issue 26, items 10 and 19): a watchdog beyond the
    # track never trips, a filter above Nyquist is no filter
    for text, message in [
        ("[safety]\nx_limit = 1e300\n", "x_limit = 1e+300 is out of range: allowed (0, 0.4] m"),
        ("[safety]\nengage_timeout = 1e9\n", "engage_timeout = 1e+09 is out of range"),
        ("[loop]\nrate = 1e-300\n", "rate = 1e-300 is out of range: allowed [1, 1000] Hz"),
        ("[encoders]\nx_resolution = 1.0\n", "x_resolution = 1 is out of range"),
        ("[filter]\ncutoff_hz = 400\n",
         "[filter]: cutoff_hz = 400 is out of range: allowed (0, 250) Hz: below half the "
         "[loop] rate 500 Hz (Nyquist)"),
        ("[filter]\ndamping = nan\n", "damping = nan is out of range"),
    ]:
        bad.write_text(text)
        with pytest.raises(PendulabError) as err:
            load_rig(bad)
        assert message in str(err.value) and "\n" not in str(err.value), str(err.value)
    good = tmp_path / "rig.toml"
    good.write_text("[encoders]\nx_sign = -1\nalpha_sign = -1\n")
    rig = load_rig(good)
    backend = open_backend("virtual:quanser-ip02", rig, duration=1.0)
    result = run_rig(lqr.design("lab"), backend, rig, tmp_path / "run", duration=1.0)
    assert result.survived and result.rows == 500
    assert backend.writes[-1] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize(("board", "signal", "mounting"), [
    ("quanser-ip02", "chirp", "hanging"), ("unknown:3", "free-swing", "hanging"),
    ("quanser-ip02", "prbs", "upright")])
def test_an_experiment_on_the_virtual_board_gives_the_labs_log(tmp_path, capsys, board,
                                                                signal, mounting):
    """pendulab rig --excite: the same signal, start and plant as pendulab lab --excite,
    so the same log bit for bit (the written V one sample ahead, as for balancing)."""
    from pendulab.virtual_lab.excite import run_experiment

    code = main(["rig", "--board", f"virtual:{board}", "--excite", signal, "--mounting",
                 mounting, "--duration", "3", "--seed", "4", "--out", str(tmp_path)])
    assert code == 0, capsys.readouterr().err
    rig = read_log(tmp_path / "rig.csv")
    _, (ref,) = run_experiment(signal, load_config(board), mounting=mounting, duration=3.0,
                               seed=4, runs=1)
    assert rig.mounting == ref.mounting == mounting and len(rig.t) == len(ref.t) == 1500
    for name in ("x", "alpha", "x_dot", "alpha_dot"):
        np.testing.assert_array_equal(getattr(rig, name), getattr(ref, name), err_msg=name)
    np.testing.assert_array_equal(rig.extra["V_cmd"], ref.extra["V_cmd"])
    np.testing.assert_array_equal(rig.V[:-1], ref.V[1:])
    if mounting == "hanging":
        assert np.all(np.abs(rig.alpha - np.pi) < 1.0)  # hanging, and no alpha watchdog trip
    assert "experiment:" in rig.meta["notes"]
    np.testing.assert_array_equal(rig.t, ref.t)
    times = [ln.split(",", 1)[0] for ln in open(tmp_path / "rig.csv")
             if not ln.startswith("#")][1:]
    assert times[9] == "0.018" and max(map(len, times)) <= 5   # k / rate, no float tails


def test_experiment_options_are_checked_in_one_line(tmp_path, capsys):
    for args, text in [
        (["--excite", "chirp", "--amplitude", "0.2"], "--amplitude = 0.2 is out of range"),
        (["--excite", "sine"], "--excite = 'sine' is out of range"),
        (["--excite", "chirp", "--taps", "1:+5deg"], "--taps: not with --excite"),
        (["--excite", "chirp", "--mounting", "sideways"], "--mounting = 'sideways'"),
    ]:
        code = main(["rig", "--board", "virtual:quanser-ip02", "--out", str(tmp_path), *args])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and text in err, (args, err)


def test_two_runs_on_one_folder_are_refused_in_one_line(tmp_path, capsys):
    import subprocess
    import time

    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"fd = os.open({str(out / '.pendulab.lock')!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, b'pid 1 (test)')\n"
        "print('held', flush=True); time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        code = main(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr",
                     "--duration", "1", "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1, err
        assert "another pendulab rig run is using this folder" in err
        assert not (out / "rig.csv").exists() and time.perf_counter() - t0 < 30
    finally:
        holder.kill()
        holder.wait()


def test_a_full_disk_names_the_log_and_leaves_no_empty_one(tmp_path, capsys, monkeypatch):
    import errno

    import pendulab.rig.logfile as logfile_mod

    calls, real = [], os.fsync

    def full(fd):
        calls.append(fd)
        raise OSError(errno.ENOSPC, "No space left on device")

    # the disk fills as the header is flushed: no 0-byte rig.csv, the error names it
    monkeypatch.setattr(logfile_mod.os, "fsync", full)
    out = tmp_path / "run"
    code = main(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr", "--duration",
                 "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and calls, err
    assert f"{out / 'rig.csv'}: No space left on device" in err
    assert not (out / "rig.csv").exists()
    # the disk fills in the middle: the rows before it are kept, the error names rig.csv
    # (not rig.json, which the same full disk refuses too)
    calls[:] = []

    def fills(fd):                          # the log's third flush fails
        if not os.readlink(f"/proc/self/fd/{fd}").endswith("rig.csv"):
            return real(fd)
        calls.append(fd)
        return full(fd) if len(calls) > 2 else real(fd)

    append = logfile_mod.LogWriter.append

    def flushing(self, *values):           # a flush every 100 rows, whatever the clock
        append(self, *values)
        if self.rows % 100 == 0:
            self.flush()

    monkeypatch.setattr(logfile_mod.os, "fsync", fills)
    monkeypatch.setattr(logfile_mod.LogWriter, "append", flushing)
    code = main(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr", "--duration",
                 "1", "--out", str(out)])
    err = capsys.readouterr().err
    monkeypatch.setattr(logfile_mod.os, "fsync", real)
    assert code == 2 and err.count("\n") == 1, err
    assert f"{out / 'rig.csv'}: No space left on device" in err
    assert (out / "rig.csv").read_text().count("\n") > 100       # the rows before it


def test_a_disk_too_small_for_the_log_is_refused_before_arming(tmp_path, capsys, monkeypatch):
    import pendulab._internal.budget as budget_mod

    monkeypatch.setattr(budget_mod, "available_disk", lambda path: 10_000)
    code = main(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr", "--duration",
                 "40", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "rig: --duration = 40 needs about" in err, err
    assert "shorten --duration or free disk space" in err
    assert not (tmp_path / "run" / "rig.csv").exists()


def test_a_rig_run_refuses_another_runs_folder(tmp_path, capsys):
    (tmp_path / "metrics.csv").write_text("episode\n")
    code = main(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr", "--duration",
                 "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "holds another run (metrics.csv)" in err and err.count("\n") == 1
    assert not (tmp_path / "rig.csv").exists()
