"""The documentation site (mkdocs.yml, tools/site_hooks.py, tools/gen_api.py): the API
pages cover every public module, links out of docs/ are rewritten or fail, and a strict
build fails on a broken link. CI builds the whole site in strict mode (.ci/run)."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_api_pages_cover_every_public_module():
    gen = _load("gen_api")
    assert gen.uncovered() == []
    assert gen.main(["--check"]) == 0, "run python tools/gen_api.py"
    listed = [line[4:] for p in (ROOT / "docs" / "api").glob("*.md")
              for line in p.read_text().splitlines() if line.startswith("::: ")]
    assert "pendulab.lqr" in listed and "pendulab.virtual_lab.unknown" in listed
    assert not any("._" in m for m in listed)          # private modules stay out
    assert len(listed) == len(set(listed))


def test_links_out_of_docs_are_rewritten():
    pytest.importorskip("mkdocs")
    hooks = _load("site_hooks")
    index = hooks.api_index()
    md = ("see [lqr.py](../src/pendulab/lqr.py), [lab](../src/pendulab/virtual_lab/), "
          "[test_models.py](../tests/test_models.py), [the bench](../benchmarks/bench_mpc.py)"
          ", [io](../src/pendulab/_internal/io.py), [rig](rig.md#x), [w](https://x.org)\n"
          "```\n[kept](../src/pendulab/lqr.py)\n```\n")
    out = hooks.rewrite(md, "", "t.md", index)
    assert "[lqr.py](api/core.md#pendulab.lqr)" in out
    assert "[lab](api/virtual_lab.md#pendulab.virtual_lab)" in out
    assert "`tests/test_models.py`" in out and "(../tests" not in out
    assert "the bench (`benchmarks/bench_mpc.py`)" in out
    assert "`src/pendulab/_internal/io.py`" in out
    assert "[rig](rig.md#x)" in out and "[w](https://x.org)" in out
    assert "[kept](../src/pendulab/lqr.py)" in out          # code keeps its text
    # from a page one folder down
    assert "[m](../api/core.md#pendulab.models)" in hooks.rewrite(
        "[m](../../src/pendulab/models.py)", "notebooks", "notebooks/x.md", index)


def test_sphinx_roles_and_doctests_become_markdown():
    pytest.importorskip("mkdocs")
    hooks = _load("site_hooks")
    fence = hooks._Fence(None)
    out = fence.run(["Uses :func:`~pendulab.lqr.design` and :mod:`pendulab.models`,",
                     ":func:`local` and :func:`pendulab._internal.io.atomic_write`.", "",
                     "    >>> 1 + 1", "    2", "", "```", ">>> kept", "```"])
    assert out[0] == "Uses [`design`][pendulab.lqr.design] and [`pendulab.models`]" \
        "[pendulab.models],"
    assert out[1] == "`local` and `pendulab._internal.io.atomic_write`."
    assert out[3:7] == ["    ```pycon", "    >>> 1 + 1", "    2", "    ```"]
    assert out[-3:] == ["```", ">>> kept", "```"]


def _tiny_site(tmp_path: Path, page: str) -> subprocess.CompletedProcess:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# Home\n\n## Two commands\n")
    (docs / "page.md").write_text(page)
    (tmp_path / "mkdocs.yml").write_text(textwrap.dedent(f"""\
        site_name: t
        docs_dir: docs
        site_dir: site
        strict: true
        hooks: [{ROOT / "tools" / "site_hooks.py"}]
        validation: {{anchors: warn, unrecognized_links: warn}}
        markdown_extensions:
          - toc: {{slugify: !!python/object/apply:pymdownx.slugs.slugify {{kwds: {{case: lower}}}}}}
        """))
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "-f",
                           str(tmp_path / "mkdocs.yml")], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)


@pytest.mark.parametrize("bad", ["[x](../src/pendulab/nonexistent.py)", "[x](missing.md)",
                                 "[x](index.md#no-such-anchor)"])
def test_strict_build_fails_on_a_broken_link(tmp_path, bad):
    pytest.importorskip("mkdocs")
    assert _tiny_site(tmp_path, "# Page\n\nfine: [home](index.md#two-commands)\n").returncode \
        == 0
    shutil.rmtree(tmp_path / "docs")
    r = _tiny_site(tmp_path, f"# Page\n\n{bad}\n")
    assert r.returncode != 0, r.stderr
