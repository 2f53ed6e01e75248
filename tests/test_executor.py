"""pendulab._internal.executor and ``pendulab roa --executor``: the same study on one
process, a spawn process pool and a Dask LocalCluster gives byte-identical files; a unit
that fails once is retried to the same result; one that always fails is reported with
its error while the others' results (and chunk files) are kept; every bad --executor is
one line. Worker processes import JAX (seconds each), so each engine is started once per
module; the Dask tests are skipped when dask/distributed are not installed."""

from __future__ import annotations

import concurrent.futures as cf
import os
import signal
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import pendulab  # noqa: F401  (enables float64)
from pendulab import lqr, roa
from pendulab._internal.executor import (
    ExecutorSpec,
    UnitExecutor,
    UnitsFailed,
    map_units,
    open_executor,
    parse_executor,
)
from pendulab.cli import main
from pendulab.errors import PendulabError

BOX = "-0.2,-1,-0.2,-1,0.2,1,0.2,1"
#: A tiny study: 3 chunks (the last partial), 1.5 s runs of the LTI LQR.
ROA_ARGS = ["roa", "--controller", "lqr", "--model", "lti", "--samples", "300",
            "--chunk-size", "128", "--duration", "1.5", f"--box={BOX}", "--no-plot",
            "--no-progress"]


def _square(i: int) -> int:
    return i * i


def _flaky(folder: str, i: int) -> int:
    """Unit 1 fails on its first attempt (a marker file remembers it across processes)."""
    marker = Path(folder) / f"tried-{i}"
    if i == 1 and not marker.exists():
        marker.touch()
        raise RuntimeError("worker lost on the first attempt")
    return i * i


def _exit_on_3(i: int) -> int:
    if i == 3:
        os._exit(1)  # the worker process dies mid-unit
    return i * i


def _killed_once(folder: str, i: int) -> int:
    """Unit 1 waits, on its first attempt, for the test to kill its worker process."""
    pid_file = Path(folder) / "pid"
    if i == 1 and not pid_file.exists():
        pid_file.write_text(str(os.getpid()))
        time.sleep(120)
        raise AssertionError("the worker was not killed")
    return i * i


def _warns(i: int) -> int:
    warnings.warn("float32 overflowed: recomputed in float64", UserWarning, stacklevel=1)
    return i


def _broken(i: int) -> int:
    if i == 2:
        raise ValueError("unit 2 is broken")
    return i * i


@pytest.fixture(scope="module")
def pool():
    with open_executor("processes:2") as ex:
        yield ex


@pytest.fixture(scope="module")
def dask_ex():
    pytest.importorskip("distributed")
    with open_executor("dask:local") as ex:
        yield ex


@pytest.fixture(scope="module")
def config():
    systems = (roa.System("lqr on lti", "lti", lqr.design("lti"), source="lqr"),)
    box = ((-0.2, -1.0, -0.2, -1.0), (0.2, 1.0, 0.2, 1.0))
    return roa.ROAConfig(systems, samples=300, box=box, duration=1.5, chunk_size=128)


# -- parsing ------------------------------------------------------------------------------
def test_parse_executor_forms():
    assert parse_executor("local") == ExecutorSpec("local", 1, text="local")
    assert parse_executor("processes:4").workers == 4
    assert parse_executor("dask:local") == ExecutorSpec("dask", 2, "local", text="dask:local")
    assert parse_executor("dask:local:3").workers == 3
    assert parse_executor("dask:tcp://10.0.0.1:8786").address == "tcp://10.0.0.1:8786"
    assert parse_executor("slurm:local").address == "local"
    assert parse_executor("slurm:partition=cpu,time=30,mem=8G,cpus=2").slurm == (
        ("partition", "cpu"), ("time", 30), ("mem", 8), ("cpus", 2))


@pytest.mark.parametrize("text", ["", "threads", "processes", "processes:0",
                                  "processes:two", "dask:", "dask:local:0", "slurm:",
                                  "slurm:queue=x", "slurm:time=soon", "slurm:partition"])
