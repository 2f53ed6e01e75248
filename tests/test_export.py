"""Export to C / MATLAB / ONNX / NumPy / PyTorch, and import from PyTorch state_dicts.

Every target is checked against the Python policy on the same 1,000 random states, a
good share of which saturate the clip: an exported controller that drops the scale or the
clip is exactly the bug this guards against.
"""

from __future__ import annotations

import ast
import ctypes
import importlib.util
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pendulab.controllers import Policy, constant, linear, linear_as_mlp
from pendulab.errors import PendulabError
from pendulab.export import (
    FORMATS,
    c_source,
    check_exportable,
    export_file,
    export_policy,
    formula,
    import_torch,
    layer_summary,
    matlab_source,
    numpy_arrays,
    parse_formats,
    policy_from_state_dict,
)

K_LQR = np.array([-7.0, -9.0, -40.0, -5.0])


def paper_policy(seed: int = 0) -> Policy:
    """A 4-36-10-1 ReLU net, output scale 10, with weights like a trained one's."""
    rng = np.random.default_rng(seed)
    sizes = (4, 36, 10, 1)
    Ws = [rng.uniform(-1, 1, (o, i)) / np.sqrt(i) for i, o in itertools.pairwise(sizes)]
    bs = [rng.uniform(-1, 1, o) / np.sqrt(i) for i, o in itertools.pairwise(sizes)]
    return Policy(Ws, bs, ["relu", "relu", "none"], output_scale=10.0, voltage_limit=10.0,
                  metadata={"kind": "test"})


def odd_policy() -> Policy:
    """Unusual but valid: a hidden layer without activation, scale 3, limit 6.5."""
    rng = np.random.default_rng(7)
    Ws = [rng.normal(size=(5, 4)), rng.normal(size=(3, 5)), rng.normal(size=(1, 3))]
    bs = [rng.normal(size=5), rng.normal(size=3), rng.normal(size=1)]
    return Policy(Ws, bs, ["relu", "none", "none"], output_scale=3.0, voltage_limit=6.5)


def odd_symmetric_policy() -> Policy:
    """A trained-shape network exported with the odd symmetry (pendulab.train.transfer):
    a 72-20 ReLU network, V(-z) = -V(z)."""
    import pendulab.train as T

    rng = np.random.default_rng(3)
    layers = [(rng.normal(size=(36, 4)), rng.normal(size=36)),
              (rng.normal(size=(10, 36)) / 6, rng.normal(size=10)),
              (rng.normal(size=(2, 10)) / 3, rng.normal(size=2))]
    return T.export_policy(T.TrainConfig(symmetry="odd").resolved(), layers, {})


POLICIES = {
    "paper": paper_policy,
    "odd_symmetric": odd_symmetric_policy,
    "linear": lambda: linear(K_LQR),
    "linear_as_mlp": lambda: linear_as_mlp(K_LQR),
    "odd": odd_policy,
    "constant": lambda: constant(15.0),  # always saturated
}


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    """1,000 states: half near upright, half large enough to saturate the clip."""
    rng = np.random.default_rng(42)
    scale = np.array([0.2, 1.0, 0.3, 2.0])
    Z = rng.normal(size=(1000, 4)) * scale
    Z[500:] *= 8.0
    return Z


def reference(policy: Policy, Z: np.ndarray) -> np.ndarray:
    return np.asarray(policy(Z, np), dtype=float)


def assert_close(got, want, tol: float = 1e-9) -> None:
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol)


def test_states_exercise_both_regimes(states):
    V = reference(paper_policy(), states)
    saturated = np.mean(np.abs(V) >= 10.0)
    assert 0.1 < saturated < 0.9, saturated


# -- formula and checks -------------------------------------------------------------
def test_formula_is_the_papers_equation():
    assert formula(paper_policy()) == \
        "V = clip(10 (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))), -10, 10)"
    assert formula(linear(K_LQR)) == "V = clip(b_m + W_m z, -10, 10)"
    assert formula(odd_policy()) == \
        "V = clip(3 (b_m + W_m (b_2 + W_2 relu(b_1 + W_1 z))), -6.5, 6.5)"
    assert layer_summary(paper_policy()) == \
        "4 -> 36 -> 10 -> 1 (W_1 36x4 relu, W_2 10x36 relu, W_m 1x10 none)"


