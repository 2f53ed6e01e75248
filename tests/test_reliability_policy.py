"""Fault injection for policy files, the torch extra's messages and the Gymnasium env.

One strict schema reads files (``Policy.load``) and checks policies built in Python
(``Policy(...)``, ``mlp``, ``linear``, ...): unknown or missing keys, non-numbers, bad
shapes and non-finite numbers are one line naming the field; a damaged file (truncated,
bit-flipped, empty, binary, oversized, nested without end) is one line, never a
traceback; and ``save()`` never writes a file that ``load()`` rejects.
"""

from __future__ import annotations

import json
import sys
import warnings

import gymnasium as gym
import jax
import numpy as np
import pytest

from pendulab import controllers as C
from pendulab.cli import main
from pendulab.errors import PendulabError

ALLOWED = ("allowed format, state_order, features, output_scale, voltage_limit, layers, "
           "metadata")


def lqr_file() -> dict:
    """A file exactly as pendulab has written LQR controllers since its first version."""
    return {"format": "pendulab.policy/1", "state_order": ["x", "x_dot", "alpha", "alpha_dot"],
            "output_scale": 1.0, "voltage_limit": 10.0,
            "layers": [{"weight": [[41.8, 47.9, -190.4, -28.5]], "bias": [0.0],
                        "activation": "none"}],
            "metadata": {"kind": "lqr", "model": "lab", "K": [-41.8, -47.9, 190.4, 28.5]}}


def net_file() -> dict:
    """A 4-3-2-1 ReLU network file."""
    return C.mlp([np.full((3, 4), 0.1), np.full((2, 3), 0.2), np.full((1, 2), 0.3)],
                 [np.zeros(3), np.zeros(2), np.zeros(1)]).to_dict()


def load_dict(tmp_path, data, name="p.json") -> C.Policy:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return C.Policy.load(path)


def one_line(info) -> str:
    text = str(info.value)
    assert "\n" not in text
    return text


# -- the schema, on files ------------------------------------------------------------------
def test_files_pendulab_wrote_still_load(tmp_path):
    pol = load_dict(tmp_path, lqr_file())
    assert pol.output_scale == 1.0 and pol.metadata["kind"] == "lqr"
    assert load_dict(tmp_path, net_file()).layer_sizes == (4, 3, 2, 1)
    old = lqr_file()
    del old["metadata"]  # the one optional key
    assert load_dict(tmp_path, old).metadata == {}
    ints = lqr_file()
    ints["layers"][0]["weight"] = [[40, 45, -180, -25]]  # integers are real numbers
    assert load_dict(tmp_path, ints).scalar([0.0, 0.0, 0.01, 0.0]) == pytest.approx(-1.8)


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(output_scal=10.0),
     f"unknown key output_scal: {ALLOWED}$"),
    (lambda d: d.update(gain=1, note="x"), f"unknown keys gain, note: {ALLOWED}$"),
    (lambda d: d["layers"][0].update(wieght=[[1, 2, 3, 4]]),
     r"layers\[0\]: unknown key wieght: allowed weight, bias, activation$"),
])
def test_unknown_and_misspelt_keys_name_the_allowed_keys(tmp_path, mutate, message):
    d = lqr_file()
    mutate(d)
    with pytest.raises(PendulabError, match=message) as info:
        load_dict(tmp_path, d)
    assert one_line(info).startswith(f"policy file {tmp_path / 'p.json'}: ")


@pytest.mark.parametrize("key", ["output_scale", "voltage_limit", "state_order", "layers"])
def test_every_key_but_metadata_is_required(tmp_path, key):
    # a missing output_scale ran at 10x the gain of an LQR file; now it is refused
    d = lqr_file()
    del d[key]
    with pytest.raises(PendulabError, match=rf": missing key {key}: required format, "
                                            r"state_order, output_scale, voltage_limit, "
                                            r"layers$"):
        load_dict(tmp_path, d)