def test_parse_executor_errors_are_one_line_naming_the_forms(text):
    with pytest.raises(PendulabError) as e:
        parse_executor(text)
    msg = str(e.value)
    assert msg.startswith(f"--executor = {text!r} is out of range")
    assert "processes:N, dask:ADDRESS" in msg and "\n" not in msg


def test_cli_refuses_a_bad_executor_and_adaptive_on_workers(capsys, tmp_path):
    assert main([*ROA_ARGS, "--out", str(tmp_path / "a"), "--executor", "gpu"]) == 2
    assert "--executor = 'gpu' is out of range" in capsys.readouterr().err
    assert main([*ROA_ARGS, "--out", str(tmp_path / "b"), "--executor", "processes:2",
                 "--method", "adaptive"]) == 2
    assert "--method adaptive runs its rounds in order" in capsys.readouterr().err


def test_a_missing_extra_is_named(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_submitit(name, *args, **kwargs):
        if name == "submitit":
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_submitit)
    with pytest.raises(PendulabError, match=r'pip install -e "\.\[slurm\]"'), \
            open_executor("slurm:local"):
        pass


# -- map_units: order, retries, failures --------------------------------------------------
@pytest.mark.parametrize("engine", ["local", "pool",
                                    pytest.param("dask_ex", marks=pytest.mark.slow)])
def test_map_units_keeps_unit_order_retries_and_reports(engine, request, tmp_path):
    if engine == "local":
        ctx = open_executor("local")
        ex = ctx.__enter__()
    else:
        ex = request.getfixturevalue(engine)
    assert map_units(ex, _square, [(i,) for i in range(7)]) == [i * i for i in range(7)]
    assert map_units(ex, _flaky, [(str(tmp_path), i) for i in range(4)]) == [0, 1, 4, 9]
    seen = {}
    with pytest.raises(UnitsFailed) as e:
        map_units(ex, _broken, [(i,) for i in range(5)], retries=1, on_done=seen.__setitem__)
    assert str(e.value) == ("1 of 5 units failed after 2 attempts: unit 2 (ValueError: "
                            "unit 2 is broken)")
    assert e.value.results == seen == {0: 0, 1: 1, 3: 9, 4: 16}
    assert e.value.failures == {2: "ValueError: unit 2 is broken"}


def _exit_once(folder: str, i: int) -> int:
    """Unit 2's worker process dies on its first attempt."""
    marker = Path(folder) / f"died-{i}"
    if i == 2 and not marker.exists():
        marker.touch()
        os._exit(1)
    return i * i


@pytest.mark.slow
def test_a_dead_pool_worker_is_replaced_and_its_unit_retried(tmp_path):
    with open_executor("processes:1") as ex:
        assert map_units(ex, _exit_once, [(str(tmp_path), i) for i in range(5)]) == \
            [0, 1, 4, 9, 16]
        seen = {}
        with pytest.raises(UnitsFailed) as e:
            map_units(ex, _exit_on_3, [(i,) for i in range(6)], on_done=seen.__setitem__)
        # the pool is renewed after each death; the other units all finish
        assert map_units(ex, _square, [(3,)]) == [9]
    assert str(e.value).startswith("1 of 6 units failed after 3 attempts: unit 3 "
                                   "(BrokenProcessPool: ")
    assert "\n" not in str(e.value)
    assert e.value.results == seen == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}
    assert set(e.value.failures) == {3}


