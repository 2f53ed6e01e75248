"""Fault injection for the region-of-attraction study (issue 12): damaged chunk files are
reported and recomputed to the undamaged result, a chunk's content is checked (checksum,
seeded samples), summary.json is written last, sizes are refused before anything is
allocated, float32 overflow never shows up as failures, and an adaptive study without
adaptive rounds says so. Every study here is tiny (2 s runs, chunks of 128)."""

from __future__ import annotations

import errno
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

import pendulab  # noqa: F401  (enables float64)
import pendulab._internal.budget as budget
import pendulab._internal.io as pio
from pendulab import lqr, roa
from pendulab.cli import main
from pendulab.controllers import Policy, linear_as_mlp
from pendulab.errors import PendulabError
from pendulab.roa.outputs import chunk_path, load_chunk, npz_bytes, save_chunk

BOX_NEAR = ((-0.2, -1.0, -0.2, -1.0), (0.2, 1.0, 0.2, 1.0))


@pytest.fixture(scope="module")
def net():
    """The paper's 4-36-10-1 ReLU shape computing the lab LQR."""
    return linear_as_mlp(lqr.design("lab").metadata["K"], seed=0)


@pytest.fixture(scope="module")
def config(net):
    """One system, 300 samples in 3 chunks (the last partial), 2 s runs."""
    return roa.ROAConfig((roa.System("net on lab", "lab", net),), samples=300,
                         box=BOX_NEAR, duration=2.0, chunk_size=128)


@pytest.fixture(scope="module")
def reference(config, tmp_path_factory):
    """A finished, undamaged run folder."""
    out = tmp_path_factory.mktemp("roa") / "ref"
    result = roa.run_study(config, 3, out, plot=False)
    assert result.complete and 0 < result.labels.mean() < 1
    return out, result


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


# -- damaged chunk files ----------------------------------------------------------------------
def _rewrite(path: Path, **changes) -> None:
    """Rewrite a chunk file with some arrays changed and its other members kept."""
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays.update(changes)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path.write_bytes(npz_bytes(**arrays))


def _flip(path: Path, at: int) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0x01
    path.write_bytes(bytes(data))


def _inverted(path: Path) -> None:  # valid zip, valid fingerprint, wrong labels
    with np.load(path) as f:
        labels = f["labels"]
    _rewrite(path, labels=~labels)


def _old_format(path: Path) -> None:  # what pendulab wrote before chunks had checksums
    _rewrite(path, sha256=None)


def _other_samples(path: Path) -> None:  # consistent and checksummed, but not this chunk's
    with np.load(path) as f:
        z0, labels, fp = f["z0"], f["labels"], str(f["fingerprint"])
    save_chunk(path.parent.parent, 1, z0[::-1].copy(), labels[:, ::-1].copy(), fp)


