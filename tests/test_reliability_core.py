"""Faults and bad inputs at the core API (models, simulate, rollout, parameters) and the
commands on top of it (`simulate`, `params show`, `lab`): each one line, before anything
is allocated or computed (issue 12). Tiny sizes throughout; `PENDULAB_MEMORY_BYTES`
stands in for a small machine."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab as pl
from pendulab.batch import MAX_CHUNK_SIZE, rollout
from pendulab.cli import main
from pendulab.controllers import Policy, linear, zero
from pendulab.errors import PendulabError
from pendulab.models import MODELS, get_model
from pendulab.params import NAMES, SPECS, Params, read_toml_params
from pendulab.simulation import control_step, simulate
from pendulab.virtual_lab.config import check_resources, preset

Z0 = [0.0, 0.0, 0.1, 0.0]
#: Weights that overflow to inf in the hidden layer: inf - inf = NaN at the output.
HUGE = Policy([np.full((8, 4), 1e300), np.full((1, 8), 1e300)], [np.zeros(8), np.zeros(1)],
              ["relu", "none"])


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line(err: str) -> bool:
    return err.startswith("pendulab: error: ") and err.count("\n") == 1 and "Traceback" not in err


# -- shapes at the public API ------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_model_refuses_a_state_without_four_components(name):
    """Before: `pl.lab([0, 0, 0.1], 2.0)` returned four numbers (JAX clamps z[..., 3])."""
    f = get_model(name)
    for bad in ([0.0, 0.0, 0.1], np.zeros((5, 3)), np.zeros((2, 5)), 1.0):
        with pytest.raises(PendulabError, match=rf"^{name}: z.shape = .* is out of range: "
                                                r"allowed \(\.\.\., 4\)"):
            f(bad, 2.0)
    # static shapes: the same line under jit and vmap, at no run-time cost
    with pytest.raises(PendulabError, match=rf"^{name}: z.shape = \(3,\)"):
        jax.jit(f)(jnp.zeros(3), 2.0)
    with pytest.raises(PendulabError, match=rf"^{name}: z.shape = \(3,\)"):
        jax.vmap(lambda z: f(z, 2.0))(jnp.zeros((5, 3)))
    # batched states with leading axes keep working, directly, jitted and vmapped
    z = jnp.asarray(np.random.default_rng(0).uniform(-0.1, 0.1, (2, 3, 4)))
    direct = f(z, 1.0)
    assert direct.shape == (2, 3, 4)
    np.testing.assert_allclose(jax.jit(f)(z, 1.0), direct, rtol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.vmap(lambda s: f(s, 1.0)))(z), direct,
                               rtol=1e-12)


@pytest.mark.parametrize(("z", "match"), [
    (jnp.zeros(3), r"^Policy: z.shape = \(3,\) is out of range: allowed \(\.\.\., 4\)"),
    (np.zeros((2, 5)), r"^Policy: z.shape = \(2, 5\) is out of range"),
    ("abcd", r"^Policy: z.shape = \(\) is out of range"),
    (np.array(list("abcd")), r"^Policy: z.dtype = <U1 is out of range: allowed real numbers"),
])
def test_a_policy_refuses_a_state_of_the_wrong_shape_in_one_line(z, match):
    K = pl.lqr.design("lab")
    with pytest.raises(PendulabError, match=match):
        K(z)
    with pytest.raises(PendulabError, match=match):     # compiled, too: at trace time
        jax.jit(K.__call__)(jnp.asarray(z)) if not isinstance(z, str) and \
            np.asarray(z).dtype.kind == "f" else K(z)
    # a plain list is a state like any other (issue 27)
    assert float(K([0.01, -0.02, 0.05, 0.1])) == pytest.approx(float(K(jnp.array(
        [0.01, -0.02, 0.05, 0.1]))))


def test_control_step_refuses_a_state_without_four_components_in_one_line():
    with pytest.raises(PendulabError, match=r"^control_step: z = 'tuple of 3' is out of range"):
        control_step(get_model("lab"), zero(), Params(), (0.0, 0.0, 0.0))
    with pytest.raises(PendulabError, match=r"^control_step: z = 'ArrayImpl' is out of range"):
        control_step(get_model("lab"), zero(), Params(), jnp.zeros(4))


def test_models_refuse_shapes_that_do_not_broadcast_and_bad_params():
    with pytest.raises(PendulabError, match=r"^lab: shapes do not broadcast: z \(4,\)"):
        pl.lab(Z0, np.ones(3), pl.params.stack([Params(), Params()]))
    with pytest.raises(PendulabError, match=r"^lab: params: expected a pendulab Params, a "
                                            r"mapping"):
        pl.lab(Z0, 1.0, [1.0])
    np.testing.assert_array_equal(pl.lab(Z0, 1.0, {"m_c": 0.57}),
                                  pl.lab(Z0, 1.0, Params(m_c=0.57)))
    with pytest.raises(PendulabError, match=r"^linearize: z_eq.shape = \(3,\)"):
        pl.linearize("lab", [0.0, 0.0, 0.0])


# -- controllers and params as the signatures say ----------------------------------------
def _feedback(z):
    return -(z[..., 0] + z[..., 1] - 10.0 * z[..., 2] - z[..., 3])


def test_simulate_takes_a_plain_jax_function_as_controller():
    """Before: `simulate(callable)` failed with a JAX TypeError."""
    K = [1.0, 1.0, -10.0, -1.0]
    ref = simulate("lab", linear(K), np.zeros((3, 4)) + 0.05, 0.5)
    got = simulate("lab", _feedback, np.zeros((3, 4)) + 0.05, 0.5)
    np.testing.assert_allclose(got.z, ref.z, rtol=1e-12, atol=1e-15)
    # a constant: one voltage for every state of the batch
    assert simulate("lab", lambda z: 1.0, np.zeros((3, 4)), 0.05).V.shape == (3, 6)


def _numpy_controller(z):
    return float(np.asarray(z)[2])


@pytest.mark.parametrize("controller, match", [
    (_numpy_controller, r"controller _numpy_controller cannot be traced by JAX \(.*\); a "
                        r"controller must be a Policy or a JAX-traceable function"),
    (lambda z: z, r"controller: its output for states of shape \((2, 4|4,)\) is an array "
                  r"of shape \((2, 4|4,)\) and dtype float64; allowed one voltage per state"),
    (lambda z: (z, z), "controller: its output .* is a tuple"),
    (3.0, "controller: expected a Policy or a JAX-traceable function .* got float"),
])
def test_a_controller_that_is_not_one_is_one_line(controller, match):
    for call in (lambda: simulate("lab", controller, Z0, 0.1),
                 lambda: rollout("lab", controller, np.zeros((2, 4)), 5)):
        with pytest.raises(PendulabError, match=match) as info:
            call()
        assert "\n" not in str(info.value)


def test_params_as_a_mapping_everywhere():
    """Before: `params=dict` raised AttributeError."""
    p = Params(m_c=0.57, B_c=4.0)
    d = {"m_c": 0.57, "B_c": 4.0}
    np.testing.assert_array_equal(simulate("lab", pl.zero(), Z0, 0.1, d).z,
                                  simulate("lab", pl.zero(), Z0, 0.1, p).z)
    np.testing.assert_array_equal(rollout("lab", pl.zero(), Z0, 10, d).z,
                                  rollout("lab", pl.zero(), Z0, 10, p).z)
    z = tuple(jnp.asarray(v) for v in Z0)
    np.testing.assert_array_equal(control_step(pl.lab, pl.zero(), d, z)[0],
                                  control_step(pl.lab, pl.zero(), p, z)[0])
    with pytest.raises(PendulabError, match=r"^simulate: m_c = 1e\+09 is out of range"):
        simulate("lab", pl.zero(), Z0, 0.1, {"m_c": 1e9})
    with pytest.raises(PendulabError, match=r"^simulate: unknown key mc"):
        simulate("lab", pl.zero(), Z0, 0.1, {"mc": 1.0})
    for call in (lambda: simulate("lab", pl.zero(), Z0, 0.1, [1.0]),
                 lambda: rollout("lab", pl.zero(), Z0, 10, "rig.toml"),
                 lambda: control_step(pl.lab, pl.zero(), 3, z)):
        with pytest.raises(PendulabError, match=r"params: expected a pendulab Params, a "
                                                r"mapping of parameter names"):
            call()
    with pytest.raises(PendulabError, match="control_step: controller: expected a callable"):
        control_step(pl.lab, None, p, z)


# -- a policy whose output is not finite -------------------------------------------------
def test_a_non_finite_policy_output_is_named_not_called_a_divergence():
    """Before: "simulation diverged at t=0.01 s" (relu(-inf) = NaN in the net)."""
    with pytest.raises(PendulabError, match=r"^simulate: the controller's output is not "
                                            r"finite \(nan\) at t = 0 s, state \(0, 0, 0.1, "
                                            r"0\): check the policy's weights$"):
        simulate("lab", HUGE, Z0, 1.0)
    with pytest.raises(PendulabError, match=r"at t = 0 s \(run \(1,\)\), state \(0.1, 0, 0, "
                                            r"0\)"):
        simulate("lab", HUGE, [[0.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0]], 1.0)
    # rollout: off by default (a NaN controller is a diverged run for evaluate and roa)
    assert np.isnan(rollout("lab", HUGE, Z0, 5).V).all()
    with pytest.raises(PendulabError, match=r"^rollout: the controller's output is not "
                                            r"finite \(nan\) at the initial state \(0, 0, "
                                            r"0.1, 0\)"):
        rollout("lab", HUGE, Z0, 5, check_policy=True)
    # a real divergence still reads as one (the state blows up before the output):
    # test_simulate.py::test_divergence_is_reported_not_returned


# -- parameter ranges and parameter files ------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_every_parameter_has_an_upper_bound(name):
    """Before: `l_p = 1e300` was accepted and met as SciPy tracebacks downstream."""
    spec = SPECS[name]
    assert 0 <= spec.low < spec.default < spec.high < np.inf
    for bad in (1e300, spec.high * 1.01, -spec.high):
        with pytest.raises(PendulabError, match=rf"^Params: {name} = .* is out of range: "
                                                rf"allowed \[{spec.low:g}, {spec.high:g}\]"):
            Params(**{name: bad})
    with pytest.raises(PendulabError, match=rf"{name} = 1e\+300"):
        Params(**{name: np.array([spec.default, 1e300])})     # any entry of a batch


def test_a_params_file_with_an_absurd_value_is_one_line(capsys, tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[params]\nl_p = 1e300\n")
    for argv in (["params", "show", "--file", str(rig)],
                 ["simulate", "--params", str(rig), "--out", str(tmp_path / "t.csv")]):
        code, _, err = run(capsys, *argv)
        assert code == 2 and one_line(err)
        assert "l_p = 1e+300 is out of range: allowed [0.0003302, 330.2] m" in err
    assert not (tmp_path / "t.csv").exists()


def test_params_show_says_which_values_are_defaults(capsys, tmp_path):
    """Before: a file that left parameters out showed the paper's values as its own."""
    rig = tmp_path / "rig.toml"
    rig.write_text("[params]\nm_c = 0.57\nB_c = 4.0\n")
    p, given = read_toml_params(rig)
    assert given == {"m_c", "B_c"} and p.m_c == 0.57 and p.m_p == 0.23
    code, out, _ = run(capsys, "params", "show", "--file", str(rig))
    assert code == 0
    rows = {line.split()[1]: line for line in out.splitlines()
            if line.startswith("│ ") and line.split()[1] in NAMES}
    assert set(rows) == set(NAMES)
    assert all(("file" if n in given else "default") in rows[n] for n in NAMES)
    assert "10 of 12 parameters are not in" in out and "paper's values" in out


