"""pendulab.batch: the batched closed-loop simulator and its reducers.

What is checked: agreement with pendulab.simulation (float64, to 1e-12) for batched
parameters and batched controllers; the reducer's view of every plant step; independence
of chunk size and device count (bitwise); the vectorizable sin/cos; input errors. (The
paper's region-of-attraction criteria, a reducer, are checked in tests/test_roa.py.)
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab  # noqa: F401  (enables float64)
from pendulab import batch, lqr
from pendulab._internal.vecmath import sincos as sincos_fn
from pendulab.batch import FunctionReducer, rollout
from pendulab.controllers import Policy, linear, linear_as_mlp, mlp
from pendulab.errors import PendulabError
from pendulab.params import Params
from pendulab.roa.criteria import ROACriteria
from pendulab.simulation import simulate

#: A neighbourhood of the origin where the LQR net succeeds about half the time.
BOX_NEAR = np.array([0.2, 1.0, 0.2, 1.0])


def lqr_network(seed: int = 0) -> Policy:
    """The paper's 4-36-10-1 ReLU shape computing the lab LQR, plus small random units:
    a seeded network that really stabilises (random weights stabilise nothing)."""
    return linear_as_mlp(lqr.design("lab").metadata["K"], seed=seed)


@pytest.fixture(scope="module")
def net() -> Policy:
    return lqr_network()


def uniform_box(n: int, box: np.ndarray, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-box, box, (n, 4))


def random_params(n: int, seed: int) -> Params:
    """n parameter sets: masses, damping and motor constant perturbed by up to 20 %."""
    rng = np.random.default_rng(seed)
    p = Params()
    return p.replace(**{name: getattr(p, name) * rng.uniform(0.8, 1.2, n)
                        for name in ("m_c", "m_p", "l_p", "B_c", "B_p", "K_m")})


# -- vectorizable sin/cos ------------------------------------------------------------------
def test_vector_trig_matches_libm():
    sincos = jax.jit(sincos_fn)
    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-1e5, 1e5, 200_001), rng.uniform(-20, 20, 50_000),
                        np.arange(-64, 65) * np.pi / 4])
    s, c = (np.asarray(a) for a in sincos(jnp.asarray(x)))
    assert s.dtype == np.float64
    eps = np.spacing(1.0)
    assert np.max(np.abs(s - np.sin(x))) <= 1.5 * eps
    assert np.max(np.abs(c - np.cos(x))) <= 1.5 * eps
    x32 = x[np.abs(x) <= 8192].astype(np.float32)
    s32, c32 = (np.asarray(a) for a in sincos(jnp.asarray(x32)))
    assert s32.dtype == np.float32
    eps32 = float(np.spacing(np.float32(1)))
    assert np.max(np.abs(s32 - np.sin(x32.astype(float)))) <= 1.5 * eps32
    assert np.max(np.abs(c32 - np.cos(x32.astype(float)))) <= 1.5 * eps32
    bad = np.asarray(sincos(jnp.array([np.nan, np.inf, -np.inf])))
    assert np.all(np.isnan(bad))
    assert batch.vector_math.sqrt is jnp.sqrt  # everything else is jax.numpy


# -- agreement with pendulab.simulation ------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("integrator,substeps,vector_trig", [
    ("semi-implicit-euler", 1, True),
    ("rk4", 2, True),
    ("semi-implicit-euler", 1, False),
])
def test_matches_simulate_float64(net, integrator, substeps, vector_trig):
    n, duration, h = 40, 2.0, 0.01
    z0 = uniform_box(n, np.array([0.05, 0.3, 0.05, 0.3]), seed=1)
    p = random_params(n, seed=2)
    tr = simulate("lab", net, z0, duration, p, h=h, control_period=h * substeps,
                  integrator=integrator)
    res = rollout("lab", net, z0, round(duration / (h * substeps)), p, h=h,
                  substeps=substeps, integrator=integrator, dtype=jnp.float64,
                  vector_trig=vector_trig)
    assert res.z.shape == (n, 4) and res.z.dtype == np.float64
    np.testing.assert_allclose(res.z, tr.z[:, -1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.V, tr.V[:, -1], rtol=1e-12, atol=1e-11)
    assert np.ptp(tr.z[:, -1, 0]) > 1e-3  # the batch really differs


@pytest.mark.slow
def test_batched_controllers_match_simulate(net):
    """One network per trajectory (weights with leading axis N)."""
    n = 24
    rng = np.random.default_rng(3)
    weights = [np.asarray(W) * rng.uniform(0.9, 1.1, (n, *np.shape(W))) for W in net.weights]
    biases = [np.asarray(b) + 0.01 * rng.uniform(-1, 1, (n, *np.shape(b)))
              for b in net.biases]
    biases[-1] = np.asarray(net.biases[-1])  # layers may mix batched and shared arrays
    nets = mlp(weights, biases)
    z0 = uniform_box(n, np.array([0.05, 0.3, 0.05, 0.3]), seed=4)
    tr = simulate("lab", nets, z0, 1.5)
    res = rollout("lab", nets, z0, 150, dtype=jnp.float64)
    np.testing.assert_allclose(res.z, tr.z[:, -1], rtol=1e-12, atol=1e-12)
    # and the batch is not secretly one network:
    one = rollout("lab", net, z0, 150, dtype=jnp.float64)
    assert np.max(np.abs(one.z - res.z)) > 1e-6


def test_one_state_many_parameter_sets():
    """z0 of shape (4,) is shared by N parameter sets (a sensitivity sweep)."""
    p = random_params(30, seed=11)
    pol = lqr.design("lab")
    z0 = np.array([0.05, 0.0, 0.1, 0.0])
    tr = simulate("lab", pol, z0, 1.0, p)
    res = rollout("lab", pol, z0, 100, p)
    assert res.z.shape == (30, 4)
    np.testing.assert_allclose(res.z, tr.z[:, -1], rtol=1e-12, atol=1e-13)
    assert np.ptp(res.z[:, 2]) > 1e-6


def _linear_feedback(z):  # a plain callable controller, module-level (hashable, stable)
    K = np.array([41.8, 47.9, -190.4, -28.5])
    return -(z @ K)


def test_callable_controller_equals_policy():
    z0 = uniform_box(50, np.array([0.05, 0.3, 0.05, 0.3]), seed=5)
    pol = linear([41.8, 47.9, -190.4, -28.5])
    a = rollout("lab", _linear_feedback, z0, 200, dtype=jnp.float64)
    b = rollout("lab", pol, z0, 200, dtype=jnp.float64)
    np.testing.assert_allclose(a.z, b.z, rtol=1e-12, atol=1e-13)


# -- reducers -------------------------------------------------------------------------------
def _acc_init(z0):
    zero = jnp.zeros_like(z0[0])
    return jnp.abs(z0[0]), zero, zero, jnp.zeros(z0[0].shape, jnp.int32)


def _acc_update(carry, step, z, V):
    max_x, sum_v, weighted, count = carry
    return (jnp.maximum(max_x, jnp.abs(z[0])), sum_v + V, weighted + step * z[2], count + 1)


def _acc_finalize(carry):
    return dict(zip(("max_abs_x", "sum_V", "step_weighted_alpha", "count"), carry,
                    strict=True))


ACCUMULATE = FunctionReducer(_acc_init, _acc_update, _acc_finalize)


def test_reducer_sees_every_plant_step(net):
    n, h, substeps, periods = 30, 0.01, 2, 60
    z0 = uniform_box(n, np.array([0.1, 0.5, 0.1, 0.5]), seed=6)
    tr = simulate("lab", net, z0, periods * substeps * h, h=h, control_period=substeps * h)
    res = rollout("lab", net, z0, periods, h=h, substeps=substeps, reducer=ACCUMULATE)
    r = res.reduced
    steps = np.arange(1, periods * substeps + 1)
    assert np.all(r["count"] == periods * substeps)
    as_tuple = rollout("lab", net, z0, periods, h=h, substeps=substeps,
                       reducer=(_acc_init, _acc_update, _acc_finalize)).reduced
    np.testing.assert_array_equal(as_tuple["sum_V"], r["sum_V"])
    np.testing.assert_allclose(r["max_abs_x"], np.abs(tr.z[:, :, 0]).max(axis=1), rtol=1e-12)
    # V held during plant step j (ending at t_j) is simulate's V[j - 1]
    np.testing.assert_allclose(r["sum_V"], tr.V[:, :-1].sum(axis=1), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(r["step_weighted_alpha"], (tr.z[:, 1:, 2] * steps).sum(axis=1),
                               rtol=1e-10, atol=1e-10)


# -- chunks and devices ---------------------------------------------------------------------
_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import jax.numpy as jnp
    import pendulab
    from pendulab import batch
    assert batch.configure_cpu_devices(2) == 2
    import jax
    assert len(jax.devices()) == 2
    from pendulab.controllers import Policy
    from pendulab.params import Params
    from pendulab.roa.criteria import ROACriteria
    d = np.load(sys.argv[1])
    pol = Policy.load(sys.argv[2])
    p = Params(**{k[2:]: d[k] for k in d.files if k.startswith("p_")})
    out = {}
    for dt in ("float32", "float64"):
        for cs in (None,):
            r = batch.rollout("lab", pol, d["z0"], int(d["n_steps"]), p, dtype=dt,
                              chunk_size=cs, reducer=ROACriteria(int(d["n_steps"]), 50))
            out[f"{dt}_{cs}_z"] = r.z
            out[f"{dt}_{cs}_ok"] = r.reduced["success"]
    np.savez(sys.argv[3], **out)
    print(json.dumps({"devices": len(jax.devices())}))
""")


