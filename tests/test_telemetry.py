"""The live view (pendulab.telemetry, --live, pendulab replay): what the loop hands the
viewer, that it never waits for it (a stalled or dead viewer process), the sinks'
one-line errors, and the recordings and videos written."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.runlog import RunLog, read_log
from pendulab.telemetry import FIELDS, ROW, LiveSink, log_rows, parse_sink, sink_for

needs_rerun = pytest.mark.skipif(
    __import__("importlib.util").util.find_spec("rerun") is None,
    reason="the live extra (rerun-sdk) is not installed")
LIMITS = {"x_limit": 0.3, "alpha_limit": 0.35, "l_p": 0.3365}
RRD_MAGIC = b"RRF"   # every .rrd file begins with it (RRF2 today)


def test_a_sample_is_one_atomic_pipe_record():
    assert ROW.size == 8 * len(FIELDS) == 80       # well under PIPE_BUF (4096): atomic
    assert FIELDS[:4] == ("t", "x", "alpha", "V")


@pytest.mark.parametrize(("spec", "fragment"), [
    ("viewer", "allowed spawn"),
    ("http://host:9876", "allowed spawn"),
    ("nowhere/x.rrd", "does not exist"),
])
def test_a_bad_sink_is_one_line(tmp_path, spec, fragment):
    with pytest.raises(PendulabError, match=fragment) as err:
        parse_sink(str(tmp_path / spec) if "/" in spec and "://" not in spec else spec)
    assert "\n" not in str(err.value) and "--live-to" in str(err.value)


def test_a_folder_or_special_file_is_no_recording(tmp_path):
    (tmp_path / "d.rrd").mkdir()
    with pytest.raises(PendulabError, match="a folder or a special file"):
        parse_sink(str(tmp_path / "d.rrd"))
    os.mkfifo(tmp_path / "f.rrd")
    with pytest.raises(PendulabError, match="a folder or a special file"):
        parse_sink(str(tmp_path / "f.rrd"))


def test_good_sinks_pass_and_several_runs_get_a_file_each(tmp_path):
    assert parse_sink("spawn") == "spawn"
    assert parse_sink("rerun+http://127.0.0.1:9876/proxy").startswith("rerun+http")
    path = parse_sink(str(tmp_path / "live.rrd"))
    assert sink_for(path, "run-2") == str(tmp_path / "live-run-2.rrd")
    assert sink_for("spawn", "run-2") == "spawn"


def test_a_log_without_the_loops_columns_gets_neutral_ones():
    t = np.arange(5) * 0.002
    log = RunLog(t=t, x=0.01 * t, alpha=-t, V=np.ones(5))
    rows = log_rows(log)
    col = dict(zip(FIELDS, rows.T, strict=True))
    assert rows.shape == (5, len(FIELDS))
    assert np.isnan(col["x_dot"]).all() and np.isnan(col["alpha_dot"]).all()
    np.testing.assert_array_equal(col["V_policy"], log.V)
    np.testing.assert_allclose(col["period"], [0.0, 0.002, 0.002, 0.002, 0.002])
    assert not col["watchdog"].any() and not col["mark"].any()


@pytest.mark.slow
@needs_rerun
def test_a_stalled_viewer_drops_samples_and_never_delays_the_sender(tmp_path):
    sink = LiveSink(str(tmp_path / "s.rrd"), "stalled", LIMITS)
    os.kill(sink._proc.pid, signal.SIGSTOP)       # the viewer stops reading
    try:
        row = (0.0,) * len(FIELDS)
        worst = 0.0
        for _ in range(40_000):                    # 3.2 MB: more than the pipe holds
            t0 = time.perf_counter()
            sink.send(*row)
            worst = max(worst, time.perf_counter() - t0)
        assert sink.dropped > 0 and sink.sent + sink.dropped == 40_000
        assert worst < 0.05                        # never blocked on the full pipe
    finally:
        os.kill(sink._proc.pid, signal.SIGCONT)
    assert sink.close() == ""                      # what it had, it wrote
    assert (tmp_path / "s.rrd").read_bytes()[:3] == RRD_MAGIC


@needs_rerun
def test_a_dead_viewer_ends_the_stream_not_the_run(tmp_path):
    sink = LiveSink(str(tmp_path / "d.rrd"), "dead", LIMITS)
    sink._proc.kill()
    sink._proc.wait()
    for _ in range(2_000):                         # the pipe breaks: no exception
        sink.send(*(0.0,) * len(FIELDS))
    assert sink.dropped >= 1
    assert sink.close() != ""                      # says it failed


@pytest.mark.slow
@needs_rerun
def test_rig_live_records_every_sample_and_says_so(tmp_path, capsys):
    import json

    code = main(["rig", "--board", "virtual:quanser-ip02", "--duration", "1",
                 "--out", str(tmp_path / "run"), "--live", "--live-to",
                 str(tmp_path / "live.rrd")])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "run" / "rig.json").read_text())
    assert summary["live"]["sent"] == summary["rows"] and summary["live"]["dropped"] == 0
    assert (tmp_path / "live.rrd").read_bytes()[:3] == RRD_MAGIC
    # and the log replays into a recording, and as a GIF
    code = main(["replay", str(tmp_path / "run" / "rig.csv"), "--speed", "0", "--live",
                 "--live-to", str(tmp_path / "replay.rrd"), "--gif", str(tmp_path / "r.gif"),
                 "--fps", "10"])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "replay.rrd").stat().st_size > 0
    assert (tmp_path / "r.gif").read_bytes()[:6] == b"GIF89a"


@pytest.mark.parametrize(("args", "fragment"), [
    (["rig", "--board", "virtual:quanser-ip02", "--out", "r", "--live-to", "x.rrd"],
     "--live-to: only with"),
    (["lab", "--policy", "lqr", "--live", "--live-to", "viewer"], "--live-to = 'viewer'"),
    (["replay", "LOG", "--no-live"], "nothing to do"),
    (["replay", "LOG", "--gif", "a.png"], "ending in .gif"),
    (["replay", "LOG", "--fps", "0", "--gif", "a.gif"], "--fps = 0 is out of range"),
    (["replay", "LOG", "--speed", "-1"], "--speed = -1.0 is out of range"),
])
def test_bad_live_options_are_one_line(tmp_path, capsys, monkeypatch, args, fragment):
    monkeypatch.chdir(tmp_path)
    args = [str(tmp_path / "run.csv") if a == "LOG" else a for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_live_without_rerun_says_which_extra(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "rerun" else real(name, *a))
    assert main(["rig", "--board", "virtual:quanser-ip02", "--live",
                 "--out", str(tmp_path / "r")]) == 2
    assert "pip install 'pendulab[live]'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()           # refused before anything ran


def test_replay_of_a_broken_log_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"# format: pendulab.log/1\nt,x,alpha,V\n0.0,0.1,\xff\n")
    assert main(["replay", str(bad), "--gif", str(tmp_path / "a.gif")]) == 2
    err = capsys.readouterr().err.strip()
    assert str(bad) in err and len(err.splitlines()) == 1
    assert not (tmp_path / "a.gif").exists()


@pytest.mark.slow
def test_replay_writes_a_gif_and_mp4_of_a_lab_run(tmp_path, capsys):
    from pendulab import lqr
    from pendulab.runlog import write_log
    from pendulab.virtual_lab import load_config, run_lab

    cfg = load_config("quanser-ip02").replace("test", protocol={"runs": 1, "duration": 1.0})
    log = run_lab(lqr.design("lab"), cfg).log(0)
    write_log(log, tmp_path / "run.csv")
    assert read_log(tmp_path / "run.csv").t.size == log.t.size
    files = ["--gif", str(tmp_path / "r.gif")]
    mp4 = __import__("importlib.util").util.find_spec("imageio_ffmpeg") is not None
    if mp4:
        files += ["--mp4", str(tmp_path / "r.mp4")]
    assert main(["replay", str(tmp_path / "run.csv"), *files, "--fps", "10"]) == 0
    assert (tmp_path / "r.gif").read_bytes()[:6] == b"GIF89a"
    if mp4:
        assert b"ftyp" in (tmp_path / "r.mp4").read_bytes()[:16]
    # a video over a special file is refused, the file left alone
    os.mkfifo(tmp_path / "p.gif")
    assert main(["replay", str(tmp_path / "run.csv"), "--gif", str(tmp_path / "p.gif")]) == 2
    assert "not a regular file" in capsys.readouterr().err


# -- the MP4 on a disk that fills up (fault injection: imageio-ffmpeg's writer faked) ------


def _frames(n: int = 3):
    from PIL import Image

    return [Image.new("RGB", (8, 8), (i * 40, 0, 0)) for i in range(n)]


def _fake_writer(fail_at: int | None, frames_on_disk: int | None):
    """A stand-in for ``imageio_ffmpeg.write_frames``: raises as imageio-ffmpeg does when
    ffmpeg's pipe breaks (a multi-line IOError without errno) at frame ``fail_at``, or
    "succeeds" leaving a file whose frame count is ``frames_on_disk``."""
    def write_frames(path, size, **kwargs):
        Path(path).write_bytes(b"\x00" * 64)
        k = 0
        while True:
            yield
            k += 1
            if fail_at is not None and k > fail_at:
                raise OSError("[Errno 28] No space left on device\n\nFFMPEG COMMAND:\n"
                              "ffmpeg -y -f rawvideo ...\n\nFFMPEG STDERR OUTPUT:\n")
    return write_frames, (lambda path: (frames_on_disk, 1.0))


@pytest.mark.parametrize("fail_at, on_disk, text", [
    (2, None, "writing the MP4 failed ([Errno 28] No space left on device)"),
    (None, 1, "came back with 1 of 13 frames"),
])
def test_an_mp4_that_cannot_be_written_is_one_line_and_leaves_the_old_file(
        tmp_path, monkeypatch, fail_at, on_disk, text):
    pytest.importorskip("imageio_ffmpeg")
    import imageio_ffmpeg

    from pendulab.study.report.animation import write_video

    write, count = _fake_writer(fail_at, on_disk)
    monkeypatch.setattr(imageio_ffmpeg, "write_frames", write)
    monkeypatch.setattr(imageio_ffmpeg, "count_frames_and_secs", count)
    out = tmp_path / "run.mp4"
    out.write_bytes(b"the video of yesterday")
    with pytest.raises(PendulabError) as err:
        write_video(_frames(), out, fps=10)
    assert text in str(err.value) and str(out) in str(err.value)
    assert "\n" not in str(err.value)
    assert out.read_bytes() == b"the video of yesterday"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mp4"]   # no part file left


def test_an_mp4_is_read_back_before_it_is_kept(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    from pendulab.study.report.animation import write_video

    out = write_video(_frames(), tmp_path / "ok.mp4", fps=10)
    import imageio_ffmpeg

    assert imageio_ffmpeg.count_frames_and_secs(str(out))[0] == 13     # 3 + 1 s held
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.mp4"]
