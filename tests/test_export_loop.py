"""The exported rig loop (``--format c-loop``, :mod:`pendulab.export.c_loop`): compiled
with ``-Wall -Wextra -Werror``, it gives the Python loop's voltages on a recorded 40 s
run with taps, sample for sample (issue 25).

The recording: ``run_rig`` on the lockstep virtual board with taps, the board's counts
and every voltage the loop wrote captured as they pass; the board's approach (the
virtual lab's start mid-raise) hidden, so the loop's filter starts at rest on the first
sample, as on a real rig and in the C loop.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from pendulab import lqr
from pendulab.controllers import load_controller
from pendulab.errors import PendulabError
from pendulab.export.c_loop import STATUS, c_loop_source
from pendulab.rig.config import RigConfig
from pendulab.rig.loop import run_rig
from pendulab.rig.virtual import VirtualBackend
from pendulab.virtual_lab import parse_taps

CC = shutil.which("cc") or shutil.which("gcc")
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wmissing-prototypes",
         "-Wshadow", "-Wconversion", "-Werror", "-O2", "-fPIC", "-shared"]
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler")


class Recorder:
    """A backend that passes everything to ``board``, records the counts it read and the
    volts written, and has no approach (the filter starts at rest)."""

    def __init__(self, board):
        self.board, self.counts, self.volts = board, [], []
        for name in ("name", "rate", "resolutions", "voltage_delay", "realtime"):
            setattr(self, name, getattr(board, name))
        self.approach = None

    def open(self):
        self.board.open()

    def wait(self):
        self.board.wait()

    def behind(self):
        return 0

    def read(self):
        c = self.board.read()
        self.counts.append(c.copy())
        return c

    def write(self, volts):
        self.volts.append(volts)
        self.board.write(volts)

    def close(self):
        self.board.close()


def _build(tmp_path, policy, rig):
    files = c_loop_source(policy, rig, "ctl", source="test")
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    lib = tmp_path / "libctl_loop.so"
    subprocess.run([CC, *FLAGS, "-o", str(lib), str(tmp_path / "ctl_loop.c")], check=True,
                   capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    so.ctl_loop_period.restype = ctypes.c_double
    so.ctl_loop_period.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double]
    return so, files


class State(ctypes.Structure):
    _fields_ = [("w", ctypes.c_double * 4), ("y", ctypes.c_double * 2),
                ("v", ctypes.c_double * 2), ("u", ctypes.c_double),
                ("volts", ctypes.c_double), ("k", ctypes.c_long),
                ("k_engaged", ctypes.c_long), ("status", ctypes.c_int)]


def _replay(so, counts):
    s = State()
    so.ctl_loop_init(ctypes.byref(s))
    volts, rows = [], []
    for cx, ca in counts:
        volts.append(so.ctl_loop_period(ctypes.byref(s), float(cx), float(ca)))
        rows.append((s.y[0], s.y[1], s.v[0], s.v[1], s.u, s.status))
    return np.array(volts), np.array(rows), s


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """40 s of the LQR on the lockstep board, taps of 14 deg at 10 and 25 s, recorded."""
    out = tmp_path_factory.mktemp("recorded")
    rig = RigConfig()
    taps = parse_taps("10:+14deg,25:-14deg")
    board = Recorder(VirtualBackend("quanser-ip02", rig, duration=40.0, taps=taps,
                                    z0=[0.0, 0.0, 0.02, 0.0]))
    policy = lqr.design("lab")
    result = run_rig(policy, board, rig, out, duration=40.0, taps=[10.0, 25.0])
    return policy, rig, board, result, out


@pytest.mark.slow
@needs_cc
def test_the_exported_loop_gives_the_python_loops_voltages_sample_for_sample(
        tmp_path, recorded):
    policy, rig, board, result, out = recorded
    assert result.reason == "completed" and len(board.counts) == 20000
    from pendulab.runlog import read_log

    log = read_log(out / "rig.csv")
    assert np.count_nonzero(log.extra["mark"]) == 2
    so, _ = _build(tmp_path, policy, rig)
    volts, rows, s = _replay(so, board.counts)
    python = np.array(board.volts[:len(volts)])
    # to float rounding: the policy's dot products and the filter's recursion are
    # XLA's there and plain C here (measured: a few ulp of the voltage, never a count)
    np.testing.assert_allclose(volts, python, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(rows[:, 0], log.x)           # the calibration: exact
    np.testing.assert_array_equal(rows[:, 1], log.alpha)
    np.testing.assert_allclose(rows[:, 2], log.x_dot, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rows[:, 3], log.alpha_dot, rtol=1e-9, atol=1e-12)
    assert s.status == 0 and s.k_engaged == 0 and s.k == 20000


@needs_cc
def test_the_exported_watchdog_and_engage_logic_latch_zero_volts(tmp_path):
    rig = RigConfig()
    so, _ = _build(tmp_path, lqr.design("lab"), rig)
    q = rig.alpha_resolution
    hanging = 0.0                                       # zeroed hanging: alpha = pi
    volts, _, s = _replay(so, [(0.0, hanging)] * 10)
    assert np.all(volts == 0.0) and s.k_engaged == -1 and s.status == 0
    upright = -round(np.pi / q)                         # the counts of upright
    far = round(0.35 / rig.x_resolution)                # 0.35 m: past the 0.3 m limit
    volts, _, s = _replay(so, [(0.0, hanging), (0.0, upright), (far, upright),
                               (0.0, upright)])
    assert volts[1] != 0.0 and volts[2] == 0.0 and volts[3] == 0.0
    assert s.status == STATUS["watchdog-x"] and s.k_engaged == 1


@needs_cc
def test_the_exported_loop_gives_up_after_the_engage_timeout(tmp_path):
    rig = RigConfig(engage_timeout=0.01).validated()     # 5 samples
    so, _ = _build(tmp_path, lqr.design("lab"), rig)
    volts, rows, s = _replay(so, [(0.0, 0.0)] * 8)
    assert np.all(volts == 0.0) and s.status == STATUS["not-engaged"]
    assert rows[4, 5] == 0 and rows[5, 5] == STATUS["not-engaged"]


@needs_cc
def test_a_trained_network_exports_and_compiles(tmp_path):
    """A ReLU network (the shipped robust recipe's shape) compiles under the same flags."""
    from pendulab.controllers import Policy

    rng = np.random.default_rng(0)
    policy = Policy([rng.normal(size=(8, 4)), rng.normal(size=(1, 8))],
                    [rng.normal(size=8), rng.normal(size=1)], ["relu", "none"])
    so, files = _build(tmp_path, policy, RigConfig())
    assert "static double ctl_policy(const double z[4])" in files["ctl_loop.c"]
    assert "mex ctl_loop_sfun.c ctl_loop.c" in files["ctl_loop_sfun.c"]
    volts, _, _ = _replay(so, [(0.0, -2048.0)] * 3)
    assert np.all(np.isfinite(volts))


def test_the_export_cli_writes_the_loop_and_checks_the_rig(tmp_path, capsys):
    from pendulab.cli import main as cli

    policy = tmp_path / "lqr.json"
    assert cli(["lqr", "--out", str(policy)]) == 0
    assert load_controller(policy) is not None
    assert cli(["export", str(policy), "--format", "c-loop", "--out", str(tmp_path / "c"),
                "--name", "ip02"]) == 0
    assert {p.name for p in (tmp_path / "c").iterdir()} == {
        "ip02_loop.h", "ip02_loop.c", "ip02_loop_sfun.c"}
    bad = tmp_path / "rig.toml"
    bad.write_text("[loop]\nrate = 0.5\n")
    capsys.readouterr()
    assert cli(["export", str(policy), "--format", "c-loop", "--rig", str(bad),
                "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "rate = 0.5 is out of range" in err and len(err.strip().splitlines()) == 1


def test_a_batch_of_controllers_is_refused(tmp_path):
    from pendulab.controllers import Policy

    batch = Policy([np.zeros((2, 1, 4))], [np.zeros((2, 1))], ["none"])
    with pytest.raises(PendulabError):
        c_loop_source(batch, RigConfig())
