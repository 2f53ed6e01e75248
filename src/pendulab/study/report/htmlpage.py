"""The report as one self-contained HTML file: :func:`pendulab.study.report.render.markdown`
rendered by markdown-it-py (CommonMark with GitHub's tables), every heading given the
anchor the table of contents links to, every figure embedded as a data URI with its
caption as alt text."""

from __future__ import annotations

import base64
import html
from pathlib import Path

from markdown_it import MarkdownIt
from markdown_it.token import Token

from pendulab.errors import PendulabError
from pendulab.study.report.render import slug

__all__ = ["to_html"]

_STYLE = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;"
          "padding:0 1em;color:#222}table{border-collapse:collapse;margin:1em 0}"
          "td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:top;font-size:14px}"
          "th{background:#f2f4f7}img{max-width:100%}"
          "code{background:#f4f4f4;padding:0 3px}")
_MIME = {".png": "image/png", ".gif": "image/gif", ".svg": "image/svg+xml"}


def _data_uri(path: Path) -> str:
    try:
        data = base64.b64encode(path.read_bytes()).decode()
    except OSError as err:
        raise PendulabError(f"report: figure {path} cannot be read ({err.strerror or err})"
                            ) from None
    return f"data:{_MIME.get(path.suffix.lower(), 'application/octet-stream')};base64,{data}"


def _embed(tokens: list[Token], run_dir: Path) -> None:
    """Anchors on headings (:func:`slug`, the links of the contents) and figures inlined."""
    for i, tok in enumerate(tokens):
        if tok.type == "heading_open":
            tok.attrSet("id", slug(tokens[i + 1].content))
        for child in tok.children or ():
            if child.type == "image":
                src = str(child.attrGet("src") or "")
                if not src.startswith("data:"):
                    child.attrSet("src", _data_uri(run_dir / src))


def to_html(md: str, run_dir: Path) -> str:
    """The report's markdown as one HTML file that stands alone (figures embedded)."""
    parser = MarkdownIt("commonmark", {"html": False}).enable("table")
    tokens = parser.parse(md)
    _embed(tokens, Path(run_dir))
    body = parser.renderer.render(tokens, parser.options, {})
    return ("<!doctype html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape('pendulab report')}</title><style>{_STYLE}</style>"
            "</head><body>\n" + body + "</body></html>\n")
