"""psirl.report: Markdown and self-contained HTML from report.json; psirl report on the command line."""

import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest
from matplotlib.figure import Figure

from psirl.cli import main
from psirl.report import load_manifest, save_manifest, write_report


def _png(path):
    fig = Figure(figsize=(2, 2))
    fig.subplots().imshow(np.arange(4.0).reshape(2, 2))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")


BLOCKS = [
    {"type": "text", "text": "**Fairness.** baselines at `20` epochs <b>not html</b>"},
    {"type": "heading", "text": "Tables", "level": 2},
    {"type": "table", "caption": "EVD", "columns": ["method", "EVD mean"], "rows": [["SIRL", "0.24 ± 0.13"]]},
    {"type": "figure", "path": "figures/a.png", "caption": "a figure"},
    {"type": "code", "text": '{"seed": 0}'},
]


class _Resources(HTMLParser):
    def __init__(self):
        super().__init__()
        self.urls, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.urls += [v for k, v in attrs if k in ("src", "href") and v is not None]


def test_markdown_and_html(tmp_path):
    _png(tmp_path / "figures" / "a.png")
    save_manifest(tmp_path, "A report", BLOCKS)
    md_path, html_path = write_report(tmp_path)
    md = md_path.read_text()
    assert md.startswith("# A report")
    assert "| SIRL | 0.24 ± 0.13 |" in md and "![a figure](figures/a.png)" in md and "```" in md
    page = html_path.read_text()
    parser = _Resources()
    parser.feed(page)
    # self-contained: every resource is an embedded PNG, no scripts, no stylesheet links
    assert parser.urls and all(u.startswith("data:image/png;base64,") for u in parser.urls)
    assert "script" not in parser.tags and "link" not in parser.tags
    assert "<strong>Fairness.</strong>" in page and "<code>20</code>" in page
    assert "&lt;b&gt;not html&lt;/b&gt;" in page  # text is escaped, not injected
    assert re.search(r"<td>SIRL</td><td>0.24 ± 0.13</td>", page)


def test_missing_figure_writes_nothing(tmp_path):
    save_manifest(tmp_path, "A report", BLOCKS)
    with pytest.raises(FileNotFoundError, match="a.png"):
        write_report(tmp_path)
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "report.html").exists()


def test_bad_blocks_are_named(tmp_path):
    with pytest.raises(ValueError, match="block 0.*type 'chart'"):
        save_manifest(tmp_path, "x", [{"type": "chart"}])
    with pytest.raises(ValueError, match="row 0 has 1 cells, the header 2"):
        save_manifest(tmp_path, "x", [{"type": "table", "columns": ["a", "b"], "rows": [["1"]]}])
    (tmp_path / "report.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_manifest(tmp_path)


def test_combined_report_of_experiment_folders(tmp_path):
    for name in ("recovery", "transfer"):
        _png(tmp_path / name / "figures" / "a.png")
        save_manifest(tmp_path / name, name.title(), BLOCKS)
    manifest = load_manifest(tmp_path)
    headings = [b["text"] for b in manifest["blocks"] if b["type"] == "heading" and b["level"] == 2]
    assert headings == ["Recovery", "Transfer"]
    figures = [b["path"] for b in manifest["blocks"] if b["type"] == "figure"]
    assert figures == ["recovery/figures/a.png", "transfer/figures/a.png"]
    write_report(tmp_path)
    assert (tmp_path / "report.html").read_text().count("data:image/png;base64,") == 2


def test_cli_report(tmp_path, capsys):
    _png(tmp_path / "figures" / "a.png")
    save_manifest(tmp_path, "A report", BLOCKS)
    assert main(["report", str(tmp_path)]) == 0
    assert (tmp_path / "report.html").exists()
    assert str(tmp_path / "report.md") in capsys.readouterr().out
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("psirl: error:") and "report.json" in err and err.count("\n") == 1


def test_manifest_json_has_no_nan(tmp_path):
    with pytest.raises(ValueError):
        save_manifest(tmp_path, "x", [{"type": "text", "text": float("nan")}])
    assert not (tmp_path / "report.json").exists()
    save_manifest(tmp_path, "x", [{"type": "text", "text": "ok"}])
    assert json.loads((tmp_path / "report.json").read_text())["title"] == "x"