@pytest.mark.parametrize("key", ["weight", "bias", "activation"])
def test_every_layer_key_is_required(tmp_path, key):
    # a missing activation ran as linear; now it is refused
    d = net_file()
    del d["layers"][1][key]
    with pytest.raises(PendulabError, match=rf"layers\[1\]: missing key {key}: required "
                                            r"weight, bias, activation$"):
        load_dict(tmp_path, d)


@pytest.mark.parametrize("bad, shown", [
    ("1.5", "'1.5'"), (True, "True"), (None, "None"), ({"v": 1}, r"\{'v': 1\}"),
    ([1.0], r"\[1\.0\]"),
])
def test_weights_must_be_real_numbers_named_by_index(tmp_path, bad, shown):
    d = net_file()
    d["layers"][0]["weight"][2][1] = bad
    with pytest.raises(PendulabError, match=rf"layers\[0\]\.weight\[2\]\[1\] = {shown} is "
                                            r"out of range: allowed a finite real number$"):
        load_dict(tmp_path, d)
    d = net_file()
    d["layers"][2]["bias"][0] = bad
    with pytest.raises(PendulabError, match=r"layers\[2\]\.bias\[0\] = "):
        load_dict(tmp_path, d)


@pytest.mark.parametrize("text, field", [
    ('NaN', r"layers\[0\]\.weight\[0\]\[2\] = nan"),
    ('-Infinity', r"layers\[0\]\.weight\[0\]\[2\] = -inf"),
    ('1e400', r"layers\[0\]\.weight\[0\]\[2\] = inf"),  # overflows a double
    ('1' + '0' * 400, r"layers\[0\]\.weight\[0\]\[2\] = inf"),  # an integer as big
])
def test_every_number_is_finite(tmp_path, text, field):
    raw = json.dumps(lqr_file()).replace("-190.4", text)
    with pytest.raises(PendulabError, match=field + " is out of range: allowed a finite "):
        load_dict(tmp_path, raw)
    raw = json.dumps(lqr_file()).replace('"output_scale": 1.0', f'"output_scale": {text}')
    with pytest.raises(PendulabError, match="output_scale = "):
        load_dict(tmp_path, raw)


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["layers"][1].update(weight=[[0.0] * 4] * 2),  # 3 units in, 4 taken
     r"layers\[1\]\.weight shape = \(2, 4\) is out of range: allowed \(out, 3\)"),
    (lambda d: d["layers"][0].update(weight=[[0.0] * 5] * 3),
     r"layers\[0\]\.weight shape = \(3, 5\) is out of range: allowed \(out, 4\)"),
    (lambda d: d["layers"][2].update(weight=[[0.0] * 2] * 2, bias=[0.0, 0.0]),
     r"outputs of the last layer = 2 is out of range: allowed 1 \(the voltage\)"),
    (lambda d: d["layers"][1].update(bias=[0.0] * 3),
     r"layers\[1\]\.bias shape = \(3,\) is out of range: allowed \(2,\)"),
    (lambda d: d["layers"][0].update(weight=[[0.0] * 4, [0.0] * 3, [0.0] * 4]),
     r"layers\[0\]\.weight shape = 'ragged' is out of range"),
    (lambda d: d["layers"][0].update(weight=[[[0.0] * 4]] * 3),  # a batch is not a file
     r"layers\[0\]\.weight\[0\]\[0\] = \[0\.0, 0\.0, 0\.0, 0\.0\] is out of range"),
    (lambda d: d["layers"][0].update(weight=[], bias=[]), r"layers\[0\]\.weight shape = "),
    (lambda d: d["layers"][1].update(activation="Relu"),
     r"layers\[1\]\.activation = 'Relu' is out of range: allowed one of relu, none"),
    (lambda d: d.update(state_order="x,x_dot,alpha,alpha_dot"), "state_order = "),
    (lambda d: d.update(layers={}), "layers = "),
    (lambda d: d.update(metadata=[1, 2]), r"metadata = "),
])
def test_shapes_must_chain_from_4_inputs_to_1_output(tmp_path, mutate, message):
    d = net_file()
    mutate(d)
    with pytest.raises(PendulabError, match=message) as info:
        load_dict(tmp_path, d)
    one_line(info)


