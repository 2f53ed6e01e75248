"""The recorded-run format pendulab.log/1 (pendulab.runlog, docs/log-format.md): a
round trip is exact (the optional V_cmd and true-state columns too), raw counts are scaled,
every bad log is one line naming the row and column."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pendulab.errors import PendulabError
from pendulab.runlog import EXTRA_COLUMNS, format_log
from pendulab.sysid import FORMAT, RunLog, read_log, write_log


def _log(n: int = 50, rate: float = 500.0, dots: bool = True) -> RunLog:
    rng = np.random.default_rng(0)
    t = np.arange(n) / rate
    extra = {"x_dot": rng.normal(size=n), "alpha_dot": rng.normal(size=n)} if dots else {}
    return RunLog(t, 0.01 * rng.normal(size=n), 0.02 * rng.normal(size=n),
                  rng.uniform(-10, 10, n), **extra,
                  meta={"rate_hz": rate, "mounting": "upright", "notes": "a test\nrun"})


def test_round_trip_is_exact(tmp_path):
    log = _log()
    path = write_log(log, tmp_path / "run.csv")
    text = path.read_text()
    assert text.startswith(f"# format: {FORMAT}\n# rate_hz: 500.0\n# mounting: upright\n")
    assert "# notes: a test run\n" in text           # one line, whitespace folded
    back = read_log(path)
    for name in ("t", "x", "alpha", "V", "x_dot", "alpha_dot"):
        assert np.array_equal(getattr(back, name), getattr(log, name)), name
    assert back.rate_hz == 500.0 and back.mounting == "upright"


def test_extra_columns_round_trip_exactly_in_their_order(tmp_path):
    log = _log()
    rng = np.random.default_rng(1)
    # given in another order: written in EXTRA_COLUMNS order, after the velocities
    log.extra = {n: rng.normal(size=len(log.t)) * 10.0 ** rng.integers(-8, 3)
                 for n in reversed(EXTRA_COLUMNS)}
    path = write_log(log, tmp_path / "run.csv")
    header = next(ln for ln in path.read_text().splitlines() if not ln.startswith("#"))
    assert header == "t,x,alpha,V,x_dot,alpha_dot," + ",".join(EXTRA_COLUMNS)
    assert path.read_text() == format_log(log)
    back = read_log(path)
    assert list(back.extra) == list(EXTRA_COLUMNS)
    for name in EXTRA_COLUMNS:
        assert np.array_equal(back.extra[name], log.extra[name]), name
    assert read_log(write_log(_log(), tmp_path / "plain.csv")).extra == {}


def test_some_extra_columns_with_counts(tmp_path):
    (tmp_path / "e.csv").write_text("# x_resolution: 0.5\nt,x_counts,alpha,V,true_alpha,V_cmd\n"
                                    "0,2,0.1,1,0.11,1.5\n0.01,4,0.2,2,0.21,2.5\n")
    log = read_log(tmp_path / "e.csv")
    assert sorted(log.extra) == ["V_cmd", "true_alpha"] and log.x_dot is None
    np.testing.assert_array_equal(log.x, [1.0, 2.0])
    np.testing.assert_array_equal(log.extra["true_alpha"], [0.11, 0.21])
    np.testing.assert_array_equal(log.extra["V_cmd"], [1.5, 2.5])


def test_counts_with_resolutions_and_no_velocities(tmp_path):
    q_x, q_a = 2.27485e-05, 2 * math.pi / 4096
    rows = "\n".join(f"{k / 100:.2f},{k},{-2 * k},{0.5 * k}" for k in range(5))
    (tmp_path / "c.csv").write_text(f"# x_resolution: {q_x!r}\n# alpha_resolution: {q_a!r}\n"
                                    f"# mounting: hanging\nt,x_counts,alpha_counts,V\n{rows}\n")
    log = read_log(tmp_path / "c.csv")
    assert log.x_dot is None and log.mounting == "hanging"
    np.testing.assert_allclose(log.x, np.arange(5) * q_x, rtol=1e-15)
    np.testing.assert_allclose(log.alpha, -2 * np.arange(5) * q_a, rtol=1e-15)
    assert log.rate_hz == pytest.approx(100.0)


HEAD = "t,x,alpha,V\n"


@pytest.mark.parametrize(("text", "message"), [
    (HEAD + "0,0,0,0\n0.01,0,nan,0\n", "row 3, column alpha: 'nan' is out of range"),
    (HEAD + "0,0,0,0\n0.01,0,abc,0\n", "row 3, column alpha: 'abc' is out of range"),
    (HEAD + "0,0,0,0\n0.01,0,0\n", "row 3: 3 values, the header has 4"),
    (HEAD + "0,0,0,0\n0.01,0,0,0\n0.01,0,0,0\n", "row 4, column t: 0.01 s is not after"),
    (HEAD + "0,0,0,0\n0.01,0,0,0\n0.02,0,0,0\n0.05,0,0,0\n",
     "row 5, column t: the interval 0.03 s differs from the sample period 0.01 s"),
    ("# rate_hz: 200\n" + HEAD + "0,0,0,0\n0.01,0,0,0\n",
     "row 4, column t: the interval 0.01 s differs from the sample period 0.005 s"),
    ("t,x,alpha\n0,0,0\n0.01,0,0\n", "missing column V"),
    ("t,x,alpha,V,theta\n0,0,0,0,0\n", "unknown column 'theta'"),
    ("t,x,alpha,V,true_theta\n0,0,0,0,0\n", "unknown column 'true_theta': allowed t, x"),
    ("t,x,alpha,V,V_cmd,V_cmd\n0,0,0,0,0,0\n", "a column is given twice"),
    ("t,x,x_counts,alpha,V\n0,0,0,0,0\n", "give exactly one of the columns x or x_counts"),
    ("t,x_counts,alpha,V\n0,1,0,0\n0.01,1,0,0\n", "column x_counts needs the metadata"),
    ("# rate: 500\n" + HEAD, "line 1: unknown metadata key 'rate'"),
    ("# mounting: sideways\n" + HEAD, "mounting = 'sideways' is out of range"),
    ("# rate_hz: -5\n" + HEAD, "rate_hz = '-5' is out of range: allowed a number > 0"),
    ("# format: other/2\n" + HEAD, "format = 'other/2' is out of range"),
    ("# just a comment\n" + HEAD, "line 1: a comment line must be '# key: value'"),
    ("# notes: only metadata\n", "no header row"),
    (HEAD + "0,0,0,0\n", "at least 2 rows"),
    # blank lines between rows count, as an editor counts them (issue 26, item 17)
    (HEAD + "0,0,0,0\n\n\n0.01,0,nan,0\n", "row 5, column alpha: 'nan' is out of range"),
    (HEAD + "0,0,0,0\n\n0.01,0,0,0\n\n0.01,0,0,0\n", "row 6, column t: 0.01 s is not after"),
])
def test_bad_logs_are_one_line(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(PendulabError) as err:
        read_log(path)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)
    assert str(err.value).startswith(f"log {path}")


def test_unreadable_files_are_one_line(tmp_path):
    with pytest.raises(PendulabError, match="not found"):
        read_log(tmp_path / "missing.csv")
    (tmp_path / "bin.csv").write_bytes(b"t,x\n\xff\xfe")
    with pytest.raises(PendulabError, match=r"not a text file \(byte 4"):
        read_log(tmp_path / "bin.csv")


def test_a_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_bytes("\ufeff".encode() + (HEAD + "0,0,0,0\n0.01,0.5,0,0\n").encode())
    assert read_log(path).x[1] == 0.5


def test_endless_and_oversized_files_are_refused_from_the_cap(tmp_path, monkeypatch):
    import os

    import pendulab.runlog as runlog_mod
    from pendulab._internal import io as io_mod
    from pendulab.params import read_toml_params

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    pid = os.fork()
    if pid == 0:                       # a writer that never stops, as `yes > fifo`
        try:
            with open(fifo, "wb") as f:
                while True:
                    f.write(b"y\n" * 4096)
        finally:
            os._exit(0)
    try:
        monkeypatch.setattr(runlog_mod, "MAX_LOG_BYTES", 2**16)
        with pytest.raises(PendulabError, match=r"fifo: size = more than 66 kB is out of range: "
                           r"allowed at most 66 kB \(a pendulab.log/1 CSV file\)"):
            read_log(fifo)
    finally:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (io_mod.MAX_TOML_BYTES + 1))
    with pytest.raises(PendulabError, match=r"size = [\d.]+ MB is out of range: allowed at "
                       r"most [\d.]+ MB \(a TOML file\)"):
        read_toml_params(big)
    with pytest.raises(PendulabError, match="is a folder, not a file"):
        read_log(tmp_path)


def test_write_refuses_non_finite_and_ragged_columns(tmp_path):
    log = _log(dots=False)
    log.V[3] = math.inf
    with pytest.raises(PendulabError, match="write_log: a column holds NaN or inf"):
        write_log(log, tmp_path / "a.csv")
    log = _log(dots=False)
    log.x = log.x[:-1]
    with pytest.raises(PendulabError, match="the same length"):
        write_log(log, tmp_path / "b.csv")
    log = _log()
    log.extra = {"V_cmd": log.V[:-1]}
    with pytest.raises(PendulabError, match="the same length"):
        write_log(log, tmp_path / "c.csv")
    log.extra = {"V_cmd": np.full(len(log.t), np.nan)}
    with pytest.raises(PendulabError, match="NaN or inf"):
        write_log(log, tmp_path / "c.csv")
    log.extra = {"theta": log.V}
    with pytest.raises(PendulabError, match=r"^write_log: unknown extra column 'theta': "
                                            r"allowed V_cmd, V_policy, true_x, "):
        write_log(log, tmp_path / "c.csv")
    assert not any((tmp_path / f).exists() for f in ("a.csv", "b.csv", "c.csv"))
