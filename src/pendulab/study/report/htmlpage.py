"""The report as one self-contained HTML file: a small markdown-to-HTML rendering
(headings, tables, figures, paragraphs) of :func:`pendulab.study.report.render.markdown`,
with every figure embedded as a data URI."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from pendulab.study.report.render import slug

__all__ = ["to_html"]

def _inline(s: str) -> str:
    s = html.escape(s)
    s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
    s = re.sub(r"`(.+?)`", r"<code>\1</code>", s)
    s = re.sub(r"\[([^\]]+)\]\((#[\w-]+)\)", r'<a href="\2">\1</a>', s)
    return re.sub(r"\*(.+?)\*", r"<i>\1</i>", s)


def _html_table(rows: list[list[str]]) -> str:
    head, rest = rows[0], rows[2:]  # rows[1] is the |---| line
    t = ["<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr>"]
    t += ["<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rest]
    return "".join(t) + "</table>"


def _html_figure(line: str, run_dir: Path) -> str | None:
    m = re.match(r"!\[(.*)\]\((.*)\)", line)
    if not m:
        return None
    p = run_dir / m.group(2)
    mime = "image/gif" if p.suffix == ".gif" else "image/png"
    data = base64.b64encode(p.read_bytes()).decode()
    return f'<figure><img alt="{html.escape(m.group(1))}" src="data:{mime};base64,{data}"></figure>'


_STYLE = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;"
          "padding:0 1em;color:#222}table{border-collapse:collapse;margin:1em 0}"
          "td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:top;font-size:14px}"
          "th{background:#f2f4f7}img{max-width:100%}figure{margin:1em 0}"
          "code{background:#f4f4f4;padding:0 3px}")


def to_html(md: str, run_dir: Path) -> str:
    """A small markdown-to-HTML rendering (headings, tables, figures, paragraphs) with
    every figure embedded, so the file stands alone."""
    body, lines, i = [], md.splitlines(), 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            title = line[level:].strip()
            body.append(f'<h{level} id="{slug(title)}">{_inline(title)}</h{level}>')
        elif line.startswith("!["):
            fig = _html_figure(line, run_dir)
            if fig:
                body.append(fig)
        elif line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                cells = re.split(r"(?<!\\)\|", lines[i].strip()[1:-1])
                rows.append([c.strip().replace("\\|", "|") for c in cells])
                i += 1
            body.append(_html_table(rows))
            continue
        elif line.strip():
            body.append(f"<p>{_inline(line)}</p>")
        i += 1
    return ("<!doctype html><html><head><meta charset='utf-8'><title>pendulab report"
            f"</title><style>{_STYLE}</style></head><body>" + "\n".join(body) +
            "</body></html>\n")
