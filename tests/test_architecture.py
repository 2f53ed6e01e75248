"""The architecture of docs/architecture.md, checked on the source.

* the import graph (read from the AST, function-level imports included) has no cycle;
* no module imports another module's ``_private`` name;
* every import goes down the layers (or stays inside its own package);
* no package attribute hides a submodule (``import pendulab.x as m`` gives the module);
* every module declares ``__all__``, and everything in it exists;
* modules and functions stay short, except the kernels listed here with their reason;
* the study's stage keys follow the real import closure: an edit to a module changes the
  keys of exactly the stages whose code reaches it.
"""

from __future__ import annotations

import ast
import importlib
import shutil
import sys
import textwrap
from pathlib import Path

import pytest

import pendulab
from pendulab._internal.imports import Import, closure, cycles, import_graph, module_files

ROOT = Path(pendulab.__file__).resolve().parent
GRAPH = import_graph(ROOT)
MODULES = module_files(ROOT)

#: The layers, bottom first. A module may import from lower layers and from its own
#: group; groups of one layer do not import each other. Core modules form one group
#: (they import each other in one acyclic order, which the cycle test checks).
LAYERS: list[list[str]] = [
    ["pendulab.errors pendulab._internal"],
    ["pendulab.params pendulab.models pendulab.integrators pendulab.controllers "
     "pendulab.simulation pendulab.batch pendulab.lqr pendulab.mpc pendulab.nmpc pendulab.safety "
     "pendulab.stats pendulab.plotting "
     "pendulab.sensing pendulab.runlog pendulab.telemetry"],
    ["pendulab.envs"],
    ["pendulab.train", "pendulab.evaluate", "pendulab.sensitivity", "pendulab.roa",
     "pendulab.virtual_lab", "pendulab.baselines", "pendulab.sysid"],
    ["pendulab.robustness", "pendulab.rig", "pendulab.swingup"],
    ["pendulab.compare"],
    ["pendulab.study", "pendulab.export", "pendulab.commission"],
    ["pendulab.cli pendulab.__main__", "pendulab"],
]


def _owner(module: str) -> tuple[int, int]:
    """(layer, group) of a module: the longest prefix that names a group."""
    best: tuple[int, int, int] | None = None
    for li, layer in enumerate(LAYERS):
        for gi, group in enumerate(layer):
            for prefix in group.split():
                if module == prefix or module.startswith(prefix + "."):
                    if best is None or len(prefix) > best[2]:
                        best = (li, gi, len(prefix))
    assert best is not None, f"{module} is in no layer of LAYERS (docs/architecture.md)"
    return best[0], best[1]


def test_the_graph_reader_sees_cycles_private_names_and_lazy_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pendulab.b import _hidden\n")
    (pkg / "b.py").write_text("def f():\n    from pendulab import a\n"
                              "if TYPE_CHECKING:\n    from pendulab.sub import c\n")
    (pkg / "sub" / "__init__.py").write_text("from .c import x\n")
    (pkg / "sub" / "c.py").write_text("x = 1\n")
    g = import_graph(pkg)
    assert cycles(g) == [["pendulab.a", "pendulab.b"]]
    assert Import("pendulab.a", "pendulab.b", "_hidden", 1) in g["pendulab.a"]
    assert [i.target for i in g["pendulab.sub"]] == ["pendulab.sub.c"]
    assert closure(g, ["pendulab.sub.c"]) == {"pendulab", "pendulab.sub", "pendulab.sub.c"}


def test_no_import_cycles():
    assert cycles(GRAPH) == []


def test_no_private_names_imported_from_other_modules():
    bad = [f"{i.importer}:{i.line} imports {i.target}.{i.name}"
           for imps in GRAPH.values() for i in imps
           if i.name and i.name.startswith("_") and not i.name.startswith("__")]
    assert bad == []


def test_imports_go_down_the_layers():
    bad = []
    for imps in GRAPH.values():
        for i in imps:
            (li, gi), (lj, gj) = _owner(i.importer), _owner(i.target)
            if lj > li or (lj == li and gj != gi):
                bad.append(f"{i.importer}:{i.line} imports {i.target}")
    assert bad == []