# -- damaged files -------------------------------------------------------------------------
def saved(tmp_path) -> bytes:
    path = tmp_path / "good.json"
    C.linear_as_mlp([-41.8, -47.9, 190.4, 28.5], hidden=(5, 3)).save(path)
    return path.read_bytes()


def test_truncated_files_are_one_line(tmp_path):
    data = saved(tmp_path)
    for n in [0, 1, *range(7, len(data), max(1, len(data) // 60))]:
        (tmp_path / "t.json").write_bytes(data[:n])
        with pytest.raises(PendulabError) as info:
            C.Policy.load(tmp_path / "t.json")
        assert one_line(info).startswith(f"policy file {tmp_path / 't.json'}: ")


def test_bit_flips_load_or_are_one_line(tmp_path):
    data = saved(tmp_path)
    rng = np.random.default_rng(0)
    refused = 0
    for pos, bit in zip(rng.integers(0, len(data), 300), rng.integers(0, 8, 300),
                        strict=True):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << bit
        (tmp_path / "f.json").write_bytes(bytes(flipped))
        try:
            C.Policy.load(tmp_path / "f.json")  # a digit flipped to a digit stays valid
        except PendulabError as err:
            assert "\n" not in str(err)
            refused += 1
    assert refused > 100


@pytest.mark.parametrize("content, message", [
    (b"\xff\xfe{\x00}\x00", r"not a text file \(byte 0 is not UTF-8\)"),  # was a traceback
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),  # was a RecursionError
    (b'{"format": 1' + b"0" * 5000 + b"}", "invalid JSON"),  # more digits than int() takes
    (b'{"format": "pendulab.policy/1", "format": "pendulab.policy/1"}',
     "key 'format' is given twice"),
    (b"null", "expected a JSON object"),
])
def test_damaged_content_is_one_line(tmp_path, content, message):
    (tmp_path / "d.json").write_bytes(content)
    with pytest.raises(PendulabError, match=message) as info:
        C.Policy.load(tmp_path / "d.json")
    one_line(info)


def test_an_oversized_file_is_refused_before_reading(tmp_path):
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(C.MAX_FILE_BYTES + 1)  # sparse: nothing is allocated on disk
    with pytest.raises(PendulabError, match=r"big.json: size = 50 MB is out of range: "
                                            r"allowed at most 50 MB"):
        C.Policy.load(big)
    with pytest.raises(PendulabError, match="is a folder, not a file"):
        C.Policy.load(tmp_path)  # a folder


def test_a_bad_file_is_one_line_on_the_command_line(capsys, tmp_path):
    d = lqr_file()
    del d["output_scale"]
    (tmp_path / "p.json").write_text(json.dumps(d))
    code = main(["simulate", "--controller", str(tmp_path / "p.json"),
                 "--out", str(tmp_path / "t.csv")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "missing key output_scale: required" in err


# -- the schema, on policies built in Python -----------------------------------------------
def test_policies_built_in_python_are_checked_the_same_way():
    W = [np.zeros((3, 4)), np.zeros((2, 3)), np.zeros((1, 2))]
    b = [np.zeros(3), np.zeros(2), np.zeros(1)]
    bad = [w.tolist() for w in W]
    bad[0][2][1] = "1.5"
    with pytest.raises(PendulabError, match=r"^Policy: weights\[0\]\[2\]\[1\] = '1\.5' is "
                                            r"out of range: allowed a finite real number$"):
        C.mlp(bad, b)
    bad[0][2][1] = True
    with pytest.raises(PendulabError, match=r"weights\[0\]\[2\]\[1\] = True"):
        C.Policy(bad, b, ["relu", "relu", "none"])
    nan = [w.copy() for w in W]
    nan[1][1, 2] = np.nan
    with pytest.raises(PendulabError, match=r"^Policy: weights\[1\]\[1\]\[2\] = nan is out"):
        C.mlp(nan, b)
    with pytest.raises(PendulabError, match=r"weights\[0\]\[0\]\[0\] = True is out"):
        C.Policy([np.array([[True, False, True, False]])], [np.zeros(1)], ["none"])
    with pytest.raises(PendulabError, match=r"weights\[1\] shape = \(2, 4\) is out of range"):
        C.mlp([W[0], np.zeros((2, 4)), W[2]], b)
    with pytest.raises(PendulabError, match=r"activations\[1\] = 'tanh' is out of range"):
        C.Policy(W, b, ["relu", "tanh", "none"])
    with pytest.raises(PendulabError, match="need one of each per layer"):
        C.Policy(W, b, ["relu", "none"])
    with pytest.raises(PendulabError, match=r"^Policy: output_scale = 0 is out of range"):
        C.mlp(W, b, output_scale=0.0)
    with pytest.raises(PendulabError, match=r"^Policy: metadata\.when = <class 'object'> is "
                                            r"out of range: allowed JSON"):
        C.mlp(W, b, metadata={"when": object()})
    with pytest.raises(PendulabError, match=r"metadata\.loss\[1\] = nan is out of range"):
        C.mlp(W, b, metadata={"loss": [1.0, float("nan")]})
    with pytest.raises(PendulabError, match=r"^linear: K\[2\] = 'x' is out of range"):
        C.linear([1.0, 2.0, "x", 4.0])
    with pytest.raises(PendulabError, match=r"^linear: K shape = \(3,\) is out of range"):
        C.linear([1.0, 2.0, 3.0])
    with pytest.raises(PendulabError, match=r"^constant: volts = nan is out of range"):
        C.constant(float("nan"))


def test_batches_built_in_python_broadcast_or_are_refused():
    one = C.linear([1.0, 2.0, 3.0, 4.0])
    batch = C.Policy([np.stack([one.weights[0]] * 3)], [np.zeros(1)], ["none"])
    assert np.shape(batch(np.zeros((3, 4)))) == (3,)
    with pytest.raises(PendulabError, match="do not broadcast"):
        C.Policy([np.zeros((3, 2, 4)), np.zeros((2, 1, 2))], [np.zeros(2), np.zeros(1)],
                 ["relu", "none"])


def test_jax_transformations_still_build_policies():
    # under jit the weights are tracers: shapes are checked, values cannot be
    @jax.jit
    def volts(w):
        return C.Policy([w], [np.zeros(1)], ["none"], output_scale=1.0)(np.ones(4))

    assert float(volts(np.full((1, 4), 0.5))) == 2.0
    g = jax.grad(lambda w: C.linear(w)(np.ones(4)))(np.ones(4))
    assert np.allclose(g, -1.0)


# -- save() never writes what load() rejects -----------------------------------------------
def constructors():
    from pendulab.export.torch_io import policy_from_state_dict
    from pendulab.lqr import design

    K = [-41.8, -47.9, 190.4, 28.5]
    rich = {"kind": "test", "tuple": (1, 2), "np": np.float32(0.5), "arr": np.arange(3),
            "nested": {"unicode": "\u00e9\u6f22", "none": None, "flag": np.bool_(True)}}
    return {
        "zero": C.zero(), "constant": C.constant(-3.5), "linear": C.linear(K),
        "linear+metadata": C.linear(K, voltage_limit=6.0, metadata=rich),
        "mlp": C.mlp([np.ones((2, 4)), np.ones((1, 2))], [np.zeros(2), np.ones(1)],
                     output_scale=2.0, metadata=rich),
        "random_mlp": C.random_mlp(jax.random.PRNGKey(0)),
        "linear_as_mlp": C.linear_as_mlp(K, seed=np.int64(3)),
        "Policy": C.Policy([np.ones((3, 4), np.float32), [[1, 2, 3]]], [[0, 0, 0], [1]],
                           ("relu", "none"), output_scale=3, voltage_limit=7, metadata=rich),
        "lqr": design("lab"),
        "torch-import": policy_from_state_dict({"0.weight": np.ones((2, 4)),
                                                "0.bias": np.zeros(2), "log_std": [0.0]}),
    }


@pytest.mark.parametrize("name", list(constructors()))
def test_every_constructor_round_trips_with_its_metadata(tmp_path, name):
    pol = constructors()[name]
    path = tmp_path / f"{name}.json"
    pol.save(path)
    back = C.Policy.load(path)
    assert back.to_dict() == pol.to_dict()
    assert back.metadata == pol.metadata == json.loads(path.read_text())["metadata"]
    z = np.array([0.01, -0.2, 0.03, 0.4])
    assert back.scalar(z) == pol.scalar(z)
    back.save(tmp_path / "again.json")
    assert (tmp_path / "again.json").read_bytes() == path.read_bytes()


@pytest.mark.parametrize("spoil, message", [
    (lambda p: setattr(p, "weights", (np.array([[1.0, np.nan, 0.0, 0.0]]),)),
     r"weights\[0\]\[0\]\[1\] = nan is out of range"),
    (lambda p: setattr(p, "activations", ("tanh",)), r"activations\[0\] = 'tanh'"),
    (lambda p: setattr(p, "output_scale", float("inf")), "output_scale = inf"),
    (lambda p: p.metadata.update(model=object()), r"metadata\.model = <class 'object'>"),
    (lambda p: p.metadata.update(score=float("nan")), r"metadata\.score = nan"),
    (lambda p: p.metadata.update({3: "three"}), r"metadata key = 3 is out of range"),
])
def test_save_refuses_what_load_would_reject_and_keeps_the_old_file(tmp_path, spoil, message):
    path = tmp_path / "p.json"
    path.write_text("previous")
    pol = C.linear([1.0, 2.0, 3.0, 4.0])
    spoil(pol)
    with pytest.raises(PendulabError, match=message + ".*; not written$"):
        pol.save(path)
    assert path.read_text() == "previous"


# -- the torch extra ------------------------------------------------------------------------
def test_missing_torch_says_how_to_install_it_for_each_command(capsys, tmp_path,
                                                              monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    C.linear([1.0, 2.0, 3.0, 4.0]).save(tmp_path / "p.json")
    (tmp_path / "sd.pt").write_bytes(b"")
    code = main(["import-torch", str(tmp_path / "sd.pt")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("pendulab: error: import-torch needs PyTorch")
    assert "--format" not in err and "pip install torch==2.13.0" in err
    code = main(["export", str(tmp_path / "p.json"), "--format", "torch",
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("pendulab: error: export: --format torch needs "
                                        "PyTorch")
    assert "pip install torch==2.13.0" in err and "pendulab[torch]" not in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


# -- the Gymnasium env ----------------------------------------------------------------------
def test_stepping_a_terminated_env_warns_once_until_reset():
    env = gym.make("pendulab/LabCartPole-v0")
    for _ in range(2):  # the warning comes back in each new episode, once
        env.reset(options={"state": [0.2, 1.0, 0.0, 0.0]})  # leaving the track bound
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert env.step(np.zeros(1, np.float32))[2]  # terminated: no warning yet
        with pytest.warns(UserWarning, match="already returned terminated = True"):
            env.step(np.zeros(1, np.float32))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            env.step(np.zeros(1, np.float32))  # once per episode


def test_the_vector_env_resets_terminated_envs_itself():
    # NEXT_STEP autoreset: no env of the batch is ever stepped past its end
    envs = gym.make_vec("pendulab/LabCartPole-v0", num_envs=2,
                        vectorization_mode="vector_entry_point")
    envs.reset(options={"state": [0.2, 1.0, 0.0, 0.0]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert envs.step(np.zeros((2, 1)))[2].all()
        obs, reward, terminated, _, _ = envs.step(np.zeros((2, 1)))
    assert not terminated.any() and (reward == 0).all() and (np.abs(obs) <= 0.08).all()