@pytest.mark.slow
def test_result_independent_of_chunks_and_devices(net, tmp_path):
    n, n_steps = 1001, 200
    z0 = uniform_box(n, BOX_NEAR, seed=8)
    p = random_params(n, seed=9)
    crit = ROACriteria(n_steps, 50)
    ref = {}
    for dt, sizes in (("float32", (None, 128, 333)), ("float64", (None,))):
        runs = [rollout("lab", net, z0, n_steps, p, dtype=dt, chunk_size=cs, reducer=crit,
                        devices=1) for cs in sizes]
        for r in runs[1:]:
            np.testing.assert_array_equal(r.z, runs[0].z)
            np.testing.assert_array_equal(r.V, runs[0].V)
            for key in r.reduced:
                np.testing.assert_array_equal(r.reduced[key], runs[0].reduced[key])
        ref[dt] = runs[0]
    ok = ref["float64"].reduced["success"]
    assert 0.1 < ok.mean() < 0.9
    # two CPU devices need a fresh process (XLA fixes its device count at start-up)
    net.save(tmp_path / "net.json")
    np.savez(tmp_path / "in.npz", z0=z0, n_steps=n_steps,
             **{f"p_{k}": v for k, v in p.as_dict().items()})
    proc = subprocess.run([sys.executable, "-c", _DEVICE_SCRIPT, str(tmp_path / "in.npz"),
                           str(tmp_path / "net.json"), str(tmp_path / "out.npz")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"devices": 2}
    out = np.load(tmp_path / "out.npz")
    for dt in ("float32", "float64"):
        np.testing.assert_array_equal(out[f"{dt}_None_z"], ref[dt].z)
        np.testing.assert_array_equal(out[f"{dt}_None_ok"], ref[dt].reduced["success"])


# -- configuration and errors ---------------------------------------------------------------
def test_configure_cpu_devices_after_start():
    jnp.zeros(1).block_until_ready()  # the backend is running now
    have = len(jax.devices("cpu"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert batch.configure_cpu_devices(have) == have
    with pytest.warns(UserWarning, match="already started"):
        assert batch.configure_cpu_devices(have + 1) == have
    with pytest.raises(PendulabError, match="integer >= 1"):
        batch.configure_cpu_devices(0)


class _Unhashable:
    """A controller and a reducer, but not hashable (so not a static kernel argument)."""

    __hash__ = None  # type: ignore[assignment]

    def __call__(self, z):
        return z[:, 0]

    def init(self, z0):
        return ()

    def update(self, carry, step, z, V):
        return carry

    def finalize(self, carry):
        return carry


def _unchecked(weights, biases):
    """A one-layer Policy rebuilt the way JAX rebuilds one (no validation), for
    rollout's own shape checks behind the constructor's."""
    like = Policy([np.ones((1, 4))], [np.zeros(1)], ["none"])
    return jax.tree.unflatten(jax.tree.structure(like), [weights, biases])


@pytest.mark.parametrize("kwargs,match", [
    ({"z0": np.zeros((5, 3))}, "shape"),
    ({"z0": np.full((2, 4), np.nan)}, "finite"),
    ({"n_steps": 0}, r"rollout: n_steps = 0 is out of range: allowed an integer in \[1, "),
    ({"h": -0.01}, r"rollout: h = -0.01 is out of range: allowed \(0, inf\) s"),
    ({"substeps": 1.5}, "rollout: substeps = 1.5 is out of range"),
    ({"voltage_limit": float("inf")}, "rollout: voltage_limit = inf is out of range"),
    ({"dtype": np.int32}, "rollout: dtype = int32 is out of range: allowed one of float32"),
    ({"dtype": "nonsense"}, "rollout: dtype = 'nonsense' is out of range"),
    ({"chunk_size": 0}, r"rollout: chunk_size = 0 is out of range: allowed an integer in \[1, "),
    ({"params": Params(m_c=np.ones(7))}, "z0 has 4 rows"),
    ({"params": Params(m_c=np.ones((4, 2)))},
     r"rollout: params.m_c shape = \(4, 2\) is out of range: allowed \(\) or \(4,\)"),
    ({"params": [1.0]}, "rollout: params: expected a pendulab Params, a mapping"),
    ({"params": {"m_c": 1e9}}, r"rollout: m_c = 1e\+09 is out of range: allowed \[0.00094, 940\]"),
    ({"params": Params(m_c=1 + 1e-3j)}, "complex"),
    ({"integrator": "euler"}, "integrator = 'euler' is out of range"),
    ({"model": "nope"}, "model = 'nope' is out of range"),
    ({"reducer": ROACriteria(99, 10)}, "expects 99 plant steps"),
    ({"reducer": object()}, "init, update and finalize"),
    ({"reducer": _Unhashable()}, "reducer must be hashable"),
    ({"controller": 3.0}, "rollout: controller: expected a Policy or a JAX-traceable"),
    ({"controller": _Unhashable()}, "a callable controller must be hashable"),
    ({"controller": Policy([np.ones((5, 1, 4))], [np.zeros((5, 1))], ["none"])},
     "z0 has 4 rows"),
    ({"controller": _unchecked(np.ones((1, 4)), np.zeros((4, 3)))},
     "controller layer 0"),
    ({"devices": 99}, r"rollout: devices = 99 is out of range: allowed an integer in \[1, "),
    ({"devices": 0.5}, "rollout: devices = 0.5 is out of range"),
    ({"vector_trig": 1}, "rollout: vector_trig = 1 is out of range: allowed true or false"),
])
def test_rollout_rejects_bad_input(kwargs, match):
    args = {"model": "lab", "controller": linear([1.0, 1.0, -10.0, -1.0]),
            "z0": np.zeros((4, 4)), "n_steps": 10}
    args.update(kwargs)
    with pytest.raises(PendulabError, match=match):
        rollout(args.pop("model"), args.pop("controller"), args.pop("z0"),
                args.pop("n_steps"), **args)
