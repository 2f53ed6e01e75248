"""MkDocs hooks for pendulab's documentation site (``mkdocs.yml``; docs/site.md).

The docs/ pages are written to be read on a repository browser too, so they link to the
code as ``../src/pendulab/x.py`` and to tests and benchmarks as ``../tests/...``; README.md
(the site's home page) links ``docs/x.md``. Those targets are outside the site. These
hooks rewrite them, page by page, before MkDocs resolves links:

* a public module or package (``../src/pendulab/a/b.py``, ``../src/pendulab/a/``) links to
  its entry in the API reference (``api/<group>.md#pendulab.a.b``, written by
  ``tools/gen_api.py``);
* any other file of the repository (tests, benchmarks, private modules, ``.ci/run``)
  becomes its path as code: the site has no copy of it;
* a target that does not exist in the repository is an error, so that ``mkdocs build
  --strict`` keeps failing on a broken link, as it does for links between pages.

README.md becomes the home page (``index.md``) with its ``docs/`` prefixes stripped.

The docstrings keep their runnable ``>>>`` examples (pytest runs them as doctests) in the
prose as well as in numpydoc's Examples sections; Markdown would read ``>>>`` as nested
quotes, so :class:`DoctestFence` fences every such run of lines as ``pycon`` code. They
also cross-reference with Sphinx's roles (``:func:`~pendulab.lqr.design```); a role
naming a full ``pendulab.`` path becomes an autorefs link (a target that does not exist
fails the strict build), a short one its name as code.
"""

from __future__ import annotations

import logging
import posixpath
import re
from pathlib import Path

from markdown import Extension
from markdown.preprocessors import Preprocessor
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

log = logging.getLogger("mkdocs.plugins.pendulab")

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# [text](target) not preceded by "!" (images stay as written: they live in docs/img).
LINK = re.compile(r"(?<!!)\[(?P<text>[^\]\n]*)\]\((?P<target>[^)\s]+)\)")
ROLE = re.compile(r":(?:py:)?(?:func|class|mod|data|attr|meth|exc|obj):`(~?)([^`<>]+)`")
DIRECTIVE = re.compile(r"^::: (pendulab(?:\.\w+)*)\s*$", re.M)


def api_index() -> dict[str, str]:
    """Module name -> the API page (relative to docs/) that documents it."""
    out = {}
    for page in sorted((DOCS / "api").glob("*.md")):
        for name in DIRECTIVE.findall(page.read_text(encoding="utf-8")):
            out[name] = f"api/{page.name}"
    return out


def module_of(path: str) -> str | None:
    """``src/pendulab/a/b.py`` -> ``pendulab.a.b`` (packages by their folder), or None."""
    p = path.rstrip("/")
    if not p.startswith("src/pendulab"):
        return None
    p = p[len("src/"):]
    if p.endswith("/__init__.py"):
        p = p[: -len("/__init__.py")]
    elif p.endswith(".py"):
        p = p[:-3]
    return p.replace("/", ".")


def rewrite(markdown: str, page_dir: str, where: str, index: dict[str, str]) -> str:
    """``markdown`` of the page ``where`` (its folder ``page_dir`` under docs/, as the
    source was written) with every link into the repository outside docs/ rewritten."""

    def repl(m: re.Match) -> str:
        text, target = m.group("text"), m.group("target")
        if re.match(r"^[a-z]+:|^#|^mailto:", target):
            return m.group(0)
        path = target.partition("#")[0]
        repo_path = posixpath.normpath(posixpath.join("docs", page_dir, path))
        if repo_path.startswith("docs/"):
            return m.group(0)                  # a page of the site: MkDocs checks it
        if not (ROOT / repo_path).exists():
            log.warning("%s links to %s, which is not in the repository", where, target)
            return m.group(0)
        here = posixpath.join(page_dir) or "."
        module = module_of(repo_path)
        if module is not None and module in index:
            rel = posixpath.relpath(index[module], here)
            return f"[{text}]({rel}#{module})"
        shown = repo_path + ("/" if target.endswith("/") else "")
        code = f"`{shown}`"
        bare = text.strip("`")
        return code if bare in (shown, posixpath.basename(repo_path.rstrip("/"))) \
            else f"{text} ({code})"

    # Fenced code keeps its text: split on fences, rewrite the prose between them.
    parts = re.split(r"(^```.*?^```[^\n]*$)", markdown, flags=re.M | re.S)
    return "".join(p if p.startswith("```") else LINK.sub(repl, p) for p in parts)


def role(m: re.Match) -> str:
    """One Sphinx role as Markdown: ``~`` shows the last name only."""
    tilde, name = m.group(1), m.group(2).strip()
    shown = name.rsplit(".", 1)[-1] if tilde else name
    if name.startswith("pendulab.") and not any(p.startswith("_") for p in name.split(".")):
        return f"[`{shown}`][{name}]"
    return f"`{shown}`"


class _Fence(Preprocessor):
    """A run of ``>>>`` lines and their output (up to a blank line), outside fenced code,
    becomes a fenced ``pycon`` block; Sphinx roles in the prose become links (:func:`role`).
    """

    def run(self, lines: list[str]) -> list[str]:
        out: list[str] = []
        fenced = doctest = False
        indent = ""
        for line in lines:
            stripped = line.lstrip()
            if doctest and (not stripped or not line.startswith(indent)):
                out.append(indent + "```")
                doctest = False
            if not doctest and stripped.startswith(("```", "~~~")):
                fenced = not fenced
            elif not fenced and not doctest and stripped.startswith(">>>"):
                indent = line[: len(line) - len(stripped)]
                out.append(indent + "```pycon")
                doctest = True
            out.append(line if fenced or doctest else ROLE.sub(role, line))
        if doctest:
            out.append(indent + "```")
        return out


class DoctestFence(Extension):
    """The Markdown extension of :class:`_Fence` (before the fenced-code preprocessor)."""

    def extendMarkdown(self, md) -> None:
        md.preprocessors.register(_Fence(md), "pendulab_doctest", 40)


@event_priority(100)          # before mkdocstrings reads the Markdown extensions
def on_config(config):
    config.markdown_extensions.append(DoctestFence())
    return config


def on_files(files, config):
    """Add README.md as the home page ``index.md`` (unless the docs have one)."""
    if files.get_file_from_path("index.md") is None:
        files.append(File.generated(config, "index.md",
                                    content=(ROOT / "README.md").read_text(encoding="utf-8")))
    return files


def on_page_markdown(markdown, page, config, files):
    src = page.file.src_uri
    index = api_index()
    if src == "index.md":                      # README.md, written from the repository's root
        return rewrite(re.sub(r"\]\((?![a-z]+:|#)(docs/)?", lambda m: "](" if m.group(1)
                              else "](../", markdown), "", "README.md", index)
    return rewrite(markdown, posixpath.dirname(src), src, index)