@pytest.mark.parametrize("text", ["", "# only a comment\n", "[params]\n"])
def test_an_empty_params_file_is_an_error(capsys, tmp_path, text):
    """Before: an empty file silently meant the paper's table."""
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    with pytest.raises(PendulabError, match=r"rig.toml: no parameters given \(an empty file "
                                            r"or \[params\] table\); allowed a \[params\]"):
        Params.from_toml(rig)
    for argv in (["params", "show", "--file", str(rig)], ["lqr", "--params", str(rig),
                                                         "--out", str(tmp_path / "k.json")]):
        code, _, err = run(capsys, *argv)
        assert code == 2 and one_line(err) and "no parameters given" in err


# -- sizes before allocating -------------------------------------------------------------
def test_simulate_bounds_duration_and_steps_before_allocating(monkeypatch):
    """Before: `simulate --duration 1e9` was JAX RESOURCE_EXHAUSTED (3.2 TB)."""
    with pytest.raises(PendulabError, match=r"^simulate: duration = 1e\+09 is out of range: "
                                            r"allowed \(0, 1e\+06\] s$"):
        simulate("lab", pl.zero(), Z0, 1e9)
    with pytest.raises(PendulabError, match=r"^simulate: duration = 100000 is out of range: "
                                            r"allowed \(0, 10000\] s: at most 1e\+08 plant "
                                            r"steps of h = 0.0001 s$"):
        simulate("lab", pl.zero(), Z0, 1e5, h=1e-4)
    # 1e300 / 1e-300 is inf: an OverflowError from round() before
    with pytest.raises(PendulabError, match=r"^simulate: duration = 1 is out of range"):
        simulate("lab", pl.zero(), Z0, 1.0, h=1e-300)
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(10**6))
    with pytest.raises(PendulabError, match=r"^simulate: duration = 100 needs about 4.8 MB "
                                            r"of memory, this machine has 1 MB free: lower "
                                            r"duration"):
        simulate("lab", pl.zero(), np.zeros((4, 4)), 100.0)
    assert simulate("lab", pl.zero(), Z0, 0.5).z.shape == (51, 4)   # small runs still fit


