"""README and docs: the Python snippet runs in an empty folder, every relative link
resolves inside the repository, and nothing points outside it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.mark.slow
def test_the_readme_snippet_runs_in_an_empty_folder(tmp_path):
    blocks = _python_blocks((ROOT / "README.md").read_text())
    assert blocks, "README has a Python snippet"
    for code in blocks:
        done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_resolve_inside_the_repository(page):
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+://|mailto:|#", target):
            continue
        path = (page.parent / target.split("#")[0]).resolve()
        assert path.is_relative_to(ROOT), f"{page.name} links outside the repository: {target}"
        assert path.exists(), f"{page.name}: broken link {target}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_no_page_relies_on_the_shared_reference_folder(page):
    # the paper's folder is not part of an installed or cloned pendulab
    assert "shared/reference" not in page.read_text(), page.name


def test_readme_anchors_exist():
    text = (ROOT / "README.md").read_text()
    for page, anchor in re.findall(r"\]\((docs/[\w.-]+\.md)#([\w-]+)\)", text):
        headings = re.findall(r"^#+ (.+)$", (ROOT / page).read_text(), flags=re.M)
        slugs = {re.sub(r"[^\w\- ]", "", h).strip().lower().replace(" ", "-")
                 for h in headings}
        assert anchor in slugs, f"README links {page}#{anchor}, not a heading there"
