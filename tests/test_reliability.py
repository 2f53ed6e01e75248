"""Fault injection for what pendulab promises about files and folders (issue 12, part):
atomic writes respect special files and name the output in errors; a run folder is used
by one run at a time, and a dead run's lock never blocks the next one.

Special files are made inside a temporary folder (a FIFO, and a character device when
the test runs as root), never on a real system path.
"""

from __future__ import annotations

import errno
import os
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from pendulab._internal import io as pio
from pendulab._internal.io import atomic_write_text
from pendulab._internal.lock import LOCK_NAME, RunLock
from pendulab.cli import main
from pendulab.errors import PendulabError


# -- atomic writes -------------------------------------------------------------------------------
def test_a_symlink_is_followed_and_kept(tmp_path):
    target = tmp_path / "real.csv"
    target.write_text("old")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    atomic_write_text(link, "new")
    assert link.is_symlink() and target.read_text() == "new"


def test_a_fifo_is_written_through_not_replaced(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    atomic_write_text(fifo, "through the pipe")
    reader.join(10)
    assert got == [b"through the pipe"]
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)          # still a FIFO


@pytest.mark.skipif(os.geteuid() != 0, reason="making a device node needs root")
def test_a_device_is_written_through_not_replaced(tmp_path):
    null = tmp_path / "null"                    # a /dev/null of our own, in tmp
    try:
        os.mknod(null, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("this container may not make device nodes")
    atomic_write_text(null, "discarded")
    assert stat.S_ISCHR(os.stat(null).st_mode)
    assert [p.name for p in tmp_path.iterdir()] == ["null"]   # no temporary file left


def test_a_folder_is_refused_in_one_line(tmp_path, capsys):
    with pytest.raises(PendulabError, match="is a folder; give a file name"):
        atomic_write_text(tmp_path, "x")
    assert main(["simulate", "--duration", "0.1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a folder" in err


def test_a_full_disk_names_the_output_and_keeps_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "summary.json"
    out.write_text("previous")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pio.os, "fsync", full)
    with pytest.raises(OSError) as info:
        atomic_write_text(out, "new content")
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(out)
    assert out.read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]   # temp file removed


def test_a_full_disk_is_one_line_from_the_cli(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pio.os, "fsync", lambda fd: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))
    out = tmp_path / "t.csv"
    assert main(["simulate", "--duration", "0.1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == f"pendulab: error: {out}: No space left on device\n"


def test_a_binary_toml_file_is_one_line(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(PendulabError, match="not a text file"):
        pio.read_toml(bad, f"parameter file {bad}")


# -- one run per folder --------------------------------------------------------------------------
HOLD = textwrap.dedent("""
    import sys, time
    from pendulab._internal.lock import RunLock
    with RunLock(sys.argv[1], "training run"):
        print("held", flush=True)
        time.sleep(float(sys.argv[2]))
""")


def _holder(folder: Path, seconds: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), str(seconds)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_on_a_folder_is_refused(tmp_path):
    proc = _holder(tmp_path / "run", 30)
    try:
        with pytest.raises(PendulabError, match=r"another pendulab training run is using "
                                                r"this folder \(pid \d+"):
            with RunLock(tmp_path / "run", "training run"):
                pass
    finally:
        proc.kill()
        proc.wait()


def test_a_killed_run_leaves_no_stale_lock(tmp_path):
    proc = _holder(tmp_path / "run", 30)
    proc.kill()                                   # kill -9: no cleanup code runs
    proc.wait()
    assert (tmp_path / "run" / LOCK_NAME).exists()
    with RunLock(tmp_path / "run"):               # the kernel released it
        pass


def test_a_file_is_not_a_run_folder(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(PendulabError, match="f: exists and is not a folder"):
        with RunLock(tmp_path / "f"):
            pass


def test_the_lock_is_reentrant_in_one_process(tmp_path):
    with RunLock(tmp_path / "r"), RunLock(tmp_path / "r"):
        pass
    with RunLock(tmp_path / "r"):                 # and released at the end
        pass


@pytest.mark.slow
@pytest.mark.parametrize("command", [
    ["train", "--resume", "{run}"],
    ["roa", "--controller", "lqr", "--model", "lab", "--samples", "64", "--out", "{run}"],
    ["reproduce", "--preset", "smoke", "--no-progress", "--out", "{run}"],
    ["train-swingup", "--steps", "768", "--envs", "8", "--judge-runs", "0", "--no-progress",
     "--out", "{run}"],
    ["commission", "--board", "virtual:unknown:7", "--no-progress", "--out", "{run}"],
])
def test_commands_refuse_a_folder_in_use(tmp_path, capsys, command):
    run = tmp_path / "run"
    if command[0] == "train":           # a run folder to resume
        assert main(["train", "--model", "lti", "--seeds", "0", "--episodes", "100",
                     "--out", str(run), "--no-progress"]) == 0
        capsys.readouterr()
    proc = _holder(run, 60)
    try:
        start = time.perf_counter()
        code = main([a.replace("{run}", str(run)) for a in command])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1, err
        assert "another pendulab" in err and "is using this folder" in err
        assert time.perf_counter() - start < 30      # refused at once, nothing computed
    finally:
        proc.kill()
        proc.wait()