@pytest.mark.parametrize("name", sorted(MODULES))
def test_module_attributes_are_the_submodules(name):
    if name.endswith("__main__"):
        return
    module = importlib.import_module(name)
    if "." in name:
        parent, leaf = name.rsplit(".", 1)
        assert getattr(sys.modules[parent], leaf) is module, (
            f"{parent}.{leaf} is not the module {name}: a name in {parent}/__init__.py "
            "hides it")


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_declares_all(name):
    if name.endswith("__main__"):
        return
    tree = ast.parse(MODULES[name].read_text())
    declared = [n for n in tree.body if (
        isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__"
                                          for t in n.targets)) or (
        isinstance(n, ast.AnnAssign) and getattr(n.target, "id", None) == "__all__")]
    assert declared, f"{name} has no __all__"
    module = importlib.import_module(name)
    missing = [n for n in module.__all__ if not hasattr(module, n)]
    assert missing == []


#: Longer than the limits below on purpose; each with the reason.
LONG_FUNCTIONS: dict[str, str] = {}
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60


def _code_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """A function's lines without its docstring (numpydoc sections and equations are
    wanted, not counted)."""
    body = node.body
    if (len(body) > 1 and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
        return (node.end_lineno - node.lineno + 1) - (body[0].end_lineno - body[0].lineno + 1)
    return node.end_lineno - node.lineno + 1


def test_modules_and_functions_are_short():
    long_modules, long_functions = [], []
    for name, path in MODULES.items():
        text = path.read_text()
        if text.count("\n") > MAX_MODULE_LINES:
            long_modules.append(f"{name}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                size = _code_lines(node)
                key = f"{name}.{node.name}"
                if size > MAX_FUNCTION_LINES and key not in LONG_FUNCTIONS:
                    long_functions.append(f"{key}: {size} lines")
    assert long_modules == []
    assert long_functions == []


# -- stage keys follow the import closure ------------------------------------------------------
def _keys(root: Path) -> dict[str, str]:
    from pendulab.study.config import PRESETS
    from pendulab.study.pipeline import STAGES
    from pendulab.study.stage import stage_keys

    return stage_keys(PRESETS["smoke"], STAGES, root)


def _changed_by_editing(root: Path, module_path: str) -> set[str]:
    before = _keys(root)
    target = root / module_path
    target.write_text(target.read_text() + "\n# an edit\n")
    after = _keys(root)
    target.write_text(target.read_text().removesuffix("\n# an edit\n"))
    assert _keys(root) == before
    return {k for k in before if before[k] != after[k]}


ALL_STAGES = {"train", "evaluate", "sensitivity", "dgsm", "roa", "lab", "robustness", "transfer",
              "swingup", "report"}


@pytest.mark.slow
@pytest.mark.parametrize(("module_path", "expected"), [
    # the float32 sin/cos polynomials: the REINFORCE kernel runs them, so training is
    # redone, and with it every stage that reads the trained controllers
    ("_internal/vecmath.py", ALL_STAGES),
    ("train/log.py", ALL_STAGES),      # the swing-up trains too (the train package)
    # the batched rollout: cross-evaluation, the region of attraction, the atlas and the
    # comparison of recipes (which cross-evaluates and runs the atlas), not training
    # (and the swing-up's, whose catch region is certified by the ROA machinery)
    ("batch.py", {"evaluate", "roa", "robustness", "transfer", "swingup", "report"}),
    ("evaluate/core.py", {"evaluate", "robustness", "transfer", "report"}),  # atlas criterion
    ("sensitivity/dgsm.py", {"dgsm", "report"}),
    ("sensitivity/local.py", {"sensitivity", "report"}),
    ("virtual_lab/sensors.py", {"lab", "robustness", "transfer", "swingup", "report"}),
    ("robustness/margins.py", {"robustness", "transfer", "report"}),
    ("roa/plot.py", {"roa", "swingup", "report"}),
    ("models.py", ALL_STAGES),           # the physics: everything
    ("cli/roa.py", set()),               # the command line runs no stage
])
def test_editing_a_module_changes_exactly_the_keys_of_the_stages_that_run_it(
        tmp_path, module_path, expected):
    copy = tmp_path / "pendulab"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert _changed_by_editing(copy, module_path) == expected


def test_a_new_import_joins_the_closure(tmp_path):
    copy = tmp_path / "pendulab"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    stage = copy / "study" / "stages" / "sensitivity.py"
    stage.write_text(stage.read_text() + textwrap.dedent("""
        def _uses_batch():
            from pendulab.batch import rollout  # noqa: F401
        """))
    assert "sensitivity" in _changed_by_editing(copy, "batch.py")
