"""``pendulab lab --sweep`` and ``pendulab atlas`` on an executor: the files of
``--executor local`` and ``processes:2`` are byte-identical (a sweep's values and the
atlas's units, per controller: its searches of each kind of knob, its joint worst case,
its largest tap); a bad ``--executor`` is one line. The pool's workers import JAX and
compile the lab's loop (seconds each), so one pool serves every test of the module."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest

import pendulab  # noqa: F401  (enables float64)
from pendulab import controllers, lqr
from pendulab._internal import executor as executor_module
from pendulab.cli import main
from pendulab.params import NAMES
from pendulab.robustness.atlas import run_atlas
from pendulab.robustness.atlas_report import atlas_csv, atlas_json
from pendulab.virtual_lab.config import load_config

_real_open = executor_module.open_executor


@pytest.fixture(scope="module")
def pool():
    with _real_open("processes:2") as ex:
        for _ in range(ex.slots):  # the workers start (import JAX) while the tests run here
            ex.submit(abs, 0)
        yield ex


@pytest.fixture
def shared_pool(pool, monkeypatch):
    """The commands' ``processes:2`` is the module's pool (started once)."""

    @contextlib.contextmanager
    def opened(spec, **kwargs):
        spec = executor_module.parse_executor(spec) if isinstance(spec, str) else spec
        if spec.kind == "processes":
            yield pool
        else:
            with _real_open(spec, **kwargs) as ex:
                yield ex

    monkeypatch.setattr(executor_module, "open_executor", opened)
    return pool


@pytest.fixture(scope="module")
def policies(tmp_path_factory) -> dict[str, Path]:
    """The LQR and a fragile one (cart gains cut to 30 %: balances, breaks early)."""
    folder = tmp_path_factory.mktemp("policies")
    K = lqr.design("lab")
    paths = {"lqr": folder / "lqr.json", "bad": folder / "bad.json"}
    K.save(paths["lqr"])
    controllers.linear(np.asarray(K.metadata["K"]) * [0.3, 0.3, 1.0, 1.0]).save(paths["bad"])
    return paths


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())
            if p.is_file() and not p.name.startswith(".")}  # not the run lock (its pid)


def _run(args: list[str], capsys) -> str:
    code = main(args)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return captured.out.replace(args[args.index("--out") + 1], "OUT")


@pytest.mark.slow
def test_sweep_files_are_byte_identical_on_a_process_pool(policies, shared_pool, tmp_path,
                                                          capsys):
    # the true parameters and the noise are traced, and both controllers are linear: one
    # compiled loop for every value (the fragile one fails from K_t = +250 %)
    args = ["lab", "--policy", str(policies["lqr"]), "--policy", str(policies["bad"]),
            "--preset", "ideal", "--runs", "3", "--duration", "2",
            "--sweep", "K_t=0,2,2.5,5", "--sweep", "alpha_noise=0,0.05", "--no-plots"]
    printed = {e: _run([*args, "--out", str(tmp_path / e), "--executor", e], capsys)
               for e in ("local", "processes:2")}
    local, pooled = _files(tmp_path / "local"), _files(tmp_path / "processes:2")
    assert set(local) == {"sweep-K_t.csv", "sweep-alpha_noise.csv", "config.toml"}
    assert pooled == local and printed["processes:2"] == printed["local"]
    assert "K_t -> survived 0: 3/3, 2: 3/3, 2.5: 1/3, 5: 0/3" in printed["local"]


@pytest.fixture(scope="module")
def table(tmp_path_factory) -> Path:
    """A plausible box of 4 corners (B_c and K_t), not the shipped table's 4096."""
    path = tmp_path_factory.mktemp("table") / "u.toml"
    path.write_text("[parameters]\n" + "".join(
        f"{n} = {0.5 if n == 'B_c' else 0.1 if n == 'K_t' else 0}\n" for n in NAMES))
    return path


@pytest.mark.slow
def test_atlas_files_are_byte_identical_on_a_process_pool(policies, table, shared_pool,
                                                          tmp_path, capsys):
    """Protocol success: every kind of unit runs on the lab (the searches of a parameter
    and of an imperfection, the joint worst corner, the largest tap's bisection)."""
    preset = tmp_path / "short.toml"
    load_config("quanser-ip02").replace(protocol={"duration": 3.0}).to_toml(preset)
    args = ["atlas", "--controller", str(policies["bad"]), "--preset", str(preset),
            "--uncertainty", str(table), "--success", "protocol", "--runs", "4",
            "--iterations", "1", "--knob", "B_c+", "--knob", "friction", "--no-progress"]
    printed = {e: _run([*args, "--out", str(tmp_path / e), "--executor", e], capsys)
               for e in ("local", "processes:2")}
    local, pooled = _files(tmp_path / "local"), _files(tmp_path / "processes:2")
    assert {"atlas.csv", "atlas.md", "atlas.json", "tornado.png"} <= set(local)
    assert pooled == local and printed["processes:2"] == printed["local"]
    data = json.loads(local["atlas.json"])
    assert [r["status"] for r in data["rows"]] == ["not broken", "broken"]
    assert data["joint_worst_case"][0]["corners"] == 4 and len(data["largest_tap"]) == 1


@pytest.mark.slow
def test_atlas_criterion_units_of_two_controllers_match_the_batched_run(policies, table,
                                                                        shared_pool):
    """The criterion (the evaluation's simulation, not the lab) for the parameter
    searches and the joint worst case; the controllers' units come back in order."""
    from pendulab.controllers import load_controller

    ctrls = {name: load_controller(str(path)) for name, path in policies.items()}
    kw = dict(runs=4, iterations=2, knobs=["B_c+", "K_t-"], tap=False, uncertainty=table)
    here = run_atlas(ctrls, "quanser-ip02", **kw)
    there = run_atlas(ctrls, "quanser-ip02", executor=shared_pool, **kw)
    assert atlas_csv(there) == atlas_csv(here) and atlas_json(there) == atlas_json(here)
    assert [j.controller for j in there.joint] == ["lqr", "bad"]


@pytest.mark.parametrize("command", [
    ["lab", "--policy", "lqr", "--sweep", "delay=0,1"],
    ["atlas", "--controller", "lqr"],
])
@pytest.mark.parametrize("text", ["threads", "processes:0", "dask:", "slurm:gpus=2"])
def test_a_bad_executor_is_one_line(command, text, tmp_path, capsys):
    out = tmp_path / "o"
    code = main([*command, "--out", str(out), "--executor", text])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("pendulab: error: --executor = ") and "allowed local" in err
    assert not out.exists()


@pytest.mark.parametrize("extra", [[], ["--excite", "chirp"]])
def test_lab_refuses_a_pool_without_sweep(extra, tmp_path, capsys):
    code = main(["lab", "--policy", "lqr", *extra, "--out", str(tmp_path / "o"),
                 "--executor", "processes:2"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "only with --sweep" in err
