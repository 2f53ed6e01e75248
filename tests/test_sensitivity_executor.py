"""``pendulab sensitivity global --executor`` and the ``executor`` of the global analysis
(pendulab.sensitivity.closed_loop, .sobol): the runs of the one sample, cut into units of
CHUNK points, give the in-process arrays bit for bit (the CSV tables keep 7 digits, so
the arrays themselves are compared), the command writes byte-identical files on a
process pool, a divergence names the same parameter set, and a bad --executor is one
line. The sizes are tiny but above CHUNK, so a sample is more than one unit and its last
unit is padded. Worker processes import JAX and compile the kernels (seconds each): one
pool for the API tests, and the command's own pool."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pendulab import controllers, lqr
from pendulab._internal.executor import open_executor
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.params import NAMES, Params
from pendulab.sensitivity import dgsm
from pendulab.sensitivity.closed_loop import CHUNK, evaluate_on

Z0 = (0.0, 0.0, 0.1, 0.0)
HORIZON = 0.05
#: Two blocks of CHUNK points each (the second padded), SALib's 128 x 14 = 1792 runs too.
SAMPLES, SOBOL_BASE = CHUNK + 76, 128
FILES = ("measures.csv", "ranking.csv", "ranking.md", "summary.json", "dgsm.png")
#: The LTI plant: its kernels compile in half the time of the lab model's.
ARGS = ["sensitivity", "global", "--controller", "zero", "--controller", "lqr", "--model", "lti",
        "--samples", str(SAMPLES), "--sobol-samples", str(SOBOL_BASE), "--bootstrap", "20",
        "--horizon", str(HORIZON), "--no-progress"]


@pytest.fixture(scope="module")
def pool():
    with open_executor("processes:2") as ex:
        yield ex


@pytest.fixture(scope="module")
def systems():
    return [("zero", dgsm.closed_loop("lti", controllers.zero(), Z0, HORIZON)),
            ("lqr", dgsm.closed_loop("lti", lqr.design("lti"), Z0, HORIZON))]


def _same(a: dgsm.GlobalSensitivity, b: dgsm.GlobalSensitivity) -> None:
    for field in ("samples", "values", "grads"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    for field in ("nu", "bound", "variance"):
        assert np.array_equal(getattr(a.measures, field), getattr(b.measures, field)), field
    assert a.ties == b.ties and a.label == b.label


@pytest.mark.slow
def test_units_give_the_in_process_arrays_bit_for_bit(pool, systems):
    box = dgsm.ParameterBox.around()
    kw = dict(samples=SAMPLES, seed=3, n_bootstrap=20)
    here = [dgsm.global_sensitivity(s, box, label=n, **kw) for n, s in systems]
    done: dict[int, int] = {}
    there = dgsm.global_sensitivities(systems, box, executor=pool, **kw,
                                      progress=lambda i, k: done.update({i: done.get(i, 0) + k}))
    for a, b in zip(here, there, strict=True):
        _same(a, b)
    assert done == {0: SAMPLES, 1: SAMPLES}
    _same(dgsm.global_sensitivity(systems[1][1], box, label="lqr", executor=pool, **kw),
          here[1])
    a = dgsm.sobol_total(systems[1][1], box, SOBOL_BASE, seed=3)
    b = dgsm.sobol_total(systems[1][1], box, SOBOL_BASE, seed=3, executor=pool)
    assert np.array_equal(a.total, b.total) and np.array_equal(a.conf, b.conf)
    assert a.evaluations == b.evaluations == SOBOL_BASE * 14


def test_a_divergence_on_the_workers_names_the_same_parameter_set(pool):
    sys = dgsm.closed_loop("lti", controllers.zero(), Z0, HORIZON)
    P = np.repeat(np.asarray(Params().as_array(), float)[None], CHUNK + 3, axis=0)
    P[CHUNK + 1, NAMES.index("g")] = 1e308     # the model's coefficients overflow
    with pytest.raises(PendulabError) as here:
        sys.evaluate(P)
    with pytest.raises(PendulabError) as there:
        evaluate_on(pool, [(sys, P, False)])
    assert str(there.value) == str(here.value)
    assert f"parameter set {CHUNK + 1}:" in str(here.value)


@pytest.mark.slow
def test_cli_files_are_byte_identical_local_and_processes(tmp_path, capsys):
    files = {}
    for e in ("local", "processes:2"):
        out = tmp_path / e.replace(":", "-")
        assert main([*ARGS, "--executor", e, "--out", str(out)]) == 0, \
            capsys.readouterr().err
        files[e] = {name: (out / name).read_bytes() for name in FILES}
    assert files["processes:2"] == files["local"]


@pytest.mark.parametrize("text", ["processes", "processes:0", "threads:2", "dask:",
                                  "slurm:foo=1"])
def test_a_bad_executor_is_one_line_before_any_work(tmp_path, capsys, monkeypatch, text):
    def refuse(*args, **kwargs):
        raise AssertionError("ran before the --executor check")
    monkeypatch.setattr("pendulab.sensitivity.dgsm.closed_loop", refuse)
    rc = main(["sensitivity", "global", "--no-progress", "--executor", text,
               "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"pendulab: error: --executor = {text!r} is out of range")
    assert not Path(tmp_path / "x").exists()


def test_stored_blocks_are_not_computed_again(systems, tmp_path, here_executor, monkeypatch):
    """``store``: each finished block kept as it arrives; a rerun computes only the
    missing ones (a failed one, a truncated file), to the same arrays."""
    import pendulab.sensitivity.closed_loop as CL
    from pendulab._internal.executor import UnitsFailed

    real, calls, failing = CL.evaluate_block, [], [systems[1][1]]

    def counting(system, block, keep, with_grad):
        calls.append((system is systems[1][1], int(keep)))
        if system in failing and keep == SAMPLES - CHUNK:
            raise RuntimeError("node lost")
        return real(system, block, keep, with_grad)

    monkeypatch.setattr(CL, "evaluate_block", counting)
    box, kw = dgsm.ParameterBox.around(), dict(samples=SAMPLES, seed=3, n_bootstrap=20)
    store = tmp_path / "blocks"
    with pytest.raises(UnitsFailed, match=r"lqr: points 1024-1099 \(RuntimeError: node lost"
                                          r"\); the finished blocks are in .*blocks: rerun"):
        dgsm.global_sensitivities(systems, box, executor=here_executor(), store=store, **kw)
    kept = sorted(store.iterdir())
    assert len(kept) == 3                              # 2 systems x 2 blocks, one failed
    failing.clear()
    calls.clear()
    first = dgsm.global_sensitivities(systems, box, executor=here_executor(), store=store, **kw)
    assert calls == [(True, SAMPLES - CHUNK)]          # only the failed block
    kept[0].write_bytes(kept[0].read_bytes()[:100])    # a truncated block
    calls.clear()
    with pytest.warns(UserWarning, match=r"sensitivity block .*: damaged .*computing it again"):
        again = dgsm.global_sensitivities(systems, box, executor=here_executor(),
                                          store=store, **kw)
    assert len(calls) == 1
    here = [dgsm.global_sensitivity(s, box, label=n, **kw) for n, s in systems]
    for a, b, c in zip(here, first, again, strict=True):
        _same(a, b)
        _same(a, c)
