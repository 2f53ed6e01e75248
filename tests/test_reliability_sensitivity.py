"""Fault injection for the sizes of the sensitivity analyses and the cross-evaluation
(issue 12, part): absurd horizons, durations and sample counts are one line before
anything is allocated, a run that would not fit in memory is refused with its estimate
(``PENDULAB_MEMORY_BYTES`` stands in for a small machine), a long run announces its
estimated time, SALib's seed 0 is a seed like any other, and the memory-light reverse
mode gives the numbers of ``jax.jacrev``.

The functions that would do the work are replaced by ones that fail loudly, so a check
that comes too late fails the test at once instead of running for hours.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pendulab import controllers, lqr
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.evaluate import eval_settings, evaluate, initial_states, write_report
from pendulab.sensitivity import dgsm, limits
from pendulab.sensitivity import local as sens
from pendulab.sensitivity.sobol import sobol_total_indices

Z0 = (0.05, 0.0, 0.1, 0.0)


@pytest.fixture(scope="module")
def lab_mlp():
    return controllers.linear_as_mlp(lqr.design("lab").metadata["K"])


def _refuse_work(monkeypatch, target: str, name: str) -> None:
    """``target.name`` raises: reaching it means a check came too late."""
    def boom(*args, **kwargs):
        raise AssertionError(f"{target}.{name} ran before the size was checked")
    monkeypatch.setattr(f"{target}.{name}", boom)


#: Where the work starts: the DGSM and SALib samples, the evaluation's rollouts and
#: random initial states ...
WORK = (("pendulab.sensitivity.dgsm.ParameterBox", "sample"),
        ("SALib.sample.sobol", "sample"), ("numpy.random", "default_rng"),
        ("pendulab.evaluate.core", "rollout"))
#: ... and the local runs the CLI calls.
CLI_WORK = (*WORK, ("pendulab.sensitivity.local", "compare_methods"),
            ("pendulab.sensitivity.local", "local_sensitivity"))


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("pendulab: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


# -- hard upper bounds --------------------------------------------------------------------------
@pytest.mark.parametrize("call, message", [
    (lambda: sens.local_sensitivity("lab", controllers.zero(), Z0, 1e9),
     "local_sensitivity: horizon = 1e+09 is out of range: allowed (0, 3600] s"),
    (lambda: sens.prepare("lab", controllers.zero(), Z0, 1.0, h=1e-7),
     "local_sensitivity: horizon / h (plant steps) = 10000000 is out of range: allowed an "
     "integer in [1, 1000000]"),
    (lambda: sens.prepare("lab", controllers.zero(), Z0, 1.0, method="reverse",
                          reverse_block=2**17),
     "local_sensitivity: reverse_block = 131072 is out of range: allowed an integer in "
     "[1, 65536]"),
    (lambda: sens.compare_methods("lab", controllers.zero(), Z0, 1.0, repeats=10**6,
                                  methods=("forward", "none")),      # checked before runs
     "compare_methods: repeats = 1000000 is out of range: allowed an integer in [1, 1000]"),
    (lambda: dgsm.closed_loop("lab", controllers.zero(), Z0, 1e9),
     "closed_loop: horizon = 1e+09 is out of range: allowed (0, 3600] s"),
    (lambda: dgsm.global_sensitivity(dgsm.closed_loop("lab", controllers.zero(), Z0, 0.1),
                                     samples=2**23),
     "global_sensitivity: samples = 8388608 is out of range: allowed an integer in "
     "[2, 4194304]"),
    (lambda: dgsm.global_sensitivity(dgsm.closed_loop("lab", controllers.zero(), Z0, 0.1),
                                     samples=8, n_bootstrap=10**6),
     "global_sensitivity: n_bootstrap = 1000000 is out of range: allowed an integer in "
     "[1, 100000]"),
    (lambda: sobol_total_indices(lambda X: X[:, 0], [0, 0], [1, 1], 2**21),
     "sobol_total_indices: n_base = 2097152 is out of range: allowed a power of 2 in "
     "[2, 1048576]"),
    (lambda: eval_settings(duration=1e9),
     "evaluate: duration = 1e+09 is out of range: allowed (0, 3600] s"),
    (lambda: eval_settings(duration=10.0, h=1e-6),
     "evaluate: duration / h (steps) = 10000000 is out of range: allowed an integer in "
     "[1, 1000000]"),
    (lambda: eval_settings(episodes=10**8),
     "evaluate: episodes = 100000000 is out of range: allowed an integer in [1, 10000000]"),
    (lambda: initial_states(10**8),
     "initial_states: episodes = 100000000 is out of range: allowed an integer in "
     "[1, 10000000]"),
])
def test_huge_sizes_are_one_line_before_any_work(monkeypatch, call, message):
    for target, name in WORK:
        _refuse_work(monkeypatch, target, name)
    with pytest.raises(PendulabError) as info:
        call()
    assert str(info.value) == message


def test_a_huge_plot_duration_is_one_line(tmp_path):
    results = evaluate({"zero": controllers.zero()}, ["lab"], episodes=2, duration=0.1,
                       settle_hold=0.05)
    with pytest.raises(PendulabError, match=r"^write_report: plot_duration = 1e\+09 is out "
                                            r"of range: allowed \(0, 3600\] s$"):
        write_report(results, tmp_path / "eval", plot_duration=1e9)


@pytest.mark.parametrize("argv, message", [
    (["sensitivity", "local", "--horizon", "1e9"],
     "--horizon = 1e+09 is out of range: allowed (0, 3600] s"),
    (["sensitivity", "local", "--reverse-block", "-1"],
     "--reverse-block = -1 is out of range: allowed an integer in [0, 65536]"),
    (["sensitivity", "global", "--horizon", "1e9"],
     "--horizon = 1e+09 is out of range: allowed (0, 3600] s"),
    (["sensitivity", "global", "--samples", str(2**30)],
     "--samples = 1073741824 is out of range: allowed an integer in [2, 4194304]"),
    (["sensitivity", "global", "--sobol-samples", str(2**30)],
     "--sobol-samples = 1073741824 is out of range: allowed 0 (skip) or a power of 2 in "
     "[2, 1048576]"),
    (["sensitivity", "global", "--bootstrap", "1000000000"],
     "--bootstrap = 1000000000 is out of range: allowed an integer in [1, 100000]"),
    (["evaluate", "--policy", "{tmp}/p.json", "--duration", "1e9"],
     "evaluate: duration = 1e+09 is out of range: allowed (0, 3600] s"),
    (["evaluate", "--policy", "{tmp}/p.json", "--plot-duration", "1e9"],
     "--plot-duration = 1e+09 is out of range: allowed (0, 3600] s"),
])
def test_cli_huge_sizes_exit_2_in_one_line(monkeypatch, tmp_path, capsys, argv, message):
    for target, name in CLI_WORK:
        _refuse_work(monkeypatch, target, name)
    controllers.zero().save(tmp_path / "p.json")
    rc = main([a.format(tmp=tmp_path) for a in argv] + ["--out", str(tmp_path / "o")])
    assert rc == 2
    assert message in _one_line(capsys)


# -- memory estimated before allocating ---------------------------------------------------------
def test_reverse_mode_is_refused_with_its_estimate_and_the_light_mode_fits(monkeypatch,
                                                                           lab_mlp):
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(int(2e9)))
    with pytest.raises(PendulabError) as info:
        sens.prepare("lti", lab_mlp, Z0, 40.0, method="reverse")
    assert str(info.value) == (
        "local_sensitivity: horizon = 40 needs about 4.1 GB of memory, this machine has "
        "2 GB free: lower horizon or set reverse_block (e.g. 256: the same numbers in far "
        "less memory)")
    sens.prepare("lti", lab_mlp, Z0, 40.0, method="reverse",
                 reverse_block=limits.LIGHT_REVERSE_BLOCK)   # fits: compiled lazily, not run


def test_cli_local_is_refused_in_one_line_naming_the_flags(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(int(1e9)))
    _refuse_work(monkeypatch, "pendulab.sensitivity.local", "compare_methods")
    rc = main(["sensitivity", "local", "--horizon", "40", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert ("sensitivity local: --horizon = 40 needs about 4.1 GB of memory, this machine "
            "has 1 GB free: lower --horizon or set --reverse-block") in _one_line(capsys)


def test_global_samples_are_refused_before_they_are_drawn(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(int(1e9)))
    _refuse_work(monkeypatch, "pendulab.sensitivity.dgsm.ParameterBox", "sample")
    system = dgsm.closed_loop("lab", controllers.zero(), Z0, 0.1)
    with pytest.raises(PendulabError, match=r"^global_sensitivity: samples = 4194304 needs "
                                            r"about 3\.9 GB of memory, this machine has 1 GB "
                                            r"free: lower samples \(or n_bootstrap\)$"):
        dgsm.global_sensitivity(system, samples=2**22)
    rc = main(["sensitivity", "global", "--samples", str(2**22), "--no-progress",
               "--out", str(tmp_path / "o")])
    assert rc == 2
    assert ("sensitivity global: --samples = 4194304 needs about 3.9 GB of memory, this "
            "machine has 1 GB free: lower --samples, --sobol-samples or --bootstrap"
            ) in _one_line(capsys)


def test_evaluate_episodes_are_refused_before_any_run(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(int(1e9)))
    _refuse_work(monkeypatch, "pendulab.evaluate.core", "initial_states")
    with pytest.raises(PendulabError, match=r"^evaluate: episodes = 10000000 needs about "
                                            r"7\.7 GB of memory, this machine has 1 GB free: "
                                            r"lower episodes$"):
        evaluate({"zero": controllers.zero()}, ["lab", "lti"], episodes=10**7, duration=0.1,
                 settle_hold=0.05)
    controllers.zero().save(tmp_path / "p.json")
    rc = main(["evaluate", "--policy", str(tmp_path / "p.json"), "--episodes", str(10**7),
               "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "evaluate: --episodes = 10000000 needs about 7.7 GB" in _one_line(capsys)


# -- estimated time of a long run ---------------------------------------------------------------
def _stop(monkeypatch, target: str, name: str) -> None:
    def stop(*args, **kwargs):
        raise PendulabError("stopped by the test")
    monkeypatch.setattr(f"{target}.{name}", stop)


@pytest.mark.parametrize("argv, target, what, remedy", [
    (["sensitivity", "local", "--horizon", "600", "--method", "reverse",
      "--reverse-block", "256"], ("pendulab.sensitivity.local", "local_sensitivity"),
     "sensitivity local (reverse, 60000 steps)", "lower --horizon or leave out reverse mode"),
    (["sensitivity", "global", "--horizon", "600", "--samples", "1024", "--no-progress"],
     ("pendulab.sensitivity.dgsm", "global_sensitivity"),
     "sensitivity global (1 x (1024 + 14 x 256) runs of 60000 steps)",
     "lower --samples, --sobol-samples or --horizon"),
    (["evaluate", "--policy", "{tmp}/p.json", "--duration", "3600", "--episodes", "1000"],
     ("pendulab.evaluate", "evaluate"), "evaluate (2 pairs x 1000 runs of 360000 steps)",
     "lower --episodes or --duration"),
])
def test_a_long_run_announces_its_estimated_time(monkeypatch, tmp_path, capsys, argv,
                                                 target, what, remedy):
    controllers.zero().save(tmp_path / "p.json")
    _stop(monkeypatch, *target)
    rc = main([a.format(tmp=tmp_path) for a in argv] + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "stopped by the test" in err     # announced, then stopped
    line = next(x for x in err.splitlines() if "estimated time" in x)
    assert re.fullmatch(rf"pendulab: {re.escape(what)}: estimated time about "
                        rf"[0-9.]+ (s|min|h|days); {re.escape(remedy)} to shorten it", line)


def test_a_short_run_announces_nothing(monkeypatch, tmp_path, capsys):
    _stop(monkeypatch, "pendulab.sensitivity.local", "local_sensitivity")
    assert main(["sensitivity", "local", "--horizon", "1", "--method", "reverse",
                 "--out", str(tmp_path / "o")]) == 2
    assert "estimated time" not in capsys.readouterr().err


# -- SALib's seed 0 -------------------------------------------------------------------------------
def _sobol(seed: int, global_state: int):
    seen = []

    def fun(X):
        seen.append(X.copy())
        return np.column_stack([X[:, 0] + 2 * X[:, 1] ** 2, X[:, 0] * X[:, 2]])

    # the legacy global state is what SALib used to fall back to for seed 0
    np.random.seed(global_state)  # noqa: NPY002
    res = sobol_total_indices(fun, [0, 0, 0], [1, 1, 1], 64, seed=seed)
    return seen[0], res


def test_sobol_seed_0_is_reproducible_and_differs_from_seed_1():
    X_a, a = _sobol(0, global_state=1)
    X_b, b = _sobol(0, global_state=2)
    np.testing.assert_array_equal(X_a, X_b)
    np.testing.assert_array_equal(a.total, b.total)
    np.testing.assert_array_equal(a.conf, b.conf)
    X_c, c = _sobol(1, global_state=1)
    assert not np.array_equal(X_a, X_c) and not np.array_equal(a.conf, c.conf)


# -- the memory-light reverse mode --------------------------------------------------------------
@pytest.mark.slow
def test_blocked_reverse_mode_equals_jacrev(lab_mlp):
    # 7 rows a pass leaves a padded last block (404 rows); 5000 is clipped to one pass
    plain = sens.local_sensitivity("lab", lab_mlp, Z0, 1.0, method="reverse")
    scale = np.abs(plain.S).max()
    assert scale > 1e-3
    cmp = sens.compare_methods("lab", lab_mlp, Z0, 1.0, methods=("reverse",), repeats=1,
                               reverse_block=7)
    one_pass = sens.local_sensitivity("lab", lab_mlp, Z0, 1.0, method="reverse",
                                      reverse_block=5000)
    for light in (cmp.results["reverse"], one_pass):
        np.testing.assert_allclose(light.S, plain.S, rtol=0, atol=1e-10 * scale)
        np.testing.assert_array_equal(light.z, plain.z)


_PEAK = textwrap.dedent("""
    import resource, sys
    from pendulab import controllers, lqr
    from pendulab.sensitivity import local
    pol = controllers.linear_as_mlp(lqr.design("lti").metadata["K"])
    block = None if sys.argv[1] == "none" else int(sys.argv[1])
    kernel, args, _ = local.prepare("lti", pol, (0.0, 0.0, 0.1, 0.0), 10.0,
                                    method="reverse", reverse_block=block)
    compiled = kernel.lower(*args).compile()      # the compiler's memory is not the run's
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    z, S = compiled(*args)
    S.block_until_ready()
    print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024)