def test_a_dask_worker_killed_mid_unit_is_retried_to_the_same_result(dask_ex, tmp_path):
    killed = []

    def kill_when_started() -> None:
        pid_file = tmp_path / "pid"
        for _ in range(600):
            if pid_file.exists() and pid_file.read_text():
                os.kill(int(pid_file.read_text()), signal.SIGKILL)
                killed.append(int(pid_file.read_text()))
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_when_started)
    killer.start()
    got = map_units(dask_ex, _killed_once, [(str(tmp_path), i) for i in range(4)])
    killer.join()
    assert killed and got == [0, 1, 4, 9]
    # the nanny restarted the worker: the cluster still runs units on 2 workers
    assert map_units(dask_ex, _square, [(i,) for i in range(4)]) == [0, 1, 4, 9]


@pytest.mark.parametrize("engine", ["local", "pool"])
def test_worker_warnings_are_raised_here_once_and_progress_counts_units(engine, request):
    seen = []
    ctx = open_executor("local") if engine == "local" else None
    ex = ctx.__enter__() if ctx else request.getfixturevalue(engine)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert map_units(ex, _warns, [(i,) for i in range(3)], progress=seen.append) == \
            [0, 1, 2]
    texts = [str(w.message) for w in caught]
    assert texts.count("float32 overflowed: recomputed in float64") == \
        (3 if engine == "local" else 1)
    assert [p.done for p in seen] == [1, 2, 3] and all(p.total == 3 for p in seen)
    assert seen[-1].eta == 0 and seen[-1].rate > 0 and seen[-1].unit_seconds >= 0
    assert "s/unit" in seen[-1].text()


def test_slurm_settings_come_from_a_file_and_inline_keys_win(tmp_path):
    from pendulab._internal.slurm import slurm_settings

    f = tmp_path / "cluster.toml"
    f.write_text('[slurm]\npartition = "cpu"\ntime = 30\nmem = "8G"\naccount = "lab"\n'
                 'setup = ["module load python"]\n')
    got = slurm_settings(parse_executor(f"slurm:file={f},time=90"))
    assert got == {"slurm_partition": "cpu", "timeout_min": 90, "mem_gb": 8,
                   "slurm_account": "lab", "slurm_setup": ["module load python"]}
    f.write_text('[slurm]\nqueue = "cpu"\n')
    with pytest.raises(PendulabError, match=r"\[slurm\] queue is not a setting: allowed "
                                            r"partition, time"):
        slurm_settings(parse_executor(f"slurm:file={f}"))
    f.write_text("[slurm]\ncpus = 0\n")
    with pytest.raises(PendulabError, match=r"\[slurm\]: cpus = 0 is out of range: "
                                            r"allowed a whole number >= 1$"):
        slurm_settings(parse_executor(f"slurm:file={f}"))
    with pytest.raises(PendulabError, match=r"missing\.toml"):
        slurm_settings(parse_executor(f"slurm:file={tmp_path / 'missing.toml'}"))


# -- the ROA study on every engine --------------------------------------------------------
def _files(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in ("summary.json", "samples.npz")}


@pytest.mark.slow
def test_roa_files_are_byte_identical_on_every_executor(config, tmp_path, capsys,
                                                         request):
    files = {}
    for e in ("local", "processes:2"):
        out = tmp_path / e.replace(":", "-")
        assert main([*ROA_ARGS, "--out", str(out), "--executor", e]) == 0, \
            capsys.readouterr().err
        files[e] = _files(out)
    assert files["processes:2"] == files["local"]
    pytest.importorskip("distributed")
    # the module's cluster, through the API: the same study as the command's
    roa.run_study(config, out_dir=tmp_path / "dask", executor=request.getfixturevalue(
        "dask_ex"), plot=False)
    assert _files(tmp_path / "dask") == files["local"]


@pytest.mark.slow
def test_roa_on_dask_matches_local_and_resumes_without_recomputing(config, dask_ex,
                                                                    tmp_path):
    ref = roa.run_study(config, seed=3, plot=False)
    out = tmp_path / "run"
    part = roa.run_study(config, seed=3, out_dir=out, executor=dask_ex, max_chunks=2,
                         plot=False)
    assert not part.complete and part.chunks_done == 2
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()}
    full = roa.run_study(config, seed=3, out_dir=out, executor=dask_ex, plot=False)
    assert full.complete and full.chunks_loaded == 2
    assert np.array_equal(full.labels, ref.labels) and np.array_equal(full.z0, ref.z0)
    assert full.summary() == ref.summary()
    assert all((out / "chunks" / n).stat().st_mtime_ns == t for n, t in stamps.items())