def test_batched_and_broken_policies_are_refused():
    p = paper_policy()
    batch = Policy([np.stack([W, W]) for W in p.weights], [np.stack([b, b]) for b in p.biases],
                   p.activations)
    with pytest.raises(PendulabError, match="batch of policies"):
        check_exportable(batch)
    with pytest.raises(PendulabError, match="batch of policies"):
        export_policy(batch, "c", "unused")
    # Policy(...) refuses these; check_exportable guards policies changed after that
    nan = linear(K_LQR)
    nan.weights = (np.full((1, 4), np.nan),)
    with pytest.raises(PendulabError, match="NaN or inf"):
        c_source(nan)
    two_out = linear(K_LQR)
    two_out.weights, two_out.biases = (np.zeros((2, 4)),), (np.zeros(2),)
    with pytest.raises(PendulabError, match=r"^export: outputs of the last layer = 2 is out "
                                            r"of range: allowed 1 \(the voltage\)$"):
        matlab_source(two_out)
    with pytest.raises(PendulabError, match=r"^export: --name = '3bad-name' is out of range: "
                                            r"allowed a letter, then letters"):
        c_source(p, "3bad-name")
    for bad in ("class", "x" * 64, ""):  # a Python keyword, too long for MATLAB, empty
        with pytest.raises(PendulabError, match="--name = "):
            matlab_source(p, bad)
    with pytest.raises(PendulabError, match=r"^export: --onnx-dtype = 'float16' is out of "
                                            r"range: allowed one of float64, float32$"):
        export_policy(p, "onnx", "unused", onnx_dtype="float16")
    tanh = paper_policy()
    tanh.activations = ("relu", "tanh", "none")
    with pytest.raises(PendulabError, match=r"^export: layers\[1\]\.activation = 'tanh' is "
                                            r"out of range: allowed one of relu, none$"):
        check_exportable(tanh)
    for field in ("output_scale", "voltage_limit"):
        broken = Policy(p.weights, p.biases, p.activations)
        setattr(broken, field, float("inf") if field == "output_scale" else -1.0)
        with pytest.raises(PendulabError, match=rf"^export: {field} = (inf|-1) is out of "
                                                r"range: allowed \(0, inf\)"):
            check_exportable(broken)
    with pytest.raises(PendulabError, match="expected a pendulab Policy"):
        check_exportable("policy.json")


def test_parse_formats():
    assert parse_formats("c") == ["c"]
    assert parse_formats(["c,matlab", "c", "NUMPY"]) == ["c", "matlab", "numpy"]
    assert parse_formats("all") == list(FORMATS)
    with pytest.raises(PendulabError, match=r"^export: --format = 'fortran' is out of range: "
                                            r"allowed one of c, c-loop, c-filter, matlab, onnx, "
                                            r"numpy, torch, all, or a comma-separated list of "
                                            r"them$"):
        parse_formats("fortran")
    with pytest.raises(PendulabError, match=r"^export: --format = ',' is out of range: "
                                            r"allowed at least one of c, c-loop, c-filter, matlab"):
        parse_formats([","])