def test_the_simulate_command_refuses_huge_runs_in_one_line(capsys, tmp_path, monkeypatch):
    out = tmp_path / "t.csv"
    code, _, err = run(capsys, "simulate", "--duration", "1e9", "--out", str(out))
    assert code == 2 and one_line(err)
    assert "simulate: --duration = 1e+09 is out of range: allowed (0, 1e+06] s" in err
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(10**7))
    code, _, err = run(capsys, "simulate", "--duration", "1000", "--out", str(out))
    assert code == 2 and one_line(err)
    assert "simulate: --duration = 1000 needs about 52 MB of memory, this machine has 10 MB " \
           "free: lower --duration or raise --h" in err
    assert not out.exists()


def test_rollout_bounds_steps_and_chunks_before_allocating(monkeypatch):
    """Before: `chunk_size=10**12` padded the batch to 10**12 trajectories (MemoryError)."""
    with pytest.raises(PendulabError, match=rf"^rollout: chunk_size = 1000000000000 is out "
                                            rf"of range: allowed an integer in \[1, "
                                            rf"{MAX_CHUNK_SIZE}\]$"):
        rollout("lab", pl.zero(), Z0, 5, chunk_size=10**12)
    with pytest.raises(PendulabError, match=r"^rollout: n_steps = 1000000000 is out of "
                                            r"range: allowed an integer in \[1, 100000000\]"):
        rollout("lab", pl.zero(), Z0, 10**9, substeps=10)
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(10**6))
    with pytest.raises(PendulabError, match=r"^rollout: chunk_size = 1000000 needs about "
                                            r".* of memory, this machine has 1 MB free: lower "
                                            r"chunk_size"):
        rollout("lab", pl.zero(), Z0, 5, chunk_size=10**6)