class _FailingChunks(cf.ThreadPoolExecutor):
    """Threads whose unit for chunk ``bad`` raises ``times`` times (a worker lost)."""

    def __init__(self, bad: int, times: int) -> None:
        super().__init__(2)
        self.bad, self.left, self.lock = bad, times, threading.Lock()

    def submit(self, fn, /, *args, **kwargs):
        with self.lock:
            fail = args[2] == self.bad and self.left > 0
            self.left -= fail
        if fail:
            future = cf.Future()
            future.set_exception(OSError(f"worker died on chunk {self.bad}"))
            return future
        return super().submit(fn, *args, **kwargs)


def test_roa_chunk_failing_once_is_retried_to_the_same_result(config, tmp_path):
    ref = roa.run_study(config, seed=5, plot=False)
    ex = UnitExecutor(_FailingChunks(bad=1, times=1), parse_executor("processes:2"), 2)
    with ex:
        got = roa.run_study(config, seed=5, out_dir=tmp_path / "run", executor=ex,
                            plot=False)
    assert got.summary() == ref.summary() and np.array_equal(got.labels, ref.labels)


def test_roa_chunk_failing_always_is_reported_and_the_others_are_kept(config, tmp_path):
    out = tmp_path / "run"
    ex = UnitExecutor(_FailingChunks(bad=1, times=99), parse_executor("processes:2"), 2)
    with ex, pytest.raises(UnitsFailed) as e:
        roa.run_study(config, seed=5, out_dir=out, executor=ex, plot=False)
    assert str(e.value) == (f"roa: 1 of 3 units failed after 3 attempts: chunk 1 (OSError: "
                            f"worker died on chunk 1); the others are in {out / 'chunks'}: "
                            "rerun to resume")
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [
        "chunk-000000.npz", "chunk-000002.npz"]
    assert not (out / "summary.json").exists()
    again = roa.run_study(config, seed=5, out_dir=out, plot=False)  # resumes the rest
    assert again.complete and again.chunks_loaded == 2
    assert again.summary() == roa.run_study(config, seed=5, plot=False).summary()


@pytest.mark.slow
def test_roa_on_submitit_local_matches_local_and_reports_a_job_error(config, tmp_path):
    pytest.importorskip("submitit")
    import math

    ref = roa.run_study(config, seed=2, plot=False)
    with open_executor("slurm:local", log_dir=tmp_path / "jobs") as ex:
        got = roa.run_study(config, seed=2, executor=ex, plot=False)
        with pytest.raises(UnitsFailed, match=r"unit 0 \(RuntimeError: job \S+: "
                                              r"ValueError: math domain error\)$"):
            map_units(ex, math.sqrt, [(-1.0,), (4.0,)], retries=0)
    assert got.summary() == ref.summary() and np.array_equal(got.labels, ref.labels)


@pytest.mark.slow
def test_pool_workers_die_with_their_parent(tmp_path):
    """``kill -9`` of the parent ends its processes:N workers (issue 26, item 11)."""
    import subprocess
    import sys

    script = (
        "import os, sys, time\n"
        "from pendulab._internal.executor import open_executor\n"
        "with open_executor('processes:2') as ex:\n"
        "    pids = {ex.submit(os.getpid).result().value for _ in range(8)}\n"
        "    print(' '.join(map(str, sorted(pids))), flush=True)\n"
        "    time.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              text=True)
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert workers and all(_alive(p) for p in workers)
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 20
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(p) for p in workers), "workers outlived their parent"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"       # a zombie is dead, not yet reaped
    except FileNotFoundError:
        return False
