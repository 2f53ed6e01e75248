"""The command line: outputs, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pendulab.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_params_show_and_write(capsys, tmp_path):
    code, out, _ = run(capsys, "params", "show")
    assert code == 0 and "m_c" in out and "0.94" in out and "N s/m" in out and "J_p" in out
    path = tmp_path / "rig.toml"
    assert run(capsys, "params", "write", str(path))[0] == 0
    path.write_text(path.read_text().replace("m_c = 0.94", "m_c = 0.57"))
    code, out, _ = run(capsys, "params", "show", "--file", str(path))
    assert code == 0 and "0.57" in out


def test_simulate_writes_csv_and_plot(capsys, tmp_path):
    csv, png = tmp_path / "t.csv", tmp_path / "t.png"
    code, _out, err = run(capsys, "simulate", "--model", "lab", "--controller", "zero",
                         "--x0", "0,0,0.1,0", "--duration", "2", "--out", str(csv),
                         "--plot", str(png))
    assert code == 0, err
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape == (201, 6)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulate_swings_up_from_hanging(capsys, tmp_path):
    """``--controller swingup`` (docs/swingup.md): from hanging to upright inside the
    track in a few seconds."""
    csv = tmp_path / "s.csv"
    code, _out, err = run(capsys, "simulate", "--controller", "swingup", "--x0",
                          "0,0,3.1316,0", "--duration", "6", "--h", "0.002",
                          "--integrator", "rk4", "--out", str(csv))
    assert code == 0, err
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    alpha = np.mod(data[:, 3] + np.pi, 2 * np.pi) - np.pi
    assert abs(alpha[0]) > 3.0 and np.max(np.abs(alpha[-250:])) < 0.02
    assert np.max(np.abs(data[:, 1])) < 0.35 and np.max(np.abs(data[:, 5])) <= 10.0


def test_lqr_then_simulate_with_policy_file(capsys, tmp_path):
    pol = tmp_path / "lqr.json"
    code, out, _ = run(capsys, "lqr", "--model", "lti", "--out", str(pol))
    assert code == 0 and "K = [" in out
    assert json.loads(pol.read_text())["format"] == "pendulab.policy/1"
    code, _, err = run(capsys, "simulate", "--controller", str(pol), "--duration", "5",
                       "--out", str(tmp_path / "t.csv"))
    assert code == 0, err
    final = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)[-1]
    assert np.max(np.abs(final[1:5])) < 0.05


def test_linearize_and_models(capsys):
    code, out, _ = run(capsys, "linearize", "--model", "lti")
    assert code == 0 and "eigenvalues" in out
    code, out, _ = run(capsys, "models")
    assert code == 0 and "lab-as-printed" in out


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--x0", "0,0,0.1"], "--x0 = '0,0,0.1' is out of range: allowed 4 comma-separated "
                                       "finite numbers"),
    (["simulate", "--x0", "0,0,a,0"], "--x0 = '0,0,a,0' is out of range"),
    (["simulate", "--model", "cartpole"], "model = 'cartpole' is out of range: allowed one of"),
    (["simulate", "--duration", "-3"], "simulate: --duration = -3 is out of range: "
                                        "allowed (0, 1e+06] s"),
    (["simulate", "--duration", "abc"], "Invalid value for '--duration'"),
    (["simulate", "--controller", "missing.json"], "policy file missing.json: not found"),
    (["simulate", "--control-period", "0.015"], "control_period = 0.015 is out of range: "
                                                 "allowed a positive integer multiple of h"),
    (["simulate", "--nope"], "No such option"),
    (["lqr", "--R", "0"], "lqr: R = [[0.0]] is out of range: allowed a "
                              "finite positive definite"),
    (["lqr", "--R", "nan"], "lqr: R = [[nan]] is out of range"),
    (["lqr", "--R", "inf"], "lqr: R = [[inf]] is out of range"),
    (["lqr", "--R", "1e300"], "lqr: no stabilising Riccati solution"),
    (["lqr", "--Q", "1,2"], "--Q = '1,2' is out of range: allowed 4 comma-separated"),
    (["params", "show", "--file", "nothere.toml"], "nothere.toml: not found"),
])
def test_bad_arguments_give_one_line_and_exit_2(capsys, tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert err.startswith("pendulab: error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_malformed_policy_file(capsys, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "pendulab.policy/1", "state_order": ["x", "x_dot", "alpha", '
                   '"alpha_dot"], "output_scale": 1, "voltage_limit": 10, "layers": '
                   '[{"weight": [[1, 2]], "bias": [0], "activation": "relu"}]}')
    code, _, err = run(capsys, "simulate", "--controller", str(bad),
                       "--out", str(tmp_path / "t.csv"))
    assert code == 2 and ("layers[0].weight shape = (1, 2) is out of range: allowed (out, 4)"
                          in err)


@pytest.mark.slow
def test_console_script_exit_code():
    proc = subprocess.run([sys.executable, "-m", "pendulab", "simulate", "--model", "x"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith(
        "pendulab: error: get_model: model = 'x' is out of range: allowed one of")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_lqr_on_an_overflowing_parameter_file_is_one_line(capsys, tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[params]\nl_p = 1e300\n")
    code, _, err = run(capsys, "lqr", "--params", str(rig), "--out", str(tmp_path / "k.json"))
    # refused when the file is read (every parameter has a range), before SciPy sees it
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "l_p = 1e+300 is out of range: allowed [0.0003302, 330.2] m" in err
    assert not (tmp_path / "k.json").exists()


@pytest.mark.slow
def test_version_from_the_command_and_python_m(capsys):
    import pendulab

    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.strip() == f"pendulab {pendulab.__version__}"
    proc = subprocess.run([sys.executable, "-m", "pendulab", "--version"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == f"pendulab {pendulab.__version__}"
    from importlib.metadata import version
    assert version("pendulab") == pendulab.__version__   # one home: _internal/version.py


def test_outputs_get_normal_permissions(tmp_path):
    import os
    import stat

    from pendulab._internal.io import atomic_write_text

    path = tmp_path / "f.txt"
    atomic_write_text(path, "x")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert not list(tmp_path.glob(".f.txt.*.tmp"))


@pytest.mark.parametrize(("argv", "target", "said"), [
    (["reproduce", "--preset", "smoke", "--no-progress"], "pendulab.study.pipeline.run_study",
     "pendulab reproduce: interrupted; rerun the same command to resume (the finished "
     "stages are reused)"),
    (["compare", "--no-progress"], "pendulab.compare.compare",
     "pendulab compare: interrupted; rerun the same command to resume (the units already "
     "judged are kept)"),
])
def test_ctrl_c_says_what_a_rerun_keeps(capsys, tmp_path, monkeypatch, argv, target, said):
    def interrupted(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(target, interrupted)
    code = main([*argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 130 and err.strip().splitlines() == [said], err


def test_a_numpy_warning_is_one_line(capsys):
    from pendulab.cli import one_line_warnings

    with one_line_warnings():
        for _ in range(2):
            np.float64(1.0) / np.float64(0.0)       # twice: said once
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pendulab: warning: divide by zero "
                                               "encountered") and "test_cli.py:" in err[0]


@pytest.mark.parametrize(("argv", "said"), [
    # issue 26, item 20: absurd values were accepted in silence
    (["simulate", "--x0", "1e300,0,0,0"], "simulate: --x0 x = 1e+300 is out of range: allowed "
                                          "[-4, 4] m"),
    (["roa", "--box=-1e300,1e300"], "--box: x = 1e+300 is out of range"),
    (["sensitivity", "global", "--relative", "0"], "relative = 0 is out of range"),
])
def test_absurd_values_are_one_line(capsys, tmp_path, argv, said):
    code = main([*argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and said in err, err


def test_a_glob_after_a_one_value_option_says_to_repeat_it(capsys, tmp_path):
    for name in ("a.csv", "b.csv"):
        (tmp_path / name).write_text("")
    code, _, err = run(capsys, "identify", "--log", str(tmp_path / "a.csv"),
                       str(tmp_path / "b.csv"), "--out", str(tmp_path / "o"))
    assert code == 2 and err.count("\n") == 1
    assert "repeat it for each, e.g. --log a.csv --log b.csv" in err


@pytest.mark.slow
def test_a_policy_trained_on_another_plant_is_named_in_a_warning(capsys, tmp_path):
    from pendulab import lqr

    pol = lqr.design("lab")
    pol.metadata["params"] = {"B_c": 7.0}
    pol.save(tmp_path / "p.json")
    (tmp_path / "bc7.toml").write_text("[params]\nB_c = 7.0\n")
    args = ["margins", "--controller", str(tmp_path / "p.json")]
    code, _, err = run(capsys, *args, "--out", str(tmp_path / "a"))
    assert code == 0 and "trained on another plant (B_c=7)" in err
    code, _, err = run(capsys, *args, "--params", str(tmp_path / "bc7.toml"), "--out",
                       str(tmp_path / "b"))
    assert code == 0 and "another plant" not in err