def test_the_lab_bounds_plant_steps_and_refuses_what_does_not_fit(capsys, tmp_path,
                                                                  monkeypatch):
    """Before: the lab took 3600 s at any h (a run of 3.6e9 plant steps at h = 1e-6)."""
    fine = preset("ideal").replace(plant={"h": 1e-5}, loop={"rate": 100.0})
    with pytest.raises(PendulabError, match=r"^LabConfig \[protocol\]: duration = 3600 is "
                                            r"out of range: allowed \(0, 1000\] s: at most "
                                            r"1e\+08 plant steps of \[plant\] h = 1e-05 s$"):
        fine.replace(protocol={"duration": 3600.0})
    cfg = preset("ideal").replace(protocol={"duration": 3600.0, "runs": 10_000})
    monkeypatch.setenv("PENDULAB_MEMORY_BYTES", str(10**9))
    with pytest.raises(PendulabError, match=r"^lab: --duration = 3600 needs about 700 GB of "
                                            r"memory, this machine has 1 GB free: lower "
                                            r"--duration or --runs"):
        check_resources(cfg, 1)
    check_resources(preset("ideal"), 2)              # the preset's five 40 s runs fit
    out = tmp_path / "lab"
    code, _, err = run(capsys, "lab", "--policy", "zero", "--preset", "ideal", "--duration",
                       "3600", "--runs", "10000", "--no-plots", "--out", str(out))
    assert code == 2 and one_line(err) and "lab: --duration = 3600 needs about" in err
    assert not out.exists()
    # the API checks too, before the first run
    from pendulab.virtual_lab.lab import run_lab, run_protocol
    with pytest.raises(PendulabError, match=r"^run_lab: duration = 3600 needs about"):
        run_lab(zero(), cfg)
    with pytest.raises(PendulabError, match=r"^run_protocol: duration = 3600 needs about"):
        run_protocol({"a": zero(), "b": zero()}, cfg)