DAMAGE = {
    "truncated": (lambda p: os.truncate(p, p.stat().st_size // 2), "BadZipFile"),
    "zero bytes": (lambda p: p.write_bytes(b""), "EOFError"),
    "flipped byte": (lambda p: _flip(p, 300), "Bad CRC-32"),
    "not a zip": (lambda p: p.write_bytes(b"\x93NUMPY garbage" * 50), "cannot be read"),
    "inverted labels": (_inverted, "does not match its checksum"),
    "old format": (_old_format, "no checksum"),
    "other samples": (_other_samples, "not this chunk's seeded samples"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_chunk_is_reported_and_recomputed(config, reference, tmp_path, damage):
    ref_dir, ref = reference
    out = tmp_path / "run"
    shutil.copytree(ref_dir, out)
    (out / "summary.json").unlink()
    hurt, reason = DAMAGE[damage]
    hurt(chunk_path(out, 1))
    with pytest.warns(roa.ROAWarning) as caught:
        result = roa.run_study(config, 3, out, plot=False)
    messages = [str(w.message) for w in caught if issubclass(w.category, roa.ROAWarning)]
    assert len(messages) == 1 and "chunk-000001.npz" in messages[0], messages
    assert reason in messages[0] and "recomputing" in messages[0]
    assert result.chunks_loaded == 2
    np.testing.assert_array_equal(result.labels, ref.labels)
    np.testing.assert_array_equal(result.z0, ref.z0)
    assert (out / "summary.json").read_text() == (ref_dir / "summary.json").read_text()
    # repaired for good: the next run loads every chunk, silently
    with warnings.catch_warnings():
        warnings.simplefilter("error", roa.ROAWarning)
        assert roa.run_study(config, 3, out, plot=False).chunks_loaded == 3


@pytest.mark.parametrize("damage", ["truncate", "empty", "binary"])
def test_a_damaged_run_json_is_named_as_damaged_not_as_another_study(
        config, reference, tmp_path, damage):
    """Before: a truncated run.json read as 'holds a different study'."""
    out = tmp_path / "r"
    shutil.copytree(reference[0], out)
    run_file = out / "run.json"
    text = run_file.read_bytes()
    run_file.write_bytes({"truncate": text[: len(text) // 2], "empty": b"",
                          "binary": b"\xff\xfe\x00garbage"}[damage])
    (out / "summary.json").unlink()
    with pytest.raises(PendulabError, match=(
            rf"^out: {re.escape(str(run_file))} is damaged \(truncated or not JSON\), so "
            rf"which study .* delete {re.escape(str(run_file))} to resume this study")):
        roa.run_study(config, 3, out, plot=False)
    run_file.unlink()                  # the way out it names: resumes to the same result
    again = roa.run_study(config, 3, out, plot=False)
    np.testing.assert_array_equal(again.labels, reference[1].labels)


def test_no_flipped_byte_crashes_or_changes_a_chunk(tmp_path):
    """Every byte of a chunk file flipped in turn: the load never raises, and returns
    either None (damage seen) or the stored labels unchanged (a byte nothing reads)."""
    rng = np.random.default_rng(0)
    z0, labels = rng.random((8, 4)), rng.random((2, 8)) < 0.5
    save_chunk(tmp_path, 0, z0, labels, "fp")
    path = chunk_path(tmp_path, 0)
    good = path.read_bytes()
    seen = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", roa.ROAWarning)
        for at in range(0, len(good), 3):
            _flip(path, at)
            got = load_chunk(tmp_path, "fp", 0, z0, 2)
            if got is None:
                seen += 1
            else:
                np.testing.assert_array_equal(got, labels)
            path.write_bytes(good)
    assert seen > 0.8 * len(good) / 3  # the rest: zip fields nothing reads (times, zip64 extras)
    np.testing.assert_array_equal(load_chunk(tmp_path, "fp", 0, z0, 2), labels)


def test_a_zero_byte_chunk_is_one_warning_from_the_cli(capsys, tmp_path):
    """Before: np.load's EOFError made the command say 'aborted' and exit 130."""
    args = ["roa", "--controller", "lqr", "--model", "lab", "--samples", 200,
            "--chunk-size", 128, "--duration", 2, "--box", "0.2,1,0.2,1", "--no-plot",
            "--no-progress", "--out", tmp_path]
    code, first, err = run(capsys, *args)
    assert code == 0, err
    (tmp_path / "summary.json").unlink()
    chunk_path(tmp_path, 0).write_bytes(b"")
    code, again, err = run(capsys, *args)
    assert code == 0, err
    assert err == (f"pendulab: warning: roa: chunk file {chunk_path(tmp_path, 0)} is damaged "
                   "or foreign: it cannot be read (EOFError: No data left in file); "
                   "recomputing it\n")
    assert "resumed: 1 of 2 chunks" in again
    assert again.splitlines()[1:] == first.splitlines()


# -- summary.json is the "complete" marker --------------------------------------------------
@pytest.mark.parametrize("victim", ["samples.npz", "roa.png"])
def test_a_full_disk_on_a_final_output_leaves_no_summary(config, tmp_path, monkeypatch,
                                                          victim):
    real_fsync, folder = pio.os.fsync, os.path.realpath(tmp_path)

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(f"{folder}/.{victim}."):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(pio.os, "fsync", fsync)
    plot = victim == "roa.png"
    with pytest.raises(OSError) as info:
        roa.run_study(config, 3, tmp_path, plot=plot)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(tmp_path / victim)
    assert not (tmp_path / "summary.json").exists()
    monkeypatch.setattr(pio.os, "fsync", real_fsync)  # space freed: the rerun completes
    result = roa.run_study(config, 3, tmp_path, plot=plot)
    assert result.chunks_loaded == 3
    assert {"summary.json", victim} <= {p.name for p in tmp_path.iterdir()}


# -- sizes are refused before anything is allocated ------------------------------------------
@pytest.mark.parametrize(("args", "needle"), [
    (("--samples", 10**14), "--samples = 100000000000000 is out of range: allowed an "
                            "integer in [1, 1000000000]"),
    (("--samples", 10**12), "--samples = 1000000000000 is out of range"),
    (("--chunk-size", 2**23), "--chunk-size = 8388608 is out of range: allowed an integer "
                              "in [1, 4194304]"),
    (("--samples", 10**9, "--chunk-size", 1000),
     "--chunk-size = 1000 is out of range: allowed an integer in [10000, 4194304] (at most "
     "100,000 chunks of 1,000,000,000 samples)"),
    (("--method", "adaptive", "--samples", 10**8, "--adaptive-round", 10),
     "--adaptive-round = 10 is out of range: allowed an integer in [1000, "),
    (("--duration", 1e9), "--duration = 1e+09 is out of range: allowed [1, 10000] s (at most "
                          "1,000,000 plant steps of h = 0.01 s)"),
    (("--duration", 10, "--h", 1e-6), "--duration = 10 is out of range: allowed [1, 1] s"),
    # under a memory limit (PENDULAB_MEMORY_BYTES), the estimate and the flag to change
    (("--samples", 10**9, "memory=1e10"), "roa: --samples = 1000000000 needs about 160 GB of "
                                          "memory, this machine has 10 GB free: lower "
                                          "--samples"),
    (("--samples", 10_000, "--chunk-size", 10_000, "memory=1e6"),
     "roa: --chunk-size = 10000 needs about 4.8 MB of memory, this machine has 1 MB free: "
     "lower --chunk-size"),
])
def test_sizes_are_refused_in_one_line(capsys, tmp_path, monkeypatch, args, needle):
    memory = [a for a in args if str(a).startswith("memory=")]
    if memory:
        monkeypatch.setenv("PENDULAB_MEMORY_BYTES", memory[0].removeprefix("memory="))
        args = tuple(a for a in args if a not in memory)
    code, _, err = run(capsys, "roa", "--controller", "zero", "--no-progress",
                       "--out", tmp_path / "out", *args)
    assert code == 2 and err.count("\n") == 1, err
    assert needle in err, err
    assert not (tmp_path / "out").exists()  # refused before it started


def test_a_study_that_does_not_fit_the_disk_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(budget, "available_disk", lambda path: 5e5)
    code, _, err = run(capsys, "roa", "--controller", "zero", "--samples", 10_000,
                       "--out", tmp_path / "out")
    assert code == 2, err
    assert err == (f"pendulab: error: roa: --samples = 10000 needs about 1.7 MB of disk at "
                   f"{tmp_path / 'out'}, this machine has 500 kB free: lower --samples or "
                   "free space\n")


def test_the_api_refuses_sizes_too(config, tmp_path, monkeypatch):
    with pytest.raises(PendulabError, match=r"ROAConfig: samples = 1000000001 is out of range"):
        roa.ROAConfig(config.systems, samples=roa.MAX_SAMPLES + 1)
    with pytest.raises(PendulabError, match="kernel_chunk = 4194305 is out of range"):
        roa.ROAConfig(config.systems, kernel_chunk=roa.MAX_CHUNK_SIZE + 1)
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", "1e5")
    with pytest.raises(PendulabError, match=r"^run_study: samples = 300 needs about .* of "
                                            r"memory, .*: lower samples$"):
        roa.run_study(config, 3, tmp_path)
    assert not list(tmp_path.iterdir())


def test_a_long_study_prints_its_estimated_time(capsys, tmp_path, monkeypatch):
    def stop(*args, **kwargs):  # the estimate comes before the study: no need to run it
        raise KeyboardInterrupt

    monkeypatch.setattr(roa, "run_study", stop)
    code, _, err = run(capsys, "roa", "--controller", "lqr", "--samples", 1_000_000,
                       "--duration", 400, "--out", tmp_path, "--no-progress")
    assert code == 130
    assert "roa: estimated time up to about 17 min on one core" in err
    assert roa.estimated_seconds(roa.ROAConfig((roa.System("z", "lab", lqr.design("lab")),),
                                               samples=80_979)) == pytest.approx(8.1, rel=0.01)


# -- float32 overflow ---------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["weights beyond float32", "products beyond float32"])
def test_float32_overflow_is_run_in_float64(net, how):
    """Before: layer-0 weights x 1e39 became inf in float32, every voltage NaN and every
    label a failure (0 % where float64 gives 44 %)."""
    W0 = np.asarray(net.weights[0])
    scale = 1e39 if how == "weights beyond float32" else 1e38 / np.abs(W0).max()
    big = Policy([W0 * scale, *net.weights[1:]], net.biases, net.activations,
                 output_scale=net.output_scale)
    cfg = roa.ROAConfig((roa.System("big", "lab", big),), samples=128, box=BOX_NEAR,
                        duration=2.0, chunk_size=128)
    with pytest.warns(roa.ROAWarning, match="'big': .*float32.*computed in float64"):
        r32 = roa.run_study(cfg, 0)
    r64 = roa.run_study(roa.ROAConfig(cfg.systems, samples=128, box=BOX_NEAR, duration=2.0,
                                      chunk_size=128, dtype="float64"), 0)
    assert r64.labels.mean() > 0.1
    np.testing.assert_array_equal(r32.labels, r64.labels)


# -- adaptive without adaptive rounds ---------------------------------------------------------
def test_adaptive_without_rounds_warns_and_skips_the_paper(capsys, tmp_path):
    code, stdout, err = run(capsys, "roa", "--controller", "lqr", "--model", "lti",
                            "--method", "adaptive", "--samples", 100, "--duration", 2,
                            "--box", "0.2,1,0.2,1", "--out", tmp_path, "--no-progress",
                            "--no-plot")
    assert code == 0, err
    assert err.count("\n") == 1 and err.startswith("pendulab: warning: roa: method adaptive "
                                                   "with samples = 100 <= its first round")
    assert "runs no adaptive round" in err and "paper" not in stdout
    cfg = roa.ROAConfig((roa.System("z", "lti", lqr.design("lti")),), samples=100,
                        method="adaptive", duration=2.0, box=BOX_NEAR)
    with pytest.warns(roa.ROAWarning, match="runs no adaptive round"):
        roa.run_study(cfg, 0)
