"""``pendulab export swingup`` (issue 29): the swing-up law with its switching logic as C
and MATLAB, checked against the Python law on states in every mode."""

from __future__ import annotations

import ctypes
import math
import shutil
import subprocess
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab.cli import main as cli
from pendulab.export.swingup_code import constants, statements, swingup_c, swingup_matlab
from pendulab.swingup import energy_swingup


def _laws():
    return {"default": energy_swingup(velocity_lag=0.0286),
            "region": energy_swingup(catch=SimpleNamespace(level=2.0, P=np.diag(
                [40.0, 3.0, 60.0, 2.0]) + 0.5))}


@pytest.fixture(scope="module")
def states():
    """Random states over several turns, and states near upright with little energy
    (the catch) and near hanging (the pump): every mode of the law."""
    rng = np.random.default_rng(0)
    wide = np.stack([rng.uniform(-0.35, 0.35, 3000), rng.uniform(-1.5, 1.5, 3000),
                     rng.uniform(-3 * np.pi, 3 * np.pi, 3000), rng.uniform(-9, 9, 3000)], -1)
    up = np.stack([rng.normal(0, 0.05, 500), rng.normal(0, 0.1, 500),
                   2 * np.pi * rng.integers(-1, 2, 500) + rng.normal(0, 0.2, 500),
                   rng.normal(0, 0.5, 500)], -1)
    down = np.stack([rng.normal(0, 0.1, 500), rng.normal(0, 0.3, 500),
                     np.pi + rng.normal(0, 0.2, 500), rng.normal(0, 3, 500)], -1)
    return np.concatenate([wide, up, down])


def _python(law, states):
    return np.asarray(jax.jit(lambda z: law(z))(states))


def _statements_in_python(law, z) -> float:
    """The generated statements evaluated in Python (floats, math): what the MATLAB file
    computes, where Octave is not installed."""
    def pl_mod(a, m):
        r = math.fmod(a, m)
        return r + m if r != 0 and (r < 0) != (m < 0) else r

    env = {**constants(law), "cos": math.cos, "pl_mod": pl_mod, "pl_abs": abs,
           "pl_sign": lambda v: float(np.sign(v)), "pl_clip": lambda v, lo, hi: min(max(v, lo), hi),
           "pl_where": lambda c, a, b: a if c else b,
           "x": float(z[0]), "xd": float(z[1]), "a": float(z[2]), "ad": float(z[3])}
    for name, _, rhs in statements(law):
        env[name] = eval(rhs.replace("&&", " and "), {"__builtins__": {}}, env)
    return float(env["V"])


def test_the_states_cover_every_mode(states):
    for law in _laws().values():
        modes = np.asarray(law.mode(states))
        assert {0, 1, 2, 3} <= set(modes.tolist())
        assert min(np.sum(modes == m) for m in range(4)) >= 50


@pytest.mark.parametrize("kind", ["default", "region"])
def test_the_statements_are_the_python_law(kind, states):
    law = _laws()[kind]
    got = np.array([_statements_in_python(law, z) for z in states[::3]])
    np.testing.assert_allclose(got, _python(law, states[::3]), rtol=1e-9, atol=1e-9)


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                    reason="no C compiler")
@pytest.mark.parametrize("kind", ["default", "region"])
def test_the_c_export_compiles_warning_free_and_is_the_python_law(kind, states, tmp_path):
    law = _laws()[kind]
    files = swingup_c(law, "su")
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    cc = shutil.which("cc") or shutil.which("gcc")
    lib = tmp_path / "libsu.so"
    proc = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Wshadow",
                           "-Wconversion", "-Wmissing-prototypes", "-Werror", "-O2", "-fPIC",
                           "-shared", "-o", str(lib), str(tmp_path / "su.c"), "-lm"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    fn = ctypes.CDLL(str(lib)).su
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.POINTER(ctypes.c_double)]
    got = np.array([fn((ctypes.c_double * 4)(*z)) for z in states])
    np.testing.assert_allclose(got, _python(law, states), rtol=1e-9, atol=1e-9)


def test_the_matlab_file_is_one_codegen_function_with_the_same_statements():
    law = _laws()["default"]
    text = swingup_matlab(law, "su")
    assert text.startswith("function V = su(z) %#codegen\n")
    for banned in ("{", "struct", "cell", "load(", "persistent", "global", "eval"):
        assert banned not in text.split("%#codegen", 1)[1].replace("% ", "")
    for name, _, rhs in statements(law):
        assert f"{name} = {rhs};\n" in text
    for k, v in constants(law).items():
        line = next(ln for ln in text.splitlines() if ln.startswith(f"{k} = "))
        assert float(line.split("=")[1].rstrip(";")) == v          # parses back exactly
    assert max(len(line) for line in text.splitlines()) <= 100


@pytest.mark.skipif(shutil.which("octave") is None, reason="octave not installed")
def test_the_matlab_export_runs_in_octave(states, tmp_path):
    law = _laws()["default"]
    (tmp_path / "su.m").write_text(swingup_matlab(law, "su"))
    Z = states[::7]
    np.savetxt(tmp_path / "z.txt", Z, fmt="%.17g")
    script = (f"addpath('{tmp_path}'); Z = load('{tmp_path / 'z.txt'}'); "
              "for i = 1:rows(Z), printf('%.17g\\n', su(Z(i, :))); end")
    proc = subprocess.run(["octave", "--no-gui", "--quiet", "--eval", script],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    got = np.array([float(v) for v in proc.stdout.split()])
    np.testing.assert_allclose(got, _python(law, Z), rtol=1e-9, atol=1e-9)


def test_the_cli_writes_the_swing_up_and_refuses_other_formats(tmp_path, capsys):
    code = cli(["export", "swingup", "-f", "c,matlab", "--out", str(tmp_path / "e"),
                "--name", "su"])
    out = capsys.readouterr().out
    assert code == 0 and "velocity lag 28.6 ms" in out and "-lm" in out
    assert sorted(p.name for p in (tmp_path / "e").iterdir()) == ["su.c", "su.h", "su.m"]
    code = cli(["export", "swingup", "-f", "onnx", "--out", str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--format = 'onnx' is out of range: allowed c or matlab" in err
    assert not (tmp_path / "f").exists()