def test_wrong_type_api_arguments_are_one_line(tmp_path):
    """Issue 26, item 14: each of these raised a raw AttributeError, TypeError or
    ValueError; the class (an argument of the wrong kind at a public entry) is checked."""
    from pendulab.rig import load_rig, open_backend, run_rig
    from pendulab.robustness.atlas import run_atlas
    from pendulab.robustness.loop import continuous_loop
    from pendulab.runlog import RunLog, read_log, write_log
    from pendulab.sysid.run import identify

    t = np.arange(5) * 0.01
    log = RunLog(t, np.zeros(5), np.zeros(5), np.zeros(5), meta={"rate_hz": 100.0})
    backend = open_backend("virtual:quanser-ip02", load_rig(), duration=1.0)
    cases = [
        (lambda: identify(["x"]), r"^identify: logs\[0\] = 'str' is out of range"),
        (lambda: identify(log), r"^identify: logs: expected a list of RunLogs"),
        (lambda: identify([log], validation="x"), r"^identify: validation: expected a list"),
        (lambda: read_log(123), r"^read_log: path: expected a file name, got int"),
        (lambda: write_log(str(tmp_path / "a.csv"), log), r"^write_log: log: expected a RunLog"),
        (lambda: run_rig("x", backend, load_rig(), tmp_path / "r", duration=1.0),
         r"^rig: policy: expected a Policy or a callable"),
        (lambda: run_atlas({"a": "x"}), r"^atlas: controllers\['a'\] = 'str' is out of range"),
        (lambda: continuous_loop("lab", None, np.zeros(3)),
         r"^continuous_loop: K.shape = \(3,\) is out of range"),
        (lambda: pl.linearize("lab", z_eq=dict), r"^linearize: z_eq, V_eq = 'type, float' is "),
    ]
    for call, match in cases:
        with pytest.raises(PendulabError, match=match):
            call()