""")


def _run_grows(block: str) -> float:
    out = subprocess.run([sys.executable, "-c", _PEAK, block], capture_output=True,
                         text=True, timeout=300, check=True)
    return float(out.stdout.split()[-1])


@pytest.mark.slow
def test_blocked_reverse_mode_memory_does_not_grow_with_the_square_of_the_horizon():
    # 10 s = 1000 steps: jax.jacrev pulls back a 4004 x 4004 identity, about 256 MB with
    # its cotangents (measured: 1 GB at 20 s, 4.3 GB at 40 s); 256 rows at a time need
    # about 25 MB (measured: 33 MB at 20 s, 0.16 GB at 40 s)
    assert limits.local_bytes("reverse", 1000, (4, 4, 1)) > 250e6
    grown = _run_grows("256")
    assert grown < 100e6, f"peak RSS grew by {grown / 1e6:.0f} MB"


def test_a_box_stays_inside_the_parameter_ranges():
    """Before: a box only had to stay positive, so l_p up to 1e300 reached the models."""
    from pendulab.sensitivity.box import ParameterBox

    with pytest.raises(PendulabError, match=r"^ParameterBox.around: high of l_p = 1e\+300 "
                                            r"is out of range: allowed \[0.3, 330.2\] m$"):
        ParameterBox.around(relative=0.1, overrides={"l_p": (0.3, 1e300)})
    with pytest.raises(PendulabError, match=r"low of m_c = 1e-06 is out of range"):
        ParameterBox.around(relative=0.1, overrides={"m_c": (1e-6, 1.0)})
