"""Controllers and the pendulab.policy/1 file format."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab as pl
from pendulab.controllers import Policy, load_controller, random_mlp, relu, saturate


def paper_net(seed=0):
    return random_mlp(jax.random.PRNGKey(seed), (4, 36, 10, 1))


def test_mlp_matches_eq_control_implemented():
    """V = 10 (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))), clipped to +/-10 V."""
    pol = paper_net()
    (W1, W2, Wm), (b1, b2, bm) = pol.weights, pol.biases
    rng = np.random.default_rng(0)
    for z in rng.uniform(-1, 1, (50, 4)):
        v = 10 * (bm + Wm @ np.maximum(0, b2 + W2 @ np.maximum(0, b1 + W1 @ z)))[0]
        assert pol.scalar(z) == pytest.approx(np.clip(v, -10, 10), rel=1e-12, abs=1e-12)
        assert float(pol(jnp.asarray(z))) == pytest.approx(np.clip(v, -10, 10), rel=1e-12)


def test_pytorch_default_init_bounds():
    pol = paper_net(3)
    for W, b in zip(pol.weights, pol.biases, strict=True):
        bound = 1 / np.sqrt(W.shape[1])
        assert np.abs(W).max() <= bound and np.abs(b).max() <= bound
        assert np.abs(W).max() > 0.8 * bound  # actually uses the range
    assert pol.layer_sizes == (4, 36, 10, 1)


def test_linear_zero_constant():
    K = np.array([-40.0, -45.0, 180.0, 25.0])
    z = np.array([0.01, -0.02, 0.03, 0.1])
    assert pl.linear(K).scalar(z) == pytest.approx(float(np.clip(-K @ z, -10, 10)))
    assert pl.zero().scalar(z) == 0.0
    assert pl.constant(3.5).scalar(z) == 3.5
    assert pl.constant(50.0).scalar(z) == 10.0  # clipped at the policy's limit


def test_batched_controllers_broadcast():
    pols = [paper_net(s) for s in range(3)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *pols)
    z = jnp.array([[0.01, 0.0, 0.05, 0.0]] * 3)
    np.testing.assert_allclose(batch(z), [p(z[0]) for p in pols], rtol=1e-12)


def test_relu_and_saturation_are_exact_under_complex_step():
    h = 1e-30
    for v in (-0.3, 0.4):
        d = jnp.imag(relu(jnp.asarray(v) + 1j * h)) / h
        assert float(d) == (1.0 if v > 0 else 0.0)
    for v, expected in ((12.0, 0.0), (-12.0, 0.0), (3.0, 1.0)):
        d = jnp.imag(saturate(jnp.asarray(v) + 1j * h, 10.0)) / h
        assert float(d) == expected
        assert float(jnp.real(saturate(jnp.asarray(v) + 0j, 10.0))) == float(np.clip(v, -10, 10))


def test_policy_file_roundtrip(tmp_path):
    pol = paper_net()
    pol.metadata["note"] = "test"
    path = tmp_path / "p.json"
    pol.save(path)
    data = json.loads(path.read_text())
    assert data["format"] == "pendulab.policy/1"
    assert data["state_order"] == ["x", "x_dot", "alpha", "alpha_dot"]
    assert [layer["activation"] for layer in data["layers"]] == ["relu", "relu", "none"]
    back = Policy.load(path)
    z = np.array([0.02, 0.1, -0.05, 0.3])
    assert back.scalar(z) == pol.scalar(z)
    assert back.metadata["note"] == "test"
    assert load_controller(path).scalar(z) == pol.scalar(z)


def good_dict():
    return pl.linear([1.0, 2.0, 3.0, 4.0]).to_dict()


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(format="other/1"),
     "bad.json: format = 'other/1' is out of range: allowed 'pendulab.policy/1'"),
    (lambda d: d.update(layers=[]), r"layers = \[\] is out of range: allowed a non-empty list"),
    (lambda d: d["layers"][0].update(weight=[[1.0, 2.0]]),
     r"layers\[0\]\.weight shape = \(1, 2\) is out of range: allowed \(out, 4\)"),
    (lambda d: d["layers"][0].update(bias=[1.0, 2.0]),
     r"layers\[0\]\.bias shape = \(2,\) is out of range: allowed \(1,\)"),
    (lambda d: d["layers"][0].update(activation="tanh"),
     r"layers\[0\].activation = 'tanh' is out of range: allowed one of relu, none"),
    (lambda d: d["layers"][0].update(weight=[[1.0, float("nan"), 0.0, 0.0]]),
     r"layers\[0\]\.weight\[0\]\[1\] = nan is out of range: allowed a finite real number"),
    (lambda d: d["layers"][0].pop("bias"),
     r"layers\[0\]: missing key bias: required weight, bias, activation"),
    (lambda d: d.update(output_scale=-1), r"bad.json: output_scale = -1 is out of range: "
                                           r"allowed \(0, inf\)"),
    (lambda d: d.update(voltage_limit="10"), r"voltage_limit = '10' is out of range: "
                                              r"allowed \(0, inf\) V"),
    (lambda d: d.update(state_order=["alpha", "x", "x_dot", "alpha_dot"]),
     r"state_order = \['alpha', 'x', 'x_dot', 'alpha_dot'\] is out of range"),
    (lambda d: d["layers"][0].update(weight=[[1.0] * 4] * 2, bias=[0.0, 0.0]),
     r"outputs of the last layer = 2 is out of range: allowed 1 \(the voltage\)"),
])
def test_malformed_policy_files_give_one_line_errors(tmp_path, mutate, message):
    d = good_dict()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(pl.PendulabError, match=message) as info:
        Policy.load(path)
    assert "\n" not in str(info.value) and "bad.json" in str(info.value)


def test_unreadable_policy_files(tmp_path):
    with pytest.raises(pl.PendulabError, match="not found"):
        Policy.load(tmp_path / "none.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(pl.PendulabError, match="invalid JSON"):
        Policy.load(tmp_path / "x.json")
    with pytest.raises(pl.PendulabError, match=r"controller 'constant:abc': constant:<volts> = "
                                               r"'abc' is out of range: allowed 1 "):
        load_controller("constant:abc")


def test_diverged_policy_is_never_written(tmp_path):
    with pytest.raises(pl.PendulabError, match=r"^linear: K\[1\] = nan is out of range"):
        pl.linear([1.0, float("nan"), 0.0, 0.0])
    pol = pl.linear([1.0, 2.0, 0.0, 0.0])
    pol.weights = (np.array([[1.0, np.nan, 0.0, 0.0]]),)  # as a diverged update leaves it
    with pytest.raises(pl.PendulabError, match=r"weights\[0\]\[0\]\[1\] = nan is out of "
                                               r"range: allowed a finite real number; not "
                                               r"written$"):
        pol.save(tmp_path / "p.json")
    assert not (tmp_path / "p.json").exists()


def test_linear_as_mlp_computes_the_linear_law():
    from pendulab.controllers import linear_as_mlp

    K = np.array([-41.8, -42.7, 174.8, 20.7])
    net = linear_as_mlp(K, seed=1, noise=0.0)
    assert net.layer_sizes == (4, 36, 10, 1)
    rng = np.random.default_rng(0)
    for z in rng.uniform(-0.05, 0.05, (20, 4)):
        assert net.scalar(z) == pytest.approx(float(np.clip(-K @ z, -10, 10)), abs=1e-12)
    noisy = linear_as_mlp(K, seed=1)
    z = np.array([0.01, 0.0, 0.02, 0.0])
    assert noisy.scalar(z) != net.scalar(z)
    assert noisy.scalar(z) == pytest.approx(net.scalar(z), abs=0.05)
    with pytest.raises(pl.PendulabError, match=">= 2 units"):
        linear_as_mlp(K, hidden=(36, 1))


def test_metadata_does_not_split_the_compilation_cache():
    import jax

    calls = []

    @jax.jit
    def f(pol, z):
        calls.append(1)  # runs only when tracing
        return pol(z)

    a, b = pl.linear([1.0, 2.0, 3.0, 4.0]), pl.linear([1.0, 2.0, 3.0, 4.0])
    b.metadata["name"] = "other"
    f(a, jnp.zeros(4))
    f(b, jnp.zeros(4))
    assert len(calls) == 1
    out = jax.tree.map(lambda x: x, b)  # metadata survives transformations
    assert out.metadata["name"] == "other"


def test_coulomb_compensation_is_its_formula_at_every_state(tmp_path):
    """-K z + V_c clip(x_dot / v0, -1, 1), saturated: near the origin, across the
    compensation's kinks and far beyond the hidden units' span (|K z| > 100 V); the same
    after a round trip through the file."""
    from pendulab.lqr import SPAN, coulomb_compensated

    K = np.array([-41.8, -47.9, 190.4, 28.5])
    pol = coulomb_compensated(K, 1.2, 0.05, metadata={"Q": [1, 2, 3, 4]})
    rng = np.random.default_rng(3)
    z = rng.normal(size=(4000, 4)) * [0.05, 0.1, 0.02, 0.3]
    z[:500] *= 300.0                                  # |K z| past SPAN
    z[500:600, 1] = rng.choice([-0.05, 0.05], 100)    # on the kinks
    assert np.abs(z[:500] @ K).max() > SPAN
    want = np.clip(-z @ K + 1.2 * np.clip(z[:, 1] / 0.05, -1, 1), -10, 10)
    assert np.abs(np.asarray(pol(z)) - want).max() < 1e-11
    assert np.abs(np.asarray(pol(z, np)) - want).max() < 1e-11
    pol.save(tmp_path / "c.json")
    back = pl.Policy.load(tmp_path / "c.json")
    assert np.abs(np.asarray(back(z)) - want).max() < 1e-11
    assert back.metadata["compensation"] == {"volts": 1.2, "velocity": 0.05}
    assert back.metadata["Q"] == [1, 2, 3, 4]


def test_the_linear_part_of_a_compensated_policy_is_its_lqr():
    from pendulab.lqr import coulomb_compensated, linear_part

    K = np.array([-41.8, -47.9, 190.4, 28.5])
    pol = coulomb_compensated(K, 0.8, 0.05)
    plain = linear_part(pol)
    assert len(plain.weights) == 1 and "compensation" not in plain.metadata
    z = np.array([0.01, 0.2, -0.01, 0.1])
    assert plain.scalar(z) == pytest.approx(float(-K @ z))
    # at rest the compensation is a velocity gain V_c / v0 beside the LQR's
    e = 1e-6
    slope = (pol.scalar([0, e, 0, 0]) - pol.scalar([0, -e, 0, 0])) / (2 * e)
    assert slope == pytest.approx(-K[1] + 0.8 / 0.05, rel=1e-9)
    lin = pl.linear(K)
    assert linear_part(lin) is lin


@pytest.mark.parametrize(("args", "text"), [
    ((np.zeros(3), 1.0, 0.05), "K shape = (3,) is out of range"),
    ((np.zeros(4), -0.1, 0.05), "volts = -0.1 is out of range: allowed [0, 10] V"),
    ((np.zeros(4), 1.0, 0.0), "velocity = 0 is out of range: allowed (0, 10] m/s"),
    ((np.array([0, np.nan, 0, 0]), 1.0, 0.05), "K[1] = nan is out of range"),
])
def test_a_bad_compensation_is_one_line(args, text):
    from pendulab.lqr import coulomb_compensated

    with pytest.raises(pl.PendulabError) as err:
        coulomb_compensated(*args)
    assert text in str(err.value) and "\n" not in str(err.value)
