"""The report's HTML (markdown-it-py): anchors the contents link to, tables with an
escaped pipe in a cell, figures embedded with their caption as alt text, a missing
figure a one-line error."""

from __future__ import annotations

import pytest
from PIL import Image

from pendulab.errors import PendulabError
from pendulab.study.report.htmlpage import to_html
from pendulab.study.report.render import figure, table


def test_headings_tables_and_figures(tmp_path):
    Image.new("RGB", (4, 3), "red").save(tmp_path / "f.png")
    md = "\n".join(["# Title\n", "- [Region of attraction](#region-of-attraction)\n",
                    "## Region of attraction\n", "Some **bold** and `code`.\n",
                    table(["a", "b"], [[1, "|x| <= 0.2"]]),
                    figure("f.png", "A red square")])
    html = to_html(md, tmp_path)
    assert '<h2 id="region-of-attraction">Region of attraction</h2>' in html
    assert '<a href="#region-of-attraction">' in html
    assert "<table>" in html and "<td>|x| &lt;= 0.2</td>" in html
    assert 'alt="A red square"' in html and 'src="data:image/png;base64,' in html
    assert "<b>" not in html and "<strong>bold</strong>" in html and "<code>code</code>" in html
    assert "f.png" not in html                       # nothing refers outside the file


def test_a_missing_figure_is_a_one_line_error(tmp_path):
    with pytest.raises(PendulabError, match=r"report: figure .*gone.png cannot be read"):
        to_html(figure("gone.png", "lost"), tmp_path)
