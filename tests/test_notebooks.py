"""The notebooks in docs/notebooks: valid nbformat v4, committed without outputs.

A fast check that runs nothing (CI runs the notebooks themselves with
``pytest --nbmake docs/notebooks``): every notebook validates against the nbformat v4
schema, has a ``python3`` kernel spec, every code cell is stripped (no outputs, a null
execution count) and no notebook carries widget state; the four notebooks README names are
there.
"""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "docs" / "notebooks"
EXPECTED = ("01_quickstart.ipynb", "02_the_paper.ipynb", "03_commissioning.ipynb",
            "04_sensitivity_and_roa.ipynb")
PATHS = sorted(NOTEBOOKS.glob("*.ipynb"))


def test_the_four_notebooks_are_there():
    names = {p.name for p in PATHS}
    missing = [n for n in EXPECTED if n not in names]
    assert not missing, f"missing from docs/notebooks: {missing}"


@pytest.mark.parametrize("path", PATHS, ids=[p.name for p in PATHS])
def test_notebook_is_valid_v4_and_stripped(path):
    nb = nbformat.read(path, as_version=nbformat.NO_CONVERT)
    assert nb.nbformat == 4, f"{path.name}: nbformat {nb.nbformat}, expected 4"
    nbformat.validate(nb)
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3", path.name
    assert "widgets" not in nb.metadata, f"{path.name}: metadata.widgets must be stripped"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name}: no code cell"
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        assert cell.outputs == [], f"{path.name}: cell {i} has outputs (strip them)"
        assert cell.execution_count is None, \
            f"{path.name}: cell {i} has execution_count {cell.execution_count} (strip it)"
        assert "widgets" not in cell.get("metadata", {}), f"{path.name}: cell {i} widgets"