# -- C --------------------------------------------------------------------------------
def _c_compiler() -> str | None:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def _compiled(cc: str, source: Path) -> ctypes.CDLL:
    """``source`` built warning-free (``-Werror`` with every warning that matters) into a
    shared library, loaded."""
    lib = source.with_name(f"lib{source.stem}.so")
    flags = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Wshadow", "-Wconversion",
             "-Wmissing-prototypes", "-Werror", "-O2", "-fPIC", "-shared"]
    proc = subprocess.run([cc, *flags, "-o", str(lib), str(source)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    return ctypes.CDLL(str(lib))


@pytest.mark.parametrize("kind", sorted(POLICIES))
def test_c_export_compiles_warning_free_and_matches(kind, states, tmp_path):
    cc = _c_compiler()
    if cc is None:
        pytest.skip("no C compiler on PATH")
    policy = POLICIES[kind]()
    report = export_policy(policy, "c", tmp_path, source=f"{kind}.json")
    assert [p.name for p in report.files] == ["pendulab_policy.h", "pendulab_policy.c"]
    src = (tmp_path / "pendulab_policy.c").read_text()
    assert "malloc" not in src and "math.h" not in src and formula(policy) in src
    fn = _compiled(cc, tmp_path / "pendulab_policy.c").pendulab_policy
    fn.restype = ctypes.c_double
    fn.argtypes = [ctypes.POINTER(ctypes.c_double)]
    got = np.array([fn((ctypes.c_double * 4)(*z)) for z in states])
    assert_close(got, reference(policy, states))
    assert np.isnan(fn((ctypes.c_double * 4)(0.0, float("nan"), 0.0, 0.0)))  # as Python


def test_the_safety_filter_exports_to_c_and_matches_the_python_filter(tmp_path, capsys):
    """``--format c-filter``: the policy behind the safety filter of the rig's loop,
    compiled warning-free, gives the Python filter's voltages (to 1e-9 V: only the dot
    products' summation order differs) on states where it intervenes and where not."""
    from pendulab.cli import main
    from pendulab.params import Params
    from pendulab.safety import INTERVENTION_TOL
    from pendulab.virtual_lab.taps import loop_safety_filter

    cc = _c_compiler()
    if cc is None:
        pytest.skip("no C compiler on PATH")
    policy = paper_policy()
    policy.save(tmp_path / "p.json")
    (tmp_path / "fit.toml").write_text("[params]\nB_c = 6.0\n")
    code = main(["export", str(tmp_path / "p.json"), "--format", "c-filter", "--params",
                 str(tmp_path / "fit.toml"), "--name", "ctl", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0 and "c-filter: the policy behind the safety filter for 500 Hz" in out
    src = (tmp_path / "ctl_filter.c").read_text()
    assert "malloc" not in src and "math.h" not in src and formula(policy) in src
    so = _compiled(cc, tmp_path / "ctl_filter.c")
    so.ctl_filtered.restype = so.ctl_filter.restype = ctypes.c_double
    so.ctl_filtered.argtypes = [ctypes.POINTER(ctypes.c_double)]
    so.ctl_filter.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_double]
    flt = loop_safety_filter(policy, Params(B_c=6.0), 0.002, 0.3, np.radians(20.0))
    Z = np.random.default_rng(0).uniform([-0.3, -1, -0.3, -3], [0.3, 1, 0.3, 3], (600, 4))
    want = np.asarray(flt(Z, np))
    got = np.array([so.ctl_filtered((ctypes.c_double * 4)(*z)) for z in Z])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    changed = np.abs(want - np.asarray(policy(Z, np))) > INTERVENTION_TOL
    assert 0.05 < changed.mean() < 0.95            # both regimes exercised
    for z in Z[:50]:                               # the filter alone, any u_p
        lo, hi = (float(v) for v in flt.bounds(z, np))
        for u_p in (-30.0, -2.0, 0.0, 2.0, 30.0):
            want_u = min(max(u_p, lo), hi) if lo <= hi else float(flt(z, np))
            assert so.ctl_filter((ctypes.c_double * 4)(*z), u_p) == pytest.approx(
                min(max(want_u, -10.0), 10.0), abs=1e-9)


def test_c_literals_are_exact():
    policy = paper_policy()
    _header, src = c_source(policy)
    arrays = dict(re.findall(r"static const double (\w+)\[[^=]*= \{(.*?)\n\};", src, re.S))
    assert len(arrays) == 6
    for x, W, b in zip(("1", "2", "m"), policy.weights, policy.biases, strict=True):
        for name, want in ((f"pendulab_policy_W_{x}", W), (f"pendulab_policy_b_{x}", b)):
            nums = [float(t) for t in re.findall(r"[-+0-9.eE]+", arrays[name])]
            assert np.array_equal(nums, np.ravel(want))


def test_c_custom_name(tmp_path):
    header, src = c_source(paper_policy(), "swingup_ctrl")
    assert "double swingup_ctrl(const double z[4]);" in header
    assert "#ifndef SWINGUP_CTRL_H" in header and '#include "swingup_ctrl.h"' in src


# -- MATLAB ---------------------------------------------------------------------------
def _parse_matlab(text: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """The .m file's matrix literals (exactly) and its remaining statements."""
    mats = {}
    for name, body in re.findall(r"^(\w+) = \[\n(.*?)\n\];$", text, re.S | re.M):
        rows = [r for r in body.replace("...\n", " ").split("\n") if r.strip()]
        mats[name] = np.array([[float(v) for v in r.split(",")] for r in rows])
    rest = re.sub(r"^\w+ = \[\n.*?\n\];$", "", text, flags=re.S | re.M)
    statements = [s.strip() for s in rest.splitlines()
                  if s.strip() and not s.strip().startswith("%")]
    return mats, statements


def _run_matlab_subset(mats, statements, z: np.ndarray) -> float:
    """Interpret the few statement forms the generator emits, with MATLAB semantics."""
    env = {k: v.copy() for k, v in mats.items()}
    lines = iter(statements[1:])  # skip the function line
    for s in lines:
        if m := re.fullmatch(r"zc = double\(z\(:\)\);", s):
            env["zc"] = np.asarray(z, float).reshape(4, 1)
        elif m := re.fullmatch(r"(\w+) = (\w+) \* (\w+) \+ (\w+);", s):
            env[m[1]] = env[m[2]] @ env[m[3]] + env[m[4]]
        elif m := re.fullmatch(r"(\w+)\((\w+) < 0\) = 0;", s):
            assert m[1] == m[2]
            env[m[1]][env[m[1]] < 0] = 0.0
        elif m := re.fullmatch(r"V = ([-0-9.e]+) \* (\w+)\(1\);", s):
            env["V"] = float(m[1]) * env[m[2]][0, 0]
        elif m := re.fullmatch(r"if V > ([-0-9.e]+)", s):
            hi = float(m[1])
            assert next(lines) == f"V = {m[1]};"
            m2 = re.fullmatch(r"elseif V < -([-0-9.e]+)", next(lines))
            assert m2 and float(m2[1]) == hi and next(lines) == f"V = -{m2[1]};"
            assert next(lines) == "end"
            env["V"] = hi if env["V"] > hi else (-hi if env["V"] < -hi else env["V"])
        elif s == "end":
            break
        else:
            raise AssertionError(f"unexpected MATLAB statement {s!r}")
    return env["V"]


@pytest.mark.parametrize("kind", sorted(POLICIES))
def test_matlab_literals_exact_and_arithmetic_matches(kind, states):
    policy = POLICIES[kind]()
    text = matlab_source(policy, source="p.json")
    assert text.startswith("function V = pendulab_policy(z) %#codegen\n")
    for banned in ("{", "struct", "cell", "load(", "persistent", "global", "eval"):
        assert banned not in text.split("%#codegen", 1)[1].replace("% ", "")
    mats, statements = _parse_matlab(text)
    n = len(policy.weights)
    labels = [str(i + 1) for i in range(n - 1)] + ["m"]
    assert sorted(mats) == sorted([f"W_{x}" for x in labels] + [f"b_{x}" for x in labels])
    for x, W, b in zip(labels, policy.weights, policy.biases, strict=True):
        assert np.array_equal(mats[f"W_{x}"], W)            # bit-exact round trip
        assert np.array_equal(mats[f"b_{x}"], np.reshape(b, (-1, 1)))
    got = np.array([_run_matlab_subset(mats, statements, z) for z in states[::10]])
    assert_close(got, reference(policy, states[::10]))


def test_matlab_long_rows_are_continued():
    text = matlab_source(paper_policy())
    assert max(len(line) for line in text.splitlines()) < 120
    assert "...\n" in text  # W_2 rows have 36 numbers


@pytest.mark.skipif(shutil.which("octave") is None, reason="octave not installed")
@pytest.mark.parametrize("kind", sorted(POLICIES))
def test_matlab_export_runs_in_octave(kind, states, tmp_path):
    policy = POLICIES[kind]()
    export_policy(policy, "matlab", tmp_path)
    Z = states[::5]
    np.savetxt(tmp_path / "z.txt", Z, fmt="%.17g")
    script = (f"addpath('{tmp_path}'); Z = load('{tmp_path / 'z.txt'}'); "
              "for i = 1:rows(Z), "  # z as a row on odd i, as a column on even i
              "if mod(i, 2), z = Z(i, :); else, z = Z(i, :)'; end, "
              "printf('%.17g\\n', pendulab_policy(z)); end")
    proc = subprocess.run(["octave", "--no-gui", "--quiet", "--eval", script],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    got = np.array([float(v) for v in proc.stdout.split()])
    assert_close(got, reference(policy, Z))


# -- ONNX -----------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("kind", ["paper", "linear", "odd", "odd_symmetric"])
def test_onnx_export_matches_onnxruntime(kind, dtype, states, tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    policy = POLICIES[kind]()
    report = export_policy(policy, "onnx", tmp_path, onnx_dtype=dtype)
    path = tmp_path / "pendulab_policy.onnx"
    assert report.files == [path]
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert {p.key: p.value for p in model.metadata_props}["formula"] == formula(policy)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (V,) = sess.run(["V"], {"z": states.astype(dtype)})
    assert V.shape == (len(states), 1) and V.dtype == np.dtype(dtype)
    tol = 1e-9 if dtype == "float64" else 2e-5
    assert_close(V[:, 0].astype(float), reference(policy, states), tol)


def test_missing_extra_is_a_one_line_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx -> ImportError
    with pytest.raises(PendulabError, match=r"^export: --format onnx needs the 'onnx' "
                                            r"package, which is not installed: pip install "
                                            r"'onnx>=1\.15'$"):
        export_policy(paper_policy(), "c,onnx", tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing half-written
    monkeypatch.setitem(sys.modules, "torch", None)
    # as README says: torch==2.13.0 first, on its own
    with pytest.raises(PendulabError, match=r"^export: --format torch needs PyTorch, which is "
                                            r"not installed: pip install torch==2\.13\.0 "):
        export_policy(paper_policy(), ["numpy", "torch"], tmp_path / "out")
    with pytest.raises(PendulabError, match=r"^import-torch needs PyTorch, which is not "
                                            r"installed: pip install torch==2\.13\.0 "):
        import_torch(tmp_path / "any.pt")
    assert not (tmp_path / "out").exists()


# -- NumPy ----------------------------------------------------------------------------
def test_numpy_export_npz_and_standalone_evaluator(states, tmp_path):
    policy = paper_policy()
    report = export_policy(policy, "numpy", tmp_path)
    assert [p.name for p in report.files] == ["pendulab_policy.npz", "pendulab_policy.py"]
    with np.load(tmp_path / "pendulab_policy.npz", allow_pickle=False) as data:
        assert list(data["activations"]) == ["relu", "relu", "none"]
        assert float(data["output_scale"]) == 10.0 and float(data["voltage_limit"]) == 10.0
        for k, (W, b) in enumerate(zip(policy.weights, policy.biases, strict=True)):
            assert np.array_equal(data[f"weight_{k}"], W)
            assert np.array_equal(data[f"bias_{k}"], b)
    evaluator = tmp_path / "pendulab_policy.py"
    imported = {(n.module if isinstance(n, ast.ImportFrom) else a.name).split(".")[0]
                for n in ast.walk(ast.parse(evaluator.read_text()))
                if isinstance(n, ast.Import | ast.ImportFrom)
                for a in (n.names if isinstance(n, ast.Import) else [n])}
    assert imported <= {"numpy", "pathlib", "sys"}, imported
    spec = importlib.util.spec_from_file_location("exported_policy", evaluator)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    npz = module.load()
    np.testing.assert_array_equal(npz(states), reference(policy, states))
    assert npz(states[3]) == policy.scalar(states[3])
    proc = subprocess.run([sys.executable, str(evaluator), *map(repr, states[600].tolist())],
                          capture_output=True, text=True, check=True, cwd=tmp_path / "..")
    assert float(proc.stdout) == policy.scalar(states[600])


def test_numpy_arrays_need_no_pickle():
    data = numpy_arrays(linear(K_LQR))
    assert all(v.dtype != object for v in data.values())


# -- PyTorch --------------------------------------------------------------------------
def _torch_volts(torch, net, Z, scale=10.0, limit=10.0, row=0):
    with torch.no_grad():
        out = net(torch.as_tensor(Z, dtype=torch.float64))
    return np.clip(scale * out[:, row].numpy(), -limit, limit)


@pytest.mark.parametrize("kind", ["paper", "linear_as_mlp", "odd", "odd_symmetric"])
def test_torch_export_loads_into_sequential_and_round_trips(kind, states, tmp_path):
    torch = pytest.importorskip("torch")
    policy = POLICIES[kind]()
    export_policy(policy, "torch", tmp_path)
    sd = torch.load(tmp_path / "pendulab_policy.pt", weights_only=True)
    if kind == "paper":
        assert list(sd) == ["0.weight", "0.bias", "2.weight", "2.bias", "4.weight", "4.bias"]
        net = torch.nn.Sequential(torch.nn.Linear(4, 36), torch.nn.ReLU(),
                                  torch.nn.Linear(36, 10), torch.nn.ReLU(),
                                  torch.nn.Linear(10, 1)).double()
        net.load_state_dict(sd)
        assert_close(_torch_volts(torch, net, states), reference(policy, states))
    back = import_torch(tmp_path / "pendulab_policy.pt", output_scale=policy.output_scale,
                        voltage_limit=policy.voltage_limit,
                        hidden_activation="relu")
    for a, b in zip(back.weights + back.biases, policy.weights + policy.biases, strict=True):
        assert np.array_equal(a, b)
    if kind != "odd":  # "odd" has a hidden layer without ReLU: a state_dict can't say so
        np.testing.assert_array_equal(reference(back, states), reference(policy, states))


def test_import_papers_mean_std_network(states, tmp_path):
    """The paper's 4-36-10-2 net (float32, output 0 = mean, 1 = std) -> 10 * mean, clipped."""
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 36), torch.nn.ReLU(), torch.nn.Linear(36, 10),
                              torch.nn.ReLU(), torch.nn.Linear(10, 2))
    path = tmp_path / "reinforce.pt"
    torch.save(net.state_dict(), path)
    for row in (0, 1):
        policy = import_torch(path, mean_output=row)
        assert policy.layer_sizes == (4, 36, 10, 1)
        assert policy.metadata["network_outputs"] == 2
        want = _torch_volts(torch, net.double(), states, row=row)
        assert_close(reference(policy, states), want, 1e-12)
    for bad in (2, -1, True, 0.5):
        with pytest.raises(PendulabError, match=rf"^import-torch: --mean-output = {bad} is "
                                                r"out of range: allowed an integer in "
                                                r"\[0, 1\]$"):
            import_torch(path, mean_output=bad)


def test_import_custom_module_with_named_layers_and_heads(states):
    torch = pytest.importorskip("torch")
    nn = torch.nn

    class Named(nn.Module):  # named Linear layers; registration order = forward order
        def __init__(self):
            super().__init__()
            self.input_layer = nn.Linear(4, 36)
            self.hidden = nn.Linear(36, 10)
            self.action = nn.Linear(10, 2)
            self.log_std = nn.Parameter(torch.zeros(1))

        def forward(self, z):
            return self.action(torch.relu(self.hidden(torch.relu(self.input_layer(z)))))

    class Heads(nn.Module):  # Gymnasium's REINFORCE tutorial layout: mean and std heads
        def __init__(self):
            super().__init__()
            self.shared_net = nn.Sequential(nn.Linear(4, 36), nn.ReLU(), nn.Linear(36, 10),
                                            nn.ReLU())
            self.policy_mean_net = nn.Sequential(nn.Linear(10, 1))
            self.policy_stddev_net = nn.Sequential(nn.Linear(10, 1))

        def forward(self, z):
            h = self.shared_net(z)
            return torch.cat([self.policy_mean_net(h), self.policy_stddev_net(h)], dim=-1)

    torch.manual_seed(1)
    for net in (Named(), Heads()):
        policy = policy_from_state_dict(net.state_dict())
        assert policy.layer_sizes == (4, 36, 10, 1)
        assert_close(reference(policy, states),
                     _torch_volts(torch, net.double(), states), 1e-12)
    assert policy_from_state_dict(Named().state_dict()).metadata["ignored_keys"] == ["log_std"]


def test_import_sorts_sequential_keys_numerically(states):
    torch = pytest.importorskip("torch")
    torch.manual_seed(2)
    mods = []
    for n_in, n_out in ((4, 8), (8, 8), (8, 8), (8, 8), (8, 8), (8, 1)):
        mods += [torch.nn.Linear(n_in, n_out), torch.nn.ReLU()]
    net = torch.nn.Sequential(*mods[:-1]).double()  # Linear indices 0, 2, ..., 10
    sd = dict(sorted(net.state_dict().items()))     # "10.weight" now sorts before "2.weight"
    assert next(iter(sd)).startswith("0.") and list(sd)[2].startswith("10.")
    policy = policy_from_state_dict({"model_state_dict": sd, "epoch": 3})
    assert_close(reference(policy, states), _torch_volts(torch, net, states), 1e-12)


def test_import_errors(tmp_path):
    torch = pytest.importorskip("torch")
    with pytest.raises(PendulabError, match="not found"):
        import_torch(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_text("not a torch file")
    with pytest.raises(PendulabError, match="cannot load"):
        import_torch(bad)
    module_file = tmp_path / "module.pt"
    torch.save(torch.nn.Sequential(torch.nn.Linear(4, 1)), module_file)  # a module
    with pytest.raises(PendulabError, match=r"save model.state_dict\(\)"):
        import_torch(module_file)
    lin = torch.nn.Linear
    with pytest.raises(PendulabError, match="takes 3 inputs"):
        policy_from_state_dict(torch.nn.Sequential(lin(3, 1)).state_dict())
    with pytest.raises(PendulabError, match="not a feed-forward chain"):
        policy_from_state_dict(torch.nn.Sequential(lin(4, 5), lin(6, 1)).state_dict())
    with pytest.raises(PendulabError, match="only Linear layers"):
        policy_from_state_dict({"0.weight": torch.zeros(4, 4, 3)})
    with pytest.raises(PendulabError, match="no Linear layers"):
        policy_from_state_dict({"log_std": torch.zeros(1)})
    with pytest.raises(PendulabError, match=r"^import-torch: --output-scale = 0 is out of "
                                            r"range: allowed \(0, inf\)$"):
        policy_from_state_dict(torch.nn.Sequential(lin(4, 1)).state_dict(), output_scale=0)
    with pytest.raises(PendulabError, match=r"^import-torch: --voltage-limit = nan is out of "
                                            r"range: allowed \(0, inf\) V$"):
        policy_from_state_dict(torch.nn.Sequential(lin(4, 1)).state_dict(),
                               voltage_limit=float("nan"))
    with pytest.raises(PendulabError, match=r"^import-torch: --hidden-activation = 'tanh' is "
                                            r"out of range: allowed one of relu, none$"):
        policy_from_state_dict(torch.nn.Sequential(lin(4, 1)).state_dict(),
                               hidden_activation="tanh")
    with pytest.raises(PendulabError, match="expected a state_dict"):
        policy_from_state_dict([("0.weight", torch.zeros(1, 4))])
    with pytest.raises(PendulabError, match=r"0\.bias has no 0\.weight"):
        policy_from_state_dict({"0.bias": torch.zeros(1)})
    with pytest.raises(PendulabError, match=r"0\.bias has shape \(2,\), expected \(1,\)"):
        policy_from_state_dict({"0.weight": torch.zeros(1, 4), "0.bias": torch.zeros(2)})
    with pytest.raises(PendulabError, match="contains NaN or inf"):
        policy_from_state_dict({"0.weight": torch.full((1, 4), float("nan"))})


# -- files and CLI --------------------------------------------------------------------
def run_cli(capsys, *argv) -> tuple[int, str, str]:
    """Run the real command line in-process: one-line errors, exit code 2."""
    from pendulab.cli import main

    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_export_prints_formula_sizes_and_files(capsys, tmp_path):
    policy_path = tmp_path / "ctrl.json"
    paper_policy().save(policy_path)
    code, out, err = run_cli(capsys, "export", str(policy_path), "--format", "c",
                             "-f", "matlab,numpy")
    assert code == 0, err
    assert "V = clip(10 (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))), -10, 10)" in out
    assert "layers: 4 -> 36 -> 10 -> 1" in out
    for suffix in ("h", "c", "m", "npz", "py"):  # default --out: next to the policy
        assert f"wrote {tmp_path / f'pendulab_policy.{suffix}'}" in out
    assert not list(tmp_path.glob(".*.tmp"))     # atomic writes leave no temporaries
    code, out, _ = run_cli(capsys, "export", str(policy_path), "--format", "c",
                           "--out", str(tmp_path / "rig" / "src"), "--name", "ip02_ctrl")
    assert code == 0 and (tmp_path / "rig" / "src" / "ip02_ctrl.c").is_file()


def test_cli_import_torch_round_trip(capsys, tmp_path, states):
    pytest.importorskip("torch")
    policy_path = tmp_path / "ctrl.json"
    policy = paper_policy()
    policy.save(policy_path)
    assert run_cli(capsys, "export", str(policy_path), "--format", "torch")[0] == 0
    code, out, err = run_cli(capsys, "import-torch", str(tmp_path / "pendulab_policy.pt"),
                             "--out", str(tmp_path / "back.json"))
    assert code == 0, err
    assert "V = clip(10 (b_m" in out and f"wrote {tmp_path / 'back.json'}" in out
    back = Policy.load(tmp_path / "back.json")
    np.testing.assert_array_equal(reference(back, states), reference(policy, states))
    assert back.metadata["kind"] == "torch-import"


@pytest.mark.parametrize("case", ["missing", "malformed", "not_a_policy", "format",
                                  "out_is_file", "out_under_file", "name"])
def test_cli_export_errors_are_one_line_exit_2(case, capsys, tmp_path):
    good = tmp_path / "good.json"
    paper_policy().save(good)
    args = {
        "missing": [str(tmp_path / "nope.json"), "-f", "c"],
        "malformed": [str(tmp_path / "bad.json"), "-f", "c"],
        "not_a_policy": [str(tmp_path / "other.json"), "-f", "c"],
        "format": [str(good), "-f", "c,fortran"],
        "out_is_file": [str(good), "-f", "c", "--out", str(good)],
        "out_under_file": [str(good), "-f", "c", "--out", str(good / "sub")],
        "name": [str(good), "-f", "c", "--name", "my-ctrl"],
    }[case]
    (tmp_path / "bad.json").write_text("{ not json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something/else"}))
    code, out, err = run_cli(capsys, "export", *args)
    assert code == 2 and out == ""
    assert err.startswith("pendulab: error: ") and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "good.json",
                                                          "other.json"]


def test_export_file_api(tmp_path):
    path = tmp_path / "p.json"
    linear(K_LQR).save(path)
    report = export_file(path, ["c", "matlab"])
    assert report.formula == "V = clip(b_m + W_m z, -10, 10)"
    assert {p.parent for p in report.files} == {tmp_path}
    assert "p.json" in (tmp_path / "pendulab_policy.m").read_text()  # names its source
    with pytest.raises(PendulabError, match="not found"):
        export_file(tmp_path / "missing.json", "c")


def test_unwritable_out_dir_is_pendulab_error(tmp_path, monkeypatch):
    import pendulab.export.common as ex

    def deny(path, data):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(ex, "atomic_write_text", deny)
    with pytest.raises(PendulabError, match=r"cannot write pendulab_policy.h "
                                            r"\(Permission denied\)"):
        export_policy(paper_policy(), "c", tmp_path)
    assert Path(tmp_path).is_dir()


def test_the_c_header_states_the_loop_it_needs(tmp_path):
    from pendulab import lqr
    from pendulab.cli import main

    pol = lqr.design("lab")
    pol.save(tmp_path / "p.json")
    assert main(["export", str(tmp_path / "p.json"), "--format", "c", "--out",
                 str(tmp_path / "c")]) == 0
    text = (tmp_path / "c" / "pendulab_policy.h").read_text()
    assert "500 Hz" in text and "10 Hz velocity filter" in text and "c-loop" in text
